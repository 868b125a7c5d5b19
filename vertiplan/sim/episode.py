"""Closed-loop, lock-step episodes: a planner drives the simulated robot to a goal.

    sim = vp.sim.Simulator(m)
    result = vp.sim.run_episode(sim, planner, vp.Goal(2.8, 0.65), start=(0.3, 0.65, 0.0))
    result.success, result.reason, result.time

``latency="lockstep"`` (default), each control step: ``plan = planner.plan(state, goal)`` (its wall
time is recorded), the logger sees (sim, state, plan, goal), then ``sim.step(plan.actions[0])``. The
simulator waits for the planner, so a slow planner changes the wall time of an episode, never its
outcome.

``latency="real"``: the world does not wait. A plan call that takes w wall seconds costs
n = ceil(w / speedup / 0.1 s) control steps (at least 1), during which the robot executes the
previous plan's next n actions (the robot brakes, throttle 0 with the last steering, before the
first plan arrives and past the end of a plan). The new plan then takes over time-aligned: it was
made for the state n steps ago, so its action n is the one for now. Then the planner is called
again on the newest state. ``speedup`` emulates a machine that many times faster than this one.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vertiplan.checks import check_goal, check_type
from vertiplan.planning import Planner
from vertiplan.sim.simulator import Simulator
from vertiplan.types import DT, Goal, Plan, State

REASONS = ("goal", "rollover", "stuck", "off_map", "timeout")
LATENCY_MODES = ("lockstep", "real")


@runtime_checkable
class EpisodeLogger(Protocol):
    """Receives every control step of an episode (e.g. a rerun recorder).

    ``log_step`` is called before the planned action is applied, ``log_result`` once at the end.
    """

    def log_step(self, sim: Simulator, state: State, plan: Plan, goal: Goal) -> None: ...

    def log_result(self, result: EpisodeResult) -> None: ...


@dataclass
class EpisodeResult:
    """Outcome of :func:`run_episode`.

    ``poses`` (T + 1, 6): the start pose and the pose after each of the T steps; ``actions`` (T, 2):
    ``actions[k]`` was applied at ``poses[k]`` (the dataset convention). ``time`` = T * 0.1 s simulated.
    ``mean_abs_roll`` / ``mean_abs_pitch`` (rad) average over ``poses``; ``plan_seconds`` (T,) is the
    wall time of each ``plan`` call. ``reason`` is one of "goal", "rollover", "stuck", "off_map",
    "timeout"; ``success`` is ``reason == "goal"``.
    """

    success: bool
    reason: str
    time: float
    poses: np.ndarray
    actions: np.ndarray
    mean_abs_roll: float
    mean_abs_pitch: float
    plan_seconds: np.ndarray
    goal: Goal | None = None
    final_distance: float = math.nan
    """Distance (m) from the final position to the goal."""
    path_length: float = 0.0
    """Horizontal distance driven, metres."""
    max_abs_roll: float = 0.0
    max_abs_pitch: float = 0.0
    wall_time: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> str:
        ms = 1e3 * float(np.mean(self.plan_seconds)) if len(self.plan_seconds) else 0.0
        return (
            f"{self.reason}: t={self.time:.1f} s, {self.final_distance:.2f} m from goal, "
            f"path {self.path_length:.2f} m, mean |roll| {math.degrees(self.mean_abs_roll):.1f} deg, "
            f"mean |pitch| {math.degrees(self.mean_abs_pitch):.1f} deg, plan {ms:.1f} ms/step"
        )


def _check_inputs(sim: Simulator, planner: Planner, goal: Goal, max_time: float, logger: Any) -> float:
    """ValueError naming the first bad argument of :func:`run_episode`; returns ``max_time`` as a float."""
    check_type(sim, Simulator, "sim")
    check_goal(goal)
    check_type(
        planner,
        Planner,
        "planner",
        what="vertiplan.Planner (name, plan(state, goal), set_map(m), reset(seed))",
    )
    max_time = float(max_time)
    if not math.isfinite(max_time) or max_time <= 0:
        raise ValueError(f"max_time must be a positive number of seconds, got {max_time}")
    if logger is not None and not isinstance(logger, EpisodeLogger):
        raise ValueError(
            "logger must be an EpisodeLogger: log_step(sim, state, plan, goal), log_result(result)"
        )
    return max_time


def _result(
    reason: str,
    goal: Goal,
    poses: list[np.ndarray],
    actions: list[np.ndarray],
    plan_s: list[float],
    wall: float,
) -> EpisodeResult:
    """The :class:`EpisodeResult` of a finished episode (the start pose first in ``poses``)."""
    P = np.asarray(poses)
    A = np.asarray(actions, dtype=np.float64).reshape(-1, 2)
    return EpisodeResult(
        success=reason == "goal",
        reason=reason,
        time=len(A) * DT,
        poses=P,
        actions=A,
        mean_abs_roll=float(np.abs(P[:, 3]).mean()),
        mean_abs_pitch=float(np.abs(P[:, 4]).mean()),
        plan_seconds=np.asarray(plan_s),
        goal=goal,
        final_distance=float(np.hypot(*(P[-1, :2] - goal.xy))),
        path_length=float(np.hypot(*np.diff(P[:, :2], axis=0).T).sum()) if len(P) > 1 else 0.0,
        max_abs_roll=float(np.abs(P[:, 3]).max()),
        max_abs_pitch=float(np.abs(P[:, 4]).max()),
        wall_time=wall,
    )


class _Run:
    """An episode in progress: its record so far and the two things a loop does (plan, step)."""

    def __init__(self, sim: Simulator, planner: Planner, goal: Goal, logger: Any, max_steps: int) -> None:
        self.sim, self.planner, self.goal, self.logger, self.max_steps = sim, planner, goal, logger, max_steps
        self.state: State = sim.state
        self.poses = [self.state.pose.copy()]
        self.actions: list[np.ndarray] = []
        self.plan_s: list[float] = []

    def plan(self) -> tuple[Plan, float]:
        """Call the planner on the current state; (plan, wall seconds)."""
        t0 = _time.perf_counter()
        plan = self.planner.plan(self.state, self.goal)
        wall = _time.perf_counter() - t0
        self.plan_s.append(wall)
        if not isinstance(plan, Plan) or len(plan.actions) < 1:
            raise ValueError(f"planner.plan must return a Plan with at least one action, got {plan!r}")
        return plan, wall

    def step(self, a: np.ndarray, plan: Plan) -> str | None:
        """One control step with action ``a`` (from ``plan``); the episode's end reason or None."""
        if self.logger is not None:
            self.logger.log_step(self.sim, self.state, plan, self.goal)
        try:
            self.state = self.sim.step(a)
        except ValueError as exc:
            raise ValueError(f"planner returned an invalid action {a}: {exc}") from exc
        self.actions.append(a.copy())
        self.poses.append(self.state.pose.copy())
        if self.sim.failure is not None:
            return self.sim.failure
        if self.goal.reached(self.state.pose):
            return "goal"
        return "timeout" if len(self.actions) >= self.max_steps else None


