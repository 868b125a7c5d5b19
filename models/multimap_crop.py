"""Coarse terrain patches under poses on many maps in one batched call: the crop every multi-step
training loop (the latent rollout, the E2E / TAL / WM-VCT unrolled loss) takes each step's patch
from, each sample on its own episode's map."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from vertiplan.terrain import MapGrid
from vertiplan.terrain.patches import CLIP, PATCH_LENGTH, PATCH_WIDTH


class MultiMapCropper:
    """Coarse patches under poses on MANY maps in one batched call: ``crop(poses (B, 6), map_id (B,))``.

    The same function as :func:`vertiplan.terrain.extract_patches` (bilinear on cell centres, border
    clamp, heights relative to z, clipped to +-0.5 m / 0.5) -- tested against it -- but each pose
    reads its own map from a zero-padded (M, NX, NY) stack, so a training batch drawn from many
    episodes needs one gather per step instead of one call per terrain."""

    def __init__(
        self,
        grids: Sequence[MapGrid],
        shape: tuple[int, int],
        length: float = PATCH_LENGTH,
        width: float = PATCH_WIDTH,
    ) -> None:
        if not grids:
            raise ValueError("MultiMapCropper needs at least one map")
        nx = max(g.shape[0] for g in grids)
        ny = max(g.shape[1] for g in grids)
        self.heights = torch.zeros(len(grids), nx, ny, dtype=torch.float32)
        for i, g in enumerate(grids):
            self.heights[i, : g.shape[0], : g.shape[1]] = g.heights.cpu()
        self.flat = self.heights.reshape(-1)
        self.nx = torch.tensor([g.shape[0] for g in grids], dtype=torch.float64)
        self.ny = torch.tensor([g.shape[1] for g in grids], dtype=torch.float64)
        self.res = torch.tensor([g.resolution for g in grids], dtype=torch.float64)
        self.x0 = torch.tensor([g.origin[0] + 0.5 * g.resolution for g in grids], dtype=torch.float64)
        self.y0 = torch.tensor([g.origin[1] + 0.5 * g.resolution for g in grids], dtype=torch.float64)
        self.NX, self.NY = nx, ny
        self.shape = (int(shape[0]), int(shape[1]))
        self.length, self.width = float(length), float(width)
        self.a, self.b = self._offsets(self.shape, self.length, self.width)

    @staticmethod
    def _offsets(shape: tuple[int, int], length: float, width: float) -> tuple[Tensor, Tensor]:
        """Body-frame sample offsets (n_i,), (n_j,) along / across the heading (cell centres)."""
        ni, nj = shape
        a = (torch.arange(ni, dtype=torch.float64) + 0.5) * (length / ni) - 0.5 * length
        b = (torch.arange(nj, dtype=torch.float64) + 0.5) * (width / nj) - 0.5 * width
        return a, b

    def __call__(
        self,
        poses: Tensor,
        map_id: Tensor,
        *,
        length: float | None = None,
        width: float | None = None,
        shape: tuple[int, int] | None = None,
    ) -> Tensor:
        """(B, n_i, n_j) patches under ``poses`` (B, 6), pose b on map ``map_id[b]``. ``length`` /
        ``width`` (m) / ``shape`` override the cropper's own (as :func:`extract_patches`' keywords,
        e.g. TAL's world-aligned map window)."""
        p = poses.detach().double()
        m = map_id.long()
        c, s = torch.cos(p[:, 5])[:, None, None], torch.sin(p[:, 5])[:, None, None]
        if length is None and width is None and shape is None:
            a, b = self.a, self.b
        else:
            a, b = self._offsets(
                self.shape if shape is None else (int(shape[0]), int(shape[1])),
                self.length if length is None else float(length),
                self.width if width is None else float(width),
            )
        a, b = a[None, :, None], b[None, None, :]
        x = p[:, 0, None, None] + c * a - s * b  # (B, ni, nj)
        y = p[:, 1, None, None] + s * a + c * b
        nx, ny = self.nx[m][:, None, None], self.ny[m][:, None, None]
        res = self.res[m][:, None, None]
        u = ((x - self.x0[m][:, None, None]) / res).clamp(min=0.0).minimum(nx - 1)
        v = ((y - self.y0[m][:, None, None]) / res).clamp(min=0.0).minimum(ny - 1)
        i0 = u.floor().minimum(nx - 2).clamp(min=0)
        j0 = v.floor().minimum(ny - 2).clamp(min=0)
        fu, fv = (u - i0).float(), (v - j0).float()
        base = m[:, None, None] * (self.NX * self.NY) + i0.long() * self.NY + j0.long()
        f = self.flat
        h00, h10 = f[base], f[base + self.NY]
        h01, h11 = f[base + 1], f[base + self.NY + 1]
        h = (1 - fu) * ((1 - fv) * h00 + fv * h01) + fu * ((1 - fv) * h10 + fv * h11)
        return (h - p[:, 2, None, None].float()).clamp(-CLIP, CLIP) / CLIP
