"""Behaviour cloning as a planner: a BC head drives towards the goal -- the VertiCoder BC head
(``verticoder-bc``: ctx of the last 2 s of patches, actions and poses) or the E2E ResNet BC model
(``e2e-bc``: the patch under the robot, its last delta, attitude and previous action), the two the
VertiCoder paper deployed on the rock testbed.

Both BC models were trained on goals ~2 s ahead (the pose 20 steps later, in the robot's heading frame;
``vertiplan.data.dataset``), so a far goal is pulled in to ``reach`` m along the same bearing (default:
the largest goal distance the head saw, its ``goal_scale``). ``plan`` returns one action (H = 1). The
safety rule every pipeline shares (:mod:`vertiplan.safety`) comes first.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from vertiplan.checks import check_goal, check_map, check_state
from vertiplan.models import load_default_head, load_default_policy
from vertiplan.models.baselines_common import state_history
from vertiplan.models.e2e import E2E
from vertiplan.models.export import load_head
from vertiplan.models.registry import load_trained
from vertiplan.planners.trackers import head_window
from vertiplan.safety import safe_stop, unactionable
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.types import ElevationMap, Goal, Plan, PlanInfo, PlanTimings, State

__all__ = ["BCPlanner"]


class BCPlanner:
    """``plan(state, goal) -> Plan`` with one action from a BC head (module docstring).

    Args:
        map: the map (patches are cut from it). head: a BC model -- a VertiCoder BC head module or an
            E2E model of task "bc" (default: the shipped ``vertiplan.models.load_default_head("bc")``,
            or with ``model="e2e"`` the shipped ``load_default_policy("e2e-bc")``). reach: goal
            distance cap, m. model: "verticoder" or "e2e", which shipped model ``head=None`` loads.
            checkpoint: a checkpoint stem of that model to load instead (a trained run's ``OUT/model``).
    """

    def __init__(
        self,
        map: ElevationMap | None = None,  # noqa: A002 - public name from the design
        *,
        head: Any = None,
        reach: float | None = None,
        device: str = "cpu",
        seed: int = 0,
        model: str = "verticoder",
        checkpoint: str | None = None,
    ) -> None:
        if model not in ("verticoder", "e2e"):
            raise ValueError(f"model must be 'verticoder' or 'e2e', got {model!r}")
        if checkpoint is not None:  # a checkpoint stem instead of the shipped weights (e.g. a trained run)
            if head is not None:
                raise ValueError("pass head= or checkpoint=, not both")
            head = (
                load_head(checkpoint, device=device)
                if model == "verticoder"
                else load_trained(checkpoint, device)
            )
        if head is None:
            head = (
                load_default_head("bc", device=device)
                if model == "verticoder"
                else load_default_policy("e2e-bc", device=device)
            )
        self.is_e2e = isinstance(head, E2E)
        if self.is_e2e and head.task != "bc":
            raise ValueError(f"an E2E model drives as BC only with task 'bc', this one is {head.task!r}")
        self.head = head.to(device).eval()
        self.device = torch.device(device)
        scale = getattr(head, "goal_scale", None)
        default = float(torch.linalg.vector_norm(scale).item()) if scale is not None else 1.5
        self.reach = default if reach is None else float(reach)
        if not (math.isfinite(self.reach) and self.reach > 0):
            raise ValueError(f"reach must be a positive number of metres, got {reach!r}")
        self.seed = int(seed)
        self.name = "e2e-bc" if self.is_e2e else "verticoder-bc"
        self.map: ElevationMap | None = None
        self._grid = None
        if map is not None:
            self.set_map(map)

    def set_map(self, m: ElevationMap) -> None:
        check_map(m)
        self.map = m
        self._grid = MapGrid.from_map(m, device=self.device)

    def reset(self, seed: int | None = None) -> None:
        """Stateless between steps: nothing to forget (``seed`` accepted for the protocol)."""

    def plan(self, state: State, goal: Goal) -> Plan:
        if self.map is None:
            raise ValueError("BCPlanner has no map: pass map= or call set_map(m) first")
        check_state(state)
        check_goal(goal)
        bad = unactionable(state, self.map)
        if bad is not None:  # the safety rule every pipeline shares (vertiplan.safety)
            return safe_stop(state, 1, *bad, planner=self.name, dynamics=self.name)
        t0 = time.perf_counter()
        x, y, yaw = state.pose[0], state.pose[1], state.pose[5]
        dx, dy = goal.x - x, goal.y - y
        c, s = math.cos(yaw), math.sin(yaw)
        g = np.array([c * dx + s * dy, -s * dx + c * dy])
        d = float(np.hypot(*g))
        if d > self.reach:
            g *= self.reach / d
        with torch.inference_mode():
            gt = torch.as_tensor(g, dtype=torch.float32, device=self.device)[None]
            a = self._action(state, gt)[0].float().cpu().numpy().astype(np.float64)
        info = PlanInfo(
            planner=self.name,
            dynamics=self.name,
            target=np.array([x + c * g[0] - s * g[1], y + s * g[0] + c * g[1]]),
            seconds=PlanTimings(total=time.perf_counter() - t0),
        )
        return Plan(actions=a[None], poses=state.pose[None].copy(), cost=0.0, info=info)

    def _action(self, state: State, goal: torch.Tensor) -> torch.Tensor:
        """(1, 2) action in [-1, 1] for a robot-frame goal (1, 2), from the model's own inputs."""
        if not self.is_e2e:
            patches, deltas, acts = head_window(self._grid, state, self.device)
            return self.head(patches, deltas, acts, goal)

        # what E2E's BC loss saw: the patch under p_t, the last delta, roll / pitch, a_{t-1}, a_t zeroed
        pose, delta, a_prev = state_history(state, 1, self.device)
        patch, _ = extract_patches(self._grid, pose)
        return self.head.predict(patch, delta, pose[:, 3:5], a_prev, torch.zeros_like(a_prev), goal)
