"""Plan-time budgets: per local MPPI pipeline, which K fits a 100 ms plan at a 2 s horizon (issue 19 item 6).

Each pipeline plans from the same state (the demo's rock testbed, the robot 1 s into the crossing:
moving, inside the rocks), H = 20 control steps (2.0 s), for K in ``--ks``; ``--plans`` timed plans
after two warm-up plans, one torch thread (as `vertiplan demo` runs). Reports plan p50 / p95 (ms) per
(pipeline, K), the largest K whose p95 fits ``--budget-ms`` (the control step: 100 ms), and the
sample-step throughput ratio of each pipeline to the fastest, measured in this one run (the machine
may be shared: compare ratios, and the load is recorded).

    .venv/bin/python benchmarks/plan_budgets.py                     # ~3 min on a 2-core CPU
    .venv/bin/python benchmarks/plan_budgets.py --quick             # two pipelines, two K

Writes benchmarks/results/plan_budgets.{json,md}.

The pipelines' default K at their 2.0 s default horizon come from this table (``PipelineSpec.defaults``
in planners/pipelines.py, :func:`vertiplan.planners.pipelines.pipeline_settings`): the largest K that
fits, or for e2e-mppi, which fits none, K = 32. Rerun it on new hardware or models before changing them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import log, write_results  # noqa: E402
from vertiplan.planners import make_planner  # noqa: E402
from vertiplan.sim import Simulator  # noqa: E402
from vertiplan.terrain import generate  # noqa: E402
from vertiplan.types import Goal  # noqa: E402

PIPELINES = ("kinematic-mppi", "verticoder-latent-mppi", "wmvct-mppi", "tal-mppi", "e2e-mppi")
KS = (32, 64, 128, 256, 512)
H = 20


def start_state(seed: int = 0):
    """(simulator, state, goal): the demo's testbed, 1 s of straight driving from its start."""
    m = generate("rock_testbed", seed=seed)
    sim = Simulator(m, seed=seed, n_threads=1)
    state = sim.reset((0.3, 0.65, 0.0))
    for _ in range(10):
        state = sim.step(np.array([0.5, 0.0]))
    return sim, state, Goal(2.8, 0.65)


def time_plans(pipeline: str, K: int, sim, state, goal, plans: int) -> dict:
    """Plan ``plans`` times (after two warm-ups) from ``state``; p50 / p95 wall ms."""
    planner = make_planner(pipeline, map=sim.map, seed=0, sim=sim, K=K, H=H)
    for _ in range(2):
        planner.plan(state, goal)
    ms = []
    for _ in range(plans):
        t0 = time.perf_counter()
        planner.plan(state, goal)
        ms.append(1e3 * (time.perf_counter() - t0))
    p50, p95 = float(np.percentile(ms, 50)), float(np.percentile(ms, 95))
    return {"pipeline": pipeline, "K": K, "H": H, "plan_ms_p50": p50, "plan_ms_p95": p95,
            "sample_steps_per_s": K * H / (p50 / 1e3)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pipelines", nargs="+", default=list(PIPELINES))
    ap.add_argument("--ks", nargs="+", type=int, default=list(KS))
    ap.add_argument("--plans", type=int, default=15, help="timed plans per (pipeline, K)")
    ap.add_argument("--budget-ms", type=float, default=100.0)
    ap.add_argument("--quick", action="store_true", help="kinematic + latent, K 32 and 64, 3 plans")
    args = ap.parse_args(argv)
    if args.quick:
        args.pipelines, args.ks, args.plans = ["kinematic-mppi", "verticoder-latent-mppi"], [32, 64], 3
    if args.plans < 1 or any(k < 2 for k in args.ks):
        raise SystemExit("error: --plans must be >= 1 and every K >= 2")
    torch.set_num_threads(1)  # what `vertiplan demo` runs with
    sim, state, goal = start_state()
    rows = []
    for p in args.pipelines:
        for K in sorted(args.ks):
            row = time_plans(p, K, sim, state, goal, args.plans)
            log(f"plan_budgets: {p} K={K}: p50 {row['plan_ms_p50']:.0f} ms, p95 {row['plan_ms_p95']:.0f} ms")
            rows.append(row)
            if row["plan_ms_p50"] > 3 * args.budget_ms:  # larger K only costs more
                break
    peak = max(r["sample_steps_per_s"] for r in rows)
    for r in rows:
        r["throughput_vs_peak"] = r["sample_steps_per_s"] / peak
        r["fits_budget"] = r["plan_ms_p95"] <= args.budget_ms
    best = {}
    for p in args.pipelines:
        fit = [r["K"] for r in rows if r["pipeline"] == p and r["fits_budget"]]
        best[p] = max(fit) if fit else None
    lines = [
        f"- {p}: largest K with p95 <= {args.budget_ms:g} ms at H = {H} (2.0 s): {k}" for p, k in best.items()
    ]
    notes = (
        f"Plan time from one state (rock testbed seed 0, 1 s into the crossing), H = {H} (2.0 s), "
        f"{args.plans} timed plans after 2 warm-ups, one torch thread. throughput_vs_peak: sample steps "
        "a second against the fastest (pipeline, K) of this run.\n\n" + "\n".join(lines)
    )
    write_results(
        "plan_budgets", rows, "Plan-time budgets per MPPI pipeline", meta={"largest_K": best}, notes=notes
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
