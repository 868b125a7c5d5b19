"""Global + local pipelines: a global path (:class:`GlobalPlanner`) tracked by a local planner.

:class:`GlobalTracker` holds the global layer shared by every tracker: it (re-)solves the global path
when there is none, when the goal changes, when the robot strays more than ``replan_distance`` m
from it (cross-track error), when the local planner reported infeasible on the last call, and on
``set_map``; it computes the carrot (the point ``lookahead`` m ahead of the robot's projection on
the path) and fills :class:`vertiplan.PlanInfo`: ``global_path`` ((N, 3) x, y, yaw), ``target`` (the
carrot's x, y), ``seconds.global_plan`` and ``extra["global"]`` (cost, length, algorithm, replans, why
the last replan happened, error). When the global solve fails (robot in a hard cell, no path) the
tracker keeps the previous path, or -- with none -- tracks the straight line to the goal, and says so
in ``extra["global"]["error"]``.

Trackers (subclasses implement :meth:`GlobalTracker._track`):

- :class:`MPPITracker`: MPPI over any Dynamics with the shared cost set (v2: progress along the
  navigation function to the goal), plus a path-following term (:class:`vertiplan.costs.PathCost`)
  and the global cost-to-go as terminal cost (:class:`vertiplan.costs.CostToGoCost`,
  :func:`vertiplan.traversability.cost_to_go`); under ``cost_set="v1"`` it aims at the carrot.
- :class:`NMPCTracker` (planners/nmpc.py): CasADi / IPOPT bicycle-model NMPC.
- :class:`IKDTracker`: the VertiCoder IKD head fed a one-step desired delta.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from vertiplan.checks import check_goal, check_map, check_state, resolve_robot
from vertiplan.costs import CostFunction, CostToGoCost, GoalCost, PathCost, default_costs
from vertiplan.geometry import pose_delta, wrap_angle
from vertiplan.models import load_default_head
from vertiplan.planners.global_planner import GlobalPath, GlobalPlanner, NoPathError
from vertiplan.planners.mppi import MPPIPlanner
from vertiplan.planning import MPPISettings
from vertiplan.safety import safe_stop, unactionable
from vertiplan.terrain import MapGrid, extract_patches, rest_height_of, terrain_attitude
from vertiplan.traversability import cost_to_go
from vertiplan.types import DT, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State

__all__ = ["GlobalTracker", "MPPITracker", "IKDTracker", "head_window"]


def head_window(
    grid: Any, state: State, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The VertiCoder heads' input window from a State: patches (1, T, 40, 40) under the last T poses,
    body-frame pose deltas (1, T, 6) (the first zero) and actions (1, T, 2) aligned with the poses
    (a_i applied at p_i: ``state.actions[1:]`` then a zero slot for a_t, which IKD / BC mask)."""
    f32 = dict(dtype=torch.float32, device=device)
    poses = torch.as_tensor(state.poses, **f32)
    acts = torch.as_tensor(state.actions, **f32)
    patches, _ = extract_patches(grid, poses)
    deltas = torch.cat([torch.zeros(1, 6, **f32), pose_delta(poses[:-1], poses[1:])], 0)
    window_acts = torch.cat([acts[1:], torch.zeros(1, 2, **f32)], 0)
    return patches[None], deltas[None], window_acts[None]


