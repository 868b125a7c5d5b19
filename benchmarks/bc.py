"""The VertiCoder paper's deployment protocol as a benchmark: behaviour cloning across the rock
testbed (paper, real robot: VertiCoder BC 8/10, 14.47 +- 1.81 s; E2E BC 7/10, 12.28 +- 2.69 s), with
the MPPI pipelines on the same tasks, as the paper compares them.

Tasks (fixed, held out from every training set -- tests/test_demonstrations.py asserts it):

- ``deploy``: the paper's task, cross the rock testbed from start (0.3, 0.65) to the far end
  (2.8, 0.65) on :data:`DEPLOY_SEEDS` (10 rock testbeds, ``rock_testbed`` default parameters);
- ``suite`` (``--suite-per-level N``): the first N certified tasks of each level of
  benchmarks/suites/closed_loop_v2.json (physics-certified passable).

Per task set and pipeline: success k/n with its Wilson 95 % interval, time of the successes
(mean +- std), the failure mix, mean |roll| / |pitch|, plan time; per pipeline against
``verticoder-bc`` on the same tasks: the exact McNemar test of the paired outcomes. Episodes run in
lockstep through :func:`vertiplan.bench_suite.run_one` (the suite's episode runner) and are appended
to ``<out>/<name>.records.jsonl``: a killed run resumes where it stopped.

    .venv/bin/python benchmarks/bc.py                          # 10 testbeds, 3 pipelines
    .venv/bin/python benchmarks/bc.py --suite-per-level 1 --pipelines verticoder-bc,e2e-bc,kinematic-mppi
    .venv/bin/python benchmarks/bc.py --quick                  # 2 tasks, short: tests the script

Writes benchmarks/results/<name>.{json,md,png} (name default ``bc_pipelines``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vertiplan as vp  # noqa: E402
from benchmarks._common import write_results  # noqa: E402
from benchmarks.closed_loop import certified_per_level  # noqa: E402
from vertiplan.bench_suite import (  # noqa: E402
    EpisodeSpec,
    Task,
    append_record,
    certified_tasks,
    load_suite,
    mcnemar_exact,
    read_records,
    run_one,
    wilson,
)

PIPELINES = ("verticoder-bc", "e2e-bc", "kinematic-mppi")
START = (0.3, 0.65, 0.0)
GOAL = vp.Goal(2.8, 0.65)
DEPLOY_SEEDS = tuple(range(100, 110))
"""Rock testbeds of the deployment task (the paper's testbed, held out from all training data)."""
DEPLOY_MAX_TIME = 30.0
SUITE = Path(__file__).resolve().parent / "suites" / "closed_loop_v2.json"
PAPER = (
    {"pipeline": "paper: VertiCoder BC (real robot)", "k": 8, "n": 10, "time": (14.47, 1.81)},
    {"pipeline": "paper: E2E BC (real robot)", "k": 7, "n": 10, "time": (12.28, 2.69)},
)
REFERENCE = "verticoder-bc"


def deploy_tasks(
    seeds: tuple[int, ...] | list[int] = DEPLOY_SEEDS, max_time: float = DEPLOY_MAX_TIME
) -> list[Task]:
    """The paper's task on each rock testbed seed: start (0.3, 0.65) -> goal (2.8, 0.65)."""
    return [
        Task(
            id=f"deploy/{s}",
            level="deploy",
            generator="rock_testbed",
            params={},
            seed=int(s),
            start=START,
            goal=(GOAL.x, GOAL.y),
            max_time=float(max_time),
        )
        for s in seeds
    ]


def suite_tasks(per_level: int, suite: Path = SUITE) -> list[Task]:
    """The first ``per_level`` certified tasks of each level of ``suite`` (its .certs.jsonl)."""
    if per_level <= 0:
        return []
    s = load_suite(suite)
    certified = certified_tasks(suite.with_suffix("").with_suffix(".certs.jsonl"))
    return [t for ts in certified_per_level(s, certified, None, per_level) for t in ts]


def summarize(records: list[dict[str, Any]], reference: str = REFERENCE) -> list[dict[str, Any]]:
    """One row per (task set, pipeline): success k/n, Wilson 95 %, time mean +- std of successes,
    failure mix, attitude, plan time, and the paired exact McNemar p against ``reference``."""
    rows = []
    sets = list(dict.fromkeys(("deploy" if r["level"] == "deploy" else "suite") for r in records))
    for ts in sets:
        rs = [r for r in records if ("deploy" if r["level"] == "deploy" else "suite") == ts]
        pipes = list(dict.fromkeys(r["pipeline"] for r in rs))
        by = {p: {r["task"]: r for r in rs if r["pipeline"] == p} for p in pipes}
        for p in pipes:
            res = list(by[p].values())
            k, n = sum(r["success"] for r in res), len(res)
            lo, hi = wilson(k, n)
            times = [r["time"] for r in res if r["success"]]
            mix: dict[str, int] = {}
            for r in res:
                mix[r["reason"]] = mix.get(r["reason"], 0) + 1
            row: dict[str, Any] = {
                "tasks": ts,
                "pipeline": p,
                "success": f"{k}/{n}",
                "wilson95": f"[{lo:.2f}, {hi:.2f}]",
                "time_s": f"{np.mean(times):.2f} +- {np.std(times):.2f}" if times else "-",
                "outcomes": ", ".join(f"{a} {b}" for a, b in sorted(mix.items())),
                "mean_abs_roll_deg": round(float(np.degrees(np.mean([r["mean_abs_roll"] for r in res]))), 2),
                "mean_abs_pitch_deg": round(
                    float(np.degrees(np.mean([r["mean_abs_pitch"] for r in res]))), 2
                ),
                "plan_ms_p50": round(float(np.median([r["plan_p50_ms"] for r in res])), 1),
                "k": int(k),
                "n": int(n),
            }
            if reference in by and p != reference:
                common = sorted(set(by[p]) & set(by[reference]))
                b = sum(by[reference][t]["success"] and not by[p][t]["success"] for t in common)
                c = sum(by[p][t]["success"] and not by[reference][t]["success"] for t in common)
                row[f"vs {reference}"] = f"{b}:{c} p={mcnemar_exact(b, c):.3g}"
            else:
                row[f"vs {reference}"] = "-"
            rows.append(row)
    for pr in PAPER:
        lo, hi = wilson(pr["k"], pr["n"])
        rows.append(
            {
                "tasks": "paper",
                "pipeline": pr["pipeline"],
                "success": f"{pr['k']}/{pr['n']}",
                "wilson95": f"[{lo:.2f}, {hi:.2f}]",
                "time_s": f"{pr['time'][0]:.2f} +- {pr['time'][1]:.2f}",
                "outcomes": "-",
                "k": pr["k"],
                "n": pr["n"],
            }
        )
    return rows


def run(
    pipelines: list[str],
    tasks: list[Task],
    records_path: Path,
    seed: int = 0,
    log: Any = None,
    weights: dict[str, str] | None = None,
) -> list[dict[str, Any]]:
    """Run every (pipeline, task) episode not yet in ``records_path``; return the records.
    ``weights``: BC pipeline -> checkpoint stem to drive with instead of the shipped weights."""
    weights = weights or {}
    if not tasks:
        raise ValueError("no tasks to run")
    from vertiplan.planners.pipelines import check_planner_name

    for p in pipelines:
        check_planner_name(p)  # ValueError naming the known ones
    done = {r["key"]: r for r in read_records(records_path)}
    out = []
    for p in pipelines:
        for t in tasks:
            w = weights.get(p)
            spec = EpisodeSpec(
                task=t,
                pipeline=p,
                seed=seed,
                settings={"checkpoint": w} if w else {},
                config=f"deploy:{w}" if w else "deploy",
            )
            r = done.get(spec.key)
            if r is None:
                r = run_one(spec)
                for big in ("poses", "actions", "plan_ms"):  # the trajectory: not needed here
                    r.pop(big, None)
                append_record(records_path, r)
            if log is not None:
                print(f"[bc] {p} {t.id}: {r['reason']} in {r['time']:.1f} s", file=log, flush=True)
            out.append(r)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pipelines", default=",".join(PIPELINES))
    ap.add_argument("--seeds", default=",".join(map(str, DEPLOY_SEEDS)), help="deployment rock testbeds")
    ap.add_argument(
        "--max-time", type=float, default=DEPLOY_MAX_TIME, help="simulated s per deployment episode"
    )
    ap.add_argument(
        "--suite-per-level", type=int, default=0, help="certified suite tasks per level (0: none)"
    )
    ap.add_argument("--seed", type=int, default=0, help="planner seed")
    ap.add_argument("--name", default="bc_pipelines", help="results file stem")
    ap.add_argument("--label", default="", help="free text in the notes (e.g. which weights)")
    ap.add_argument("--verticoder-bc-weights", help="checkpoint stem for verticoder-bc (default: shipped)")
    ap.add_argument("--e2e-bc-weights", help="checkpoint stem for e2e-bc (default: shipped)")
    ap.add_argument("--quick", action="store_true", help="2 testbeds, 3 s: tests the script")
    ap.add_argument("--out", type=Path, help="results folder (default benchmarks/results)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers, got {a.seeds!r}")
    pipelines = [p.strip() for p in a.pipelines.split(",") if p.strip()]
    max_time = a.max_time
    if a.quick:
        seeds, max_time = seeds[:2], 3.0
    if not (math.isfinite(max_time) and max_time > 0):
        ap.error(f"--max-time must be a positive number of seconds, got {max_time}")
    if a.suite_per_level < 0:
        ap.error("--suite-per-level must be >= 0")
    tasks = deploy_tasks(seeds, max_time) + suite_tasks(a.suite_per_level)
    out_dir = a.out if a.out is not None else Path(__file__).resolve().parent / "results"
    records_path = out_dir / f"{a.name}.records.jsonl"
    try:
        weights = {"verticoder-bc": a.verticoder_bc_weights, "e2e-bc": a.e2e_bc_weights}
        weights = {k: v for k, v in weights.items() if v}
        records = run(pipelines, tasks, records_path, seed=a.seed, log=sys.stderr, weights=weights)
    except ValueError as exc:
        print(f"bc.py: error: {exc}", file=sys.stderr)
        return 2
    rows = summarize(records)

    def plot(ax: Any, rows: list[dict[str, Any]]) -> None:
        names = [f"{r['tasks']}: {r['pipeline']}" for r in rows]
        rate = [r["k"] / max(r["n"], 1) for r in rows]
        ax.barh(names, rate)
        ax.set_xlabel("success rate")
        ax.set_xlim(0, 1)

    paths = write_results(
        a.name,
        rows,
        "Deployment protocol: BC across the rock testbed, with the MPPI pipelines on the same tasks",
        plot,
        meta={
            "seeds": seeds,
            "max_time": max_time,
            "suite_per_level": a.suite_per_level,
            "pipelines": pipelines,
            "quick": a.quick,
            "label": a.label,
            "weights": {"verticoder-bc": a.verticoder_bc_weights, "e2e-bc": a.e2e_bc_weights},
            "records": str(records_path),
            "seconds": round(time.perf_counter() - t0, 1),
        },
        notes=(
            (a.label + ". " if a.label else "")
            + f"deploy: held-out rock testbeds (seeds {seeds[0]}-{seeds[-1]}), "
            f"start {START[:2]} -> goal ({GOAL.x}, {GOAL.y}), {max_time:g} s, lockstep, MuJoCo. "
            + (
                f"suite: the first {a.suite_per_level} certified task(s) of each closed_loop_v2 level. "
                if a.suite_per_level
                else ""
            )
            + "wilson95: 95 % interval of the success rate; time_s: successes only; "
            f"'vs {REFERENCE}': discordant pairs ({REFERENCE} only : this one only) and the exact McNemar p. "
            "Paper rows: the real robot on the real testbed (not the same tasks)."
        ),
        out_dir=a.out,
    )
    print(paths["md"].read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
