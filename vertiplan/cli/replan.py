"""`vertiplan replan`: offline planning on a recorded elevation map (no simulator).

See :mod:`vertiplan.replan` (:func:`~vertiplan.replan.replan` is the same as a function).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from vertiplan.cli._common import add_threads_option, set_threads, weights_dynamics
from vertiplan.types import DT, Goal, Plan, State


def _fmt_costs(c: dict[str, float]) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in c.items())


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan replan``."""
    p = subparsers.add_parser(
        "replan",
        help="offline planning on a recorded map (.npz, .npy, grid_map bag), open loop, writes an .rrd",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("map", help="map file: .npz, .npy (needs --resolution), .bag, .db3, .mcap, ROS 2 bag dir")
    p.add_argument("--start", type=float, nargs=3, required=True, metavar=("X", "Y", "YAW"), help="m, m, rad")
    p.add_argument("--goal", type=float, nargs=2, required=True, metavar=("X", "Y"), help="m")
    p.add_argument("--tolerance", type=float, default=0.2, help="goal tolerance, m (default 0.2)")
    p.add_argument(
        "--planner", default="kinematic-mppi", help="any pipeline but oracle-mppi (default kinematic-mppi)"
    )
    p.add_argument("--weights", default=None, metavar="STEM", help="checkpoint for a learned pipeline")
    p.add_argument("--topic", default=None, help="bag topic with grid_map_msgs/GridMap")
    p.add_argument("--layer", default="elevation", help="map layer used as heights (default elevation)")
    p.add_argument("--index", type=int, default=-1, help="which GridMap message of the topic (-1 = last)")
    p.add_argument("--resolution", type=float, default=None, help="cell size in m (.npy input)")
    p.add_argument(
        "--out",
        default="replan.rrd",
        help="rerun recording to write, replaced if it exists (default replan.rrd)",
    )
    p.add_argument("--no-rrd", action="store_true", help="write no recording")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=100, help="plan steps (0.1 s each) at most (default 100)")
    p.add_argument("--K", type=int, default=None, help="MPPI samples")
    p.add_argument("--H", type=int, default=None, help="MPPI horizon steps")
    p.add_argument("--top-n", type=int, default=32, help="rollouts logged per step")
    p.add_argument("--device", default="cpu")
    add_threads_option(p)
    p.add_argument("--quiet", action="store_true", help="print only the summary, not every step")
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``vertiplan replan``; 0 when planning ran, 2 on bad input."""
    import numpy as np

    from vertiplan.io import load_map
    from vertiplan.replan import replan

    out = None if args.no_rrd else args.out
    if not set_threads(args.threads):
        return 2

    def show(k: int, state: State, plan: Plan) -> None:
        if args.quiet:
            return
        x, y, z, r, p, yw = state.pose
        a = plan.actions[0]
        print(
            f"{k:4d} t={state.time:5.1f} x={x:6.3f} y={y:6.3f} z={z:6.3f} roll={math.degrees(r):6.1f} "
            f"pitch={math.degrees(p):6.1f} yaw={math.degrees(yw):7.1f} | thr={a[0]:+.2f} steer={a[1]:+.2f} | "
            f"cost={plan.cost:.4g} {_fmt_costs(plan.info.costs)}"
            + (" INFEASIBLE" if plan.info.infeasible else "")
        )

    try:
        m = load_map(
            args.map, topic=args.topic, layer=args.layer, index=args.index, resolution=args.resolution
        )
        goal = Goal(args.goal[0], args.goal[1], tolerance=args.tolerance)
        dyn = weights_dynamics(args.planner, args.weights, args.device)
        print(f"replan: {args.planner} on {args.map}: {m!r}")
        print(f"start {tuple(args.start)} -> goal ({goal.x}, {goal.y}), up to {args.steps} steps")
        res = replan(
            m,
            tuple(args.start),
            goal,
            planner=args.planner,
            seed=args.seed,
            steps=args.steps,
            out=out,
            K=args.K,
            H=args.H,
            top_n=args.top_n,
            device=args.device,
            on_step=show,
            dynamics=dyn,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    x, y = res.poses[-1, :2]
    mean_ms = 1e3 * res.plan_seconds.mean() if len(res.plan_seconds) else 0.0
    print(
        f"result: {'reached the goal' if res.reached else 'goal not reached'} after {len(res.actions)} steps "
        f"({len(res.actions) * DT:.1f} s), final ({x:.3f}, {y:.3f}), {res.final_distance:.2f} m from goal, "
        f"{res.infeasible_steps} infeasible plan(s), mean plan {mean_ms:.1f} ms"
    )
    if res.costs:
        mean = {k: float(np.mean([c.get(k, np.nan) for c in res.costs])) for k in res.costs[0]}
        print(f"mean per-term plan cost: {_fmt_costs(mean)}")
    idx = list(range(0, len(res.poses), max(1, len(res.poses) // 20)))
    if idx[-1] != len(res.poses) - 1:
        idx.append(len(res.poses) - 1)
    print("path: " + " ".join(f"({res.poses[i, 0]:.2f},{res.poses[i, 1]:.2f})" for i in idx))
    if out is not None:
        print(f"wrote {out} ({Path(out).stat().st_size / 1e6:.1f} MB); open it with: rerun {out}")
    return 0
