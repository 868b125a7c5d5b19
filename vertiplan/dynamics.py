"""The `Dynamics` protocol: the only thing a planner knows about a kinodynamic model.

Every forward model (VertiCoder-FKD, E2E-FKD, TAL, WM-VCT, planar kinematics, MuJoCo itself)
implements it, so any model plugs into any planner.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch

from vertiplan.types import ElevationMap, State


@runtime_checkable
class Dynamics(Protocol):
    """A batched forward model.

    ``rollout(state, actions, map)``: from ``state`` (its pose and 20-step history), apply each of the
    K action sequences ``actions`` (K, H, 2) (throttle, steering in [-1, 1], one per 0.1 s control
    step) on ``map`` and return the predicted poses (K, H, 6): ``poses[k, h]`` is the pose after
    applying ``actions[k, h]``. Runs without autograd, on ``self.device``, returns float32.
    """

    name: str
    device: torch.device

    def rollout(self, state: State, actions: torch.Tensor, map: ElevationMap) -> torch.Tensor: ...


def check_actions(actions: torch.Tensor) -> None:
    """Raise ValueError unless ``actions`` is a finite (K, H, 2) tensor in [-1, 1]."""
    if not isinstance(actions, torch.Tensor):
        raise ValueError(f"actions must be a torch.Tensor (K, H, 2), got {type(actions).__name__}")
    if actions.ndim != 3 or actions.shape[-1] != 2 or actions.shape[0] < 1 or actions.shape[1] < 1:
        raise ValueError(f"actions must have shape (K, H, 2), got {tuple(actions.shape)}")
    peak = float(actions.abs().amax())  # NaN and inf propagate: one pass checks both
    if not math.isfinite(peak):
        raise ValueError("actions contain non-finite values")
    if peak > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1], got max |a| = {peak:.3f}")
