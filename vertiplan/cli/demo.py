"""`vertiplan demo`: plan across a generated rock testbed, closed loop in the MuJoCo simulator.

See :mod:`vertiplan.demo` (:func:`~vertiplan.demo.run_demo` is the same as a function).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from vertiplan.cli._common import (
    add_force_option,
    add_threads_option,
    check_run_options,
    set_threads,
    weights_dynamics,
)
from vertiplan.demo import DEFAULT_LATENCY, DEFAULT_PLANNER, format_summary, run_demo
from vertiplan.planners.pipelines import PipelineUnavailable, list_planners

WEIGHTS_HINT = (
    "The shipped weights for this pipeline are not installed (models/weights/). "
    "Run the demo without learned weights with:  vertiplan demo --planner kinematic-mppi"
)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan demo``."""
    p = subparsers.add_parser(
        "demo",
        help="plan across a generated rock testbed in the simulator, print a summary, write an .rrd",
        description=__doc__.splitlines()[0],
    )

    names = ", ".join(n for n, _ in list_planners())
    p.add_argument("--planner", default=DEFAULT_PLANNER, help=f"one of {names} (default {DEFAULT_PLANNER})")
    p.add_argument("--seed", type=int, default=0, help="terrain, simulator and planner seed")
    p.add_argument(
        "--latency",
        choices=("real", "lockstep"),
        default=DEFAULT_LATENCY,
        help="real (default): the robot drives on while the planner thinks; lockstep: the world waits "
        "for every plan (same seed, same episode)",
    )
    p.add_argument(
        "--weights",
        default=None,
        metavar="STEM",
        help="checkpoint STEM(.safetensors/.json) for a learned pipeline, instead of the shipped weights",
    )
    p.add_argument(
        "--out", default="demo.rrd", help="rerun recording to write, replaced if it exists (default demo.rrd)"
    )
    p.add_argument("--no-rrd", action="store_true", help="write no recording")
    p.add_argument(
        "--bag",
        default=None,
        metavar="PATH",
        help="also record the run as a robot would, to PATH (.bag, .db3 or .mcap): a robot-centric "
        "GridMap stream at 5 Hz, odometry at 10 Hz and the commands (replay: `vertiplan replan --bag`)",
    )
    p.add_argument("--max-time", type=float, default=40.0, help="simulated seconds before timeout")
    p.add_argument("--terrain", default="rock_testbed", help="terrain generator (see `vertiplan map list`)")
    p.add_argument("--K", type=int, default=None, help="MPPI samples (default 64 learned, 128 kinematic)")
    p.add_argument("--H", type=int, default=None, help="MPPI horizon steps (default 20)")
    p.add_argument("--top-n", type=int, default=32, help="rollouts logged per step (lowest cost first)")
    p.add_argument("--all-rollouts", action="store_true", help="log all K rollouts every step (bigger .rrd)")
    p.add_argument("--spawn", action="store_true", help="also stream to a live rerun viewer")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    add_threads_option(p)
    add_force_option(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``vertiplan demo``; 0 when the episode ran (whatever its outcome), 2 on bad input."""
    if not set_threads(args.threads):
        return 2
    out = None if args.no_rrd else args.out
    print(
        f"vertiplan demo: {args.planner} on {args.terrain} (seed {args.seed}), "
        f"up to {args.max_time:g} s simulated, latency {args.latency}"
    )
    t0 = time.perf_counter()
    try:
        check_run_options(args.device, out, outputs={"--bag": (args.bag, "bag")}, force=args.force)
        dyn = weights_dynamics(args.planner, args.weights, args.device)
        result = run_demo(
            planner=args.planner,
            seed=args.seed,
            out=out,
            max_time=args.max_time,
            terrain=args.terrain,
            K=args.K,
            H=args.H,
            top_n=args.top_n,
            all_rollouts=args.all_rollouts,
            spawn=args.spawn,
            device=args.device,
            progress=not args.no_progress,
            dynamics=dyn,
            bag=args.bag,
            latency=args.latency,
        )
    except PipelineUnavailable as e:
        print(f"error: {e}", file=sys.stderr)
        if "weights" in str(e):
            print(WEIGHTS_HINT, file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(result))
    if out is not None:
        size = Path(out).stat().st_size / 1e6
        print(f"recording:     wrote {out} ({size:.1f} MB) in {time.perf_counter() - t0:.1f} s")
        print(f"open it with:  rerun {out}")
    if args.bag is not None:
        n = result.info["bag_messages"]
        print(
            f"bag:           wrote {args.bag} ({n['map']} maps, {n['odom']} odometry, {n['cmd']} commands); "
            f"replay it with:  vertiplan replan --bag {args.bag}"
        )
    return 0
