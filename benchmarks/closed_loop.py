"""Closed-loop suite: every pipeline on the graded, certified terrain suite (success with intervals).

    vertiplan bench closed-loop --quick                       # CI-sized: 3 levels x 1 task, 2 pipelines
    vertiplan bench closed-loop --tasks-per-level 6 --budgets K64-H15 --workers 2
    vertiplan bench closed-loop --executor ray --ray-address auto ...
    .venv/bin/python benchmarks/closed_loop.py --certify --budget 300      # resumable certificates

Episodes go to ``--out`` (JSON lines, one record per episode, appended atomically; re-running the
same command resumes: recorded episodes are skipped). The report (``--report-only`` to rebuild it
from the records) is benchmarks/results/closed_loop.{json,md,png} plus closed_loop_paths.png. Tasks
without a certificate (benchmarks/suites/closed_loop_v1.certs.jsonl) are reported apart, never
counted against a pipeline.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from vertiplan import bench_suite as bs  # noqa: E402
from vertiplan.planning import MPPISettings  # noqa: E402

HERE = Path(__file__).resolve().parent
SUITE = HERE / "suites" / "closed_loop_v2.json"
CERTS = HERE / "suites" / "closed_loop_v2.certs.jsonl"


def parse_budgets(text: str) -> dict[str, dict]:
    """ "K64-H15,K256-H30" -> {"K64-H15": {"K": 64, "H": 15}, ...}."""
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        try:
            k, h = item.split("-")
            if not (k.startswith("K") and h.startswith("H")):
                raise ValueError
            out[item] = {"K": int(k[1:]), "H": int(h[1:])}
        except ValueError:
            raise ValueError(f"bad budget {item!r}; write e.g. K64-H15") from None
        try:
            MPPISettings(**out[item])  # K >= 2, H >= 1, K x H within the bound: before any episode runs
        except ValueError as e:
            raise ValueError(f"budget {item!r}: {e}") from None
    if not out:
        raise ValueError("--budgets is empty")
    return out


def select_tasks(suite: bs.Suite, levels: list[str] | None, per_level: int) -> list[bs.Task]:
    """The first ``per_level`` tasks of each level, interleaved (task 0 of every level first)."""
    levels = levels or suite.levels
    unknown = sorted(set(levels) - set(suite.levels))
    if unknown:
        raise ValueError(f"unknown level(s) {unknown}; the suite has {suite.levels}")
    per = {lv: [t for t in suite.tasks if t.level == lv][:per_level] for lv in levels}
    return [per[lv][i] for i in range(per_level) for lv in levels if i < len(per[lv])]


def certified_per_level(
    suite: bs.Suite, certified: set[str], levels: list[str] | None, n: int, skip: int = 0
) -> list[list[bs.Task]]:
    """Per level (suite order), the tasks ``skip`` to ``skip + n`` of it among ``certified`` (task ids,
    :func:`vertiplan.bench_suite.certified_tasks`)."""
    per_level: dict[str, list[bs.Task]] = {}
    for t in select_tasks(suite, levels, len(suite.tasks)):
        if t.id in certified:
            per_level.setdefault(t.level, []).append(t)
    return [lv[skip : skip + n] for lv in per_level.values()]


def plan_specs(plan: dict, suite: bs.Suite) -> list[bs.EpisodeSpec]:
    """The episodes of a run plan (JSON: {"rows": [...]}), ordered so that every row progresses in
    proportion: task i of a row of n tasks per level sorts at (i + 0.5) / n (times the row's
    ``"pace"``, default 1; below 1 runs a row ahead of the others). A killed or stopped run thus
    leaves every row with the same share of its tasks, each row's tasks a prefix of every level.

    A row: {"row": name, "pipelines": [...], "budget": "K32-H10" (MPPI pipelines; others ignore it),
    "budgets": {pipeline: budget} (per-pipeline override), "tasks_per_level": n, "levels": [...]
    (default all), "latency": "lockstep" | "real", "speedup": 1.0, "pace": 1.0}."""
    keyed: dict[str, tuple[float, bs.EpisodeSpec]] = {}
    for row in plan["rows"]:
        n = int(row["tasks_per_level"])
        pace = float(row.get("pace", 1.0))
        tasks = select_tasks(suite, row.get("levels"), n)
        for t in tasks:
            i = int(t.id.rsplit("/", 1)[1])
            for name in row["pipelines"]:
                budget = row.get("budgets", {}).get(name, row.get("budget"))
                cfg, settings = ("", {})
                if name.endswith("-mppi"):
                    if not budget:
                        raise ValueError(f"plan row {row.get('row')!r}: {name} needs a budget")
                    cfg, settings = next(iter(parse_budgets(budget).items()))
                spec = bs.EpisodeSpec(
                    t, name, settings, 0, row.get("latency", "lockstep"), float(row.get("speedup", 1.0)), cfg
                )
                order = pace * (i + 0.5) / n
                if spec.key not in keyed or order < keyed[spec.key][0]:
                    keyed[spec.key] = (order, spec)
    return [s for _, s in sorted(keyed.values(), key=lambda kv: kv[0])]


def compare_rows(plan: dict) -> list[str]:
    """Row names (``bs.row_name``) of the plan rows marked ``"compare": true`` (the shared budget)."""
    out = set()
    for row in plan["rows"]:
        if not row.get("compare"):
            continue
        for name in row["pipelines"]:
            budget = row.get("budgets", {}).get(name, row.get("budget")) if name.endswith("-mppi") else ""
            lat, sp = row.get("latency", "lockstep"), float(row.get("speedup", 1.0))
            out.add(bs.row_name({"pipeline": name, "config": budget, "latency": lat, "speedup": sp}))
    return sorted(out)


def certify_all(tasks: list[bs.Task], budget: int, certs: Path, version: str) -> None:
    """Primitive search for every task of ``tasks`` without a certificate (resumable)."""
    have = bs.load_certificates(certs)
    for t in tasks:
        if t.id in have and (have[t.id]["certified"] or have[t.id].get("budget", 0) >= budget):
            continue
        c = bs.certify(t, budget=budget)
        bs.append_record(certs, {"task": t.id, "budget": budget, "suite": version, **c})
        print(
            f"certify {t.id}: {c['certified']} ({c['expansions']} expansions, {c['seconds']} s)", flush=True
        )


def report(
    records: list[dict],
    certs: dict,
    suite: bs.Suite,
    meta: dict,
    out_dir: Path | None,
    compare: list[str] | None = None,
) -> dict:
    """Write the report; ``compare``: rows (``bs.row_name``) compared on equal terms, on the tasks all
    of them ran (their own table, paired tests and winners)."""
    certified = {tid for tid, c in certs.items() if c["certified"]}
    summary = bs.summarize(records, certified)
    ran = sorted({r["task"] for r in records})
    summary["tasks_run"] = len(ran)
    summary["tasks_uncertified"] = sorted(set(ran) - certified)
    rows = []
    for level, lv in summary["levels"].items():
        for name, m in sorted(lv.items()):
            fm = m["failures"]
            rows.append(
                {
                    "level": level,
                    "pipeline": name,
                    "success": f"{m['success']}/{m['n']}",
                    "ci95": f"{m['wilson95'][0]:.2f}-{m['wilson95'][1]:.2f}",
                    "roll/stuck/off/time": f"{fm['rollover']}/{fm['stuck']}/{fm['off_map']}/{fm['timeout']}",
                    "time_s": "-" if m["time_s"] is None else round(m["time_s"], 1),
                    "path_m": "-" if m["path_m"] is None else round(m["path_m"], 2),
                    "roll_mean/max": _pair(m["mean_abs_roll_deg"], m["max_abs_roll_deg"]),
                    "pitch_mean/max": _pair(m["mean_abs_pitch_deg"], m["max_abs_pitch_deg"]),
                    "plan_p50/p95_ms": f"{m['plan_p50_ms']:.0f}/{m['plan_p95_ms']:.0f}",
                }
            )
    levels = [lv for lv in suite.levels if lv in summary["levels"]]

    def plot(ax, rows):
        names = sorted({n for lv in summary["levels"].values() for n in lv})
        x = np.arange(len(levels))
        w = 0.8 / max(1, len(names))
        for i, n in enumerate(names):
            ms = [summary["levels"][lv].get(n) for lv in levels]
            rate = np.array([m["rate"] if m else np.nan for m in ms])
            lo = np.clip([m["rate"] - m["wilson95"][0] if m else 0 for m in ms], 0, 1)  # clip rounding
            hi = np.clip([m["wilson95"][1] - m["rate"] if m else 0 for m in ms], 0, 1)
            ax.bar(x + (i - len(names) / 2 + 0.5) * w, rate, w, yerr=[lo, hi], capsize=2, label=n)
        ax.set_xticks(x, levels, rotation=30, fontsize=7)
        ax.set_ylabel("success rate (Wilson 95 % CI)")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=6)

    md = bs.markdown(summary)
    shared = ""
    if compare:
        sub = bs.summarize(bs.on_common_tasks(records, compare), certified)
        summary["shared_budget"] = {"rows": sorted(compare), **sub}
        smd = bs.markdown(sub)
        shared = (
            "\nShared budget: the rows "
            + ", ".join(sorted(compare))
            + " on the certified tasks all of them ran:\n\n"
            + bs.pivot_markdown(sub, suite.levels)
            + "\nPooled over levels:\n\n"
            + bs.pooled_markdown(sub)
            + "\n"
            + smd[smd.index("Pooled over all levels") :]
            + "\nAll rows:\n\n"
        )
    notes = (
        shared
        + bs.pivot_markdown(summary, suite.levels)
        + "\nPooled over levels:\n\n"
        + bs.pooled_markdown(summary)
        + "\n"
        + md[md.index("Paired comparisons") :]
        + (
            f"\nTasks run: {len(ran)}; uncertified (reported apart, not counted): "
            f"{len(summary['tasks_uncertified'])} ({summary['uncertified_episodes']} episodes)."
        )
    )
    paths = write_results(
        "closed_loop",
        rows,
        "Closed-loop suite",
        plot,
        meta={**meta, "summary": summary},
        notes=notes,
        out_dir=out_dir,
    )
    _plot_paths(records, suite, certified, (out_dir or HERE / "results") / "closed_loop_paths.png")
    print("wrote", ", ".join(str(p) for p in paths.values()))
    return summary


def _pair(a, b) -> str:
    return "-" if a is None else f"{a:.1f}/{b:.1f}"


def _plot_paths(records: list[dict], suite: bs.Suite, certified: set, path: Path, per_level: int = 1) -> None:
    """Per level, the first task: a top-down map with every pipeline's executed path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = []
    for lv in suite.levels:
        ids = [t for t in suite.tasks if t.level == lv and any(r["task"] == t.id for r in records)]
        tasks += ids[:per_level]
    if not tasks:
        return
    cols = min(3, len(tasks))
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.2 * rows), squeeze=False)
    for ax, t in zip(axes.ravel(), tasks):
        world, _, start, goal = bs.build_task(t)
        x0, x1, y0, y1 = world.bounds
        ax.imshow(np.nan_to_num(world.heights).T, origin="lower", extent=(x0, x1, y0, y1), cmap="terrain")
        for r in records:
            if r["task"] == t.id:
                xy = np.asarray(r["path_xy"])
                ax.plot(
                    xy[:, 0],
                    xy[:, 1],
                    lw=1,
                    label=f"{r['pipeline']} {r['config']} {r['latency']}: {r['reason']}",
                )
        ax.plot(*start[:2], "go")
        ax.plot(*goal.xy, "r*", ms=10)
        ax.set_title(f"{t.id}{'' if t.id in certified else ' (uncertified)'}", fontsize=8)
        ax.legend(fontsize=5)
    for ax in axes.ravel()[len(tasks) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", type=Path, default=SUITE)
    p.add_argument("--certs", type=Path, default=CERTS)
    p.add_argument(
        "--quick",
        action="store_true",
        help="CI-sized defaults (options given explicitly win): "
        + ", ".join(f"{k} {v}" for k, v in QUICK.items()),
    )
    p.add_argument("--levels", default=None, help="comma-separated levels (default: all)")
    p.add_argument("--tasks-per-level", type=int, default=None, help="default 30")
    p.add_argument("--pipelines", default=None, help="comma-separated (default: every list_planners() name)")
    p.add_argument(
        "--oracle-tasks-per-level", type=int, default=None, help="oracle-mppi runs on this subset (default 2)"
    )
    p.add_argument(
        "--budgets",
        default=None,
        help=f"MPPI K and H rows, e.g. K64-H15,K256-H30 (default {FULL['budgets']})",
    )
    p.add_argument("--seeds", type=int, default=1, help="episodes per task and row (planner seeds 0..n-1)")
    p.add_argument("--latency", choices=("lockstep", "real"), default="lockstep")
    p.add_argument("--speedup", type=float, default=1.0, help="real mode: emulate a machine this much faster")
    p.add_argument(
        "--max-time",
        type=float,
        default=None,
        help="cap each task's time limit (s); named in the row as -T<s>",
    )
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", choices=("process", "ray"), default="process")
    p.add_argument("--ray-address", default=None, help="existing Ray cluster (default: a local instance)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="episode records (JSON lines; an existing records file is resumed, any other file is refused "
        "without --force)",
    )
    p.add_argument("--force", action="store_true", help="replace an --out that is not a records file")
    p.add_argument("--results", type=Path, default=None, help="report folder (default benchmarks/results)")
    p.add_argument("--report-only", action="store_true", help="report every record in --out (run nothing)")
    p.add_argument(
        "--certify", action="store_true", help="certify the selected tasks (resumable), run nothing"
    )
    p.add_argument("--budget", type=int, default=300, help="--certify: search expansions per task")
    p.add_argument(
        "--certify-from-runs",
        action="store_true",
        help="certify tasks from the successful episodes in --out (replayed), run nothing",
    )
    p.add_argument("--plan", type=Path, default=None, help="run plan JSON (rows with their own subsets)")
    return p


def _certify_from_runs(a: argparse.Namespace, suite: bs.Suite) -> None:
    have = bs.certified_tasks(a.certs)
    records = bs.read_records(a.out or HERE / "results" / "closed_loop.jsonl")
    for c in bs.certificates_from_records(records, suite.by_id(), have):
        bs.append_record(a.certs, {**c, "budget": 0, "suite": suite.version})
        print(f"certified {c['task']} from episode {c['source']}", flush=True)


def _cap_time(specs: list[bs.EpisodeSpec], max_time: float) -> list[bs.EpisodeSpec]:
    """Cap every task's time limit at ``max_time`` s; the row's config gets a -T<s> tag."""
    if not max_time > 0:
        raise ValueError(f"--max-time must be positive, got {max_time}")
    tag = f"T{max_time:g}"
    return [
        replace(
            s,
            task=replace(s.task, max_time=min(s.task.max_time, max_time)),
            config=f"{s.config}-{tag}" if s.config else tag,
        )
        for s in specs
    ]


FULL = {
    "levels": "",
    "tasks_per_level": 30,
    "pipelines": "",
    "oracle_tasks_per_level": 2,
    "budgets": "K64-H15,K256-H30",
}
"""Defaults of the selection options."""
QUICK = {
    "levels": "rock_h0.08,slopes,cul_de_sac",
    "tasks_per_level": 1,
    "pipelines": "kinematic-mppi,pure-pursuit",
    "oracle_tasks_per_level": 0,
    "budgets": "K32-H10",
    "max_time": 12.0,
}
"""``--quick``: CI-sized defaults (shorter episodes check the machinery); explicit options win."""


def main(argv: list[str] | None = None) -> int:
    """Run the suite; 0 when it ran, 2 (one ``error:`` line) on bad input, 130 on Ctrl-C (the records
    written so far are kept, the pool workers are shut down; the same command resumes)."""
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print(
            "interrupted: the records written so far are kept; run the same command to resume",
            file=sys.stderr,
        )
        return 130
    except (ValueError, OSError) as e:  # bad input (json.JSONDecodeError is a ValueError)
        print(f"error: {e}", file=sys.stderr)
        return 2


def _check_options(a: argparse.Namespace) -> None:
    """Everything that can be checked before any episode runs (ValueError, one line)."""
    from vertiplan.files import check_output, check_writable

    for name, lo in (
        ("--workers", 1),
        ("--seeds", 1),
        ("--tasks-per-level", 1),
        ("--oracle-tasks-per-level", 0),
    ):
        v = getattr(a, name[2:].replace("-", "_"))
        if v < lo:
            raise ValueError(f"{name} must be >= {lo}, got {v}")
    for name in ("suite", "plan"):
        path = getattr(a, name)
        if path is not None and not path.is_file():
            raise ValueError(f"--{name} {str(path)!r} is not a file")
    if a.report_only or a.certify_from_runs:
        if not a.out.is_file():
            raise ValueError(f"--out {str(a.out)!r}: no records file to read")
    elif not a.certify:
        check_output(a.out, inputs=(a.suite, a.plan, a.certs), force=a.force, kind="records", what="--out")
        if a.force and a.out.is_file() and not _is_records(a.out):
            a.out.unlink()  # --force: the other file is replaced by the new records
    if a.certify or a.certify_from_runs:
        check_output(a.certs, inputs=(a.suite, a.plan, a.out), kind="records", what="--certs")
    else:
        check_writable((a.results or HERE / "results") / "closed_loop.json", "--results")


def _is_records(path: Path) -> bool:
    from vertiplan.files import check_output

    try:
        check_output(path, kind="records")
        return True
    except ValueError:
        return False


def _main(argv: list[str] | None) -> int:
    from vertiplan.planners import list_planners

    a = _parser().parse_args(argv)
    for k, v in (QUICK if a.quick else FULL).items():
        if getattr(a, k, None) is None:
            setattr(a, k, v)
    a.out = a.out or (HERE / "results" / ("closed_loop_quick.jsonl" if a.quick else "closed_loop.jsonl"))
    _check_options(a)
    suite = bs.load_suite(a.suite)
    levels = [s for s in a.levels.split(",") if s] or None
    known = {n for n, _ in list_planners()}
    pipelines = [s for s in a.pipelines.split(",") if s] or [n for n, _ in list_planners()]
    bad = sorted(set(pipelines) - known)
    if bad:
        raise ValueError(f"unknown pipeline(s) {bad}; available: {sorted(known)}")
    tasks = select_tasks(suite, levels, a.tasks_per_level)
    if a.certify_from_runs:
        _certify_from_runs(a, suite)
        return 0
    if a.certify:
        certify_all(tasks, a.budget, a.certs, suite.version)
        return 0
    plan = _load_plan(a.plan)
    specs, budgets, pipelines = _build_specs(a, suite, levels, tasks, pipelines, plan)
    bad = sorted(set(pipelines) - known)
    if bad:
        raise ValueError(f"plan names unknown pipeline(s) {bad}; available: {sorted(known)}")
    out = a.out
    if a.max_time is not None:
        specs = _cap_time(specs, a.max_time)
    if not specs and not a.report_only:
        raise ValueError("the selection holds no episode (check --levels, --pipelines, --plan)")
    t0 = time.time()
    warn = _print_warning
    if not a.report_only:
        bs.run_suite(specs, out, workers=a.workers, executor=a.executor, ray_address=a.ray_address, warn=warn)
    wanted = {s.key for s in specs}
    # --report-only reports every record in --out (e.g. several runs concatenated; a key twice counts once)
    records = [r for r in bs.read_records(out, warn=warn) if a.report_only or r["key"] in wanted]
    from vertiplan.machine import cpu_info

    meta = {
        "suite": suite.version,
        "suite_digest": suite.digest(),
        "latency": a.latency,
        "speedup": a.speedup,
        "budgets": budgets,
        "pipelines": pipelines,
        "episodes": len(records),
        "cpu": cpu_info(),
        "executor": a.executor,
        "workers": a.workers,
        "wall_s": round(time.time() - t0, 1),
        "records": str(out),
    }
    compare = compare_rows(plan) if plan is not None else None
    report(records, bs.load_certificates(a.certs), suite, meta, a.results, compare)
    return 0


def _load_plan(path: Path | None) -> dict | None:
    """The run plan JSON at ``path`` (None: none); ValueError naming it when it is not one."""
    if path is None:
        return None
    try:
        plan = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"--plan {str(path)!r} is not valid JSON: {e}") from None
    if not isinstance(plan, dict) or not isinstance(plan.get("rows"), list):
        raise ValueError(f'--plan {str(path)!r} must be a JSON object with a list of "rows"')
    return plan


def _build_specs(
    a: argparse.Namespace,
    suite: bs.Suite,
    levels: list[str] | None,
    tasks: list[bs.Task],
    pipelines: list[str],
    plan: dict | None,
) -> tuple[list[bs.EpisodeSpec], dict[str, dict], list[str]]:
    """The episodes to run (from the options, or from ``plan``), their budgets and pipelines."""
    budgets = parse_budgets(a.budgets)
    if plan is not None:
        try:
            specs = plan_specs(plan, suite)
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"--plan {str(a.plan)!r}: a row lacks or mistypes {e}") from None
        return specs, {s.config: s.settings for s in specs if s.config}, sorted({s.pipeline for s in specs})
    oracle_ids = (
        {t.id for t in select_tasks(suite, levels, a.oracle_tasks_per_level)}
        if a.oracle_tasks_per_level
        else set()
    )
    specs = []
    for t in tasks:
        for name in pipelines:
            rows = budgets.items() if name.endswith("-mppi") else [("", {})]
            if name == "oracle-mppi" and t.id not in oracle_ids:
                continue
            for cfg, settings in rows:
                for seed in range(a.seeds):
                    specs.append(bs.EpisodeSpec(t, name, settings, seed, a.latency, a.speedup, config=cfg))
    return specs, budgets, pipelines


def _print_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
