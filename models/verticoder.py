"""VertiCoder: the self-supervised pretext transformer whose ctx token the heads read.

Inputs per window of T = 20 control steps (oldest first, as :class:`vertiplan.data.WindowDataset`
gives them): terrain patches (T, 40, 40) under p_k, body-frame pose deltas (T, 6) p_{k-1} -> p_k in
PHYSICAL units (metres, radians), actions (T, 2) a_k applied at p_k.

Tokens (width d = 128):
- patch  -> frozen SWAE encoder latent (128);
- action -> Linear(2, d);
- pose   -> Linear(6, d) of the delta divided by the dataset's ``delta_scale`` (max |delta| per dim,
  held as a buffer and saved in the checkpoint). The oldest delta of every window is set to zero:
  a ``State`` has no pose before its oldest one, so training and planning see the same input.
- a learnable ctx token first.

Token order (``ordering``):
- "sequential" (the paper's default): [ctx, P_0..P_{T-1}, A_0..A_{T-1}, D_0..D_{T-1}];
- "interleaved": [ctx, P_0, A_0, D_0, P_1, A_1, D_1, ...].

Masked tokens are replaced by a learnable mask vector before the learnable positional embedding
(1 + 3T, d) is added. Pretext masking: exactly ``round(mask_ratio * 3T)`` random observation tokens
per sample. Pre-norm TransformerEncoder (4 layers, 4 heads, FF 512, GELU, dropout 0.1), final
LayerNorm. Pretext loss = MSE(Linear(ctx_out), SWAE latent of the next patch) + MSE(Linear(out at
masked positions), the clean (detached) token embeddings there).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.models.common import DELTA_SCALE_MIN
from vertiplan.models.config import ConfigDict
from vertiplan.models.swae import SWAE, SWAEConfig
from vertiplan.types import HISTORY

ORDERINGS = ("sequential", "interleaved")


@dataclass
class VertiCoderConfig(ConfigDict):
    """Architecture of :class:`VertiCoder`; the defaults are the paper's."""

    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    d_ff: int = 512
    dropout: float = 0.1
    history: int = HISTORY
    mask_ratio: float = 0.75
    ordering: str = "sequential"
    recon_weight: float = 1.0
    swae: SWAEConfig = field(default_factory=SWAEConfig)

    def __post_init__(self) -> None:
        if isinstance(self.swae, dict):
            self.swae = SWAEConfig.from_dict(self.swae)
        if self.ordering not in ORDERINGS:
            raise ValueError(f"ordering must be one of {ORDERINGS}, got {self.ordering!r}")
        if not 0.0 <= float(self.mask_ratio) < 1.0:
            raise ValueError(f"mask_ratio must lie in [0, 1), got {self.mask_ratio!r}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_heads {self.n_heads}")
        if self.swae.latent_dim != self.d_model:
            raise ValueError(
                f"SWAE latent_dim {self.swae.latent_dim} must equal d_model {self.d_model} "
                "(patch tokens are the SWAE latents)"
            )
        if self.history < 2 or self.n_layers < 1:
            raise ValueError("history must be >= 2 and n_layers >= 1")

    @property
    def n_tokens(self) -> int:
        return 1 + 3 * self.history


def token_slots(ordering: str, history: int) -> tuple[slice, slice, slice]:
    """Sequence positions of the (patch, action, pose) tokens, steps oldest first, as slices.
    Position 0 is ctx."""
    t = history
    if ordering == "sequential":
        return slice(1, 1 + t), slice(1 + t, 1 + 2 * t), slice(1 + 2 * t, 1 + 3 * t)
    if ordering == "interleaved":
        return slice(1, 1 + 3 * t, 3), slice(2, 1 + 3 * t, 3), slice(3, 1 + 3 * t, 3)
    raise ValueError(f"ordering must be one of {ORDERINGS}, got {ordering!r}")


def token_order(ordering: str, history: int = HISTORY) -> list[tuple[str, int]]:
    """The documented token order: ``[("ctx", -1), ("patch", 0), ...]`` (kind, step)."""
    order: list[tuple[str, int] | None] = [None] * (1 + 3 * history)
    order[0] = ("ctx", -1)
    for kind, sl in zip(("patch", "action", "pose"), token_slots(ordering, history)):
        for step, pos in enumerate(range(sl.start, sl.stop, sl.step or 1)):
            order[pos] = (kind, step)
    return order  # type: ignore[return-value]


def stats_tensor(stats: dict[str, Any] | None, key: str, size: int) -> Tensor:
    """``stats[key]`` as a float32 (size,) tensor (ones if absent); rejects wrong sizes / non-finite."""
    if stats is None or key not in stats or stats[key] is None:
        return torch.ones(size)
    t = torch.as_tensor(stats[key], dtype=torch.float32).reshape(-1).clone()
    if t.numel() != size or not torch.isfinite(t).all():
        raise ValueError(f"stats[{key!r}] must be {size} finite numbers, got {stats[key]!r}")
    return t


