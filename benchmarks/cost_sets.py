"""Cost sets in closed loop: the same pipelines, tasks and budget under the ``v1`` and ``v2`` costs.

    .venv/bin/python benchmarks/cost_sets.py --pipelines kinematic-mppi --tasks-per-level 2 \
        --budget K32-H10 --out runs/cost_sets.jsonl --workers 2

Every episode is one record (JSON lines, resumable: recorded keys are skipped) with the suite runner's
fields (:func:`vertiplan.bench_suite.run_one`); the config name says the cost set (``K32-H10-v1``).
The report pairs v1 and v2 on the tasks both ran (exact McNemar) and writes
benchmarks/results/cost_sets.{json,md} (``--name`` another stem). Only certified tasks (MuJoCo has
driven them) count.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from benchmarks.closed_loop import CERTS, SUITE, certified_per_level, parse_budgets  # noqa: E402
from vertiplan import bench_suite as bs  # noqa: E402


def task_key(r: dict) -> str:
    """A record's task, with its seed when not 0 (``"rock_h0.20/00@1"``): episodes pair per seed."""
    seed = int(r.get("seed", 0))
    return r["task"] if seed == 0 else f"{r['task']}@{seed}"


def specs_for(args: argparse.Namespace) -> list[bs.EpisodeSpec]:
    suite = bs.load_suite(args.suite)
    chosen = certified_per_level(
        suite, bs.certified_tasks(args.certs), args.levels, args.tasks_per_level, args.skip
    )
    if args.tasks:  # only these task ids of the selection (e.g. the episodes a planner change touches)
        unknown = set(args.tasks) - {t.id for ts in chosen for t in ts}
        if unknown:
            raise SystemExit(f"error: --tasks not among the selected certified tasks: {sorted(unknown)}")
        chosen = [[t for t in ts if t.id in args.tasks] for ts in chosen]
    # interleaved (task i of every level before task i + 1 of any): a stopped run covers every level
    tasks = [ts[i] for i in range(args.tasks_per_level) for ts in chosen if i < len(ts)]
    ((name, budget),) = parse_budgets(args.budget).items()
    out = []
    for seed in args.seeds:
        for t in tasks:
            for p in args.pipelines:
                for cs in args.cost_sets:
                    # v1 is the planner as it was: v1 costs, no widening when stalled
                    settings = {**budget, "cost_set": cs, **({"widen_on_stall": False} if cs == "v1" else {})}
                    cfg = f"{name}-{cs}"
                    out.append(bs.EpisodeSpec(task=t, pipeline=p, settings=settings, seed=seed, config=cfg))
    return out


def report(records: list[dict]) -> dict:
    """Per pipeline and cost set: successes, failure mix; v1 vs v2 paired (exact McNemar)."""
    by: dict[tuple[str, str], dict[str, dict]] = defaultdict(dict)
    for r in records:
        by[(r["pipeline"], r["config"].rsplit("-", 1)[1])][task_key(r)] = r
    rows, pairs = {}, {}
    for (p, cs), recs in sorted(by.items()):
        reasons: dict[str, int] = defaultdict(int)
        for r in recs.values():
            reasons[r["reason"]] += 1
        rows[f"{p} {cs}"] = {"n": len(recs), "success": sum(r["success"] for r in recs.values()), **reasons}
    for p in sorted({p for p, _ in by}):
        a, b = by.get((p, "v1"), {}), by.get((p, "v2"), {})
        common = sorted(set(a) & set(b))
        only_v2 = sum(1 for t in common if b[t]["success"] and not a[t]["success"])
        only_v1 = sum(1 for t in common if a[t]["success"] and not b[t]["success"])
        pairs[p] = {
            "tasks": len(common),
            "v1": sum(a[t]["success"] for t in common),
            "v2": sum(b[t]["success"] for t in common),
            "v2_only": only_v2,
            "v1_only": only_v1,
            "p": bs.mcnemar_exact(only_v2, only_v1),
        }
    levels = sorted({r["level"] for r in records})
    per_level = {
        name: {lv: [sum(r["success"] for r in recs.values() if r["level"] == lv),
                    sum(1 for r in recs.values() if r["level"] == lv)] for lv in levels}
        for name, recs in ((f"{p} {cs}", recs) for (p, cs), recs in sorted(by.items()))
    }  # fmt: skip
    return {"rows": rows, "paired": pairs, "levels": levels, "per_level": per_level}


def markdown(rep: dict) -> str:
    lines = [
        "| row | success | n | goal | rollover | stuck | off_map | timeout |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rep["rows"].items():
        lines.append(
            f"| {name} | {r['success']} | {r['n']} | "
            + " | ".join(str(r.get(k, 0)) for k in ("goal", "rollover", "stuck", "off_map", "timeout"))
            + " |"
        )
    lines += [
        "",
        "| pipeline | tasks | v1 | v2 | v2 only | v1 only | McNemar p |",
        "|---|---|---|---|---|---|---|",
    ]
    for p, q in rep["paired"].items():
        lines.append(
            f"| {p} | {q['tasks']} | {q['v1']} | {q['v2']} | {q['v2_only']} | {q['v1_only']} | {q['p']:.3g} |"
        )
    lv = rep["levels"]
    lines += ["", "| row | " + " | ".join(lv) + " |", "|---" * (len(lv) + 1) + "|"]
    for name, counts in rep["per_level"].items():
        cells = [f"{k}/{n}" if n else "-" for k, n in (counts[x] for x in lv)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pipelines", nargs="+", default=["kinematic-mppi"])
    ap.add_argument("--cost-sets", nargs="+", default=["v1", "v2"], choices=["v1", "v2"])
    ap.add_argument("--levels", nargs="+", default=None)
    ap.add_argument("--tasks-per-level", type=int, default=2)
    ap.add_argument("--skip", type=int, default=0, help="skip the first N certified tasks of each level")
    ap.add_argument("--tasks", nargs="+", default=None, help="only these task ids (of the selection)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="episode seeds (simulator and planner)")
    ap.add_argument("--budget", default="K32-H10")
    ap.add_argument("--suite", default=str(SUITE))
    ap.add_argument("--certs", default=str(CERTS), help="certificates of the suite's tasks (JSON lines)")
    ap.add_argument("--out", default="runs/cost_sets.jsonl")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--report-only", action="store_true", help="report every record of --out (and --more)")
    ap.add_argument("--more", nargs="*", default=[], help="more records files for --report-only")
    ap.add_argument(
        "--name", default="cost_sets", help="results file stem (benchmarks/results/NAME.{json,md})"
    )
    args = ap.parse_args(argv)
    if args.tasks_per_level < 1 or args.workers < 1:
        raise SystemExit("error: --tasks-per-level and --workers must be >= 1")
    if args.report_only:  # every record of a certified task in every file given (each a run of this script)
        certified = bs.certified_tasks(args.certs)
        records = [
            r for path in [args.out, *args.more] for r in bs.read_records(path) if r["task"] in certified
        ]
    else:
        specs = specs_for(args)
        keys = {s.key for s in specs}
        records = [r for r in bs.run_suite(specs, args.out, workers=args.workers) if r["key"] in keys]
    rep = report(records)
    md = markdown(rep)
    print(md)
    rows = [{"row": k, **v} for k, v in rep["rows"].items()]
    write_results(
        args.name,
        rows,
        "Cost sets v1 vs v2 in closed loop",
        meta={"paired": rep["paired"], "args": vars(args)},
        notes=md,
    )


if __name__ == "__main__":
    main()
