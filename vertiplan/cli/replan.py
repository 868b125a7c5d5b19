"""`vertiplan replan`: offline planning on a recorded elevation map (no simulator), or ``--bag``: replay
a recorded run (map stream + poses + commands) through a planner.

See :mod:`vertiplan.replan` (:func:`~vertiplan.replan.replan` is the same as a function).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.cli._common import (
    add_force_option,
    add_threads_option,
    check_run_options,
    set_threads,
    weights_dynamics,
)
from vertiplan.types import DT, Goal, Plan, State

# Lazy imports on purpose (the CLI only): library modules are imported inside the functions that
# use them, so `vertiplan --help` and argument errors answer without loading torch, MuJoCo or OMPL.


def _fmt_costs(c: dict[str, float]) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in c.items())


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan replan``."""
    p = subparsers.add_parser(
        "replan",
        help="offline planning on a recorded map (.npz, .npy, grid_map bag), open loop, writes an .rrd",
        description=__doc__.splitlines()[0],
    )
    _add_plan_options(p)
    _add_bag_options(p.add_argument_group("replay a recorded run (--bag)"))
    return p


def _add_plan_options(p: argparse.ArgumentParser) -> None:
    """The map, start and goal, the planner and its budget, the recording and the run's options."""
    p.add_argument(
        "map",
        nargs="?",
        help="map file: .npz, .npy (needs --resolution), .bag, .db3, .mcap, ROS 2 bag dir (not with --bag)",
    )
    p.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "YAW"), help="m, m, rad (static map)")
    p.add_argument(
        "--goal",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="m (with --bag: default the last recorded position)",
    )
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
    p.add_argument(
        "--steps", type=int, default=None, help="plan steps (0.1 s each) at most (default 100; --bag: all)"
    )
    p.add_argument("--K", type=int, default=None, help="MPPI samples")
    p.add_argument("--H", type=int, default=None, help="MPPI horizon steps")
    p.add_argument("--cost-set", default=None, help="cost set of a local *-mppi pipeline: v2 (default) or v1")
    p.add_argument("--top-n", type=int, default=32, help="rollouts logged per step")
    p.add_argument("--device", default="cpu")
    add_threads_option(p)
    add_force_option(p)
    p.add_argument("--quiet", action="store_true", help="print only the summary, not every step")


def _add_bag_options(b: Any) -> None:
    """``--bag``: the recorded run's topics, the Twist mapping, clock, replay step and outputs."""
    b.add_argument(
        "--bag", default=None, metavar="PATH", help="recorded run: .bag, .db3, .mcap or ROS 2 bag dir"
    )
    b.add_argument("--map-topic", default=None, help="grid_map_msgs/GridMap topic (default: the only one)")
    b.add_argument(
        "--pose-topic",
        default=None,
        help="Odometry / PoseStamped / PoseWithCovarianceStamped topic (default: the only one)",
    )
    b.add_argument(
        "--cmd-topic",
        default=None,
        help="Twist / TwistStamped / AckermannDriveStamped topic (default: the only one)",
    )
    b.add_argument(
        "--every", type=int, default=1, metavar="N", help="plan at every N-th control step (default 1)"
    )
    b.add_argument(
        "--twist",
        choices=("direct", "velocity"),
        default="direct",
        help="Twist -> (throttle, steering): direct = linear.x, angular.z are the normalised commands "
        "(default); velocity = m/s and rad/s through the robot's max speed, wheelbase and max steer",
    )
    b.add_argument(
        "--throttle-scale", type=float, default=1.0, help="direct Twist: throttle = linear.x / this"
    )
    b.add_argument(
        "--steering-scale", type=float, default=1.0, help="direct Twist: steering = angular.z / this"
    )
    b.add_argument(
        "--clock",
        choices=("header", "bag"),
        default="header",
        help="message stamps (default) or bag log times",
    )
    b.add_argument(
        "--max-pose-gap",
        type=float,
        default=None,
        metavar="S",
        help="longest gap between recorded poses accepted, s (default 10: a longer one is lost odometry "
        "or a clock glitch)",
    )
    b.add_argument("--follow", action="store_true", help="the recording's 3D eye follows the robot")
    b.add_argument(
        "--csv", default=None, metavar="PATH", help="write every replayed step (recorded vs planned) as CSV"
    )


