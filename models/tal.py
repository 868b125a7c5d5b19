"""TAL: Terrain-Attentive Learning 6-DoF forward kinodynamics (Datar et al. 2024).

The model sees a local elevation map around the robot the way the public TAL port does: a
world-aligned window (``window`` m square, ``cells`` x ``cells`` samples, heights relative to the robot
z, clipped to +-0.5 m and / 0.5) whose centre is the robot position snapped to a ``snap`` m grid, as a
robot-centric elevation map that moves in discrete steps would be. The robot therefore sits somewhere
inside the window, at the map offset (ox, oy) (normalised by snap / 2, so in [-1, 1]) with heading
(sin yaw, cos yaw).

Network:
    map encoder      3 x [Conv 3x3 / 2, ReLU] on the window -> flatten -> Linear -> F features
    patch decoder    MLP F -> F (terrain features)
    terrain attention gate = sigmoid(MLP(ox, oy, sin yaw, cos yaw)) in (0, 1)^F; features * gate
    state MLP        (roll, pitch, last delta (dx, dy, dz, dyaw) / delta_scale) (6) -> 64
    command MLP      action a_t (2) -> 32
    heads            concat -> (dx, dy, dz, dyaw) / delta_scale, and -> (roll, pitch) / angle_scale
                     of the NEXT pose (absolute, so attitude does not drift in long rollouts)
Loss: MSE of the normalised (dx, dy, dz, dyaw) and (roll, pitch) targets.

Training data: the WindowDataset holds patches only, so TAL needs its window and offset in the batch
("tal_window" (B, cells, cells), "tal_offset" (B, 4)): :func:`tal_inputs` computes them from a map and
poses (:func:`vertiplan.models.stages.tal_tensors` does so for a whole training set).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.geometry import compose_delta, wrap_angle
from vertiplan.models.baseline_base import (
    BaselineModule,
    Crop,
    check_delta_scale,
    need,
    network_autocast,
)
from vertiplan.models.common import mlp
from vertiplan.models.config import ConfigDict
from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.types import ElevationMap

_PLANAR = [0, 1, 2, 5]  # dx, dy, dz, dyaw


@dataclass
class TALConfig(ConfigDict):
    """Architecture + normalisation of :class:`TAL` (defaults = the shipped model)."""

    window: float = 1.28
    cells: int = 32
    snap: float = 0.32
    channels: tuple[int, ...] = (16, 32, 64)
    features: int = 128
    state_hidden: int = 64
    command_hidden: int = 32
    head_hidden: tuple[int, ...] = (128, 64)
    delta_scale: list[float] = field(default_factory=lambda: [1.0] * 6)
    angle_scale: float = 0.5

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        self.head_hidden = tuple(int(c) for c in self.head_hidden)
        self.delta_scale = check_delta_scale(self.delta_scale)
        if not (self.window > 0 and self.snap > 0 and self.angle_scale > 0):
            raise ValueError("TALConfig window, snap and angle_scale must be positive")
        if self.snap > self.window / 2:
            raise ValueError(f"snap {self.snap} m must be at most half the window {self.window} m")
        if self.cells % (2 ** len(self.channels)) != 0:
            raise ValueError(f"cells ({self.cells}) must be divisible by 2**len(channels)")


def tal_inputs(
    map: ElevationMap | MapGrid, poses: Tensor, config: TALConfig | None = None
) -> tuple[Tensor, Tensor]:
    """Local map windows and map offsets for robots at ``poses`` (..., 6).

    Returns window (..., cells, cells) (``window[..., i, j]``: i along world +x, j along world +y)
    and offset (..., 4) = ((x - cx) / (snap/2), (y - cy) / (snap/2), sin yaw, cos yaw), where
    (cx, cy) = the pose's xy rounded to the ``snap`` grid."""
    return tal_inputs_from(lambda p, **kw: extract_patches(map, p, **kw)[0], poses, config)


def tal_inputs_from(crop: Crop, poses: Tensor, config: TALConfig | None = None) -> tuple[Tensor, Tensor]:
    """:func:`tal_inputs` with the window cut by ``crop`` (:data:`~vertiplan.models.baseline_base.Crop`;
    e.g. one map per sample in multi-step training)."""
    cfg = config or TALConfig()
    xy = poses[..., :2]
    centre = torch.round(xy / cfg.snap) * cfg.snap
    wpose = torch.cat([centre, poses[..., 2:3], torch.zeros_like(poses[..., 3:6])], -1)
    window = crop(wpose, length=cfg.window, width=cfg.window, shape=(cfg.cells, cfg.cells))
    rel = (xy - centre) / (0.5 * cfg.snap)
    yaw = poses[..., 5:6]
    offset = torch.cat([rel, torch.sin(yaw), torch.cos(yaw)], -1).to(window.dtype)
    return window, offset


