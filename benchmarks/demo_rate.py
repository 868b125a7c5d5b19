"""`make demo`'s plan rate: the demo episode with its default pipeline against the exact VertiCoder one.

Runs :func:`vertiplan.demo.run_demo` (rock testbed, seed 0, one torch thread, no recording) with
``verticoder-latent-mppi`` (the demo's default, at its demo budget ``vertiplan.demo.demo_budget``) for
the whole episode, and with ``verticoder-mppi`` (the exact rollout, the demo's K = 64, H = 20) for the
first ``--exact-seconds`` simulated seconds (its plans take seconds each on a small CPU). Both in
lockstep, so the plan times are the planner's alone and the episode does not depend on them; the
real-time demo (``latency="real"``) drives the same planner on the same clock. The rate is
1 / mean plan wall time against the 10 Hz control rate.

    .venv/bin/python benchmarks/demo_rate.py            # ~1 min on a 2-core CPU
    .venv/bin/python benchmarks/demo_rate.py --quick    # the latent pipeline for 2 s simulated only

Writes benchmarks/results/demo_rate.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import log, write_results  # noqa: E402
from vertiplan.demo import CONTROL_RATE_HZ, DEFAULT_PLANNER, run_demo  # noqa: E402


def _row(planner: str, max_time: float) -> dict:
    """One pipeline's demo episode (lockstep, seed 0): its plan-time statistics (ms) and rate (Hz)."""
    log(f"demo_rate: {planner}, up to {max_time:g} s simulated")
    r = run_demo(planner, seed=0, out=None, max_time=max_time, progress=False, latency="lockstep")
    ps = np.asarray(r.plan_seconds) * 1e3
    rate = 1e3 / ps.mean()
    return {
        "pipeline": planner,
        "K": r.info["K"],
        "H": r.info["H"],
        "plans": len(ps),
        "plan_ms_mean": float(ps.mean()),
        "plan_ms_p95": float(np.percentile(ps, 95)),
        "plan_rate_hz": float(rate),
        "real_time": bool(rate >= CONTROL_RATE_HZ),
        "outcome": r.reason,
        "sim_s": float(r.time),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the default pipeline for 2 s simulated only")
    ap.add_argument("--exact-seconds", type=float, default=1.0, help="simulated s of the exact pipeline")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # what `vertiplan demo` runs with (--threads 1)
    rows = [_row(DEFAULT_PLANNER, 2.0 if args.quick else 40.0)]
    if not args.quick:
        rows.append(_row("verticoder-mppi", args.exact_seconds))
    notes = (
        "Demo episode (rock testbed seed 0, lockstep, one torch thread, no recording). "
        f"plan_rate_hz = 1 / mean plan wall time; real_time = at least the {CONTROL_RATE_HZ:.0f} Hz "
        "control rate. verticoder-mppi runs only the first seconds of the episode."
    )
    write_results("demo_rate", rows, "make demo: plan rate against the 10 Hz control rate", notes=notes)
    for r in rows:
        print(f"{r['pipeline']}: {r['plan_ms_mean']:.0f} ms a plan, {r['plan_rate_hz']:.1f} Hz")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
