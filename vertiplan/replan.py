"""`vertiplan replan`: offline planning on a recorded elevation map (no simulator).

    vertiplan map generate rock_testbed map.npz
    vertiplan replan map.npz --start 0.3 0.65 0 --goal 2.8 0.65 --planner kinematic-mppi --out replan.rrd
    rerun replan.rrd

The robot starts at rest at ``--start X Y YAW`` (z, roll and pitch from the map surface under its four
wheels, exactly as the kinematic model sets them: :func:`start_state`). Then, open loop, up to
``--steps`` times: ``plan = planner.plan(state, goal)``, and the plan's first predicted pose becomes the
new state (its first action joins the history) -- the planner driving its own model, which shows what
it would do on this map. It stops at the goal. Prints the path and the per-term costs; writes an .rrd.

The same as a function: :func:`replan`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.types import DT, ElevationMap, Goal, Plan, RobotSpec, State


@dataclass
class ReplanResult:
    """Open-loop planning result: ``poses`` (T + 1, 6) from the start, ``actions`` (T, 2) applied,
    ``costs`` per step {term: value} of the chosen plan, ``plan_costs`` (T,) totals, ``plan_seconds`` (T,),
    ``reason`` "goal" or "steps", ``infeasible_steps`` how many plans came back infeasible (stop)."""

    poses: np.ndarray
    actions: np.ndarray
    costs: list[dict[str, float]]
    plan_costs: np.ndarray
    plan_seconds: np.ndarray
    reason: str
    goal: Goal
    infeasible_steps: int = 0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def reached(self) -> bool:
        return self.reason == "goal"

    @property
    def final_distance(self) -> float:
        return float(np.hypot(*(self.poses[-1, :2] - self.goal.xy)))


def start_state(m: ElevationMap, x: float, y: float, yaw: float, robot: RobotSpec | None = None) -> State:
    """A State at rest at (x, y, yaw) on map ``m``, with z, roll, pitch from the terrain surface
    (:func:`vertiplan.models.kinematic.terrain_attitude`, rest height of the chassis frame
    :func:`~vertiplan.models.kinematic.rest_height_of`). Raises ValueError off the map or on unknown cells."""
    import torch

    from vertiplan.models.kinematic import rest_height_of, terrain_attitude
    from vertiplan.terrain import MapGrid, inside, known_at

    robot = robot or RobotSpec.v4w()
    vals = [float(v) for v in (x, y, yaw)]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"start must be three finite numbers (x, y, yaw), got {vals}")
    x, y, yaw = vals
    xy = np.array([x, y])
    if not bool(inside(m, xy)):
        b = m.bounds
        raise ValueError(
            f"start ({x:.3f}, {y:.3f}) is off the map "
            f"(x in [{b[0]:.3f}, {b[1]:.3f}], y in [{b[2]:.3f}, {b[3]:.3f}])"
        )
    if not bool(known_at(m, xy)):
        raise ValueError(f"start ({x:.3f}, {y:.3f}) is on an unknown (NaN) map cell")
    grid = MapGrid.from_map(m)
    z, roll, pitch = terrain_attitude(
        grid, torch.tensor([[x, y]], dtype=torch.float32), torch.tensor([yaw]), robot, rest_height_of(robot)
    )
    yaw = math.remainder(yaw, 2 * math.pi)
    return State.at_rest(np.array([x, y, float(z[0]), float(roll[0]), float(pitch[0]), yaw]))


def advance(state: State, plan: Plan) -> State:
    """Open-loop step: the plan's first predicted pose becomes the state; its first action is appended to
    the action history (``State.actions[k]`` is the action that ended at ``poses[k]``)."""
    pose = np.asarray(plan.poses[0], dtype=np.float64)
    action = np.asarray(plan.actions[0], dtype=np.float64)
    vel = np.zeros(6)
    vel[:3] = (pose[:3] - state.pose[:3]) / DT
    vel[3:] = np.remainder(pose[3:] - state.pose[3:] + np.pi, 2 * np.pi) - np.pi
    vel[3:] /= DT  # euler-angle rates as a rough twist (only informative)
    return State(
        pose=pose,
        poses=np.concatenate([state.poses[1:], pose[None]], 0),
        actions=np.concatenate([state.actions[1:], action[None]], 0),
        time=state.time + DT,
        velocity=vel,
    )


def replan(
    m: ElevationMap,
    start: tuple[float, float, float],
    goal: Goal,
    planner: str | Any = "kinematic-mppi",
    seed: int = 0,
    steps: int = 100,
    out: str | Path | None = None,
    K: int | None = None,
    H: int | None = None,
    top_n: int | None = 32,
    device: str = "cpu",
    on_step: Any = None,
    dynamics: Any = None,
) -> ReplanResult:
    """Plan open loop on ``m`` from ``start`` (x, y, yaw) towards ``goal`` for up to ``steps`` steps.

    Args:
        planner: a pipeline name (not ``oracle-mppi``: there is no simulator) or a planner object.
        out: .rrd file to write (None: none).
        K, H: MPPI overrides for a named ``*-mppi`` pipeline.
        on_step: optional callable(step, state, plan) after each plan (e.g. printing).
        dynamics: replaces a named pipeline's dynamics (e.g. :func:`vertiplan.demo.load_weights`).
    """
    from vertiplan.planners import make_planner

    if not isinstance(m, ElevationMap):
        raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(m).__name__}")
    if not isinstance(goal, Goal):
        raise ValueError(f"goal must be a vertiplan.Goal, got {type(goal).__name__}")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    from vertiplan.terrain import inside

    if not bool(inside(m, goal.xy)):
        b = m.bounds
        raise ValueError(
            f"goal ({goal.x:.3f}, {goal.y:.3f}) is off the map (x in [{b[0]:.3f}, {b[1]:.3f}], "
            f"y in [{b[2]:.3f}, {b[3]:.3f}])"
        )
    if out is not None and Path(out).suffix != ".rrd":
        raise ValueError(f"out must be an .rrd file, got {str(out)!r}")
    state = start_state(m, *start)
    if isinstance(planner, str):
        from vertiplan.planners import list_planners

        names = [n for n, _ in list_planners()]
        if planner not in names:
            raise ValueError(f"unknown planner {planner!r}; choose one of {', '.join(names)}")
        if planner == "oracle-mppi":
            raise ValueError("oracle-mppi needs the simulator; replan plans on a recorded map without one")
        kw: dict[str, Any] = {}
        if planner.endswith("-mppi"):
            kw = dict(return_rollouts=out is not None, n_rollouts=top_n or 32)
            if K is not None:
                kw["K"] = int(K)
            if H is not None:
                kw["H"] = int(H)
        elif K is not None or H is not None:
            raise ValueError(f"{planner} is not an MPPI pipeline: it takes no K / H")
        name = planner
        if dynamics is not None:
            kw["dynamics"] = dynamics
        pl = make_planner(planner, map=m, seed=seed, device=device, **kw)
    else:
        pl, name = planner, getattr(planner, "name", type(planner).__name__)
        if hasattr(pl, "set_map"):
            pl.set_map(m)
    reset = getattr(pl, "reset", None)
    if reset is not None:
        try:
            reset(seed=seed)
        except TypeError:
            reset()
    viz = None
    if out is not None:
        from vertiplan.viz import RerunLogger

        viz = RerunLogger(out, map=m, top_n=top_n, recording_id=f"vertiplan-replan-{name}-seed{seed}")
    poses, actions, costs, totals, secs = [state.pose.copy()], [], [], [], []
    infeasible = 0
    reason = "goal" if goal.reached(state.pose) else "steps"
    try:
        for k in range(int(steps)):
            if reason == "goal":
                break
            t0 = time.perf_counter()
            plan = pl.plan(state, goal)
            secs.append(time.perf_counter() - t0)
            if viz is not None:
                viz.log_plan_step(state, plan, goal)
            if on_step is not None:
                on_step(k, state, plan)
            infeasible += bool(plan.info.get("infeasible", False))
            costs.append(dict((plan.info.get("costs") or {}).get("plan", {})))
            totals.append(plan.cost)
            actions.append(np.asarray(plan.actions[0], dtype=np.float64))
            state = advance(state, plan)
            poses.append(state.pose.copy())
            if goal.reached(state.pose):
                reason = "goal"
        if viz is not None:
            viz.set_time(state.time)
            from vertiplan.viz import log_path, log_pose

            log_pose(viz.rec, state.pose)
            log_path(viz.rec, np.asarray(poses))
    finally:
        if viz is not None:
            viz.close()
    return ReplanResult(
        poses=np.asarray(poses),
        actions=np.asarray(actions, dtype=np.float64).reshape(-1, 2),
        costs=costs,
        plan_costs=np.asarray(totals, dtype=np.float64),
        plan_seconds=np.asarray(secs, dtype=np.float64),
        reason=reason,
        goal=goal,
        infeasible_steps=infeasible,
        info={"planner": name, "rrd": None if out is None else str(out)},
    )


def _fmt_costs(c: dict[str, float]) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in c.items())


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``vertiplan replan``."""
    from vertiplan.demo import add_threads_option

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
    from vertiplan.demo import set_threads
    from vertiplan.io import load_map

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
            f"cost={plan.cost:.4g} {_fmt_costs((plan.info.get('costs') or {}).get('plan', {}))}"
            + (" INFEASIBLE" if plan.info.get("infeasible") else "")
        )

    try:
        m = load_map(
            args.map, topic=args.topic, layer=args.layer, index=args.index, resolution=args.resolution
        )
        goal = Goal(args.goal[0], args.goal[1], tolerance=args.tolerance)
        dyn = None
        if args.weights is not None:
            from vertiplan.demo import load_weights

            dyn = load_weights(args.planner, args.weights, args.device)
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
