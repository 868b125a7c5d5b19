"""Downstream heads on VertiCoder's ctx token: FKD, IKD, BC, PR (REFERENCE.md section 1).

Each head model wraps a :class:`~vertiplan.models.verticoder.VertiCoder` backbone and an MLP
[in, 64, 32, 16, n] (Linear, LayerNorm, LeakyReLU, dropout between layers, no activation at the end).
``frozen=True``: the backbone gets ``requires_grad=False`` and stays in eval mode (heads-only
training); ``frozen=False``: the backbone is fine-tuned with the head.

All models take PHYSICAL inputs and return physical outputs; targets are normalised inside the
losses (MSE on normalised targets, as in the paper):
- FKD: ctx -> body-frame delta p_t -> p_{t+1} (normalised by ``delta_scale``), composed onto p_t.
- IKD: (ctx with a_t masked, desired delta p_t -> p_{t+1} / delta_scale) -> a_t.
- BC: (ctx with a_t masked, robot-frame goal xy / goal_scale) -> a_t.
- PR: ctx -> SWAE latent (Linear) -> frozen SWAE decoder -> next patch (40, 40).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from vertiplan.models.verticoder import DELTA_SCALE_MIN, VertiCoder, VertiCoderConfig, stats_tensor

from vertiplan.geometry import compose_delta

HEAD_HIDDEN = (64, 32, 16)


class MLPHead(nn.Module):
    """MLP ``in_dim -> hidden... -> out_dim`` with LayerNorm, LeakyReLU and dropout between layers."""

    def __init__(
        self, in_dim: int, out_dim: int, hidden: tuple[int, ...] = HEAD_HIDDEN, dropout: float = 0.1
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for h in hidden:
            layers += [nn.Linear(prev, h), nn.LayerNorm(h), nn.LeakyReLU(0.01), nn.Dropout(dropout)]
            prev = h
        layers.append(nn.Linear(prev, out_dim))
        self.net = nn.Sequential(*layers)
        self.in_dim, self.out_dim, self.hidden, self.dropout = in_dim, out_dim, tuple(hidden), dropout

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def _need(batch: dict[str, Tensor], keys: tuple[str, ...], who: str) -> None:
    for k in keys:
        if k not in batch:
            raise ValueError(f"{who}.loss needs batch[{k!r}]")


class HeadModel(nn.Module):
    """Backbone + head. Subclasses set ``kind``, ``out_dim``, ``extra_dim`` and ``mask_last_action``."""

    kind = "head"
    out_dim = 0
    extra_dim = 0
    mask_last_action = False

    def __init__(
        self,
        backbone: VertiCoder,
        frozen: bool = True,
        hidden: tuple[int, ...] | None = None,
        dropout: float = 0.1,
        stats: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(backbone, VertiCoder):
            raise ValueError(f"backbone must be a VertiCoder, got {type(backbone).__name__}")
        self.backbone = copy.deepcopy(backbone)
        self.frozen = bool(frozen)
        hidden = HEAD_HIDDEN if hidden is None else tuple(int(h) for h in hidden)
        d = backbone.config.d_model
        self.head = MLPHead(d + self.extra_dim, self.out_dim, hidden, dropout)
        if stats is not None:
            self.backbone.set_stats(stats)
        self._init_stats(stats)
        self.set_frozen(self.frozen)

    def _init_stats(self, stats: dict[str, Any] | None) -> None:
        pass

    def set_frozen(self, frozen: bool) -> None:
        """Freeze (requires_grad False, eval mode) or unfreeze the backbone. The SWAE inside the
        backbone stays frozen either way."""
        self.frozen = bool(frozen)
        for name, p in self.backbone.named_parameters():
            p.requires_grad_(not self.frozen and not name.startswith("swae."))
        self.train(self.training)

    def train(self, mode: bool = True) -> HeadModel:
        super().train(mode)
        if self.frozen:
            self.backbone.eval()
        return self

    def arch(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "backbone": self.backbone.config.to_dict(),
            "head": {"hidden": list(self.head.hidden), "dropout": self.head.dropout},
            "frozen": self.frozen,
        }

    def stats(self) -> dict[str, list[float]]:
        return self.backbone.stats()

    def learnable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def ctx(self, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
        """ctx (B, d) of the windows (a_t masked for IKD / BC); no autograd graph when frozen."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self.backbone.encode(patches, deltas, actions, mask_last_action=self.mask_last_action)

    def _scale(self) -> Tensor:
        return self.backbone.delta_scale.clamp_min(DELTA_SCALE_MIN)


