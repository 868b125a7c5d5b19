"""Offline planning on a recorded elevation map, no simulator (the library behind `vertiplan replan`).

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

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vertiplan.checks import check_goal, check_map, check_type, resolve_robot
from vertiplan.dynamics import Dynamics
from vertiplan.planners.pipelines import GLOBAL_PIPELINES, MPPI_PIPELINES, make_planner, mppi_budget
from vertiplan.planning import Planner
from vertiplan.terrain import MapGrid, inside, known_at, rest_height_of, terrain_attitude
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
    (:func:`vertiplan.terrain.terrain_attitude`, rest height of the chassis frame
    :func:`~vertiplan.terrain.rest_height_of`). Raises ValueError off the map or on unknown cells."""
    robot = resolve_robot(robot)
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
    planner: str | Planner = "kinematic-mppi",
    seed: int = 0,
    steps: int = 100,
    out: str | Path | None = None,
    K: int | None = None,
    H: int | None = None,
    top_n: int | None = 32,
    device: str = "cpu",
    on_step: Any = None,
    dynamics: Dynamics | None = None,
    cost_set: str | None = None,
) -> ReplanResult:
    """Plan open loop on ``m`` from ``start`` (x, y, yaw) towards ``goal`` for up to ``steps`` steps.

    Args:
        planner: a pipeline name (not ``oracle-mppi``: there is no simulator) or a
            :class:`vertiplan.Planner` (given ``m`` with ``set_map``).
        out: .rrd file to write (None: none).
        K, H: MPPI overrides for a named ``*-mppi`` pipeline.
        on_step: optional callable(step, state, plan) after each plan (e.g. printing).
        dynamics: replaces a named pipeline's dynamics (e.g.
            :func:`vertiplan.planners.pipelines.learned_dynamics`).
        cost_set: a named ``*-mppi`` pipeline's cost set (:data:`vertiplan.costs.COST_SETS`; None: default).
    """
    _check_inputs(m, goal, steps, out)
    state = start_state(m, *start)
    pl = build_planner(planner, m, seed, out is not None, K, H, top_n, device, dynamics, cost_set)
    pl.reset(seed=seed)
    viz = None
    if out is not None:
        from vertiplan.viz import RerunLogger  # lazy: imports rerun (~0.5 s); only when recording

        viz = RerunLogger(out, map=m, top_n=top_n, recording_id=f"vertiplan-replan-{pl.name}-seed{seed}")
    try:
        res = _open_loop(pl, state, goal, int(steps), viz, on_step)
    except BaseException:
        if viz is not None:
            viz.abort()  # an earlier recording at ``out`` stays as it was
        raise
    finally:
        if viz is not None:
            viz.close()
    res.info = {"planner": pl.name, "rrd": None if out is None else str(out)}
    return res


def _check_inputs(m: ElevationMap, goal: Goal, steps: int, out: str | Path | None) -> None:
    check_map(m)
    check_goal(goal)
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not bool(inside(m, goal.xy)):
        b = m.bounds
        raise ValueError(
            f"goal ({goal.x:.3f}, {goal.y:.3f}) is off the map (x in [{b[0]:.3f}, {b[1]:.3f}], "
            f"y in [{b[2]:.3f}, {b[3]:.3f}])"
        )
    if out is not None and Path(out).suffix != ".rrd":
        raise ValueError(f"out must be an .rrd file, got {str(out)!r}")


def _open_loop(pl: Planner, state: State, goal: Goal, steps: int, viz: Any, on_step: Any) -> ReplanResult:
    """Up to ``steps`` plan + :func:`advance` steps from ``state``, logged to ``viz`` (a RerunLogger)."""
    poses, actions, costs, totals, secs = [state.pose.copy()], [], [], [], []
    infeasible = 0
    reason = "goal" if goal.reached(state.pose) else "steps"
    for k in range(steps):
        if reason == "goal":
            break
        t0 = time.perf_counter()
        plan = pl.plan(state, goal)
        secs.append(time.perf_counter() - t0)
        if viz is not None:
            viz.log_plan_step(state, plan, goal)
        if on_step is not None:
            on_step(k, state, plan)
        infeasible += plan.info.infeasible
        costs.append(dict(plan.info.costs))
        totals.append(plan.cost)
        actions.append(np.asarray(plan.actions[0], dtype=np.float64))
        state = advance(state, plan)
        poses.append(state.pose.copy())
        if goal.reached(state.pose):
            reason = "goal"
    if viz is not None:
        from vertiplan.viz import log_path, log_pose  # lazy: imports rerun; only when recording

        viz.set_time(state.time)
        log_pose(viz.rec, state.pose)
        log_path(viz.rec, np.asarray(poses))
    return ReplanResult(
        poses=np.asarray(poses),
        actions=np.asarray(actions, dtype=np.float64).reshape(-1, 2),
        costs=costs,
        plan_costs=np.asarray(totals, dtype=np.float64),
        plan_seconds=np.asarray(secs, dtype=np.float64),
        reason=reason,
        goal=goal,
        infeasible_steps=infeasible,
    )


def build_planner(
    planner: str | Planner,
    m: ElevationMap,
    seed: int,
    rollouts: bool,
    K: int | None,
    H: int | None,
    top_n: int | None,
    device: str,
    dynamics: Dynamics | None,
    cost_set: str | None = None,
) -> Planner:
    """The planner :func:`replan` (and :func:`vertiplan.replay.replay_run`) drives: a pipeline built by
    name on ``m`` (``rollouts``: it returns its top ``top_n`` sampled rollouts for the recording;
    ``K``, ``H``, ``cost_set``: a ``*-mppi`` pipeline's budget and cost set), or the given Planner,
    given ``m``. ValueError for ``oracle-mppi`` (it needs the simulator)."""
    if not isinstance(planner, str):
        check_type(planner, Planner, "planner", what="pipeline name or a vertiplan.Planner")
        planner.set_map(m)
        return planner
    kw: dict[str, Any] = mppi_budget(planner, K, H)
    if planner == "oracle-mppi":
        raise ValueError("oracle-mppi needs the simulator; replan plans on a recorded map without one")
    if planner in MPPI_PIPELINES:
        kw.update(return_rollouts=rollouts, n_rollouts=top_n or 32)
    if cost_set is not None:
        if planner not in MPPI_PIPELINES or planner in GLOBAL_PIPELINES:
            raise ValueError(f"{planner} takes no cost set (the local *-mppi pipelines do)")
        kw["cost_set"] = cost_set
    return make_planner(planner, map=m, seed=seed, device=device, dynamics=dynamics, **kw)