class GlobalTracker:
    """Base of the global+local pipelines (module docstring).

    Args:
        map: the map (or later via :meth:`set_map`). robot: geometry (default V4W).
        seed: seeds the global roadmap and the local planner.
        global_planner: a prebuilt :class:`GlobalPlanner`, or None to build one with
            ``global_kwargs`` (algorithm, milestones, cost_weight, traversability, ...).
        replan_distance: cross-track error (m) that triggers a re-solve.
        lookahead: carrot distance ahead along the path (m).
    """

    name = "ompl-tracker"

    def __init__(
        self,
        map: ElevationMap | None = None,  # noqa: A002 - public name from the design
        *,
        robot: RobotSpec | None = None,
        seed: int = 0,
        global_planner: GlobalPlanner | None = None,
        global_kwargs: dict[str, Any] | None = None,
        replan_distance: float = 0.35,
        lookahead: float = 0.6,
    ) -> None:
        self.robot = resolve_robot(robot)
        self.seed = int(seed)
        if not (math.isfinite(replan_distance) and replan_distance > 0):
            raise ValueError(f"replan_distance must be a positive number of metres, got {replan_distance!r}")
        if not (math.isfinite(lookahead) and lookahead > 0):
            raise ValueError(f"lookahead must be a positive number of metres, got {lookahead!r}")
        self.replan_distance = float(replan_distance)
        self.lookahead = float(lookahead)
        self._global_kwargs = dict(global_kwargs or {})
        self.global_planner = global_planner
        self.map: ElevationMap | None = None
        self.path: GlobalPath | None = None
        self._path_goal: tuple[float, float] | None = None
        self._need_replan: str | None = "no path yet"
        self.replans = 0
        self._last_error: str | None = None
        if map is not None:
            self.set_map(map)

    # --- planner interface -------------------------------------------------------------------
    def set_map(self, m: ElevationMap) -> None:
        """Plan on ``m``; the global path is re-solved at the next ``plan``."""
        check_map(m)
        self.map = m
        if self.global_planner is None:
            kw = {"seed": self.seed, **self._global_kwargs}
            self.global_planner = GlobalPlanner(m, self.robot, **kw)
        else:
            self.global_planner.set_map(m)
        self._need_replan = "new map"
        self._set_local_map(m)

    def reset(self, seed: int | None = None) -> None:
        """New episode: forget the path (and the local planner's warm start)."""
        if seed is not None:
            self.seed = int(seed)
        self.path = None
        self._path_goal = None
        self._need_replan = "reset"
        self.replans = 0
        self._last_error = None
        self._reset_local(seed)

    def plan(self, state: State, goal: Goal) -> Plan:
        if self.map is None:
            raise ValueError(f"{self.name} has no map: pass map= or call set_map(m) first")
        check_state(state)
        check_goal(goal)
        bad = unactionable(state, self.map)
        if bad is not None:  # the safety rule every pipeline shares (vertiplan.safety)
            return safe_stop(state, 20, *bad, planner=self.name)
        t0 = time.perf_counter()
        why = self._replan_reason(state, goal)
        t_global = 0.0
        if why is not None:
            tg = time.perf_counter()
            self._replan(state, goal, why)
            t_global = time.perf_counter() - tg
        s0, _ = self.path.project(state.pose[:2])
        carrot = self.carrot(state, goal, s0)
        plan = self._track(state, goal, carrot, s0)
        info = plan.info
        self._need_replan = "local planner infeasible" if info.infeasible else None
        info.planner = self.name
        info.global_path = self.path.waypoints.copy()
        info.target = carrot[:2].copy()
        info.extra["global"] = {
            "cost": self.path.cost,
            "length": self.path.length,
            "algorithm": self.path.algorithm,
            "replans": self.replans,
            "replanned": why,
            "error": self._last_error,
            "timings": dict(self.path.timings),
        }
        fallback = self.path.info.get("fallback")
        if fallback is not None:
            # no traversable global path: the plan follows a fallback; say so where every caller looks
            # (the global one first: the local navigation field's own flag, e.g. no_route, stays in
            # info.reason)
            info.fallback = fallback
            what = "the straight line to the goal" if fallback == "straight-line" else "the least-bad path"
            msg = f"no traversable global path ({self.path.info.get('error')}); tracking {what}"
            info.reason = f"{info.reason}; {msg}" if info.reason else msg
        info.seconds.global_plan = t_global
        info.seconds.total = time.perf_counter() - t0
        info.seconds.other = max(
            0.0, info.seconds.total - info.seconds.global_plan - info.seconds.dynamics - info.seconds.costs
        )
        return plan

    # --- global layer ------------------------------------------------------------------------
    def _replan_reason(self, state: State, goal: Goal) -> str | None:
        if self._need_replan is not None:
            return self._need_replan
        if self.path is None:
            return "no path yet"
        if self._path_goal != (goal.x, goal.y):
            return "new goal"
        _, cte = self.path.project(state.pose[:2])
        if cte > self.replan_distance:
            return f"cross-track error {cte:.2f} m > {self.replan_distance:g} m"
        return None

    def _replan(self, state: State, goal: Goal, why: str) -> None:
        try:
            path = self.global_planner.solve(state, goal)
            self._last_error = None
        except NoPathError as e:
            self._last_error = f"{e.reason}: {e}"
            if self.path is not None and self._path_goal == (goal.x, goal.y):
                self._need_replan = None
                return  # keep tracking the previous path
            path = self._least_bad(state, goal, e)
        if path is None:
            # no path at all: the straight line to the goal (the local planner's costs still apply)
            xy = np.array([state.pose[:2], [goal.x, goal.y]])
            d = xy[1] - xy[0]
            yaw = math.atan2(d[1], d[0])
            path = GlobalPath(
                waypoints=np.array([[*xy[0], yaw], [*xy[1], yaw]]),
                cost=math.inf,
                length=float(np.hypot(*d)),
                algorithm="straight-line-fallback",
                info={"error": self._last_error, "fallback": "straight-line"},
            )
        self.path = path
        self._path_goal = (goal.x, goal.y)
        self.replans += 1
        self._need_replan = None
        self._on_new_path(path, goal)

    def _least_bad(self, state: State, goal: Goal, err: NoPathError) -> GlobalPath | None:
        """No traversable path: the roadmap path that crosses the least hard terrain (the map is
        conservative; the local planner's own costs decide what it actually drives), or None."""
        if self.global_planner.algorithm != "prm-roadmap" or err.reason.endswith("off_map"):
            return None
        try:
            path = self.global_planner.solve(state, goal, allow_hard=True)
        except NoPathError:
            return None
        path.info.update(fallback="least-bad-path", error=self._last_error)
        return path

    def carrot(self, state: State, goal: Goal, s0: float | None = None) -> np.ndarray:
        """(3,) x, y, yaw of the point ``lookahead`` m ahead of the robot's projection on the path."""
        if s0 is None:
            s0, _ = self.path.project(state.pose[:2])
        return self.path.point_at(s0 + self.lookahead)

    # --- hooks for subclasses ------------------------------------------------------------------
    def _set_local_map(self, m: ElevationMap) -> None:
        pass

    def _reset_local(self, seed: int | None) -> None:
        pass

    def _on_new_path(self, path: GlobalPath, goal: Goal) -> None:
        pass

    def _track(self, state: State, goal: Goal, carrot: np.ndarray, s0: float) -> Plan:
        raise NotImplementedError


