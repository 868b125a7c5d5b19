"""The base the E2E, TAL and WM-VCT baselines build on: normalisation stats, batch access, the
common ``Dynamics`` wrapper (action checks, inference mode, device, the State's history) and the
common module base (checkpoint ``arch()`` / ``stats()``, ``from_stats``, ``dynamics()``).
Rebuilding and loading the three (which needs them all) is :mod:`vertiplan.models.baselines_common`."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from vertiplan.checks import check_state
from vertiplan.dynamics import check_actions, per_sample_states
from vertiplan.geometry import pose_delta
from vertiplan.models.common import DELTA_SCALE_MIN
from vertiplan.models.config import ConfigDict
from vertiplan.terrain import MapGrid
from vertiplan.types import ElevationMap, State

Crop = Callable[..., Tensor]
"""``crop(poses (B, 6), **extract_patches keywords) -> (B, n_i, n_j)`` height patches under the poses:
a rollout crops from its one map (:func:`vertiplan.terrain.extract_patches`), multi-step training from
each sample's own episode map (:class:`vertiplan.models.multimap_crop.MultiMapCropper`)."""


def delta_scale_from(stats: Mapping[str, Any] | None) -> list[float]:
    """The (6,) per-dimension pose-delta scale (``stats["delta_scale"]``, max |delta| on the train
    split) as a list of positive floats; ones when ``stats`` is None."""
    if stats is None:
        return [1.0] * 6
    if "delta_scale" not in stats:
        raise ValueError(f"stats has no 'delta_scale' (keys: {sorted(stats)})")
    s = np.asarray(
        stats["delta_scale"].detach().cpu()
        if isinstance(stats["delta_scale"], Tensor)
        else stats["delta_scale"],
        dtype=np.float64,
    ).reshape(-1)
    if s.shape != (6,) or not np.isfinite(s).all():
        raise ValueError(f"stats['delta_scale'] must be 6 finite numbers, got {s.tolist()}")
    return [float(max(v, DELTA_SCALE_MIN)) for v in s]


def check_delta_scale(values: Sequence[float]) -> list[float]:
    vals = [float(v) for v in values]
    if len(vals) != 6 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"delta_scale must be 6 finite positive numbers, got {list(values)}")
    return vals


def need(batch: Mapping[str, Any], key: str, shape_tail: tuple[int, ...]) -> Tensor:
    """``batch[key]`` as a float tensor whose trailing dims are ``shape_tail`` (ValueError otherwise)."""
    if key not in batch:
        raise ValueError(f"batch has no {key!r} (keys: {sorted(batch)})")
    t = batch[key]
    if not isinstance(t, Tensor):
        t = torch.as_tensor(np.asarray(t))
    if t.ndim != 1 + len(shape_tail) or tuple(t.shape[1:]) != shape_tail:
        raise ValueError(
            f"batch[{key!r}] must have shape (B, {', '.join(map(str, shape_tail))}), got {tuple(t.shape)}"
        )
    return t.float()


