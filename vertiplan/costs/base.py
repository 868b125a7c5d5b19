"""The cost terms' shared contract: what a term knows (:class:`CostContext`), what it returns
(:class:`CostTerm`: ``weight * raw + INFEASIBLE_COST * infeasible``) and the bounds on raw values.

Every term scores whole batches: ``term(poses (K, H, 6), actions (K, H, 2), ctx) -> (K,)`` where
``poses[k, h]`` is the predicted pose AFTER applying ``actions[k, h]`` (the Dynamics convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from vertiplan.checks import check_goal, check_state, check_type
from vertiplan.terrain.grid import MapGrid
from vertiplan.types import DT, ElevationMap, Goal, RobotSpec, State

INFEASIBLE_COST = 1.0e6
"""Added (unweighted) to a sample's total for each term that declares it infeasible. Samples whose
total reaches this are treated as infeasible by the planner. Finite, so weights stay finite."""

MAX_RAW = 1.0e4
"""Every raw term is clamped to [0, MAX_RAW]: sums of weighted raws stay far below INFEASIBLE_COST."""


@dataclass
class CostContext:
    """What the cost terms know besides the trajectories.

    ``map`` is a :class:`vertiplan.terrain.MapGrid` (an ElevationMap is converted on construction);
    ``bounds`` (x_min, x_max, y_min, y_max) in metres; ``pose0`` (6,) the current pose and
    ``prev_action`` (2,) the last applied command, as tensors on ``device``. ``nav``: the
    navigation function towards ``goal`` on ``map`` (a :class:`vertiplan.navigation.NavigationField`,
    ``query(xy (..., 2)) -> (...)`` m-equivalent), which the ``progress`` term measures along; None:
    straight-line distance (:func:`vertiplan.navigation.cost_context` builds a context with it).
    """

    goal: Goal
    map: MapGrid | ElevationMap
    state: State
    robot: RobotSpec = field(default_factory=RobotSpec.v4w)
    dt: float = DT
    device: torch.device | str = "cpu"
    bounds: tuple[float, float, float, float] | None = None
    nav: Any = None
    pose0: Tensor = field(init=False)
    prev_action: Tensor = field(init=False)
    goal_xy: Tensor = field(init=False)

    def __post_init__(self) -> None:
        check_goal(self.goal, "CostContext.goal")
        check_state(self.state, "CostContext.state")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"CostContext.dt must be a positive number of seconds, got {self.dt!r}")
        self.device = torch.device(self.device)
        check_type(self.map, (ElevationMap, MapGrid), "CostContext.map")
        if isinstance(self.map, ElevationMap):
            self.map = MapGrid.from_map(self.map, device=self.device)
        if self.bounds is None:
            self.bounds = tuple(float(v) for v in self.map.bounds)
        f32 = dict(dtype=torch.float32, device=self.device)
        self.pose0 = torch.as_tensor(self.state.pose, **f32)
        self.prev_action = torch.as_tensor(self.state.actions[-1], **f32)
        self.goal_xy = torch.tensor([self.goal.x, self.goal.y], **f32)


class CostTerm:
    """Base class: ``weight`` (>= 0), ``name``; subclasses implement :meth:`evaluate`.

    ``term(poses, actions, ctx) -> (K,)`` = ``weight * raw + INFEASIBLE_COST * infeasible``.
    """

    name = "term"

    def __init__(self, weight: float = 1.0) -> None:
        weight = float(weight)
        if not math.isfinite(weight) or weight < 0:
            raise ValueError(f"{type(self).__name__}.weight must be finite and >= 0, got {weight!r}")
        self.weight = weight

    def evaluate(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> tuple[Tensor, Tensor | None]:
        """-> (raw (K,) >= 0, infeasible (K,) bool or None)."""
        raise NotImplementedError

    def __call__(self, poses: Tensor, actions: Tensor, ctx: CostContext) -> Tensor:
        raw, infeasible = self.evaluate(poses, actions, ctx)
        return self._combine(raw, infeasible)

    def _combine(self, raw: Tensor, infeasible: Tensor | None) -> Tensor:
        out = self.weight * torch.nan_to_num(raw, nan=MAX_RAW, posinf=MAX_RAW).clamp(0.0, MAX_RAW)
        if infeasible is not None:
            out = out + INFEASIBLE_COST * infeasible.to(out.dtype)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g})"


def normal_tensors() -> torch.inference_mode:
    """For constants cached across calls: built as normal tensors even inside inference mode (an
    inference tensor cannot be used by a later call that autograd records)."""
    return torch.inference_mode(False)
