"""The episode logger: :class:`RerunLogger` writes one recording of a closed-loop episode
(:func:`vertiplan.sim.run_episode`) or of open-loop planning steps."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from vertiplan.terrain import height_at
from vertiplan.types import ElevationMap, Goal, Plan, RobotSpec, State
from vertiplan.viz.layout import LEGEND_MD, default_blueprint, opening_steps
from vertiplan.viz.plans import log_metrics, log_plan, log_rollouts
from vertiplan.viz.recording import check_rrd_path, new_recording
from vertiplan.viz.scene import (
    log_global_path,
    log_goal,
    log_map,
    log_path,
    log_pose,
    log_robot,
    log_target,
    log_traversability,
    map_mesh_arrays,
    mesh_normals,
)

if TYPE_CHECKING:
    from vertiplan.sim import EpisodeResult, Simulator

__all__ = ["RerunLogger"]


def _cost_terms(plan: Plan) -> list[str]:
    """Names of the plan's per-term costs (the plots the layout gets one panel each for)."""
    return [str(k) for k in plan.info.costs]


# --------------------------------------------------------------------------------------------- logger
class RerunLogger:
    """Episode logger for :func:`vertiplan.sim.run_episode` (``log_step(sim, state, plan, goal)``) and for
    open-loop planning (:meth:`log_plan_step`), writing one recording.

    Args:
        path: .rrd file to write, or None with ``spawn=True``.
        map: the map to log (else taken from ``sim.map`` at the first step).
        spawn: also open the live viewer.
        top_n: rollouts logged per step, lowest cost first (None: all the plan carries).
        robot: geometry for the chassis box (else ``sim.robot``, else V4W).
        max_map_vertices: mesh size bound (see :func:`map_mesh_arrays`).
        recording_id: rerun recording id (default random).
        follow: the default 3D eye tracks the robot (else it stays framed on the map and the route).
        route: (x0, x1, y0, y1) box the default eye frames (default: the start pose and the goal of
            the first step, 0.5 m around them, within the map).
        timeline, extra_plots: see :func:`default_blueprint`.
        traversability: a :class:`vertiplan.traversability.TraversabilityMap` to show as a layer
            (e.g. ``planner.global_planner.trav`` of an ``ompl-*`` pipeline).
        open_on_plans: a file opens on the planner at work: the viewer plays into
            :data:`~vertiplan.viz.layout.OPENING_STEPS` steps mid-run that logged rollouts and loops
            over them (:meth:`opening`); False, or a ``timeline`` other than ``step``: it plays from
            step 0 to the end. The file's layout is written on :meth:`close` (a live viewer gets it at
            the first step, without the loop).
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        map: ElevationMap | None = None,
        spawn: bool = False,
        top_n: int | None = 32,
        robot: RobotSpec | None = None,
        max_map_vertices: int = 20000,
        recording_id: str | None = None,
        follow: bool = False,
        route: tuple[float, float, float, float] | None = None,
        timeline: str | None = None,
        extra_plots: dict[str, list[str]] | None = None,
        traversability: Any = None,
        open_on_plans: bool = True,
    ) -> None:
        self.path = None if path is None else check_rrd_path(path)
        # rerun writes the file as it goes: write a temporary .rrd beside it and move it into place on
        # close(), so a failed or interrupted run never replaces an earlier recording (abort() drops it)
        self._tmp = None
        if self.path is not None:
            self._tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}.rrd")
        self.rec = new_recording(self._tmp, spawn=spawn, recording_id=recording_id, blueprint=False)
        self.top_n = top_n
        self.max_map_vertices = int(max_map_vertices)
        self.robot = robot
        self.map = map
        self.steps = 0
        self._map_logged = False
        self._robot_logged = False
        self._goal: Goal | None = None
        self._closed = False
        self.follow = bool(follow)
        self.spawn = bool(spawn)
        self.open_on_plans = bool(open_on_plans)
        self._layout: tuple[State, Goal, list[str]] | None = None  # the first step's route and terms
        self._rollout_steps: list[int] = []
        self.route = route
        self.timeline = timeline
        self.extra_plots = extra_plots
        self._trail: list[np.ndarray] = []
        self._blueprint_sent = False
        self.rec.log("legend", rr.TextDocument(LEGEND_MD, media_type=rr.MediaType.MARKDOWN), static=True)
        self.traversability = traversability
        if map is not None:
            self._log_map(map)

    def _log_map(self, m: ElevationMap) -> None:
        log_map(self.rec, m, max_vertices=self.max_map_vertices)
        self.map = m
        self._map_logged = True
        if self.traversability is not None:
            log_traversability(self.rec, self.traversability, m)

    def log_map_at(self, m: ElevationMap, t: float) -> None:
        """Log ``m`` as the map from time ``t`` (s) on (a map stream: each received map replaces the
        last on the timeline). Use instead of a static ``map=``: a static map hides the timeline's."""
        self.set_time(t)
        verts, tris, colors, _ = map_mesh_arrays(m, self.max_map_vertices)
        mesh = rr.Mesh3D(
            vertex_positions=verts,
            triangle_indices=tris,
            vertex_normals=mesh_normals(verts, tris),
            vertex_colors=colors,
        )
        self.rec.log("world/map", mesh)
        self.map = m
        self._map_logged = True

    def send_blueprint(
        self, state: State, goal: Goal, terms: list[str], opening: tuple[int, int] | None = None
    ) -> None:
        """Send the default layout framed on the route (``route``, else the start and the goal), with
        one panel per cost term and the ``opening`` steps (see :func:`default_blueprint`)."""
        if self.route is not None:
            box = tuple(float(v) for v in self.route)
        else:
            xs = (float(state.pose[0]), goal.x)
            ys = (float(state.pose[1]), goal.y)
            box = (min(xs) - 0.5, max(xs) + 0.5, min(ys) - 0.5, max(ys) + 0.5)
            if self.map is not None:
                b = self.map.bounds
                clipped = (max(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]), min(box[3], b[3]))
                if clipped[1] > clipped[0] and clipped[3] > clipped[2]:
                    box = clipped
        z = self.map.height_range() if self.map is not None else (float(state.pose[2]),) * 2
        bp = default_blueprint(
            box,
            z,
            terms,
            follow=self.follow,
            timeline=self.timeline,
            extra_plots=self.extra_plots,
            opening=opening,
        )
        self.rec.send_blueprint(bp)
        self._blueprint_sent = True

    def opening(self) -> tuple[int, int] | None:
        """(first, last) step a file opens on: :func:`~vertiplan.viz.layout.opening_steps` of the steps
        that logged rollouts so far (None: ``open_on_plans=False``, a ``timeline`` given, no rollouts)."""
        if not self.open_on_plans or self.timeline is not None:
            return None
        return opening_steps(self._rollout_steps)

    def _first_layout(self, state: State, goal: Goal, plan: Plan) -> None:
        """At the first step: keep the route and the cost terms for the layout; a live viewer gets it
        now, a file on close() (when the steps it opens on are known)."""
        if self._layout is None and not self._blueprint_sent:
            # a copy of the start pose: a caller may reuse the state's arrays
            self._layout = (dataclasses.replace(state, pose=state.pose.copy()), goal, _cost_terms(plan))
            if self.spawn:
                self.send_blueprint(*self._layout)

    def _log_trail(self, pose: np.ndarray) -> None:
        """Grow the driven-path trail by ``pose`` (6,) and log it (visible during playback)."""
        self._trail.append(np.asarray(pose, dtype=np.float64)[:6].copy())
        if len(self._trail) > 1:
            log_path(self.rec, np.asarray(self._trail))

    def _ground(self, x: float, y: float) -> float:
        if self.map is None:
            return 0.0
        z = float(height_at(self.map, np.array([x, y])))
        return z if math.isfinite(z) else 0.0

    def set_time(self, t: float, step: int | None = None) -> None:
        """Set the ``sim_time`` (s) and ``step`` timelines for what is logged next."""
        self.rec.set_time("sim_time", duration=float(t))
        self.rec.set_time("step", sequence=int(self.steps if step is None else step))

    def log_plan_step(self, state: State, plan: Plan, goal: Goal, robot: RobotSpec | None = None) -> None:
        """Log one planning step: pose, goal (when it changes), rollouts, plan, metrics, warnings."""
        if self._closed:
            raise ValueError("this RerunLogger is closed")
        if not self._robot_logged:
            log_robot(self.rec, robot or self.robot)
            self._robot_logged = True
        self.set_time(state.time)
        self._first_layout(state, goal, plan)
        log_pose(self.rec, state.pose)
        self._log_trail(state.pose)
        if goal != self._goal:
            log_goal(self.rec, goal, self._ground(goal.x, goal.y) + 0.05)
            self._goal = goal
        info = plan.info
        if info.rollouts is not None and info.rollout_costs is not None:
            log_rollouts(self.rec, info.rollouts, info.rollout_costs, state.pose, self.top_n)
            self._rollout_steps.append(self.steps)
        if info.global_path is not None:
            log_global_path(self.rec, info.global_path, self.map)
        if info.target is not None:
            log_target(self.rec, info.target, self._ground(*info.target[:2]) + 0.05)
        log_plan(self.rec, plan, state.pose)
        log_metrics(self.rec, plan, state.pose)
        if info.infeasible or info.fallback:
            level = rr.TextLogLevel.WARN if info.infeasible else rr.TextLogLevel.INFO
            self.rec.log("log", rr.TextLog(info.reason or str(info.fallback), level=level))
        self.steps += 1

    def log_step(self, sim: Simulator, state: State, plan: Plan, goal: Goal) -> None:
        """``run_episode`` hook: called each control step before the plan's first action is applied."""
        if not self._map_logged:
            self._log_map(sim.map)
        self.log_plan_step(state, plan, goal, robot=self.robot or sim.robot)

    def log_result(self, result: EpisodeResult) -> None:
        """``run_episode`` hook at the end: the final pose, the driven path and the outcome text."""
        self.set_time(result.time)
        poses = np.asarray(result.poses)
        if len(poses):
            log_pose(self.rec, poses[-1])
            log_path(self.rec, poses)
            self._trail = [p for p in poses]
        level = rr.TextLogLevel.INFO if result.success else rr.TextLogLevel.WARN
        self.rec.log("log", rr.TextLog(f"episode end: {result.summary()}", level=level))

    def _send_file_layout(self) -> None:
        """The file's layout, on close: framed on the first step's route and opening on
        :meth:`opening`; nothing planned: the generic layout, framed on the map."""
        if self._layout is not None:
            self.send_blueprint(*self._layout, opening=self.opening())
        else:
            self.rec.send_blueprint(default_blueprint(self.map.bounds if self.map is not None else None))
            self._blueprint_sent = True

    def close(self) -> None:
        """Flush everything to the file/viewer (the .rrd is complete after this)."""
        if not self._closed:
            if not self._blueprint_sent:
                self._send_file_layout()
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True
            if self._tmp is not None:
                os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Stop recording and drop the file being written: ``path`` keeps what it held before."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(Exception):
                self.rec.disconnect()
            if self._tmp is not None:
                with contextlib.suppress(FileNotFoundError):
                    self._tmp.unlink()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
