"""Small pieces every model family (VertiCoder and its heads, E2E, TAL, WM-VCT) shares: the MLP
builder and the VertiCoder heads' MLP, the floor of the pose-delta normalisation and the PSNR of
reconstructed patches."""

from __future__ import annotations

import math
from collections.abc import Sequence

from torch import Tensor, nn

DELTA_SCALE_MIN = 1e-4
"""Pose-delta scale entries below this (a dimension that never moved in the data, e.g. dz on flat
ground) are raised to it, so that normalising by the scale never divides by zero."""


def mlp(
    sizes: Sequence[int], *, dropout: float = 0.0, norm: bool = True, always_dropout: bool = False
) -> nn.Sequential:
    """Linear -> [LayerNorm] -> LeakyReLU(0.01) -> [Dropout] between ``sizes``; a plain Linear at the end.

    A Dropout layer is added when ``dropout > 0`` or ``always_dropout`` (the VertiCoder heads always
    hold one, so that their state-dict indices, and with them their checkpoints, do not depend on
    the dropout rate)."""
    if len(sizes) < 2:
        raise ValueError(f"an MLP needs at least input and output sizes, got {list(sizes)}")
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(int(a), int(b)))
        if i < len(sizes) - 2:
            if norm:
                layers.append(nn.LayerNorm(int(b)))
            layers.append(nn.LeakyReLU(0.01))
            if dropout > 0 or always_dropout:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


def psnr(mse: float, value_range: float = 2.0) -> float:
    """Peak signal-to-noise ratio (dB), 10 log10(range^2 / MSE), of patches in [-1, 1] (range 2)."""
    return 10.0 * math.log10(value_range**2 / max(float(mse), 1e-12))


HEAD_HIDDEN = (64, 32, 16)


class MLPHead(nn.Module):
    """MLP ``in_dim -> hidden... -> out_dim`` with LayerNorm, LeakyReLU and dropout between layers."""

    def __init__(
        self, in_dim: int, out_dim: int, hidden: tuple[int, ...] = HEAD_HIDDEN, dropout: float = 0.1
    ) -> None:
        super().__init__()
        self.net = mlp([in_dim, *hidden, out_dim], dropout=dropout, always_dropout=True)
        self.in_dim, self.out_dim, self.hidden, self.dropout = in_dim, out_dim, tuple(hidden), dropout

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)