def state_history(state: State | list[State], K: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """From a State: current pose (K, 6), last body-frame delta p_{t-1} -> p_t (K, 6) and the previous
    action a_{t-1} = ``state.actions[-1]`` (K, 2), float32 on ``device``, repeated over K. From a list
    of K States (one start per sample): row k from ``state[k]``."""
    states = per_sample_states(state, K)
    if states is not None:
        rows = [state_history(s, 1, device) for s in states]
        return tuple(torch.cat(parts, 0) for parts in zip(*rows, strict=True))  # type: ignore[return-value]
    check_state(state)
    poses = torch.as_tensor(state.poses, dtype=torch.float64)
    pose = torch.as_tensor(state.pose, dtype=torch.float64)
    prev = poses[-2] if poses.shape[0] >= 2 else pose
    delta = pose_delta(prev, pose)
    aprev = torch.as_tensor(state.actions[-1], dtype=torch.float64)

    def rep(t: Tensor) -> Tensor:
        return t.to(device=device, dtype=torch.float32).unsqueeze(0).expand(K, -1).contiguous()

    return rep(pose), rep(delta), rep(aprev)


DTYPES = ("fp32", "bf16")


def network_autocast(module: nn.Module, device: torch.device) -> Any:
    """Autocast context for a baseline's NETWORK calls during a rollout: bf16 when the module's
    ``rollout_dtype`` is "bf16", else a no-op. Pose arithmetic (compose_delta, kinematics) always
    stays outside it, in fp32: bf16 keeps ~3 significant digits, i.e. centimetres at x = 3 m."""
    enabled = getattr(module, "rollout_dtype", "fp32") == "bf16"
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


class ModelDynamics:
    """``Dynamics`` around a trained module: a private eval-mode copy on ``device``; ``rollout``
    checks the actions, runs under ``torch.inference_mode`` and hands the module's ``_rollout`` the
    State's history and the map as a :class:`MapGrid` on the same device.

    ``dtype``: "fp32" (default, exact batching) or "bf16" (networks under bf16 autocast, poses in
    fp32; ~2-3x faster convolutions on CPUs with AMX, ~0.5 % relative error in the network output).
    Conv weights are kept channels-last, which is faster for these small 2D convolutions on CPU."""

    def __init__(self, module: nn.Module, name: str, device: Any = "cpu", dtype: str = "fp32") -> None:
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
        self.name = name
        self.device = torch.device(device)
        self.dtype = dtype
        self.module = copy.deepcopy(module).to(self.device).eval()
        self.module.to(memory_format=torch.channels_last)
        self.module.rollout_dtype = dtype
        for p in self.module.parameters():
            p.requires_grad_(False)

    def rollout(self, state: State | list[State], actions: Tensor, map: ElevationMap | MapGrid) -> Tensor:
        """(K, H, 2) actions -> (K, H, 6) float32 poses in physical units (see the module's docs);
        ``state``: one State, or K States (one start per sample: the module's per-sample history)."""
        check_actions(actions)
        with torch.inference_mode():
            a = actions.to(self.device, torch.float32)
            pose, delta, aprev = state_history(state, a.shape[0], self.device)
            grid = MapGrid.from_map(map, self.device)
            out = self.module._rollout(pose, delta, aprev, a, grid)
            return out.float()

    def __repr__(self) -> str:
        return (
            f"{type(self.module).__name__}Dynamics(name={self.name!r}, device={self.device}, "
            f"dtype={self.dtype!r})"
        )


class BaselineModule(nn.Module):
    """Checkpoint and ``Dynamics`` plumbing shared by E2E, TAL and WM-VCT. A subclass sets ``kind``
    (its ``arch()["kind"]`` and Dynamics name) and ``config_cls`` (a :class:`ConfigDict` dataclass
    with a ``delta_scale`` field), keeps its config in ``self.config`` and registers the
    ``delta_scale`` buffer."""

    kind: ClassVar[str]
    config_cls: ClassVar[type[ConfigDict]]
    config: Any
    delta_scale: Tensor

    def arch(self) -> dict[str, Any]:
        """Architecture dict for checkpoints (rebuilt by
        :func:`~vertiplan.models.baselines_common.build_baseline`)."""
        return {"kind": self.kind, "config": self.config.to_dict()}

    def stats(self) -> dict[str, list[float]]:
        """Normalisation statistics for checkpoints (the config's, as stored in the buffers)."""
        return {"delta_scale": [float(v) for v in self.delta_scale]}

    @classmethod
    def stats_config(cls, stats: Mapping[str, Any] | None) -> dict[str, Any]:
        """The config fields :meth:`from_stats` takes from the dataset's ``stats``."""
        return {"delta_scale": delta_scale_from(stats)}

    @classmethod
    def from_stats(cls, stats: Mapping[str, Any] | None, **overrides: Any) -> Any:
        """Build with the dataset's normalisation ``stats`` (``delta_scale``) and config overrides."""
        return cls(cls.config_cls(**{**overrides, **cls.stats_config(stats)}))

    def dynamics(self, device: Any = "cpu", dtype: str = "fp32") -> ModelDynamics:
        """This model as a ``Dynamics`` (named ``kind``) on ``device``."""
        return ModelDynamics(self, self.kind, device, dtype)