def run(args: argparse.Namespace) -> int:
    """Run ``vertiplan replan``; 0 when planning ran, 2 on bad input."""
    from vertiplan.io import load_map
    from vertiplan.replan import replan

    out = None if args.no_rrd else args.out
    if not set_threads(args.threads):
        return 2
    if args.bag is not None:
        return _run_bag(args, out)
    missing = [n for n, v in (("MAP", args.map), ("--start", args.start), ("--goal", args.goal)) if v is None]
    if missing:
        print(f"error: planning on a static map needs {', '.join(missing)} (or --bag RUN)", file=sys.stderr)
        return 2
    steps = 100 if args.steps is None else args.steps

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
        check_run_options(args.device, out, inputs=(args.map,), force=args.force)
        dyn = weights_dynamics(args.planner, args.weights, args.device)
        print(f"replan: {args.planner} on {args.map}: {m!r}")
        print(f"start {tuple(args.start)} -> goal ({goal.x}, {goal.y}), up to {steps} steps")
        res = replan(
            m,
            tuple(args.start),
            goal,
            planner=args.planner,
            seed=args.seed,
            steps=steps,
            out=out,
            K=args.K,
            H=args.H,
            top_n=args.top_n,
            device=args.device,
            on_step=show,
            dynamics=dyn,
            cost_set=args.cost_set,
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


def _run_bag(args: argparse.Namespace, out: str | None) -> int:
    """``vertiplan replan --bag``: replay the recorded run, print each step (unless --quiet) and the
    summary table; 0 when it ran, 2 on bad input."""
    from vertiplan.bags import TwistMapping
    from vertiplan.replay import format_replay, replay_bag

    if args.map is not None:
        print("error: give either a MAP file or --bag RUN, not both", file=sys.stderr)
        return 2

    def show(step: Any, state: State, plan: Plan) -> None:
        if args.quiet:
            return
        r, a = step.recorded, step.planned
        print(
            f"t={step.t:6.1f} x={state.pose[0]:6.3f} y={state.pose[1]:6.3f} | recorded thr={r[0]:+.2f} "
            f"steer={r[1]:+.2f} | planned thr={a[0]:+.2f} steer={a[1]:+.2f} | cost={step.cost:.4g}"
            + (f" | {', '.join(step.predicts).upper()}" if step.predicts else "")
        )

    try:
        goal = None if args.goal is None else Goal(args.goal[0], args.goal[1], tolerance=args.tolerance)
        mapping = TwistMapping(
            mode=args.twist, throttle_scale=args.throttle_scale, steering_scale=args.steering_scale
        )
        check_run_options(
            args.device, out, outputs={"--csv": (args.csv, "csv")}, inputs=(args.bag,), force=args.force
        )
        dyn = weights_dynamics(args.planner, args.weights, args.device)
        print(f"replan --bag {args.bag}: {args.planner}, every {args.every} step(s)")
        res = replay_bag(
            args.bag,
            args.planner,
            map_topic=args.map_topic,
            pose_topic=args.pose_topic,
            cmd_topic=args.cmd_topic,
            layer=args.layer,
            goal=goal,
            mapping=mapping,
            clock=args.clock,
            max_pose_gap=args.max_pose_gap,
            every=args.every,
            seed=args.seed,
            out=out,
            K=args.K,
            H=args.H,
            top_n=args.top_n,
            device=args.device,
            max_steps=args.steps,
            follow=args.follow,
            on_step=show,
            dynamics=dyn,
            cost_set=args.cost_set,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_replay(res))
    if args.csv is not None:
        from vertiplan.files import atomic_write_text
        from vertiplan.replay import steps_csv

        atomic_write_text(args.csv, steps_csv(res))
        print(f"wrote {args.csv} ({len(res.steps)} steps)")
    if out is not None:
        print(f"wrote {out} ({Path(out).stat().st_size / 1e6:.1f} MB); open it with: rerun {out}")
    return 0
