"""Sliced-Wasserstein autoencoder (SWAE) for 40 x 40 terrain patches (VertiCoder's patch tokenizer).

Encoder: 5 x [Conv 3x3 stride 2 pad 1, BatchNorm, LeakyReLU] with 32/64/128/256/512 channels
(40 -> 20 -> 10 -> 5 -> 3 -> 2), flatten 2048 -> Linear -> latent (128). The decoder mirrors it with
transposed convolutions. Loss = reconstruction MSE + ``sw_weight`` * sliced-Wasserstein distance
between the batch's latents and samples of N(0, I) over ``n_projections`` random directions.

Patches are in the model units of :func:`vertiplan.terrain.extract_patches` (height relative to the
pose z, clipped to +-0.5 m and divided by 0.5, so values in [-1, 1]); no further normalisation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.checks import check_type
from vertiplan.models.config import ConfigDict

PATCH_SHAPE = (40, 40)


@dataclass
class SWAEConfig(ConfigDict):
    """Architecture of :class:`SWAE`; the defaults are the paper's."""

    latent_dim: int = 128
    channels: tuple[int, ...] = (32, 64, 128, 256, 512)
    patch_shape: tuple[int, int] = PATCH_SHAPE
    n_projections: int = 200
    sw_weight: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SWAEConfig:
        # SWAEConfig has no __post_init__: JSON's lists become the tuple fields here
        d = cls.known_fields(d)
        if "channels" in d:
            d["channels"] = tuple(int(c) for c in d["channels"])
        if "patch_shape" in d:
            d["patch_shape"] = tuple(int(c) for c in d["patch_shape"])
        return cls(**d)


def _conv_out(n: int) -> int:
    return (n + 2 - 3) // 2 + 1


def sliced_wasserstein(
    z: Tensor, n_projections: int = 200, generator: torch.Generator | None = None
) -> Tensor:
    """Sliced-Wasserstein-2 distance (squared, averaged) between samples ``z`` (B, D) and N(0, I)."""
    b, d = z.shape
    proj = torch.randn(d, n_projections, generator=generator, device=z.device, dtype=z.dtype)
    proj = proj / proj.norm(dim=0, keepdim=True)
    prior = torch.randn(b, d, generator=generator, device=z.device, dtype=z.dtype)
    zp = torch.sort(z @ proj, dim=0).values
    pp = torch.sort(prior @ proj, dim=0).values
    return ((zp - pp) ** 2).mean()


