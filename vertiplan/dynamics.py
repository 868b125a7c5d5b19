"""The `Dynamics` protocol: the only thing a planner knows about a kinodynamic model.

Every forward model (VertiCoder-FKD, E2E-FKD, TAL, WM-VCT, planar kinematics, MuJoCo itself)
implements it, so any model plugs into any planner.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch

from vertiplan.checks import check_state, check_type
from vertiplan.types import ElevationMap, State


@runtime_checkable
class Dynamics(Protocol):
    """A batched forward model.

    ``rollout(state, actions, map)``: from ``state`` (its pose and 20-step history), apply each of the
    K action sequences ``actions`` (K, H, 2) (throttle, steering in [-1, 1], one per 0.1 s control
    step) on ``map`` and return the predicted poses (K, H, 6): ``poses[k, h]`` is the pose after
    applying ``actions[k, h]``. Runs without autograd, on ``self.device``, returns float32.

    ``state`` may also be a sequence of K States, one per sample: sample k starts from ``state[k]``
    (e.g. the global planner's roadmap edges, each from the robot at rest at its own start, in one
    call). Every model supports both forms; the result for sample k is what ``rollout(state[k],
    actions[k:k+1], map)`` gives. Models that cannot share work across different starts use
    :func:`rollout_each`. Models are causal: ``poses[k, :h]`` does not depend on ``actions[k, h:]``.
    """

    name: str
    device: torch.device

    def rollout(
        self, state: State | Sequence[State], actions: torch.Tensor, map: ElevationMap
    ) -> torch.Tensor: ...


def per_sample_states(state: Any, k: int) -> list[State] | None:
    """``None`` for one State (every sample starts from it); the list for a sequence of ``k`` States
    (sample i from ``state[i]``). Anything else, or a sequence of the wrong length, is a ValueError."""
    if isinstance(state, State):
        return None
    if isinstance(state, (list, tuple)):
        if len(state) != k:
            raise ValueError(f"got {len(state)} start states for {k} action sequences: one per sample")
        for i, s in enumerate(state):
            check_state(s, f"state[{i}]")
        return list(state)
    raise ValueError(f"state must be a vertiplan.State or a list of K States, got {type(state).__name__}")


def rollout_each(
    rollout_one: Callable[[State, torch.Tensor, Any], torch.Tensor],
    states: Sequence[State],
    actions: torch.Tensor,
    map: Any,  # noqa: A002 - the protocol's name
) -> torch.Tensor:
    """Per-sample start states for a model that rolls out from one State: one ``rollout_one`` call per
    run of identical consecutive States (the same object), concatenated -> (K, H, 6)."""
    out, i = [], 0
    while i < len(states):
        j = i + 1
        while j < len(states) and states[j] is states[i]:
            j += 1
        out.append(rollout_one(states[i], actions[i:j], map))
        i = j
    return torch.cat(out, 0)


def check_actions(actions: torch.Tensor) -> None:
    """Raise ValueError unless ``actions`` is a finite (K, H, 2) tensor in [-1, 1]."""
    check_type(actions, torch.Tensor, "actions", what="torch.Tensor (K, H, 2)")
    if actions.ndim != 3 or actions.shape[-1] != 2 or actions.shape[0] < 1 or actions.shape[1] < 1:
        raise ValueError(f"actions must have shape (K, H, 2), got {tuple(actions.shape)}")
    peak = float(actions.abs().amax())  # NaN and inf propagate: one pass checks both
    if not math.isfinite(peak):
        raise ValueError("actions contain non-finite values")
    if peak > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1], got max |a| = {peak:.3f}")
