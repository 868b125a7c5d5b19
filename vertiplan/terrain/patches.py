"""Batched, heading-aligned terrain patches under robot poses (the hot path of every model rollout).

A patch is the 2.5D map resampled on a body-aligned grid centred on the robot:
``length`` (0.8 m) along the heading x ``width`` (0.32 m) across, ``shape`` (40, 40) samples, heights
relative to the pose's z, clipped to +-0.5 m and divided by 0.5, so values lie in [-1, 1].
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vertiplan.checks import check_type
from vertiplan.terrain.grid import MapGrid, local_bounds, local_points
from vertiplan.types import ElevationMap

__all__ = ["extract_patches", "PATCH_LENGTH", "PATCH_WIDTH", "PATCH_SHAPE", "CLIP"]

PATCH_LENGTH = 0.8
"""Patch extent along the heading, metres."""
PATCH_WIDTH = 0.32
"""Patch extent across the heading, metres."""
PATCH_SHAPE = (40, 40)
"""(along heading, across) sample counts."""
CLIP = 0.5
"""Relative heights are clipped to +-CLIP metres, then divided by CLIP."""

# Poses per grid_sample call on the CPU: keeps the (chunk, 40, 40, 2) sampling grid (6.5 MB) and the
# chunk's output in cache and reuses the allocations, instead of page-faulting and streaming ~400 MB
# per call for 1024 x 20 poses; with one thread 512 was the fastest of 512, 2048, 8192 and one
# chunk when measured with benchmarks/patches.py. With T threads a chunk holds 512 * T poses. CUDA
# runs in one chunk.
_CHUNK = 512


@lru_cache(maxsize=32)
def _body_offsets(
    length: float, width: float, shape: tuple[int, int], device: torch.device, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """Body-frame sample coordinates: a (n_i,) along x (rear -> front), b (n_j,) along y (right ->
    left), at the centres of the n_i x n_j cells that tile the footprint rectangle."""
    ni, nj = shape
    a = (torch.arange(ni, dtype=torch.float64) + 0.5) * (length / ni) - 0.5 * length
    b = (torch.arange(nj, dtype=torch.float64) + 0.5) * (width / nj) - 0.5 * width
    return a.to(device=device, dtype=dtype), b.to(device=device, dtype=dtype)


def _check_params(length: float, width: float, shape: Any) -> tuple[float, float, tuple[int, int]]:
    length, width = float(length), float(width)
    for name, v in (("length", length), ("width", width)):
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f"{name} must be a finite positive number of metres, got {v!r}")
    try:
        ni, nj = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be two positive ints (along, across), got {shape!r}") from None
    if ni < 1 or nj < 1 or (ni, nj) != tuple(shape):
        raise ValueError(f"shape must be two positive ints (along, across), got {shape!r}")
    return length, width, (ni, nj)


def extract_patches(
    map: ElevationMap | MapGrid,
    poses: Tensor | np.ndarray,
    *,
    length: float = PATCH_LENGTH,
    width: float = PATCH_WIDTH,
    shape: tuple[int, int] = PATCH_SHAPE,
    out: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Heading-aligned height patches under ``poses``, in one batched call.

    Args:
        map: an ElevationMap (its :class:`MapGrid` is built once per device and cached) or a MapGrid.
        poses: (..., 6) = (x, y, z, roll, pitch, yaw), metres / radians; tensor or array.
        length: patch extent along the heading, metres. width: across, metres.
        shape: (n_i, n_j) samples along / across.
        out: optional preallocated (patches, valid) to write into, shaped and placed like the result
            (float32 / bool, contiguous, on the grid's device); lets a rollout loop reuse its buffers.

    Returns:
        patches: (..., n_i, n_j) float32 tensor. ``patches[..., i, j]`` samples body-frame point
            ``x_b = -length/2 + (i + 0.5) length / n_i`` (rear -> front) and
            ``y_b = -width/2 + (j + 0.5) width / n_j`` (robot's right -> left), i.e. the centres of
            the cells tiling the footprint. Value = clip(h - z, -0.5, 0.5) / 0.5 with h the bilinear
            map height there (:func:`vertiplan.terrain.height_at`).
        valid: (...) bool tensor, False when any sample is off the map (outside the outer cell
            edges) or touches an unknown cell (some cell of its bilinear stencil was NaN).

    Policy: only (x, y, z, yaw) are used. The crop is a yaw-aligned window of the 2.5D map seen from
    above: roll and pitch do not tilt it (same as the public VertiCoder pipeline). Unknown cells carry
    their nearest-known fill (:class:`MapGrid`); off-map samples take the nearest edge cell's height.
    Such patches still hold finite numbers, but ``valid`` flags them.

    Not differentiable: computed under ``torch.no_grad()`` (poses may require grad; no graph is
    kept).

    Device: a tensor ``poses`` with an ElevationMap runs on the tensor's device; with a MapGrid the
    poses go to the grid's device. Arrays run on the CPU (or the MapGrid's device).

    Raises:
        ValueError: poses' last dim is not 6, poses contain NaN/inf, bad length/width/shape, or an
            ``out`` of the wrong shape, dtype or device.
    """
    length, width, shape = _check_params(length, width, shape)
    check_type(map, (ElevationMap, MapGrid), "map")
    if isinstance(poses, Tensor):
        grid = MapGrid.from_map(map, poses.device) if isinstance(map, ElevationMap) else map
        p = poses.to(grid.device)
        if not p.is_floating_point():
            p = p.to(torch.float64)
    else:
        grid = MapGrid.from_map(map, "cpu") if isinstance(map, ElevationMap) else map
        p = torch.as_tensor(np.asarray(poses, dtype=np.float64), device=grid.device)
    if p.ndim < 1 or p.shape[-1] != 6:
        raise ValueError(f"poses must have shape (..., 6), got {tuple(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError("poses contain non-finite values (NaN or inf)")

    batch = p.shape[:-1]
    p = p.reshape(-1, 6)
    n = p.shape[0]
    ni, nj = shape
    if out is None:
        res_p = torch.empty((*batch, ni, nj), dtype=torch.float32, device=grid.device)
        res_v = torch.empty(batch, dtype=torch.bool, device=grid.device)
    else:
        res_p, res_v = _check_out(out, (*batch, ni, nj), grid.device)
    if n == 0:
        return res_p, res_v
    out_p, valid = res_p.view(n, ni, nj), res_v.view(n)
    # ~_CHUNK poses per thread per call: each thread's share stays cache-sized, and fewer parallel
    # regions mean less waiting for descheduled threads on a busy machine.
    chunk = _CHUNK * max(1, torch.get_num_threads()) if grid.device.type == "cpu" else n
    # Patches are model inputs, not differentiated through (in-place writes into the buffers).
    with torch.no_grad():
        rows, cols, z = _pose_terms(grid, p, length, width, shape, valid)
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            _sample_chunk(grid, rows[s:e], cols[s:e], z[s:e], out_p[s:e], valid[s:e])
    return res_p, res_v


def _check_out(out: Any, shape: tuple[int, ...], device: torch.device) -> tuple[Tensor, Tensor]:
    try:
        op, ov = out
    except (TypeError, ValueError):
        raise ValueError("out must be a (patches, valid) pair of tensors") from None
    checks = (("patches", op, torch.float32, shape), ("valid", ov, torch.bool, shape[:-2]))
    for name, t, dtype, want in checks:
        if not isinstance(t, Tensor) or t.dtype != dtype or tuple(t.shape) != tuple(want):
            got = f"{t.dtype} {tuple(t.shape)}" if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"out {name} must be a {dtype} tensor of shape {tuple(want)}, got {got}")
        if t.device != device or not t.is_contiguous():
            raise ValueError(f"out {name} must be contiguous on {device}, got {t.device}")
    return op, ov