class SWAE(nn.Module):
    """Patch autoencoder. ``encode(patches (..., 40, 40)) -> (..., latent)``,
    ``decode(z (..., latent)) -> (..., 40, 40)``; ``loss(batch)`` for the training loop."""

    def __init__(self, config: SWAEConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or SWAEConfig()
        if len(config.channels) < 1:
            raise ValueError("SWAEConfig.channels must list at least one conv layer")
        sizes = [tuple(config.patch_shape)]
        enc: list[nn.Module] = []
        cin = 1
        for c in config.channels:
            enc += [nn.Conv2d(cin, c, 3, stride=2, padding=1), nn.BatchNorm2d(c), nn.LeakyReLU(0.2)]
            cin = c
            sizes.append((_conv_out(sizes[-1][0]), _conv_out(sizes[-1][1])))
        self.encoder_conv = nn.Sequential(*enc)
        self._bottleneck = (cin, *sizes[-1])
        flat = cin * sizes[-1][0] * sizes[-1][1]
        self.encoder_fc = nn.Linear(flat, config.latent_dim)
        self.decoder_fc = nn.Linear(config.latent_dim, flat)
        dec: list[nn.Module] = []
        chans = list(config.channels[::-1]) + [1]
        for i in range(len(config.channels)):
            # output_padding chosen so each transposed conv exactly inverts the encoder's size step.
            tgt, src = sizes[-2 - i], sizes[-1 - i]
            op = (tgt[0] - (2 * src[0] - 1), tgt[1] - (2 * src[1] - 1))
            dec.append(nn.ConvTranspose2d(chans[i], chans[i + 1], 3, stride=2, padding=1, output_padding=op))
            if i < len(config.channels) - 1:
                dec += [nn.BatchNorm2d(chans[i + 1]), nn.LeakyReLU(0.2)]
        self.decoder_conv = nn.Sequential(*dec)

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    def arch(self) -> dict[str, Any]:
        """Architecture dict for checkpoints (see :func:`vertiplan.models.heads.build_model`)."""
        return {"kind": "swae", "swae": self.config.to_dict()}

    def stats(self) -> dict[str, Any]:
        return {}

    def _check_patches(self, patches: Tensor) -> None:
        check_type(patches, Tensor, "patches")
        if patches.ndim < 2 or tuple(patches.shape[-2:]) != tuple(self.config.patch_shape):
            raise ValueError(
                f"patches must have shape (..., {self.config.patch_shape[0]}, {self.config.patch_shape[1]}), "
                f"got {tuple(patches.shape)}"
            )

    def encode(self, patches: Tensor) -> Tensor:
        """(..., 40, 40) patches (model units, [-1, 1]) -> (..., latent_dim) latents."""
        self._check_patches(patches)
        lead = patches.shape[:-2]
        x = patches.reshape(-1, 1, *patches.shape[-2:])
        z = self.encoder_fc(self.encoder_conv(x).flatten(1))
        return z.reshape(*lead, -1)

    def decode(self, z: Tensor) -> Tensor:
        """(..., latent_dim) latents -> (..., 40, 40) patches."""
        if z.shape[-1] != self.latent_dim:
            raise ValueError(f"latents must have last dim {self.latent_dim}, got {tuple(z.shape)}")
        lead = z.shape[:-1]
        x = self.decoder_fc(z.reshape(-1, self.latent_dim)).reshape(-1, *self._bottleneck)
        return self.decoder_conv(x).reshape(*lead, *self.config.patch_shape)

    def forward(self, patches: Tensor) -> tuple[Tensor, Tensor]:
        z = self.encode(patches)
        return self.decode(z), z

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Reconstruction MSE + sliced-Wasserstein regulariser on every patch of the batch
        (``batch["patches"]`` (B, T, 40, 40) or (B, 40, 40))."""
        if "patches" not in batch:
            raise ValueError("SWAE.loss needs batch['patches']")
        p = batch["patches"].reshape(-1, *self.config.patch_shape)
        rec, z = self(p)
        mse = F.mse_loss(rec, p)
        sw = sliced_wasserstein(z, self.config.n_projections)
        total = mse + self.config.sw_weight * sw
        return total, {"loss": float(total.detach()), "recon": float(mse.detach()), "sw": float(sw.detach())}

    def fused_encoder(self) -> nn.Module:
        """An inference-only copy of the encoder with each BatchNorm folded into its conv (the same
        function as ``encode`` in eval mode, fewer passes over memory). Call after loading weights."""
        return _FusedEncoder(self)


class _FusedEncoder(nn.Module):
    def __init__(self, swae: SWAE) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        mods = list(swae.encoder_conv)
        with torch.no_grad():
            for i in range(0, len(mods), 3):
                conv, bn, act = mods[i], mods[i + 1], mods[i + 2]
                assert isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                fused = nn.Conv2d(conv.in_channels, conv.out_channels, 3, stride=2, padding=1)
                fused.weight.copy_(conv.weight * scale[:, None, None, None])
                bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
                fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
                layers += [fused, nn.LeakyReLU(act.negative_slope)]
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(swae.encoder_fc.in_features, swae.encoder_fc.out_features)
        self.fc.load_state_dict(swae.encoder_fc.state_dict())
        self.patch_shape = tuple(swae.config.patch_shape)
        self.requires_grad_(False)
        self.eval()

    def forward(self, patches: Tensor) -> Tensor:
        lead = patches.shape[:-2]
        x = patches.reshape(-1, 1, *self.patch_shape)
        return self.fc(self.conv(x).flatten(1)).reshape(*lead, -1)
