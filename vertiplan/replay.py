"""Replay a recorded run through a planner: "what would this planner have done at each moment of the
run, on the map it had then?" (``vertiplan replan --bag``).

    import vertiplan as vp
    res = vp.replay.replay_bag("run.mcap", "kinematic-mppi", map_topic="/elevation_mapping/elevation_map_raw",
                               pose_topic="/odom", cmd_topic="/cmd_vel", out="replay.rrd")
    print(vp.replay.format_replay(res))

At each control step of the recording (0.1 s; or every ``every``-th), the latest map received at or
before that moment goes to ``planner.set_map`` (only when a new one arrived), the recorded state is
built (:meth:`vertiplan.bags.RecordedRun.state`: pose and 20-step history of poses and commands) and
the planner plans towards the goal (default: the last recorded position). Nothing is driven: the next
step starts again from the recording. Steps before the first map are skipped.

The planner is reset once (``seed``) and then plans every selected step in order, so an MPPI
warm-start carries over from step to step as on the robot; with ``every=1`` and the same seed, a run
the same planner drove in the simulator replays to the same first actions wherever the maps agree.

Per step the result holds the planner's first action beside the recorded command, and what the
planner predicts: ``infeasible`` (it found no feasible plan), ``rollover`` (its chosen plan passes
|roll| or |pitch| of 60 deg, the simulator's rollover), ``stuck`` (its plan commands |throttle| >= 0.2
on average but moves less than 5 cm over the horizon). The .rrd puts everything on the recording's own
clock (``ros_time``) as well as ``sim_time`` (seconds from the start): the map of each moment, the
whole recorded path (white) and the robot's recorded pose, the sampled rollouts and the chosen plan.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.bags import MapStream, RecordedRun, TwistMapping, read_run
from vertiplan.replan import build_planner
from vertiplan.types import (
    ROLLOVER_ANGLE,
    STUCK_DISTANCE,
    STUCK_THROTTLE,
    ElevationMap,
    Goal,
    Plan,
    RobotSpec,
)

__all__ = [
    "ReplayStep",
    "ReplayResult",
    "replay_bag",
    "replay_run",
    "format_replay",
    "steps_csv",
    "predictions",
]


@dataclass
class ReplayStep:
    """One replayed moment: grid step ``k`` at ``t`` seconds from the run's start (``stamp_ns`` on the
    recording's clock), the map used (index in the stream), the ``recorded`` command (2,) applied from
    that moment, the planner's first ``planned`` action (2,), its plan ``cost``, ``predicts`` (a list
    of "infeasible", "rollover", "stuck"), ``reason`` (the planner's, when it gave one) and the wall
    ``plan_seconds``."""

    k: int
    t: float
    stamp_ns: int
    map_index: int
    recorded: np.ndarray
    planned: np.ndarray
    cost: float
    predicts: list[str]
    reason: str
    plan_seconds: float


@dataclass
class ReplayResult:
    """All replayed steps, the recorded run, the goal and the planner's name."""

    steps: list[ReplayStep]
    run: RecordedRun
    goal: Goal
    planner: str
    skipped: int = 0
    """Grid steps skipped because no map had arrived yet."""
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def planned(self) -> np.ndarray:
        """(N, 2) first actions."""
        return np.asarray([s.planned for s in self.steps]).reshape(-1, 2)

    @property
    def recorded(self) -> np.ndarray:
        """(N, 2) recorded commands at the same moments."""
        return np.asarray([s.recorded for s in self.steps]).reshape(-1, 2)

    def flagged(self) -> list[ReplayStep]:
        """The steps where the planner predicts rollover, stuck or infeasible."""
        return [s for s in self.steps if s.predicts]


def predictions(plan: Plan) -> list[str]:
    """What the chosen plan predicts: "infeasible", "rollover", "stuck" (see the module docstring)."""
    out = []
    if plan.info.infeasible:
        out.append("infeasible")
    P = np.asarray(plan.poses)
    if len(P) and float(np.abs(P[:, 3:5]).max()) > ROLLOVER_ANGLE:
        out.append("rollover")
    A = np.asarray(plan.actions)
    if len(P) > 1 and float(np.abs(A[:, 0]).mean()) >= STUCK_THROTTLE:
        if float(np.hypot(*(P[-1, :2] - P[0, :2]))) < STUCK_DISTANCE:
            out.append("stuck")
    return out


def replay_run(
    run: RecordedRun,
    maps: MapStream,
    planner: str | Any,
    goal: Goal | None = None,
    *,
    every: int = 1,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    K: int | None = None,
    H: int | None = None,
    top_n: int | None = 32,
    device: str = "cpu",
    max_steps: int | None = None,
    follow: bool = False,
    on_step: Any = None,
    dynamics: Any = None,
    cost_set: str | None = None,
) -> ReplayResult:
    """Replay ``run`` with the map stream ``maps`` through ``planner`` (a pipeline name or a Planner).

    Args:
        goal: default the last recorded position (tolerance 0.2 m).
        every: plan at every ``every``-th control step (1 = all).
        seed: the planner's seed (reset once before the first step).
        out: .rrd to write (None: none).
        K, H: MPPI overrides for a named ``*-mppi`` pipeline; ``top_n`` rollouts logged per step.
        max_steps: stop after this many planned steps.
        follow: the recording's 3D eye follows the robot.
        on_step: callable(step: ReplayStep, state, plan) after each plan.
        dynamics: replaces a named pipeline's dynamics (e.g.
            :func:`vertiplan.planners.pipelines.learned_dynamics` of your own checkpoint).
        cost_set: a named local ``*-mppi`` pipeline's cost set (None: the default ``v2``). The ``v2``
            progress term measures along a navigation function of each map given, so a replay on
            cropped map windows plans towards the goal as seen in the window; ``v1`` is map-local.
    """
    every = int(every)
    if out is not None and Path(out).suffix != ".rrd":
        raise ValueError(f"out must be an .rrd file, got {str(out)!r}")
    if goal is None:
        goal = Goal(float(run.poses[-1, 0]), float(run.poses[-1, 1]))
    ks, skipped = _replay_steps(run, maps, every, max_steps)
    first = maps.at(run.stamp_ns(ks[0]))
    pl = build_planner(
        planner, maps.maps[first], seed, out is not None, K, H, top_n, device, dynamics, cost_set
    )
    pl.reset(seed=seed)
    viz = None if out is None else _ReplayRecording(out, run, goal, top_n, follow, pl.name)
    try:
        steps = _replay_loop(pl, run, maps, ks, goal, viz, on_step)
    except BaseException:
        if viz is not None:
            viz.abort()  # an earlier recording at ``out`` stays as it was
        raise
    finally:
        if viz is not None:
            viz.close()
    return ReplayResult(
        steps=steps,
        run=run,
        goal=goal,
        planner=pl.name,
        skipped=skipped,
        info={"rrd": None if out is None else str(out), "every": every, "seed": seed, "maps": len(maps)},
    )


def _replay_loop(
    pl: Any, run: RecordedRun, maps: MapStream, ks: list[int], goal: Goal, viz: Any, on_step: Any
) -> list[ReplayStep]:
    """Plan at each recorded step ``k`` of ``ks`` in order, giving ``pl`` each new map as it arrives
    (the first one it already has), logged to ``viz`` (a _ReplayRecording or None)."""
    steps: list[ReplayStep] = []
    current = -1
    for k in ks:
        stamp = run.stamp_ns(k)
        idx = maps.at(stamp)
        if idx != current:
            if current >= 0:  # the first map went in when the planner was built
                pl.set_map(maps.maps[idx])
            current = idx
            if viz is not None:
                viz.log_map(stamp, maps.maps[idx], float(run.t[k]))
        state = run.state(k)
        t0 = time.perf_counter()
        plan = pl.plan(state, goal)
        secs = time.perf_counter() - t0
        if viz is not None:
            viz.log_step(stamp, state, plan, goal, run.actions[k])
        step = ReplayStep(
            k=k,
            t=float(run.t[k]),
            stamp_ns=stamp,
            map_index=idx,
            recorded=run.actions[k].copy(),
            planned=np.asarray(plan.actions[0], dtype=np.float64).copy(),
            cost=float(plan.cost),
            predicts=predictions(plan),
            reason=plan.info.reason,
            plan_seconds=secs,
        )
        steps.append(step)
        if on_step is not None:
            on_step(step, state, plan)
    return steps


def _replay_steps(
    run: RecordedRun, maps: MapStream, every: int, max_steps: int | None
) -> tuple[list[int], int]:
    """The grid steps to plan at (every ``every``-th that has a map by then, at most ``max_steps``)
    and how many were skipped for want of a map."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if len(maps) == 0:
        raise ValueError("the map stream is empty")
    grid = range(0, len(run), every)
    ks = [k for k in grid if maps.at(run.stamp_ns(k)) >= 0]
    if not ks:
        raise ValueError(
            "no map arrives before the end of the recorded run: the first map is stamped "
            f"{(maps.stamps_ns[0] - run.start_ns) * 1e-9:.2f} s after the first pose, the run lasts "
            f"{run.duration:.2f} s"
        )
    return (ks if max_steps is None else ks[: int(max_steps)]), len(grid) - len(ks)


class _ReplayRecording:
    """The replay's .rrd: a RerunLogger on the recording's clock (``ros_time``) with the whole recorded
    path, one map mesh per received map, and planned vs recorded commands."""

    def __init__(self, out: Any, run: RecordedRun, goal: Goal, top_n: Any, follow: bool, name: str) -> None:
        from vertiplan.viz import RECORDED_RGBA, RerunLogger, log_path  # lazy: imports rerun (~0.5 s)

        lo, hi = run.poses[:, :2].min(0), run.poses[:, :2].max(0)
        route = (
            min(lo[0], goal.x) - 0.5,
            max(hi[0], goal.x) + 0.5,
            min(lo[1], goal.y) - 0.5,
            max(hi[1], goal.y) + 0.5,
        )
        plots = {
            f"{a}: planned vs recorded": [f"/metrics/action/{w}_{a}" for w in ("planned", "recorded")]
            for a in ("throttle", "steering")
        }
        self.viz = RerunLogger(
            out,
            top_n=top_n,
            follow=follow,
            route=route,
            timeline="ros_time",
            extra_plots=plots,
            recording_id=f"vertiplan-replay-{name}",
        )
        log_path(self.viz.rec, run.poses, "world/recorded_path", RECORDED_RGBA, "recorded", static=True)

    def _clock(self, stamp_ns: int) -> None:
        self.viz.rec.set_time("ros_time", timestamp=np.datetime64(int(stamp_ns), "ns"))

    def log_map(self, stamp_ns: int, m: ElevationMap, t: float) -> None:
        self._clock(stamp_ns)
        self.viz.log_map_at(m, t)

    def log_step(self, stamp_ns: int, state: Any, plan: Plan, goal: Goal, recorded: np.ndarray) -> None:
        self._clock(stamp_ns)
        self.viz.log_plan_step(state, plan, goal)
        for i, a in enumerate(("throttle", "steering")):
            self.viz.rec.log(f"metrics/action/recorded_{a}", _scalar(recorded[i]))
            self.viz.rec.log(f"metrics/action/planned_{a}", _scalar(plan.actions[0, i]))

    def close(self) -> None:
        self.viz.close()

    def abort(self) -> None:
        self.viz.abort()


def _scalar(v: float) -> Any:
    import rerun as rr  # optional heavy dependency (~0.5 s to import): only when logging

    return rr.Scalars([float(v)])


def replay_bag(
    path: str | os.PathLike,
    planner: str | Any,
    *,
    map_topic: str | None = None,
    pose_topic: str | None = None,
    cmd_topic: str | None = None,
    layer: str = "elevation",
    goal: Goal | None = None,
    mapping: TwistMapping | None = None,
    robot: RobotSpec | None = None,
    clock: str = "header",
    max_pose_gap: float | None = None,
    **kwargs: Any,
) -> ReplayResult:
    """:func:`replay_run` on a bag: the map stream of ``map_topic`` (:class:`vertiplan.bags.MapStream`)
    and the run of ``pose_topic`` / ``cmd_topic`` (:func:`vertiplan.bags.read_run`); None picks the only
    topic of the right type. ``max_pose_gap``: s (default :data:`vertiplan.bags.MAX_POSE_GAP`).
    ``kwargs`` go to :func:`replay_run`."""
    gap = {} if max_pose_gap is None else {"max_pose_gap": float(max_pose_gap)}
    maps = MapStream.read(path, map_topic, layer, clock=clock)
    run = read_run(path, pose_topic, cmd_topic, mapping=mapping, robot=robot, clock=clock, **gap)
    res = replay_run(run, maps, planner, goal, **kwargs)
    res.info["bag"] = str(path)
    return res


def format_replay(res: ReplayResult, rows: int = 20) -> str:
    """The summary table: the planner's first action beside the recorded command (every n-th step,
    about ``rows`` rows), the agreement over all steps, and every moment the planner predicts
    rollover / stuck / infeasible."""
    P, R = res.planned, res.recorded
    lines = [
        f"replay: {res.planner} on {res.info.get('bag', 'a recorded run')}: {len(res.steps)} step(s) planned "
        f"(every {res.info.get('every', 1)}), {res.skipped} skipped before the first map, "
        f"{res.info.get('maps', '?')} map(s); goal ({res.goal.x:.2f}, {res.goal.y:.2f})",
    ]
    gap, clipped = res.run.info.get("max_pose_gap"), res.run.info.get("clipped_commands", 0)
    lines.append(
        f"recording: {len(res.run)} control steps, longest gap between poses {gap:.2f} s"
        if gap is not None
        else f"recording: {len(res.run)} control steps"
    )
    if clipped:
        lines.append(f"warning: {clipped} recorded command(s) outside [-1, 1] were clipped to it")
    if not len(P):
        return "\n".join(lines)
    d = np.abs(P - R)
    same_dir = np.mean(np.sign(np.round(P[:, 1], 2)) == np.sign(np.round(R[:, 1], 2)))
    ms = 1e3 * np.mean([s.plan_seconds for s in res.steps])
    lines += [
        f"first action vs recorded command: mean |d throttle| {d[:, 0].mean():.3f}, mean |d steering| "
        f"{d[:, 1].mean():.3f}, max |d| {d.max():.3f}, steering same side {100 * same_dir:.0f}%; "
        f"mean plan {ms:.1f} ms",
        "",
        "   t (s)  recorded thr  steer | planned thr  steer |   cost   | predicts",
    ]
    stride = max(1, math.ceil(len(res.steps) / rows))
    shown = set(range(0, len(res.steps), stride)) | {len(res.steps) - 1}
    for i in sorted(shown):
        s = res.steps[i]
        lines.append(
            f"{s.t:8.1f}  {s.recorded[0]:+12.2f} {s.recorded[1]:+6.2f} | {s.planned[0]:+11.2f} "
            f"{s.planned[1]:+6.2f} | {s.cost:8.3g} | {', '.join(s.predicts) or '-'}"
        )
    flagged = res.flagged()
    lines.append("")
    if flagged:
        lines.append(f"moments the planner predicts rollover / stuck / infeasible ({len(flagged)}):")
        for s in flagged:
            why = f" ({s.reason})" if s.reason else ""
            lines.append(f"  t={s.t:6.1f} s  {', '.join(s.predicts)}{why}")
    else:
        lines.append("the planner predicts no rollover, stuck or infeasible moment")
    return "\n".join(lines)


def steps_csv(res: ReplayResult) -> str:
    """Every replayed step as CSV text: k, t (s from the start), stamp_ns, map index, recorded and
    planned throttle / steering (full precision), plan cost, predictions ("|"-separated), plan ms."""
    rows = [
        "k,t,stamp_ns,map,recorded_throttle,recorded_steering,planned_throttle,planned_steering,cost,predicts,plan_ms"
    ]
    for s in res.steps:
        nums = [s.t, *s.recorded, *s.planned, s.cost]
        t, rt, rs, pt, ps, c = (repr(float(v)) for v in nums)  # repr: exact round trip
        rows.append(
            f"{s.k},{t},{s.stamp_ns},{s.map_index},{rt},{rs},{pt},{ps},{c},{'|'.join(s.predicts)},"
            f"{1e3 * s.plan_seconds:.3f}"
        )
    return "\n".join(rows) + "\n"