class TAL(BaselineModule):
    """Terrain-attentive FKD: (window, offset, state, command) -> next pose (module docstring).
    ``arch()``, ``stats()``, ``from_stats`` and ``dynamics()`` (name "tal"): :class:`BaselineModule`."""

    kind = "tal"
    config_cls = TALConfig

    def __init__(self, config: TALConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or TALConfig()
        convs: list[nn.Module] = []
        cin = 1
        for c in cfg.channels:
            convs += [nn.Conv2d(cin, c, 3, 2, 1), nn.ReLU(inplace=True)]
            cin = c
        side = cfg.cells // 2 ** len(cfg.channels)
        self.map_encoder = nn.Sequential(*convs, nn.Flatten(), nn.Linear(cin * side * side, cfg.features))
        self.patch_decoder = mlp([cfg.features, cfg.features, cfg.features])
        self.attention = mlp([4, 64, cfg.features], norm=False)
        self.state_mlp = mlp([6, cfg.state_hidden, cfg.state_hidden])
        self.command_mlp = mlp([2, cfg.command_hidden, cfg.command_hidden])
        n = cfg.features + cfg.state_hidden + cfg.command_hidden
        self.delta_head = mlp([n, *cfg.head_hidden, 4])
        self.attitude_head = mlp([n, *cfg.head_hidden, 2])
        self.register_buffer("delta_scale", torch.tensor(cfg.delta_scale, dtype=torch.float32))

    def gate(self, offset: Tensor) -> Tensor:
        """Terrain attention (B, F) in (0, 1) from the map offset (B, 4)."""
        return torch.sigmoid(self.attention(offset))

    def forward(
        self, window: Tensor, offset: Tensor, attitude: Tensor, delta: Tensor, action: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Normalised outputs: (dx, dy, dz, dyaw) / delta_scale (B, 4), next (roll, pitch) /
        angle_scale (B, 2). window (B, cells, cells); offset (B, 4); attitude (B, 2) rad; delta (B, 6)
        physical last delta; action (B, 2)."""
        terrain = self.patch_decoder(self.map_encoder(window.unsqueeze(1))) * self.gate(offset)
        state = torch.cat([attitude, (delta / self.delta_scale)[:, _PLANAR]], -1)
        z = torch.cat([terrain, self.state_mlp(state), self.command_mlp(action)], -1)
        return self.delta_head(z), self.attitude_head(z)

    def step(
        self, pose: Tensor, delta: Tensor, action: Tensor, grid: MapGrid | ElevationMap
    ) -> tuple[Tensor, Tensor]:
        """One physical step: poses (B, 6), last deltas (B, 6), actions (B, 2) -> (next pose, delta)."""
        return self._advance(pose, delta, action, *tal_inputs(grid, pose, self.config))

    def _advance(
        self, pose: Tensor, delta: Tensor, action: Tensor, window: Tensor, offset: Tensor
    ) -> tuple[Tensor, Tensor]:
        with network_autocast(self, pose.device):
            d4, att = self.forward(window, offset, pose[:, 3:5], delta, action)
        d4 = d4.float() * self.delta_scale[_PLANAR]
        rp = att.float() * self.config.angle_scale
        drp = wrap_angle(rp - pose[:, 3:5])
        new_delta = torch.stack([d4[:, 0], d4[:, 1], d4[:, 2], drp[:, 0], drp[:, 1], d4[:, 3]], -1)
        return compose_delta(pose, new_delta), new_delta

    def loss(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """MSE of normalised (dx, dy, dz, dyaw) and next (roll, pitch); needs "tal_window" and
        "tal_offset" in the batch (:func:`tal_inputs`)."""
        c = self.config.cells
        window = need(batch, "tal_window", (c, c))
        offset = need(batch, "tal_offset", (4,))
        poses = need(batch, "poses", (20, 6))
        deltas = need(batch, "deltas", (20, 6))
        actions = need(batch, "actions", (20, 2))
        d4, att = self.forward(window, offset, poses[:, -1, 3:5], deltas[:, -1], actions[:, -1])
        t4 = need(batch, "target_delta", (6,))[:, _PLANAR] / self.delta_scale[_PLANAR]
        tatt = need(batch, "next_pose", (6,))[:, 3:5] / self.config.angle_scale
        l_delta, l_att = F.mse_loss(d4, t4), F.mse_loss(att, tatt)
        loss = (4.0 * l_delta + 2.0 * l_att) / 6.0
        return loss, {
            "fkd_mse": float(loss.detach()),
            "delta_mse": float(l_delta.detach()),
            "attitude_mse": float(l_att.detach()),
        }

    def _rollout(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, grid: MapGrid) -> Tensor:
        return self.unroll(pose, delta, a_prev, actions, lambda p, **kw: extract_patches(grid, p, **kw)[0])

    def unroll(self, pose: Tensor, delta: Tensor, a_prev: Tensor, actions: Tensor, crop: Crop) -> Tensor:
        """The rollout with the map windows cut by ``crop`` (see :meth:`E2E.unroll
        <vertiplan.models.e2e.E2E.unroll>`); differentiable. -> poses (B, H, 6)."""
        out = []
        for h in range(actions.shape[1]):  # one batched call per step for all samples
            window, offset = tal_inputs_from(crop, pose, self.config)
            pose, delta = self._advance(pose, delta, actions[:, h], window, offset)
            out.append(pose)
        return torch.stack(out, 1)