class FKD(HeadModel):
    """Forward kinodynamics: window (a_t included) -> next pose p_{t+1}."""

    kind = "fkd"
    out_dim = 6

    def predict_delta(self, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
        """Physical body-frame delta p_t -> p_{t+1}, (B, 6)."""
        return self.head(self.ctx(patches, deltas, actions)) * self._scale()

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor, pose: Tensor) -> Tensor:
        """(B, T, 40, 40), (B, T, 6), (B, T, 2), current pose (B, 6) -> next pose (B, 6)."""
        if pose.ndim != 2 or pose.shape != (deltas.shape[0], 6):
            raise ValueError(f"pose must have shape ({deltas.shape[0]}, 6), got {tuple(pose.shape)}")
        return compose_delta(pose, self.predict_delta(patches, deltas, actions))

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("patches", "deltas", "actions", "target_delta"), "FKD")
        pred = self.head(self.ctx(batch["patches"], batch["deltas"], batch["actions"]))
        loss = F.mse_loss(pred, batch["target_delta"] / self._scale())
        return loss, {"loss": float(loss.detach())}

    def dynamics(self, device: str | torch.device = "cpu", dtype: str = "auto"):
        """This model as a planner :class:`~vertiplan.dynamics.Dynamics`."""
        from vertiplan.models.verticoder_dynamics import VerticoderDynamics

        return VerticoderDynamics(self.backbone, self.head, device=device, dtype=dtype)


class IKD(HeadModel):
    """Inverse kinodynamics: (window without a_t, desired delta p_t -> p_{t+1}) -> a_t."""

    kind = "ikd"
    out_dim = 2
    extra_dim = 6
    mask_last_action = True

    def _raw(self, patches: Tensor, deltas: Tensor, actions: Tensor, desired_delta: Tensor) -> Tensor:
        if desired_delta.shape != (deltas.shape[0], 6):
            raise ValueError(
                f"desired_delta must have shape ({deltas.shape[0]}, 6), got {tuple(desired_delta.shape)}"
            )
        c = self.ctx(patches, deltas, actions)
        return self.head(torch.cat([c, desired_delta / self._scale()], -1))

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor, desired_delta: Tensor) -> Tensor:
        """-> action (B, 2) in [-1, 1]. ``actions[:, -1]`` is ignored (masked)."""
        return self._raw(patches, deltas, actions, desired_delta).clamp(-1.0, 1.0)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("patches", "deltas", "actions", "target_delta", "target_action"), "IKD")
        pred = self._raw(batch["patches"], batch["deltas"], batch["actions"], batch["target_delta"])
        loss = F.mse_loss(pred, batch["target_action"])
        return loss, {"loss": float(loss.detach())}


