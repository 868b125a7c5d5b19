"""Terrain-blind pure pursuit: the baseline that drives straight at the goal and ignores the map.

Path: the straight line from where the robot was at the first ``plan`` call after ``reset`` to the goal
(or waypoints given with :meth:`PurePursuit.set_path`). Each call picks the point ``lookahead`` metres
ahead of the robot's projection on the path (the goal itself near the end), and steers on the arc
through it: curvature k = 2 sin(alpha) / d (alpha = bearing of the point in the robot frame, d its
distance), bicycle angle delta = atan(k * wheelbase), steering = delta / max_steer clipped to [-1, 1].
Throttle = speed / max_speed. The plan repeats that action H times; its predicted poses are the
planar constant-curvature arc (z, roll, pitch held at their current values, since the terrain is
ignored).

    pp = PurePursuit(lookahead=0.5, speed=0.5)
    plan = pp.plan(state, vp.Goal(2.8, 0.65))
"""

from __future__ import annotations

import math
import time

import numpy as np

from vertiplan.checks import resolve_robot
from vertiplan.safety import safe_stop, unactionable
from vertiplan.types import DT, ElevationMap, Goal, Plan, PlanInfo, PlanTimings, RobotSpec, State

PURE_PURSUIT_SETTINGS = ("robot", "lookahead", "speed", "H")
"""The keyword settings of :class:`PurePursuit` besides ``map`` and ``seed``."""


def arc_poses(pose: np.ndarray, actions: np.ndarray, robot: RobotSpec, dt: float = DT) -> np.ndarray:
    """Planar Ackermann bicycle: poses (H, 6) after each of ``actions`` (H, 2) from ``pose`` (6,).

    Exact constant-curvature integration per step; z, roll and pitch stay at ``pose``'s values.
    """
    out = np.repeat(np.asarray(pose, dtype=np.float64)[None], len(actions), axis=0)
    x, y, yaw = float(pose[0]), float(pose[1]), float(pose[5])
    for h, (thr, st) in enumerate(np.asarray(actions, dtype=np.float64)):
        v = thr * robot.max_speed
        dyaw = v * math.tan(st * robot.max_steer) / robot.wheelbase * dt
        half = 0.5 * dyaw
        chord = v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
        x += chord * math.cos(yaw + half)
        y += chord * math.sin(yaw + half)
        yaw = math.remainder(yaw + dyaw, 2.0 * math.pi)
        out[h, 0], out[h, 1], out[h, 5] = x, y, yaw
    return out


class PurePursuit:
    """Pure-pursuit controller towards a goal (see module docstring); a :class:`vertiplan.Planner`.

    Args:
        robot: geometry and action mapping.
        lookahead: look-ahead distance along the path, metres (> 0).
        speed: commanded ground speed, m/s (0 < speed <= robot.max_speed).
        H: plan length in control steps.
        map: accepted and ignored (terrain-blind); kept so every planner is built the same way.
        seed: unused (pure pursuit is deterministic); accepted for the common planner signature.

    ``Plan.info.target`` is the look-ahead point steered at; ``Plan.cost`` the distance (m) from the
    plan's last predicted pose to the goal.
    """

    def __init__(
        self,
        robot: RobotSpec | None = None,
        lookahead: float = 0.5,
        speed: float = 0.5,
        H: int = 20,
        map: ElevationMap | None = None,
        seed: int = 0,
    ) -> None:
        self.name = "pure-pursuit"
        self.robot = resolve_robot(robot)
        if not (math.isfinite(lookahead) and lookahead > 0):
            raise ValueError(f"lookahead must be a positive distance in metres, got {lookahead}")
        if not (math.isfinite(speed) and 0 < speed <= self.robot.max_speed + 1e-9):
            raise ValueError(f"speed must be in (0, max_speed={self.robot.max_speed}] m/s, got {speed}")
        if int(H) < 1:
            raise ValueError(f"H must be >= 1, got {H}")
        self.lookahead = float(lookahead)
        self.speed = float(speed)
        self.H = int(H)
        self.seed = int(seed)
        self.map = map
        self._path: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._fixed_path = False

    def set_map(self, m: ElevationMap) -> None:
        """Store the map (pure pursuit never looks at it)."""
        self.map = m

    def set_path(self, waypoints: np.ndarray) -> None:
        """Follow ``waypoints`` (N, 2) (world xy, metres) instead of the straight line to the goal."""
        w = np.asarray(waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < 1 or not np.isfinite(w).all():
            raise ValueError(f"waypoints must be a finite (N, 2) array, got shape {w.shape}")
        self._path = w
        self._fixed_path = True

    def reset(self, seed: int | None = None) -> None:
        """Forget the straight-line path's start (a path given with ``set_path`` is kept); ``seed`` is
        accepted for the Planner protocol (pure pursuit has no randomness)."""
        self._start = None

    def _target(self, xy: np.ndarray, goal: Goal) -> np.ndarray:
        if self._fixed_path:
            path = self._path
            if np.linalg.norm(path[-1] - goal.xy) > 1e-9:
                path = np.concatenate([path, goal.xy[None]])
        else:
            if self._start is None:
                self._start = xy.copy()
            path = np.stack([self._start, goal.xy])
        if len(path) == 1:
            return path[0]
        # Projection of the robot on the polyline, then walk `lookahead` metres further along it.
        seg = np.diff(path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        safe = np.maximum(seg_len, 1e-12)
        t = np.clip(np.einsum("ij,ij->i", xy - path[:-1], seg) / safe**2, 0.0, 1.0)
        proj = path[:-1] + t[:, None] * seg
        i = int(np.argmin(np.linalg.norm(proj - xy, axis=1)))
        along = t[i] * seg_len[i] + self.lookahead
        while i < len(seg) and along > seg_len[i]:
            along -= seg_len[i]
            i += 1
        if i >= len(seg):
            return path[-1]
        return path[i] + seg[i] / safe[i] * along

    def plan(self, state: State, goal: Goal) -> Plan:
        """One pure-pursuit action, repeated ``H`` times, and its kinematic prediction."""
        bad = unactionable(state, getattr(self, "map", None))
        if bad is not None:  # the safety rule every pipeline shares (vertiplan.safety)
            return safe_stop(state, self.H, *bad, planner=self.name)
        t0 = time.perf_counter()
        pose = state.pose
        xy = pose[:2]
        target = self._target(xy, goal)
        d_vec = target - xy
        d = float(np.hypot(*d_vec))
        yaw = float(pose[5])
        alpha = math.atan2(d_vec[1], d_vec[0]) - yaw
        alpha = math.remainder(alpha, 2.0 * math.pi)
        if d < 1e-6:
            steer = 0.0
        elif abs(alpha) >= 0.5 * math.pi:
            steer = math.copysign(1.0, alpha)  # target behind: turn as hard as possible towards it
        else:
            kappa = 2.0 * math.sin(alpha) / max(d, 1e-6)
            steer = float(np.clip(math.atan(kappa * self.robot.wheelbase) / self.robot.max_steer, -1, 1))
        throttle = self.speed / self.robot.max_speed
        actions = np.tile([throttle, steer], (self.H, 1))
        poses = arc_poses(pose, actions, self.robot)
        dist = float(np.hypot(*(goal.xy - poses[-1, :2])))
        info = PlanInfo(planner=self.name, target=target, seconds=PlanTimings(total=time.perf_counter() - t0))
        return Plan(actions=actions, poses=poses, cost=dist, info=info)
