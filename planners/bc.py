"""Behaviour cloning as a planner: the VertiCoder BC head drives towards the goal (``verticoder-bc``).

The BC head was trained on goals ~2 s ahead (the pose 20 steps later, in the robot's heading frame;
``vertiplan.data.dataset``), so a far goal is pulled in to ``reach`` m along the same bearing (default:
the largest goal distance the head saw, its ``goal_scale``). ``plan`` returns one action (H = 1).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from vertiplan.planners.trackers import head_window
from vertiplan.safety import safe_stop, unactionable
from vertiplan.types import ElevationMap, Goal, Plan, PlanInfo, PlanTimings, State

__all__ = ["BCPlanner"]


class BCPlanner:
    """``plan(state, goal) -> Plan`` with one action from a BC head (module docstring).

    Args:
        map: the map (patches are cut from it). head: a BC head module (default: the shipped
            ``vertiplan.models.load_default_head("bc")``). reach: goal distance cap, m.
    """

    def __init__(
        self,
        map: ElevationMap | None = None,  # noqa: A002 - public name from the design
        *,
        head: Any = None,
        reach: float | None = None,
        device: str = "cpu",
        seed: int = 0,
    ) -> None:
        if head is None:
            from vertiplan.models import load_default_head

            head = load_default_head("bc", device=device)
        self.head = head.eval()
        self.device = torch.device(device)
        scale = getattr(head, "goal_scale", None)
        default = float(torch.linalg.vector_norm(scale).item()) if scale is not None else 1.5
        self.reach = default if reach is None else float(reach)
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise ValueError(f"reach must be a positive number of metres, got {reach!r}")
        self.seed = int(seed)
        self.name = "verticoder-bc"
        self.map: ElevationMap | None = None
        self._grid = None
        if map is not None:
            self.set_map(map)

    def set_map(self, m: ElevationMap) -> None:
        if not isinstance(m, ElevationMap):
            raise ValueError(f"map must be a vertiplan.ElevationMap, got {type(m).__name__}")
        from vertiplan.terrain import MapGrid

        self.map = m
        self._grid = MapGrid.from_map(m, device=self.device)

    def reset(self, seed: int | None = None) -> None:
        """Stateless between steps: nothing to forget (``seed`` accepted for the protocol)."""

    def plan(self, state: State, goal: Goal) -> Plan:
        if self.map is None:
            raise ValueError("BCPlanner has no map: pass map= or call set_map(m) first")
        if not isinstance(state, State) or not isinstance(goal, Goal):
            raise ValueError("plan takes a vertiplan.State and a vertiplan.Goal")
        bad = unactionable(state, self.map)
        if bad is not None:  # the safety rule every pipeline shares (vertiplan.safety)
            return safe_stop(state, 1, *bad, planner=self.name, dynamics="verticoder-bc")
        t0 = time.perf_counter()
        x, y, yaw = state.pose[0], state.pose[1], state.pose[5]
        dx, dy = goal.x - x, goal.y - y
        c, s = math.cos(yaw), math.sin(yaw)
        g = np.array([c * dx + s * dy, -s * dx + c * dy])
        d = float(np.hypot(*g))
        if d > self.reach:
            g *= self.reach / d
        with torch.inference_mode():
            patches, deltas, acts = head_window(self._grid, state, self.device)
            gt = torch.as_tensor(g, dtype=torch.float32, device=self.device)[None]
            a = self.head(patches, deltas, acts, gt)[0].float().cpu().numpy().astype(np.float64)
        info = PlanInfo(
            planner=self.name,
            dynamics="verticoder-bc",
            target=np.array([x + c * g[0] - s * g[1], y + s * g[0] + c * g[1]]),
            seconds=PlanTimings(total=time.perf_counter() - t0),
        )
        return Plan(actions=a[None], poses=state.pose[None].copy(), cost=0.0, info=info)
