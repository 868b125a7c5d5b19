"""E2E baselines of the VertiCoder paper: ResNet patch encoder + MLP [512, 256, 512, 64, n], given the
current pose and action explicitly, for the FKD, IKD, BC and PR tasks.

Inputs (one window at time t, WindowDataset keys, physical units; normalised inside):
    patch      ``patches[:, -1]`` (40, 40), the patch under p_t (one input channel)
    motion     ``deltas[:, -1] / delta_scale`` (6): the last body-frame delta p_{t-1} -> p_t
    attitude   ``poses[:, -1, 3:5]`` (2): current roll and pitch, rad
    a_prev     ``actions[:, -2]`` (2): a_{t-1}, the command that led to p_t
    a_t        ``actions[:, -1]`` (2) for FKD and PR; zeros for IKD and BC (they must not see a_t)
    task input IKD: ``target_delta / delta_scale`` (6); BC: ``goal / goal_scale`` (2)
Outputs: FKD the body-frame delta p_t -> p_{t+1} (trained on delta / delta_scale, composed onto p_t
in physical units); IKD and BC the action a_t (clamped to [-1, 1] by :meth:`E2E.predict`); PR the
next patch (40, 40) through tanh (patch units are in [-1, 1]).

Size: ``depth=18, width=64`` is the paper's E2E-18 (11.7 M parameters with the MLP; ``depth=50`` gives
E2E-50). The shipped default is the slim ``width=16`` (1.1 M parameters, about 2 MB in fp16), because
the paper-size encoder alone (22 MB fp16) would nearly double the shipped weights (36.5 MB with every
model), and because it trains on 2 CPU cores in minutes.

The FKD model is a ``Dynamics`` through :meth:`E2E.dynamics`: the rollout is autoregressive; each
step crops the K patches under the K predicted poses from the map, runs the network once for all K
and composes the predicted deltas.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vertiplan.geometry import compose_delta
from vertiplan.models.baseline_base import (
    BaselineModule,
    Crop,
    ModelDynamics,
    check_delta_scale,
    need,
    network_autocast,
)
from vertiplan.models.common import mlp
from vertiplan.models.config import ConfigDict
from vertiplan.models.resnet import ResNet
from vertiplan.terrain import MapGrid, extract_patches

TASKS = {"fkd": 6, "ikd": 2, "bc": 2, "pr": 1600}
_TASK_EXTRA = {"fkd": 0, "ikd": 6, "bc": 2, "pr": 0}


@dataclass
class E2EConfig(ConfigDict):
    """Architecture + normalisation of :class:`E2E`. Defaults = the shipped slim E2E-18 FKD."""

    task: str = "fkd"
    depth: int = 18
    width: int = 16
    hidden: tuple[int, ...] = (512, 256, 512, 64)
    dropout: float = 0.0
    delta_scale: list[float] = field(default_factory=lambda: [1.0] * 6)
    goal_scale: list[float] = field(default_factory=lambda: [2.0, 2.0])
    """BC goals (robot-frame x, y, m) are divided by this (the data's max |goal|, ``stats["goal_scale"]``)."""

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"E2E task must be one of {sorted(TASKS)}, got {self.task!r}")
        self.hidden = tuple(int(h) for h in self.hidden)
        self.delta_scale = check_delta_scale(self.delta_scale)
        gs = [float(v) for v in np.asarray(self.goal_scale, dtype=np.float64).reshape(-1)]
        if len(gs) != 2 or not all(math.isfinite(v) and v > 0 for v in gs):
            raise ValueError(f"goal_scale must be 2 finite positive numbers, got {self.goal_scale!r}")
        self.goal_scale = gs