def _lockstep(run: _Run) -> str:
    """Plan, apply the plan's first action, repeat: the world waits for the planner."""
    reason = None
    while reason is None:
        plan, _ = run.plan()
        reason = run.step(np.asarray(plan.actions[0], dtype=np.float64), plan)
    return reason


def _real_time(run: _Run, speedup: float, steps_per_plan: list[int]) -> str:
    """While a plan call of w s runs, ceil(w / speedup / DT) steps of the previous plan execute."""
    reason = None
    current: Plan | None = None  # the plan being executed; idx = its action for the next step
    idx = 0
    while reason is None:
        plan, wall = run.plan()
        n = max(1, math.ceil(wall / speedup / DT - 1e-9))
        steps_per_plan.append(n)
        for _ in range(n):
            if current is not None and idx < len(current.actions):
                a = np.asarray(current.actions[idx], dtype=np.float64)
            else:  # nothing planned for now: brake, keep the wheels where they point
                a = np.array([0.0, run.actions[-1][1] if run.actions else 0.0])
            idx += 1
            reason = run.step(a, current if current is not None else plan)
            if reason is not None:
                break
        current, idx = plan, n
    return reason


def run_episode(
    sim: Simulator,
    planner: Planner,
    goal: Goal,
    max_time: float = 60.0,
    seed: int = 0,
    logger: EpisodeLogger | None = None,
    start: Any = None,
    latency: str = "lockstep",
    speedup: float = 1.0,
) -> EpisodeResult:
    """Drive ``sim`` with ``planner`` towards ``goal`` until the goal, a failure or ``max_time``.

    Args:
        sim: the simulator, already ``reset`` (or pass ``start``).
        planner: a :class:`vertiplan.Planner`; ``planner.reset(seed=seed)`` is called first.
        goal: reached when the robot's xy is within ``goal.tolerance``.
        max_time: simulated seconds before "timeout".
        seed: handed to the planner's reset (the loop itself has no randomness).
        logger: None or an :class:`EpisodeLogger` (``log_step(sim, state, plan, goal)`` every step,
            ``log_result(result)`` at the end), e.g. :class:`vertiplan.viz.RerunLogger`.
        start: optional (x, y, yaw): ``sim.reset(start)`` first.
        latency: "lockstep" (the simulator waits for the planner) or "real" (it keeps executing the
            previous plan while the planner thinks; see the module docstring).
        speedup: "real" mode only: plan wall time is divided by this (emulates a faster machine).
    Returns:
        :class:`EpisodeResult`. A planner action outside [-1, 1] raises ValueError (never clipped).
    """
    max_time = _check_inputs(sim, planner, goal, max_time, logger)
    if latency not in LATENCY_MODES:
        raise ValueError(f"latency must be one of {LATENCY_MODES}, got {latency!r}")
    speedup = float(speedup)
    if not math.isfinite(speedup) or speedup <= 0:
        raise ValueError(f"speedup must be a positive number, got {speedup}")
    if start is not None:
        sim.reset(start)
    if sim.state is None:
        raise ValueError("the simulator has not been reset: call sim.reset(pose) or pass start=")
    if sim.failure is not None:
        raise ValueError(f"the simulator's episode is already over ({sim.failure}); reset it first")
    planner.reset(seed=seed)

    t_wall = _time.perf_counter()
    run = _Run(sim, planner, goal, logger, int(math.ceil(max_time / DT - 1e-9)))
    steps_per_plan: list[int] = []
    if goal.reached(run.state.pose):
        reason = "goal"
    elif run.max_steps < 1:
        reason = "timeout"
    elif latency == "lockstep":
        reason = _lockstep(run)
    else:
        reason = _real_time(run, speedup, steps_per_plan)
    poses, actions, plan_s = run.poses, run.actions, run.plan_s
    result = _result(reason, goal, poses, actions, plan_s, _time.perf_counter() - t_wall)
    result.info.update(latency=latency, speedup=speedup)
    if latency == "real":
        result.info["steps_per_plan"] = np.asarray(steps_per_plan, dtype=np.int64)
    if logger is not None:
        logger.log_result(result)
    return result