def _pose_terms(
    grid: MapGrid, p: Tensor, length: float, width: float, shape: tuple[int, int], valid: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-pose work, done once for the whole batch (the chunk loop then runs only big kernels).

    Returns float32 row terms (n, 2, ni), column terms (n, 2, nj) of the normalised sampling grid and
    z (n, 1, 1); writes the off-map test into ``valid`` (n,)."""
    nx, ny = grid.shape
    res = grid.resolution
    a, b = _body_offsets(length, width, shape, grid.device, p.dtype)
    c, s = torch.cos(p[:, 5]), torch.sin(p[:, 5])

    # grid_sample(align_corners=True) puts normalised -1 / +1 on the first / last cell centre, so the
    # normalised coordinate of world x is kx * (x - x_first_centre) - 1, kx = 2 / (res * (nx - 1)).
    # Sample (a_i, b_j) of a pose lies at xy + R(yaw) (a_i, b_j), an affine map of (a, b, 1):
    # theta (n, 2, 3), rows = normalised (W, H) = (map iy, map ix) coordinates as grid_sample wants,
    # columns = coefficients of a, b and 1. Computed in the poses' dtype, then float32.
    kx = 2.0 / (res * (nx - 1))
    ky = 2.0 / (res * (ny - 1))
    # offsets from the map origin (float64 where needed), so a map far from 0 crops as precisely
    xy = local_points(grid, p[:, :2])
    theta = torch.stack(
        [
            torch.stack([ky * s, ky * c, ky * (xy[:, 1] - 0.5 * res) - 1.0], -1),
            torch.stack([kx * c, -kx * s, kx * (xy[:, 0] - 0.5 * res) - 1.0], -1),
        ],
        -2,
    )
    rows = (theta[:, :, None, 2] + theta[:, :, None, 0] * a).to(torch.float32)
    cols = (theta[:, :, None, 1] * b).to(torch.float32)
    z = p[:, 2].to(torch.float32)[:, None, None]

    # Off-map: the samples' convex hull is the rectangle of the 4 corner samples and the map is an
    # axis-aligned box, so checking those 4 (in the poses' dtype) is exact.
    ca = a[[0, -1, 0, -1]]
    cb = b[[0, 0, -1, -1]]
    cx = xy[:, 0:1] + c[:, None] * ca - s[:, None] * cb
    cy = xy[:, 1:2] + s[:, None] * ca + c[:, None] * cb
    x0, x1, y0, y1 = local_bounds(grid)
    valid.copy_(((cx >= x0) & (cx <= x1) & (cy >= y0) & (cy <= y1)).all(-1))
    return rows, cols, z


def _sample_chunk(grid: MapGrid, rows: Tensor, cols: Tensor, z: Tensor, out: Tensor, valid: Tensor) -> None:
    """Sample one chunk: patches into ``out`` (n, ni, nj); the unknown-cell test and-ed into ``valid``."""
    n, ni, nj = out.shape
    nx, ny = grid.shape
    # The grid is written planar (n, 2, ni, nj) by one broadcast add of the row and column terms;
    # grid_sample reads the permuted view (n, ni, nj, 2) without a copy. Cheaper than adds into an
    # interleaved (..., 2) layout, and unlike a GEMM it needs no BLAS thread pool.
    planar = torch.empty((n, 2, ni, nj), dtype=torch.float32, device=out.device)
    torch.add(rows[..., None], cols[:, :, None, :], out=planar)
    g = planar.permute(0, 2, 3, 1)

    # Expanding the single map over the batch costs no copy, and lets the CPU kernel parallelise
    # over poses (it splits work along the batch dimension).
    img = grid.heights[None, None].expand(n, 1, nx, ny)
    h = F.grid_sample(img, g, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]
    # The subtraction writes straight into the caller's buffer (no extra copy of the output).
    torch.sub(h, z, out=out).clamp_(-CLIP, CLIP).mul_(1.0 / CLIP)

    if not grid.all_known:
        # quad_known[i, j] covers centre indices u in [i, i+1] x [j, j+1]. With align_corners=False
        # on its (nx-1, ny-1) grid, the same normalised coordinate lands on pixel u - 0.5, so
        # nearest sampling returns quad floor(u) (clamped to the edge quads, as the bilinear stencil).
        q = grid.quad_known[None, None].expand(n, 1, nx - 1, ny - 1)
        kq = F.grid_sample(q, g, mode="nearest", padding_mode="border", align_corners=False)
        valid &= kq.reshape(n, -1).amin(-1) > 0.5
