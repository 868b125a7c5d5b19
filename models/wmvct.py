"""WM-VCT (Datar et al. 2023): planar Ackermann kinematics for x, y, yaw plus a
learned model of how the chassis sits on the terrain (z, roll, pitch).

Per control step from pose p_t with action a_t:
    (x, y, yaw)_{t+1}  = the planar bicycle of :mod:`vertiplan.models.kinematic` (same code, same
                         numbers as :class:`~vertiplan.models.kinematic.KinematicDynamics`)
    footprints         previous = the patch under p_t; current = the patch under the new planar pose
                         (x_{t+1}, y_{t+1}, yaw_{t+1}), both relative to z_t (z_{t+1} is not known yet);
                         each average-pooled by ``pool`` and stacked, flattened
    MLP                -> (z_{t+1} - z_t) / delta_scale[2], roll_{t+1} / angle_scale,
                         pitch_{t+1} / angle_scale
Training uses the true next footprint ``next_patch`` (relative to z_{t+1}) re-referenced to z_t,
clip(next_patch + (z_{t+1} - z_t) / 0.5, -1, 1), which is what the rollout sees.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from vertiplan.models.baseline_base import (
    BaselineModule,
    Crop,
    check_delta_scale,
    need,
    network_autocast,
)
from vertiplan.models.common import mlp
from vertiplan.models.config import ConfigDict
from vertiplan.models.kinematic import planar_rollout
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.terrain.patches import CLIP
from vertiplan.types import DT, RobotSpec


@dataclass
class WMVCTConfig(ConfigDict):
    """Architecture, robot and normalisation of :class:`WMVCT` (defaults = the shipped model)."""

    pool: int = 2
    hidden: tuple[int, ...] = (256, 128, 64)
    dropout: float = 0.0
    robot: dict[str, float] = field(default_factory=lambda: RobotSpec.v4w().to_dict())
    delta_scale: list[float] = field(default_factory=lambda: [1.0] * 6)
    angle_scale: float = 0.5

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        self.delta_scale = check_delta_scale(self.delta_scale)
        RobotSpec.from_dict(self.robot)  # validates
        if self.pool < 1 or 40 % self.pool != 0:
            raise ValueError(f"pool must divide 40, got {self.pool!r}")
        if not self.angle_scale > 0:
            raise ValueError(f"angle_scale must be positive, got {self.angle_scale!r}")


class WMVCT(BaselineModule):
    """Footprint MLP for (dz, roll, pitch) on top of planar Ackermann kinematics.
    ``arch()``, ``stats()``, ``from_stats`` and ``dynamics()`` (name "wmvct"): :class:`BaselineModule`."""

    kind = "wmvct"
    config_cls = WMVCTConfig

    def __init__(self, config: WMVCTConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or WMVCTConfig()
        self.robot = RobotSpec.from_dict(cfg.robot)
        side = 40 // cfg.pool
        self.net = mlp([2 * side * side, *cfg.hidden, 3], dropout=cfg.dropout)
        self.register_buffer("delta_scale", torch.tensor(cfg.delta_scale, dtype=torch.float32))

    def forward(self, prev_patch: Tensor, new_patch: Tensor) -> Tensor:
        """(B, 40, 40) footprints relative to z_t -> normalised (dz, roll, pitch) (B, 3)."""
        x = torch.stack([prev_patch, new_patch], 1)
        if self.config.pool > 1:
            x = F.avg_pool2d(x, self.config.pool)
        return self.net(x.flatten(1))

    def _scale(self, device: torch.device) -> Tensor:
        a = self.config.angle_scale
        return torch.stack(
            [self.delta_scale[2], torch.tensor(a, device=device), torch.tensor(a, device=device)]
        )

    def loss(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """MSE of normalised (z_{t+1} - z_t, roll_{t+1}, pitch_{t+1})."""
        patches = need(batch, "patches", (20, 40, 40))
        poses = need(batch, "poses", (20, 6))
        nxt = need(batch, "next_pose", (6,))
        next_patch = need(batch, "next_patch", (40, 40))
        dz = nxt[:, 2] - poses[:, -1, 2]
        new_patch = (next_patch + (dz / CLIP)[:, None, None]).clamp(-1.0, 1.0)
        out = self.forward(patches[:, -1], new_patch)
        target = torch.stack([dz, nxt[:, 3], nxt[:, 4]], -1) / self._scale(out.device)
        loss = F.mse_loss(out, target)
        return loss, {"fkd_mse": float(loss.detach())}

    def _rollout(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, grid: MapGrid) -> Tensor:
        return self.unroll(pose, delta, a_prev, actions, lambda p, **kw: extract_patches(grid, p, **kw)[0])

    def unroll(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, crop: Crop) -> Tensor:
        """The rollout with the footprints cut by ``crop`` (see :meth:`E2E.unroll
        <vertiplan.models.e2e.E2E.unroll>`); differentiable. -> poses (B, H, 6)."""
        xy, yaw = planar_rollout(pose[:, :2], pose[:, 5], actions, self.robot, DT)  # all steps at once
        scale = self._scale(actions.device)
        out = []
        z = pose[:, 2]
        prev_patch = crop(pose)
        for h in range(actions.shape[1]):  # z depends on the previous step's z; one batched MLP call per step
            planar = torch.stack([xy[:, h, 0], xy[:, h, 1], z, pose[:, 3], pose[:, 4], yaw[:, h]], -1)
            new_patch = crop(planar)
            with network_autocast(self, actions.device):
                pred = self.forward(prev_patch, new_patch).float() * scale
            z = z + pred[:, 0]
            out.append(torch.stack([xy[:, h, 0], xy[:, h, 1], z, pred[:, 1], pred[:, 2], yaw[:, h]], -1))
            # the next step's previous footprint is this new one re-referenced to the new z (the same
            # re-referencing the loss applies to next_patch): identical to cropping it again except
            # at cells clipped at +-0.5 m, and it saves one patch extraction per step
            prev_patch = (new_patch - (pred[:, 0] / CLIP)[:, None, None]).clamp(-1.0, 1.0)
        return torch.stack(out, 1)