class MPPITracker(GlobalTracker):
    """MPPI over ``dynamics`` guided by the global path (module docstring).

    Args:
        dynamics: any Dynamics. path_weight, cost_to_go_weight: weights of the two added terms.
        weights: overrides of the shared cost terms by name; cost_set: their set
            (:data:`vertiplan.costs.COST_SETS`; v2 as every local pipeline, progress to the real
            goal; v1's goal term aims at the carrot, as the tracker was); settings: the
            :class:`vertiplan.MPPISettings` (default ``MPPISettings()``), **mppi: single overrides.
    """

    name = "ompl-mppi"

    def __init__(
        self,
        dynamics: Any,
        map: ElevationMap | None = None,  # noqa: A002
        *,
        path_weight: float = 1.0,
        cost_to_go_weight: float = 0.5,
        weights: dict[str, float] | None = None,
        cost_set: str = "v2",
        settings: MPPISettings | None = None,
        robot: RobotSpec | None = None,
        seed: int = 0,
        device: str | torch.device | None = None,
        global_planner: GlobalPlanner | None = None,
        global_kwargs: dict[str, Any] | None = None,
        replan_distance: float = 0.35,
        lookahead: float = 0.6,
        **mppi: Any,
    ) -> None:
        self.path_term = PathCost(path_weight)
        self.ctg_term = CostToGoCost(cost_to_go_weight)
        weights = dict(weights or {})
        self.carrot_goal = cost_set == "v1"
        if self.carrot_goal:
            # v1, the tracker as it was: progress is the straight-line goal term towards a carrot
            # `lookahead` m ahead on the path. Its gain saturates at the carrot, inside what one
            # horizon can drive, so a climb that the hazard terms price above ~1 s is never worth it.
            goal_term = GoalCost(weights.pop("goal", 1.0))
            shared = [goal_term if t.name == "goal" else t for t in default_costs(cost_set, **weights)]
        else:
            # v2: the shared set unchanged -- progress in seconds along the navigation function to the
            # real goal, the stall re-route with it -- and the global path as two more terms.
            shared = default_costs(cost_set, **weights)
        terms = [*shared, self.path_term, self.ctg_term]
        self.local = MPPIPlanner(
            dynamics, CostFunction(terms), settings=settings, robot=robot, seed=seed, device=device, **mppi
        )
        super().__init__(
            map,
            robot=robot,
            seed=seed,
            global_planner=global_planner,
            global_kwargs=global_kwargs,
            replan_distance=replan_distance,
            lookahead=lookahead,
        )

    def _set_local_map(self, m: ElevationMap) -> None:
        self.local.set_map(m)

    def _reset_local(self, seed: int | None) -> None:
        self.local.reset(seed)

    @property
    def mppi(self) -> MPPISettings:
        """The local MPPI's live settings (``tracker.mppi.K = 64`` applies at the next solve)."""
        return self.local.mppi

    def _on_new_path(self, path: GlobalPath, goal: Goal) -> None:
        self.path_term.set_path(path.resample(0.05)[:, :2])
        tm = self.global_planner.trav
        try:
            ctg = cost_to_go(tm, (goal.x, goal.y), self.global_planner.cost_weight)
        except ValueError:
            ctg = None
        self.ctg_term.set_field(ctg, tm.origin, tm.resolution)

    def _track(self, state: State, goal: Goal, carrot: np.ndarray, s0: float) -> Plan:
        if not self.carrot_goal:  # v2: the real goal; the path and cost-to-go terms keep to the path
            return self.local.plan(state, goal)
        remaining = self.path.length - s0
        # the carrot is the local goal; the real goal once it is within the look-ahead
        local_goal = (
            goal if remaining <= self.lookahead else Goal(float(carrot[0]), float(carrot[1]), goal.tolerance)
        )
        # the stall monitor watches the path still to go: the carrot stays ~lookahead ahead of a
        # moving robot, so its distance would call every run longer than 2 s a stall
        return self.local.plan(state, local_goal, to_go=max(0.0, remaining))


