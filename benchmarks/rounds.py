"""Training rounds in closed loop: the same pipelines, certified tasks, budget and costs, each round's
weights (issue 21's per-round rows; issue 19's slope level).

A round's episodes are run by ``benchmarks/cost_sets.py`` from a checkout whose ``models/weights`` hold
that round's weights (the records do not name the weights: the file they are in does)::

    .venv/bin/python benchmarks/cost_sets.py --pipelines verticoder-latent-mppi tal-mppi wmvct-mppi \
        --cost-sets v2 --tasks-per-level 5 --out runs/r1.jsonl --workers 2

and paired here, round by round, on the tasks every round of a pipeline ran (exact McNemar of each
round against the first), with reference rows (pipelines without learned weights, e.g. pure-pursuit,
kinematic-mppi, oracle-mppi) on the same tasks::

    .venv/bin/python benchmarks/rounds.py --round r0=runs/final/lat_run.jsonl,runs/final/talwm_run.jsonl \
        --round r1=runs/r1.jsonl --reference runs/final/kin_run.jsonl runs/final/oracle.jsonl runs/pp.jsonl

Writes benchmarks/results/model_rounds.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import write_results  # noqa: E402
from benchmarks.closed_loop import CERTS  # noqa: E402
from benchmarks.cost_sets import task_key  # noqa: E402
from vertiplan import bench_suite as bs  # noqa: E402

REASONS = ("goal", "rollover", "stuck", "off_map", "timeout")


def parse_round(text: str) -> tuple[str, list[str]]:
    """``"r1=a.jsonl,b.jsonl"`` -> ("r1", ["a.jsonl", "b.jsonl"]); SystemExit naming a bad one."""
    name, sep, paths = text.partition("=")
    if not sep or not name or not paths:
        raise SystemExit(f"error: --round wants NAME=FILE[,FILE...], got {text!r}")
    return name, paths.split(",")


def by_task(
    paths: list[str], config: str, certified: set[str] | None = None, seeds: set[int] | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """pipeline -> task id (with its seed when not 0) -> record, for the records of ``paths`` run
    with ``config``; only tasks in ``certified`` and episode seeds in ``seeds`` when given (an
    uncertified task is never counted)."""
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for path in paths:
        for r in bs.read_records(path):
            if r["config"] != config or (certified is not None and r["task"] not in certified):
                continue
            if seeds is None or int(r.get("seed", 0)) in seeds:
                out[r["pipeline"]][task_key(r)] = r
    return out


def _row(recs: list[dict[str, Any]]) -> dict[str, Any]:
    row: dict[str, Any] = {"n": len(recs), "success": sum(r["success"] for r in recs)}
    row.update({k: sum(r["reason"] == k for r in recs) for k in REASONS})
    levels: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for r in recs:
        levels[r["level"]][0] += int(r["success"])
        levels[r["level"]][1] += 1
    row["levels"] = {lv: f"{k}/{n}" for lv, (k, n) in sorted(levels.items())}
    return row


def report(rounds: dict[str, dict[str, dict[str, dict]]], refs: dict[str, dict[str, dict]]) -> dict[str, Any]:
    """Rows per (pipeline, round) on the tasks all rounds of that pipeline share; paired tests of every
    round against the first, and of the last round against every reference row on those tasks
    (``"r3 vs kinematic-mppi"``); reference rows on the union of those tasks."""
    names = list(rounds)
    pipelines = sorted({p for r in rounds.values() for p in r})
    rows: list[dict[str, Any]] = []
    paired: list[dict[str, Any]] = []
    all_tasks: set[str] = set()
    for p in pipelines:
        have = [n for n in names if p in rounds[n]]
        common = sorted(set.intersection(*(set(rounds[n][p]) for n in have)))
        all_tasks |= set(common)
        for n in have:
            rows.append({"row": f"{p} {n}", **_row([rounds[n][p][t] for t in common])})
        last = rounds[have[-1]][p]
        against = [(f"{n} vs {have[0]}", rounds[n][p], rounds[have[0]][p]) for n in have[1:]]
        against += [(f"{have[-1]} vs {q}", last, recs) for q, recs in sorted(refs.items())
                    if set(common) <= set(recs)]  # fmt: skip
        for label, cur, first in against:
            gain = sum(1 for t in common if cur[t]["success"] and not first[t]["success"])
            loss = sum(1 for t in common if first[t]["success"] and not cur[t]["success"])
            paired.append({"pipeline": p, "rounds": label, "tasks": len(common),
                           "before": sum(first[t]["success"] for t in common),
                           "after": sum(cur[t]["success"] for t in common),
                           "gained": gain, "lost": loss, "p": bs.mcnemar_exact(gain, loss)})  # fmt: skip
    for p, recs in sorted(refs.items()):
        shared = sorted(all_tasks & set(recs))
        if shared:
            rows.append({"row": f"{p} (reference, {len(shared)} of {len(all_tasks)} tasks)",
                         **_row([recs[t] for t in shared])})  # fmt: skip
    return {"rows": rows, "paired": paired, "tasks": len(all_tasks)}


def markdown(rep: dict[str, Any]) -> str:
    levels = sorted({lv for r in rep["rows"] for lv in r["levels"]})
    lines = ["| row | success | n | " + " | ".join(REASONS) + " | " + " | ".join(levels) + " |",
             "|---" * (3 + len(REASONS) + len(levels)) + "|"]  # fmt: skip
    for r in rep["rows"]:
        cells = [str(r[k]) for k in REASONS] + [r["levels"].get(lv, "-") for lv in levels]
        lines.append(f"| {r['row']} | {r['success']} | {r['n']} | " + " | ".join(cells) + " |")
    lines += ["", "| pipeline | rounds | tasks | before | after | gained | lost | McNemar p |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for q in rep["paired"]:
        lines.append(f"| {q['pipeline']} | {q['rounds']} | {q['tasks']} | {q['before']} | {q['after']} | "
                     f"{q['gained']} | {q['lost']} | {q['p']:.3g} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--round", action="append", required=True, help="NAME=FILE[,FILE...] (in order)")
    ap.add_argument("--reference", nargs="*", default=[], help="records of the reference rows")
    ap.add_argument("--config", default="K32-H10-v2", help="the records' config (budget and cost set)")
    ap.add_argument("--name", default="model_rounds", help="results file stem")
    ap.add_argument("--certs", default=str(CERTS), help="certificates: only certified tasks are counted")
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="only these episode seeds (default: all)"
    )
    args = ap.parse_args(argv)
    rounds = dict(parse_round(t) for t in args.round)
    if not rounds:
        raise SystemExit("error: give at least one --round")
    certified = bs.certified_tasks(args.certs)
    if not certified:
        raise SystemExit(f"error: no certified task in {args.certs}")
    seeds = set(args.seeds) if args.seeds else None
    data = {n: by_task(paths, args.config, certified, seeds) for n, paths in rounds.items()}
    refs = by_task(args.reference, args.config, certified, seeds)
    learned = {p for d in data.values() for p in d}
    rep = report(data, {p: r for p, r in refs.items() if p not in learned})
    md = markdown(rep)
    print(md)
    meta = {"paired": rep["paired"], "rounds": rounds, "reference": args.reference, "config": args.config,
            "certs": args.certs, "seeds": args.seeds}  # fmt: skip
    write_results(args.name, rep["rows"], "Training rounds in closed loop", meta=meta, notes=md)


if __name__ == "__main__":
    main()