class E2E(BaselineModule):
    """ResNet + MLP end-to-end model for one task ("fkd", "ikd", "bc" or "pr"). ``arch()``,
    ``from_stats`` and ``dynamics()`` (name "e2e", FKD only): :class:`BaselineModule`."""

    kind = "e2e"
    config_cls = E2EConfig

    def __init__(self, config: E2EConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or E2EConfig()
        self.encoder = ResNet(config.depth, in_channels=1, width=config.width)
        n_in = self.encoder.out_features + 12 + _TASK_EXTRA[config.task]
        self.head = mlp([n_in, *config.hidden, TASKS[config.task]], dropout=config.dropout)
        self.register_buffer("delta_scale", torch.tensor(config.delta_scale, dtype=torch.float32))
        self.register_buffer("goal_scale", torch.tensor(config.goal_scale, dtype=torch.float32))

    def stats(self) -> dict[str, list[float]]:
        return {**super().stats(), "goal_scale": [float(v) for v in self.goal_scale]}

    @classmethod
    def stats_config(cls, stats: Mapping[str, Any] | None) -> dict[str, Any]:
        """``delta_scale`` and, when ``stats`` has it, ``goal_scale`` (each at least 1 mm)."""
        kw = super().stats_config(stats)
        if stats is not None and "goal_scale" in stats:
            g = stats["goal_scale"]
            g = np.asarray(g.detach().cpu() if isinstance(g, Tensor) else g, dtype=np.float64).reshape(-1)
            kw["goal_scale"] = [max(float(v), 1e-3) for v in np.broadcast_to(g, (2,))]
        return kw

    @property
    def task(self) -> str:
        return self.config.task

    def forward(
        self,
        patch: Tensor,
        delta: Tensor,
        attitude: Tensor,
        a_prev: Tensor,
        a_t: Tensor,
        extra: Tensor | None = None,
    ) -> Tensor:
        """Raw (normalised) network output (B, n). patch (B, 40, 40); delta (B, 6) physical;
        attitude (B, 2) roll, pitch rad; a_prev, a_t (B, 2); extra: IKD target delta (B, 6) physical,
        BC goal (B, 2) m; None for FKD / PR."""
        # a dense input: a strided slice of the window (patches[:, -1]) sent torch 2.13's CPU convs down
        # a channels-last path whose backward corrupted the heap on an AVX2-only EPYC (one thread)
        x = patch.unsqueeze(1).contiguous()
        if self.encoder.features[0].weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)  # a Dynamics copy keeps convs channels-last
        feat = self.encoder(x)
        parts = [feat, delta / self.delta_scale, attitude, a_prev, a_t]
        if self.task == "ikd":
            parts.append(extra / self.delta_scale)
        elif self.task == "bc":
            parts.append(extra / self.goal_scale)
        return self.head(torch.cat(parts, -1))

    def predict(self, *args: Tensor) -> Tensor:
        """Physical output: FKD delta (B, 6); IKD / BC action (B, 2) in [-1, 1]; PR patch (B, 40, 40)."""
        out = self.forward(*args)
        if self.task == "fkd":
            return out * self.delta_scale
        if self.task == "pr":
            return torch.tanh(out).reshape(-1, 40, 40)
        return out.clamp(-1.0, 1.0)

    def _inputs(self, batch: Mapping[str, Any]) -> tuple[Tensor, ...]:
        patches = need(batch, "patches", (20, 40, 40))
        deltas = need(batch, "deltas", (20, 6))
        poses = need(batch, "poses", (20, 6))
        actions = need(batch, "actions", (20, 2))
        a_t = actions[:, -1] if self.task in ("fkd", "pr") else torch.zeros_like(actions[:, -1])
        extra = None
        if self.task == "ikd":
            extra = need(batch, "target_delta", (6,))
        elif self.task == "bc":
            extra = need(batch, "goal", (2,))
        return patches[:, -1], deltas[:, -1], poses[:, -1, 3:5], actions[:, -2], a_t, extra

    def loss(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """MSE on normalised targets (the paper's metric): FKD delta / delta_scale, IKD / BC action,
        PR next patch (patch units)."""
        out = self.forward(*self._inputs(batch))
        if self.task == "fkd":
            target = need(batch, "target_delta", (6,)) / self.delta_scale
        elif self.task == "pr":
            out = torch.tanh(out)
            target = need(batch, "next_patch", (40, 40)).reshape(out.shape[0], -1)
        else:
            target = need(batch, "target_action", (2,))
        loss = F.mse_loss(out, target)
        return loss, {f"{self.task}_mse": float(loss.detach())}

    def dynamics(self, device: Any = "cpu", dtype: str = "fp32") -> ModelDynamics:
        """The FKD model as a ``Dynamics`` (name "e2e") on ``device``."""
        if self.task != "fkd":
            raise ValueError(f"only the FKD E2E model is a Dynamics, this one is {self.task!r}")
        return super().dynamics(device, dtype)

    def _rollout(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, grid: MapGrid) -> Tensor:
        """Autoregressive FKD rollout: (K, 6) start, (K, H, 2) actions -> (K, H, 6) poses."""
        return self.unroll(pose, delta, a_prev, actions, lambda p, **kw: extract_patches(grid, p, **kw)[0])

    def unroll(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, crop: Crop) -> Tensor:
        """The rollout with the patches from ``crop(poses (B, 6), **extract_patches keywords) ->
        (B, 40, 40)`` (a map, or one map per sample when training on many episodes); differentiable
        (the multi-step loss, :mod:`vertiplan.models.multistep_train`). start pose / last delta (B, 6),
        a_{t-1} (B, 2), actions (B, H, 2) -> poses (B, H, 6)."""
        out = []
        for h in range(actions.shape[1]):  # one batched network call per horizon step, all samples at once
            a_t = actions[:, h]
            with network_autocast(self, actions.device):
                raw = self.forward(crop(pose), delta, pose[:, 3:5], a_prev, a_t)
            delta = raw.float() * self.delta_scale
            pose = compose_delta(pose, delta)
            out.append(pose)
            a_prev = a_t
        return torch.stack(out, 1)
