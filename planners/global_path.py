"""What the global planner returns (:class:`GlobalPath`) and raises (:class:`NoPathError`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vertiplan.types import State

__all__ = ["GlobalPath", "NoPathError", "pose_xy_yaw"]


class NoPathError(ValueError):
    """No traversable path: ``reason`` says why ("start_off_map", "goal_in_hard_cell", "no_path", ...)."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class GlobalPath:
    """A global path. ``waypoints`` (N, 3) x, y (m), yaw (rad: the direction of travel); ``cost``
    (edge-cost units, see module docstring); ``length`` (m); ``algorithm``; ``timings`` (s) by phase;
    ``info`` (milestones, edges, shortcut count, ...)."""

    waypoints: np.ndarray
    cost: float
    length: float
    algorithm: str
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.waypoints = np.asarray(self.waypoints, dtype=np.float64).reshape(-1, 3)

    @property
    def xy(self) -> np.ndarray:
        return self.waypoints[:, :2]

    def cumulative(self) -> np.ndarray:
        """(N,) arc length (m) at each waypoint."""
        d = np.hypot(*np.diff(self.xy, axis=0).T) if len(self.xy) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(d)])

    def resample(self, spacing: float = 0.05) -> np.ndarray:
        """(M, 3) points every ``spacing`` m along the polyline (yaw of the segment each lies on)."""
        s = self.cumulative()
        if s[-1] <= 0:
            return self.waypoints[:1].copy()
        q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
        return self.point_at(q)

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """(..., 3) points at arc length(s) ``s`` (m), clamped to the path."""
        cum = self.cumulative()
        q = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
        if len(cum) == 1:
            return np.broadcast_to(self.waypoints[0], (*q.shape, 3)).copy()
        i = np.clip(np.searchsorted(cum, q, side="right") - 1, 0, len(cum) - 2)
        seg = np.maximum(cum[i + 1] - cum[i], 1e-12)
        t = ((q - cum[i]) / seg)[..., None]
        xy = self.xy[i] * (1 - t) + self.xy[i + 1] * t
        d = self.xy[i + 1] - self.xy[i]
        yaw = np.arctan2(d[..., 1], d[..., 0])
        return np.concatenate([xy, yaw[..., None]], -1)

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """(arc length s (m) of the closest point on the path, distance (m) from ``xy`` to it)."""
        p = np.asarray(xy, dtype=np.float64)[:2]
        if len(self.xy) == 1:
            return 0.0, float(np.hypot(*(p - self.xy[0])))
        a, b = self.xy[:-1], self.xy[1:]
        d = b - a
        L2 = np.maximum((d * d).sum(-1), 1e-12)
        t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)
        c = a + t[:, None] * d
        dist = np.hypot(*(c - p).T)
        i = int(np.argmin(dist))
        return float(self.cumulative()[i] + t[i] * math.sqrt(L2[i])), float(dist[i])


def pose_xy_yaw(state_or_pose: Any) -> tuple[float, float, float]:
    """(x, y, yaw) of a State, an (x, y), an (x, y, yaw) or a 6-pose (yaw 0 for (x, y))."""
    if isinstance(state_or_pose, State):
        p = state_or_pose.pose
        return float(p[0]), float(p[1]), float(p[5])
    p = np.asarray(state_or_pose, dtype=np.float64).reshape(-1)
    if p.shape[0] == 6:
        return float(p[0]), float(p[1]), float(p[5])
    if p.shape[0] in (2, 3):
        return float(p[0]), float(p[1]), float(p[2]) if p.shape[0] == 3 else 0.0
    raise ValueError(f"start must be a State, (x, y), (x, y, yaw) or a 6-pose, got shape {p.shape}")