class BC(HeadModel):
    """Behaviour cloning: (window without a_t, robot-frame goal (x, y) in metres) -> a_t."""

    kind = "bc"
    out_dim = 2
    extra_dim = 2
    mask_last_action = True

    def _init_stats(self, stats: dict[str, Any] | None) -> None:
        self.register_buffer("goal_scale", stats_tensor(stats, "goal_scale", 2))

    def stats(self) -> dict[str, list[float]]:
        return {**self.backbone.stats(), "goal_scale": self.goal_scale.tolist()}

    def _raw(self, patches: Tensor, deltas: Tensor, actions: Tensor, goal: Tensor) -> Tensor:
        if goal.shape != (deltas.shape[0], 2):
            raise ValueError(f"goal must have shape ({deltas.shape[0]}, 2), got {tuple(goal.shape)}")
        c = self.ctx(patches, deltas, actions)
        return self.head(torch.cat([c, goal / self.goal_scale.clamp_min(DELTA_SCALE_MIN)], -1))

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor, goal: Tensor) -> Tensor:
        """-> action (B, 2) in [-1, 1]. ``actions[:, -1]`` is ignored (masked)."""
        return self._raw(patches, deltas, actions, goal).clamp(-1.0, 1.0)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("patches", "deltas", "actions", "goal", "target_action"), "BC")
        pred = self._raw(batch["patches"], batch["deltas"], batch["actions"], batch["goal"])
        loss = F.mse_loss(pred, batch["target_action"])
        return loss, {"loss": float(loss.detach())}


class PR(HeadModel):
    """Patch reconstruction: ctx -> next patch (B, 40, 40) through the frozen SWAE decoder.
    Default head: one Linear(d, latent) (the shape of the pretext's next-patch projection)."""

    kind = "pr"

    def __init__(
        self, backbone: VertiCoder, frozen: bool = True, hidden=(), dropout: float = 0.1, stats=None
    ):
        self.out_dim = backbone.config.swae.latent_dim
        super().__init__(backbone, frozen, hidden, dropout, stats)

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
        z = self.head(self.ctx(patches, deltas, actions))
        return self.backbone.swae.decode(z)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("patches", "deltas", "actions", "next_patch"), "PR")
        pred = self(batch["patches"], batch["deltas"], batch["actions"])
        loss = F.mse_loss(pred, batch["next_patch"])
        return loss, {"loss": float(loss.detach()), "psnr": psnr(float(loss.detach()))}


def psnr(mse: float, value_range: float = 2.0) -> float:
    """Peak signal-to-noise ratio (dB) of patches in [-1, 1] (range 2) for a given MSE."""
    return 10.0 * math.log10(value_range**2 / max(mse, 1e-12))


HEADS: dict[str, type[HeadModel]] = {"fkd": FKD, "ikd": IKD, "bc": BC, "pr": PR}


def build_model(arch: dict[str, Any], stats: dict[str, Any] | None = None) -> nn.Module:
    """Rebuild a VertiCoder-family module from its ``arch()`` dict (the checkpoint's
    ``config["arch"]``): kinds "swae", "verticoder", "fkd", "ikd", "bc", "pr"."""
    from vertiplan.models.swae import SWAE, SWAEConfig

    if not isinstance(arch, dict) or "kind" not in arch:
        raise ValueError(f"arch must be a dict with a 'kind', got {arch!r}")
    kind = arch["kind"]
    if kind == "swae":
        return SWAE(SWAEConfig.from_dict(arch["swae"]))
    if "backbone" not in arch:
        raise ValueError(f"arch of kind {kind!r} needs a 'backbone' config")
    backbone = VertiCoder(VertiCoderConfig.from_dict(arch["backbone"]), stats=stats)
    if kind == "verticoder":
        return backbone
    if kind not in HEADS:
        raise ValueError(f"unknown model kind {kind!r}; expected swae, verticoder or one of {sorted(HEADS)}")
    head = arch.get("head", {})
    kw = {}
    if "hidden" in head:
        kw["hidden"] = tuple(head["hidden"])
    return HEADS[kind](
        backbone, frozen=bool(arch.get("frozen", True)), dropout=head.get("dropout", 0.1), stats=stats, **kw
    )


def build_from_config(config: dict[str, Any]) -> nn.Module:
    """``build_fn`` for :func:`vertiplan.models.checkpoint.load_checkpoint`: the module described by
    a checkpoint config's ``arch`` and ``stats``."""
    if "arch" not in config:
        raise ValueError("checkpoint config has no 'arch'")
    return build_model(config["arch"], config.get("stats"))