class VertiCoder(nn.Module):
    """The pretext transformer. ``encode(patches, deltas, actions) -> ctx (B, d)``; ``loss(batch)``.

    ``swae``: a pretrained :class:`SWAE` (copied in and frozen: requires_grad False, always in eval
    mode). ``stats``: the dataset's normalisation statistics; only ``delta_scale`` (6,) is used.
    """

    def __init__(
        self,
        config: VertiCoderConfig | None = None,
        swae: SWAE | None = None,
        stats: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.config = cfg = config or VertiCoderConfig()
        if swae is not None and swae.config.to_dict() != cfg.swae.to_dict():
            raise ValueError(
                f"the SWAE's config {swae.config.to_dict()} differs from VertiCoderConfig.swae "
                f"{cfg.swae.to_dict()}"
            )
        self.swae = copy.deepcopy(swae) if swae is not None else SWAE(cfg.swae)
        self.swae.requires_grad_(False)
        self.swae.eval()
        d = cfg.d_model
        self.action_tok = nn.Linear(2, d)
        self.pose_tok = nn.Linear(6, d)
        self.ctx_token = nn.Parameter(torch.randn(d) * 0.02)
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(cfg.n_tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, cfg.d_ff, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.next_patch_head = nn.Linear(d, d)
        self.recon_head = nn.Linear(d, d)
        self.register_buffer("delta_scale", stats_tensor(stats, "delta_scale", 6))
        self.slots = token_slots(cfg.ordering, cfg.history)

    # -- bookkeeping --------------------------------------------------------------------------
    def train(self, mode: bool = True) -> VertiCoder:
        super().train(mode)
        self.swae.eval()  # the SWAE is frozen: BatchNorm statistics must not move
        return self

    def set_stats(self, stats: dict[str, Any]) -> None:
        self.delta_scale.copy_(stats_tensor(stats, "delta_scale", 6))

    def stats(self) -> dict[str, list[float]]:
        return {"delta_scale": self.delta_scale.tolist()}

    def arch(self) -> dict[str, Any]:
        return {"kind": "verticoder", "backbone": self.config.to_dict()}

    def learnable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def without_swae(self) -> nn.Module:
        """A shallow view of this backbone without its frozen SWAE: the same parameters and buffers
        (loading into it loads into this model), for checkpoints that reference the shipped SWAE
        instead of storing it again."""
        view = copy.copy(self)  # shallow: same parameters, its own submodule table
        view._modules = {k: v for k, v in self._modules.items() if k != "swae"}
        return view

    # -- inputs -------------------------------------------------------------------------------
    def check_window(self, patches: Tensor | None, deltas: Tensor, actions: Tensor) -> int:
        """Validate a batch of windows; returns the batch size B."""
        t = self.config.history
        for name, x, tail in (("deltas", deltas, (t, 6)), ("actions", actions, (t, 2))):
            if not isinstance(x, Tensor) or x.ndim != 3 or tuple(x.shape[1:]) != tail:
                shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
                raise ValueError(f"{name} must have shape (B, {tail[0]}, {tail[1]}), got {shape}")
        b = deltas.shape[0]
        if actions.shape[0] != b:
            raise ValueError(f"deltas batch {b} != actions batch {actions.shape[0]}")
        if patches is not None:
            ps = tuple(self.config.swae.patch_shape)
            if not isinstance(patches, Tensor) or tuple(patches.shape) != (b, t, *ps):
                shape = tuple(patches.shape) if isinstance(patches, Tensor) else type(patches).__name__
                raise ValueError(f"patches must have shape ({b}, {t}, {ps[0]}, {ps[1]}), got {shape}")
        return b

    def normalise_deltas(self, deltas: Tensor) -> Tensor:
        """Physical (..., T, 6) deltas -> model units, oldest step zeroed (see module docstring)."""
        nd = deltas / self.delta_scale.clamp_min(DELTA_SCALE_MIN)
        return torch.cat([torch.zeros_like(nd[..., :1, :]), nd[..., 1:, :]], dim=-2)

    def embed(
        self,
        patch_latents: Tensor,
        deltas: Tensor,
        actions: Tensor,
        obs_mask: Tensor | None = None,
        mask_last_action: bool = False,
    ) -> tuple[Tensor, Tensor]:
        """Token sequence (B, 1 + 3T, d) with masking and positions applied, and the clean
        (unmasked, position-free) tokens (B, 1 + 3T, d) used as reconstruction targets.
        ``obs_mask`` (B, 1 + 3T) bool marks masked positions (position 0, ctx, is never masked)."""
        b = deltas.shape[0]
        d = self.config.d_model
        clean = patch_latents.new_empty(b, self.config.n_tokens, d)
        clean[:, 0] = self.ctx_token
        ps, as_, ds = self.slots
        clean[:, ps] = patch_latents
        clean[:, as_] = self.action_tok(actions)
        clean[:, ds] = self.pose_tok(self.normalise_deltas(deltas))
        mask = obs_mask
        if mask_last_action:
            last = torch.zeros(b, self.config.n_tokens, dtype=torch.bool, device=deltas.device)
            last[:, range(as_.start, as_.stop, as_.step or 1)[-1]] = True
            mask = last if mask is None else (mask | last)
        x = clean
        if mask is not None:
            x = torch.where(mask[..., None], self.mask_token.to(clean.dtype), clean)
        return x + self.pos_embed, clean

    def random_mask(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        """(B, 1 + 3T) bool: exactly round(mask_ratio * 3T) observation positions per row."""
        n_obs = 3 * self.config.history
        n_mask = int(round(self.config.mask_ratio * n_obs))
        noise = torch.rand(batch, n_obs, device=device)
        ranks = noise.argsort(dim=1).argsort(dim=1)
        obs = ranks < n_mask
        return torch.cat([torch.zeros(batch, 1, dtype=torch.bool, device=device), obs], dim=1)

    def transformer(self, x: Tensor) -> Tensor:
        """(B, L, d) -> (B, L, d): the encoder stack and the final LayerNorm."""
        return self.norm(self.encoder(x))

    def encode(
        self, patches: Tensor, deltas: Tensor, actions: Tensor, mask_last_action: bool = False
    ) -> Tensor:
        """Windows -> ctx (B, d). ``patches`` (B, T, 40, 40) model units, ``deltas`` (B, T, 6)
        physical body-frame deltas, ``actions`` (B, T, 2). ``mask_last_action`` hides a_t (IKD/BC)."""
        self.check_window(patches, deltas, actions)
        return self._ctx(self.swae.encode(patches), deltas, actions, mask_last_action)

    def encode_latents(
        self, patch_latents: Tensor, deltas: Tensor, actions: Tensor, mask_last_action: bool = False
    ) -> Tensor:
        """:meth:`encode` from the SWAE latents (B, T, d) of the patches, e.g. precomputed once per
        distinct patch for training (the SWAE is frozen and in eval mode: the same function)."""
        b = self.check_window(None, deltas, actions)
        self.check_latents(patch_latents, b)
        return self._ctx(patch_latents, deltas, actions, mask_last_action)

    def _ctx(self, lat: Tensor, deltas: Tensor, actions: Tensor, mask_last_action: bool) -> Tensor:
        x, _ = self.embed(lat, deltas, actions, mask_last_action=mask_last_action)
        return self.transformer(x)[:, 0]

    def forward(self, patches: Tensor, deltas: Tensor, actions: Tensor) -> Tensor:
        return self.encode(patches, deltas, actions)

    def check_latents(self, patch_latents: Tensor, batch: int) -> None:
        """ValueError unless ``patch_latents`` is (batch, T, d)."""
        want = (batch, self.config.history, self.config.d_model)
        if not isinstance(patch_latents, Tensor) or tuple(patch_latents.shape) != want:
            shape = tuple(patch_latents.shape) if isinstance(patch_latents, Tensor) else type(patch_latents)
            raise ValueError(f"patch_latents must have shape {want}, got {shape}")

    def window_latents(self, batch: dict[str, Tensor]) -> tuple[Tensor, int]:
        """(SWAE latents (B, T, d) of a batch's window patches, B): ``batch["patch_latents"]`` when the
        batch carries them precomputed, else the frozen SWAE's encoding of ``batch["patches"]``."""
        deltas, actions = batch.get("deltas"), batch.get("actions")
        if "patch_latents" in batch:
            b = self.check_window(None, deltas, actions)
            self.check_latents(batch["patch_latents"], b)
            return batch["patch_latents"], b
        if "patches" not in batch:
            raise ValueError("the batch needs 'patches' (or precomputed 'patch_latents')")
        b = self.check_window(batch["patches"], deltas, actions)
        with torch.no_grad():
            return self.swae.encode(batch["patches"]), b

    # -- pretext ------------------------------------------------------------------------------
    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Pretext loss on a WindowDataset batch (keys patches, deltas, actions, next_patch; or
        precomputed SWAE latents patch_latents (B, T, d) and next_latent (B, d) instead of patches)."""
        for k in ("deltas", "actions"):
            if k not in batch:
                raise ValueError(f"VertiCoder.loss needs batch[{k!r}]")
        if "next_latent" not in batch and "next_patch" not in batch:
            raise ValueError("VertiCoder.loss needs batch['next_patch'] (or a precomputed 'next_latent')")
        deltas, actions = batch["deltas"], batch["actions"]
        lat, b = self.window_latents(batch)
        if "next_latent" in batch:
            target_next = batch["next_latent"]
        else:
            with torch.no_grad():
                target_next = self.swae.encode(batch["next_patch"])
        mask = self.random_mask(b, device=deltas.device)
        x, clean = self.embed(lat, deltas, actions, obs_mask=mask)
        out = self.transformer(x)
        next_loss = F.mse_loss(self.next_patch_head(out[:, 0]), target_next)
        if mask.any():
            rec_loss = F.mse_loss(self.recon_head(out[mask]), clean[mask].detach())
        else:
            rec_loss = out.new_zeros(())
        total = next_loss + self.config.recon_weight * rec_loss
        return total, {
            "loss": float(total.detach()),
            "next_patch": float(next_loss.detach()),
            "recon": float(rec_loss.detach()),
            "masked_fraction": float(mask[:, 1:].float().mean()),
        }