class IKDTracker(GlobalTracker):
    """The VertiCoder IKD head tracks the global path (module docstring; the IKD papers' layout).

    Each step: pure-pursuit curvature kappa towards the carrot, the desired next pose = the arc of
    length ``speed`` x dt along kappa from the current pose, set on the terrain (z, roll, pitch from
    the wheel-contact plane), as a body-frame delta -> the IKD head (the window of the last 20
    patches, pose deltas and actions, a_t masked) -> action. ``speed`` m/s slows to reach the goal.

    Args:
        head: an IKD head module, or the name of a shipped one: "ikd" (default, the fine-tuned head on
            its own fine-tuned backbone) or "ikd-frozen" (the head on the frozen pretext backbone);
            see ``vertiplan.models.load_default_head``. The head module carries the backbone its
            ctx comes from, so a head always runs on the backbone it was trained with.
        speed: desired ground speed, m/s.
    """

    name = "ompl-ikd"

    def __init__(
        self,
        map: ElevationMap | None = None,  # noqa: A002
        *,
        head: Any = None,
        speed: float = 0.5,
        device: str = "cpu",
        robot: RobotSpec | None = None,
        seed: int = 0,
        global_planner: GlobalPlanner | None = None,
        global_kwargs: dict[str, Any] | None = None,
        replan_distance: float = 0.35,
        lookahead: float = 0.45,
    ) -> None:
        if head is None or isinstance(head, str):
            kind = "ikd" if head is None else head
            if kind not in ("ikd", "ikd-frozen"):
                raise ValueError(f"head must be an IKD head module, 'ikd' or 'ikd-frozen', got {head!r}")
            head = load_default_head(kind, device=device)
        if getattr(head, "kind", None) != "ikd":
            raise ValueError(f"head must be a VertiCoder IKD head, got {type(head).__name__}")
        self.head = head.eval()
        self.device = torch.device(device)
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number of m/s, got {speed!r}")
        self.speed = float(speed)
        self._grid = None
        super().__init__(
            map,
            robot=robot,
            seed=seed,
            global_planner=global_planner,
            global_kwargs=global_kwargs,
            replan_distance=replan_distance,
            lookahead=lookahead,
        )

    def _set_local_map(self, m: ElevationMap) -> None:
        self._grid = MapGrid.from_map(m, device=self.device)

    def desired_pose(self, state: State, carrot: np.ndarray, speed: float) -> np.ndarray:
        """(6,) the pose one control step ahead along the pure-pursuit arc to ``carrot``, on the terrain."""
        x, y, yaw = state.pose[0], state.pose[1], state.pose[5]
        dx, dy = carrot[0] - x, carrot[1] - y
        ld = max(math.hypot(dx, dy), 1e-3)
        alpha = math.atan2(dy, dx) - yaw
        kappa = 2.0 * math.sin(alpha) / ld
        kmax = math.tan(self.robot.max_steer) / self.robot.wheelbase
        kappa = max(-kmax, min(kmax, kappa))
        ds = speed * DT
        dyaw = kappa * ds
        # chord of the arc
        chord = ds * (math.sin(dyaw / 2) / (dyaw / 2) if abs(dyaw) > 1e-9 else 1.0)
        nx_ = x + chord * math.cos(yaw + dyaw / 2)
        ny_ = y + chord * math.sin(yaw + dyaw / 2)
        nyaw = float(wrap_angle(torch.tensor(yaw + dyaw)))
        xy = torch.tensor([[nx_, ny_]], dtype=torch.float32, device=self.device)
        z, roll, pitch = terrain_attitude(
            self._grid, xy, torch.tensor([nyaw], device=self.device), self.robot, rest_height_of(self.robot)
        )
        return np.array([nx_, ny_, float(z[0]), float(roll[0]), float(pitch[0]), nyaw])

    def _track(self, state: State, goal: Goal, carrot: np.ndarray, s0: float) -> Plan:
        t0 = time.perf_counter()
        remaining = math.hypot(goal.x - state.pose[0], goal.y - state.pose[1])
        target = carrot if self.path.length - s0 > self.lookahead else np.array([goal.x, goal.y, 0.0])
        # slow down over the last half metre so the one-step delta does not overshoot the goal
        speed = self.speed * min(1.0, max(0.3, remaining / 0.5))
        desired = self.desired_pose(state, target, speed)
        f32 = dict(dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            patches, deltas, window_acts = head_window(self._grid, state, self.device)
            poses = torch.as_tensor(state.poses, **f32)
            want = pose_delta(poses[-1:], torch.as_tensor(desired, **f32)[None])
            a = self.head(patches, deltas, window_acts, want)[0]
        action = a.float().cpu().numpy().astype(np.float64)
        info = PlanInfo(
            dynamics="verticoder-ikd",
            seconds=PlanTimings(dynamics=time.perf_counter() - t0),
            extra={"desired_pose": desired, "desired_delta": want[0].cpu().numpy()},
        )
        return Plan(actions=action[None], poses=desired[None], cost=0.0, info=info)
