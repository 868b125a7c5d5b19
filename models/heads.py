"""Downstream heads on VertiCoder's ctx token: FKD, IKD, BC, PR (the VertiCoder paper's four tasks).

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
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.geometry import compose_delta
from vertiplan.models.common import DELTA_SCALE_MIN, HEAD_HIDDEN, MLPHead, psnr
from vertiplan.models.config import check_field
from vertiplan.models.swae import SWAE, SWAEConfig
from vertiplan.models.verticoder import VertiCoder, VertiCoderConfig, stats_tensor
from vertiplan.models.verticoder_dynamics import VerticoderDynamics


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

    def batch_ctx(self, batch: dict[str, Tensor]) -> Tensor:
        """ctx (B, d) of a WindowDataset batch, from what it carries: a precomputed ``"ctx"`` (B, d)
        (valid only for a frozen backbone, whose eval-mode ctx is a fixed function of the window),
        precomputed SWAE latents ``"patch_latents"`` (B, T, d), or the ``"patches"``."""
        if "ctx" in batch:
            if not self.frozen:
                raise ValueError(f"{type(self).__name__}: a precomputed batch['ctx'] needs a frozen backbone")
            return batch["ctx"]
        for k in ("deltas", "actions"):
            if k not in batch:
                raise ValueError(f"{type(self).__name__} needs batch[{k!r}]")
        if "patch_latents" not in batch:
            if "patches" not in batch:
                raise ValueError(f"{type(self).__name__} needs batch['patches'] (or 'patch_latents' / 'ctx')")
            return self.ctx(batch["patches"], batch["deltas"], batch["actions"])
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self.backbone.encode_latents(
                batch["patch_latents"],
                batch["deltas"],
                batch["actions"],
                mask_last_action=self.mask_last_action,
            )

    def _scale(self) -> Tensor:
        return self.backbone.delta_scale.clamp_min(DELTA_SCALE_MIN)

    def predict_batch(self, batch: dict[str, Tensor]) -> Tensor:
        """The physical prediction for a WindowDataset batch (see :meth:`batch_ctx` for its inputs)."""
        raise NotImplementedError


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

    def predict_batch(self, batch: dict[str, Tensor]) -> Tensor:
        """Body-frame delta p_t -> p_{t+1} (B, 6)."""
        return self.head(self.batch_ctx(batch)) * self._scale()

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("target_delta",), "FKD")
        pred = self.head(self.batch_ctx(batch))
        loss = F.mse_loss(pred, batch["target_delta"] / self._scale())
        return loss, {"loss": float(loss.detach())}

    def dynamics(self, device: str | torch.device = "cpu", dtype: str = "auto"):
        """This model as a planner :class:`~vertiplan.dynamics.Dynamics`."""
        return VerticoderDynamics(self.backbone, self.head, device=device, dtype=dtype)


class _ActionHead(HeadModel):
    """A head that maps (ctx with a_t masked, a normalised extra input (B, extra_dim)) to a_t."""

    out_dim = 2
    mask_last_action = True
    extra_key = ""  # the batch key of the extra input
    extra_arg = ""  # its name as an argument of forward

    def _extra_scale(self) -> Tensor:
        raise NotImplementedError

    def _raw(self, ctx: Tensor, extra: Tensor) -> Tensor:
        if extra.shape != (ctx.shape[0], self.extra_dim):
            raise ValueError(
                f"{self.extra_arg} must have shape ({ctx.shape[0]}, {self.extra_dim}), "
                f"got {tuple(extra.shape)}"
            )
        return self.head(torch.cat([ctx, extra / self._extra_scale()], -1))

    def predict_batch(self, batch: dict[str, Tensor]) -> Tensor:
        """Action a_t (B, 2) in [-1, 1]."""
        _need(batch, (self.extra_key,), type(self).__name__)
        return self._raw(self.batch_ctx(batch), batch[self.extra_key]).clamp(-1.0, 1.0)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, (self.extra_key, "target_action"), type(self).__name__)
        pred = self._raw(self.batch_ctx(batch), batch[self.extra_key])
        loss = F.mse_loss(pred, batch["target_action"])
        return loss, {"loss": float(loss.detach())}


class IKD(_ActionHead):
    """Inverse kinodynamics: (window without a_t, desired delta p_t -> p_{t+1}) -> a_t."""

    kind = "ikd"
    extra_dim = 6
    extra_key, extra_arg = "target_delta", "desired_delta"

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor, desired_delta: Tensor) -> Tensor:
        """-> action (B, 2) in [-1, 1] for a physical body-frame ``desired_delta`` (B, 6).
        ``actions[:, -1]`` is ignored (masked)."""
        return self._raw(self.ctx(patches, deltas, actions), desired_delta).clamp(-1.0, 1.0)

    def _extra_scale(self) -> Tensor:
        return self._scale()


class BC(_ActionHead):
    """Behaviour cloning: (window without a_t, robot-frame goal (x, y) in metres) -> a_t."""

    kind = "bc"
    extra_dim = 2
    extra_key = extra_arg = "goal"

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor, goal: Tensor) -> Tensor:
        """-> action (B, 2) in [-1, 1] for a robot-frame ``goal`` (B, 2) in metres.
        ``actions[:, -1]`` is ignored (masked)."""
        return self._raw(self.ctx(patches, deltas, actions), goal).clamp(-1.0, 1.0)

    def _init_stats(self, stats: dict[str, Any] | None) -> None:
        self.register_buffer("goal_scale", stats_tensor(stats, "goal_scale", 2))

    def stats(self) -> dict[str, list[float]]:
        return {**self.backbone.stats(), "goal_scale": self.goal_scale.tolist()}

    def _extra_scale(self) -> Tensor:
        return self.goal_scale.clamp_min(DELTA_SCALE_MIN)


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
        return self.backbone.swae.decode(self.head(self.ctx(patches, deltas, actions)))

    def predict_batch(self, batch: dict[str, Tensor]) -> Tensor:
        """Next patch (B, 40, 40)."""
        return self.backbone.swae.decode(self.head(self.batch_ctx(batch)))

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        _need(batch, ("next_patch",), "PR")
        pred = self.predict_batch(batch)
        loss = F.mse_loss(pred, batch["next_patch"])
        return loss, {"loss": float(loss.detach()), "psnr": psnr(float(loss.detach()))}


HEADS: dict[str, type[HeadModel]] = {"fkd": FKD, "ikd": IKD, "bc": BC, "pr": PR}


def build_model(arch: dict[str, Any], stats: dict[str, Any] | None = None) -> nn.Module:
    """Rebuild a VertiCoder-family module from its ``arch()`` dict (the checkpoint's
    ``config["arch"]``): kinds "swae", "verticoder", "fkd", "ikd", "bc", "pr"."""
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
    if not isinstance(head, dict):
        raise ValueError(f"arch.head must be an object, got {head!r}")
    unknown = set(head) - {"hidden", "dropout"}
    if unknown:
        raise ValueError(f"unknown arch.head fields: {sorted(unknown)}")
    check_field("arch.head.hidden", tuple[int, ...], head.get("hidden", [1]))
    dropout = head.get("dropout", 0.1)
    check_field("arch.head.dropout", float, dropout)
    if not dropout < 1.0:
        raise ValueError(f"arch.head.dropout must be in [0, 1), got {dropout!r}")
    if not isinstance(arch.get("frozen", True), bool):
        raise ValueError(f"arch.frozen must be true or false, got {arch.get('frozen')!r}")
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
