"""Torch-side elevation grid and batched map queries (height, normal, slope, inside, known).

:class:`MapGrid` is an :class:`~vertiplan.types.ElevationMap` moved to a torch device once, with its
unknown (NaN) cells filled, so every batched query (patch extraction, height look-ups in costs and
kinematic models) runs without touching numpy.

Conventions: ``heights[ix, iy]`` is the height of the cell whose centre is
``origin + (i + 0.5) * resolution``. Heights between cell centres are bilinear; outside the square of
cell centres the value of the nearest edge cell is used (clamped, i.e. constant extension), also off
the map.

NaN fill rule: each unknown cell takes the height of the nearest known cell (Euclidean distance between
cell centres, ties broken by ``scipy.ndimage.distance_transform_edt``). The ``known`` mask records which
cells were measured. A query point is *known* when it is inside the map and every cell of its bilinear
stencil (the 2 x 2 cells around it, clamped at the edges) is known, so a known value never mixes in a
filled cell.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from vertiplan.checks import check_type
from vertiplan.types import ElevationMap

__all__ = [
    "MapGrid",
    "Workspace",
    "bilinear_local",
    "local_xy",
    "scratch",
    "into",
    "as_grid",
    "height_at",
    "surface_normal",
    "slope_at",
    "inside",
    "known_at",
]


def _canonical_device(device: Any) -> torch.device:
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", torch.cuda.current_device())
    return dev


def fill_unknown(heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nx, ny) heights with NaN -> (filled float32 heights, known bool mask).

    Each NaN cell gets the value of its nearest known cell (Euclidean, in cells)."""
    h = np.asarray(heights, dtype=np.float32)
    known = np.isfinite(h)
    if known.all():
        return h.copy(), known
    if not known.any():
        raise ValueError("heights has no known cell to fill the unknown ones from")
    # distance_transform_edt measures the distance to the nearest zero; indices point at that zero,
    # i.e. at the nearest known cell.
    _, (ix, iy) = ndimage.distance_transform_edt(~known, return_indices=True)
    return h[ix, iy].astype(np.float32), known


# One MapGrid per (map object, device). Keyed weakly on the map so that a dropped map frees its grid;
# ElevationMap is frozen with a read-only heights array, so a cached grid cannot go stale.
_CACHE: weakref.WeakKeyDictionary[ElevationMap, dict[torch.device, MapGrid]] = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class MapGrid:
    """An elevation map on a torch device, NaN-free, ready for batched queries.

    Attributes:
        heights: (nx, ny) float32 tensor, metres, unknown cells filled (module docstring rule).
        known: (nx, ny) bool tensor, True where the source map had a measured (non-NaN) height.
        resolution: cell size, metres.
        origin: (x, y) of the map's lower outer corner, metres.
        all_known: True when the source map had no NaN (lets queries skip the known-mask work).
        quad_known: (nx - 1, ny - 1) float32 tensor; 1 where all four cells of the bilinear stencil
            with lower corner (i, j) are known. Used by the batched validity checks.

    Build with :meth:`from_map`; repeated calls with the same map object and device return the same
    cached instance.
    """

    heights: Tensor
    known: Tensor
    resolution: float
    origin: tuple[float, float]
    all_known: bool
    quad_known: Tensor

    @classmethod
    def from_map(cls, m: ElevationMap | MapGrid, device: Any = "cpu") -> MapGrid:
        """Grid of ``m`` on ``device`` (cached per map object and device)."""
        dev = _canonical_device(device)
        if isinstance(m, MapGrid):
            return m.to(dev)
        check_type(m, (ElevationMap, MapGrid), "map")
        per_map = _CACHE.get(m)
        if per_map is None:
            per_map = {}
            _CACHE[m] = per_map
        grid = per_map.get(dev)
        if grid is None:
            cpu = per_map.get(torch.device("cpu"))
            grid = cpu.to(dev) if cpu is not None else cls._build(m, dev)
            per_map[dev] = grid
        return grid

    @classmethod
    def _build(cls, m: ElevationMap, dev: torch.device) -> MapGrid:
        filled, known = fill_unknown(m.heights)
        quad = known[:-1, :-1] & known[1:, :-1] & known[:-1, 1:] & known[1:, 1:]
        return cls(
            heights=torch.from_numpy(filled).to(dev),
            known=torch.from_numpy(known).to(dev),
            resolution=float(m.resolution),
            origin=(float(m.origin[0]), float(m.origin[1])),
            all_known=bool(known.all()),
            quad_known=torch.from_numpy(quad.astype(np.float32)).to(dev),
        )

    def to(self, device: Any) -> MapGrid:
        """This grid on another device (self if already there)."""
        dev = _canonical_device(device)
        if self.device == dev:
            return self
        return MapGrid(
            heights=self.heights.to(dev),
            known=self.known.to(dev),
            resolution=self.resolution,
            origin=self.origin,
            all_known=self.all_known,
            quad_known=self.quad_known.to(dev),
        )

    @property
    def device(self) -> torch.device:
        return self.heights.device

    @property
    def shape(self) -> tuple[int, int]:
        """(nx, ny) cell counts."""
        return int(self.heights.shape[0]), int(self.heights.shape[1])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the outer cell edges, metres."""
        nx, ny = self.shape
        ox, oy = self.origin
        return ox, ox + nx * self.resolution, oy, oy + ny * self.resolution

    def __repr__(self) -> str:
        nx, ny = self.shape
        return (
            f"MapGrid({nx}x{ny} cells @ {self.resolution:g} m, origin={self.origin}, "
            f"device={self.device}, all_known={self.all_known})"
        )


def as_grid(m: ElevationMap | MapGrid, device: Any = None) -> MapGrid:
    """``m`` as a MapGrid; an ElevationMap goes to ``device`` (default CPU), a MapGrid stays put
    unless ``device`` is given."""
    if isinstance(m, MapGrid):
        return m if device is None else m.to(device)
    return MapGrid.from_map(m, "cpu" if device is None else device)


def _points(m: ElevationMap | MapGrid, xy: Any, name: str = "xy") -> tuple[MapGrid, Tensor, bool]:
    """Resolve (grid, xy tensor on the grid's device, whether the caller passed a non-tensor).

    A tensor with an ElevationMap uses the grid on the tensor's device; with a MapGrid the points are
    moved to the grid's device."""
    is_tensor = isinstance(xy, Tensor)
    if is_tensor:
        grid = MapGrid.from_map(m, xy.device) if isinstance(m, ElevationMap) else as_grid(m)
        pts = xy.to(grid.device)
        if not pts.is_floating_point():
            pts = pts.to(torch.float64)
    else:
        grid = as_grid(m)
        pts = torch.as_tensor(np.asarray(xy, dtype=np.float64), device=grid.device)
    if pts.ndim < 1 or pts.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (..., 2), got {tuple(pts.shape)}")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError(f"{name} contains non-finite values")
    return grid, local_points(grid, pts), not is_tensor


def local_points(grid: MapGrid, pts: Tensor) -> Tensor:
    """World points -> offsets from the map origin (metres), in ``pts``' dtype.

    Every query works on these offsets, so a map far from 0 (UTM / odometry frames: 5e5, 4e6) is
    queried as precisely as one at 0. The subtraction runs in float64 unless the origin is exactly
    representable in ``pts``' dtype (then it is exact there already, e.g. the planner's local frame
    with origin 0)."""
    ox, oy = grid.origin
    if ox == 0.0 and oy == 0.0:
        return pts
    exact = all(float(torch.tensor(o, dtype=pts.dtype)) == o for o in (ox, oy))
    if exact or pts.device.type == "mps":  # MPS has no float64
        return pts - torch.tensor([ox, oy], dtype=pts.dtype, device=pts.device)
    off = torch.tensor([ox, oy], dtype=torch.float64, device=pts.device)
    return (pts.to(torch.float64) - off).to(pts.dtype)


def local_xy(grid: MapGrid, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """World coordinates ``x``, ``y`` (same shape) -> offsets from the map origin, each as
    :func:`local_points` computes them (the same values; for callers that keep x and y in separate
    contiguous tensors)."""
    ox, oy = grid.origin
    if ox == 0.0 and oy == 0.0:
        return x, y
    exact = all(float(torch.tensor(o, dtype=x.dtype)) == o for o in (ox, oy))
    if exact or x.device.type == "mps":  # MPS has no float64
        return x - ox, y - oy
    return (x.to(torch.float64) - ox).to(x.dtype), (y.to(torch.float64) - oy).to(y.dtype)


def local_bounds(grid: MapGrid) -> tuple[float, float, float, float]:
    """The map's outer cell edges as offsets from its origin."""
    nx, ny = grid.shape
    return 0.0, nx * grid.resolution, 0.0, ny * grid.resolution


def _out(t: Tensor, as_numpy: bool) -> Tensor | np.ndarray:
    return t.cpu().numpy() if as_numpy else t


def _centre_index(grid: MapGrid, pts: Tensor) -> tuple[Tensor, Tensor]:
    """Continuous cell-centre indices (u along x, v along y), clamped to [0, n - 1], of points given
    as offsets from the map origin (:func:`local_points`)."""
    nx, ny = grid.shape
    res = grid.resolution
    u = (pts[..., 0] / res - 0.5).clamp(0.0, nx - 1)
    v = (pts[..., 1] / res - 0.5).clamp(0.0, ny - 1)
    return u, v


def _bilinear(grid: MapGrid, pts: Tensor) -> Tensor:
    """Bilinear height over cell centres, edge-clamped; result in ``pts``' dtype. ``pts`` are offsets
    from the map origin (:func:`local_points`)."""
    return bilinear_local(grid, pts[..., 0], pts[..., 1])[0]


class Workspace:
    """Named scratch tensors kept between calls, so a hot loop (a planner's every solve) allocates
    nothing: ``work.get(name, shape, dtype, device)`` returns the same tensor each time it is asked
    for the same name, shape, dtype and device (uninitialised the first time).

    A buffer is overwritten by the next call that asks for it: results living in one must be used
    (or copied) before the next query. Not thread-safe: one workspace per planner / model."""

    _MAX = 256  # buffers kept; beyond that (many shapes) the pool starts over

    def __init__(self) -> None:
        self._bufs: dict[tuple, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
        # inference-mode tensors cannot be written outside inference mode: one set per mode
        key = (name, tuple(shape), dtype, device, torch.is_inference_mode_enabled())
        buf = self._bufs.get(key)
        if buf is None:
            if len(self._bufs) >= self._MAX:
                self._bufs.clear()
            buf = self._bufs[key] = torch.empty(shape, dtype=dtype, device=device)
        return buf


def scratch(work: Workspace | None, *refs: Tensor) -> Any:
    """``buf(name, dtype=None, shape=None) -> Tensor | None``: a ``work`` buffer shaped / typed like
    ``refs[0]`` (unless given), or None (compute into a fresh tensor) when there is no workspace,
    ``refs[0]`` is small, or autograd is recording through ``refs`` (out= ops do not differentiate).
    Use with :func:`into`."""
    ref = refs[0]
    # small batches (e.g. the one plan MPPI scores after its update) allocate from malloc's small
    # bins for less than a buffer lookup costs in Python
    if work is None or ref.numel() < 512 or (torch.is_grad_enabled() and any(r.requires_grad for r in refs)):
        return lambda name, dtype=None, shape=None: None

    def buf(name: str, dtype: torch.dtype | None = None, shape: tuple[int, ...] | None = None) -> Tensor:
        return work.get(name, tuple(ref.shape) if shape is None else shape, dtype or ref.dtype, ref.device)

    return buf


def into(fn: Any, *args: Any, out: Tensor | None = None) -> Tensor:
    """``fn(*args, out=out)``, or ``fn(*args)`` when ``out`` is None (see :func:`scratch`)."""
    return fn(*args) if out is None else fn(*args, out=out)


def _stencil(
    grid: MapGrid, x: Tensor, y: Tensor, work: Workspace | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(fu, fv, i0, j0): the lower stencil cell (float, integer-valued) of local points ``x``, ``y``
    and the fractions towards the next cell centre, edge-clamped as :func:`_centre_index` (the same
    operations, into scratch buffers and in place)."""
    nx, ny = grid.shape
    res = grid.resolution
    buf = scratch(work, x, y)
    u = into(torch.div, x, res, out=buf("u")).sub_(0.5).clamp_(0.0, nx - 1)
    v = into(torch.div, y, res, out=buf("v")).sub_(0.5).clamp_(0.0, ny - 1)
    i0 = into(torch.floor, u, out=buf("i0")).clamp_(max=nx - 2)
    j0 = into(torch.floor, v, out=buf("j0")).clamp_(max=ny - 2)
    return u.sub_(i0), v.sub_(j0), i0, j0


def _flat_index(i0: Tensor, j0: Tensor, stride: int, cells: int, work: Workspace | None = None) -> Tensor:
    """Flat index ``i0 * stride + j0`` (1-D, int32 or int64) of integer-valued float cell indices
    into a grid of ``cells`` cells. Exact either way: computed in the float dtype while every index
    fits its mantissa (one cast instead of two casts and two int64 ops), in int64 otherwise."""
    if (i0.dtype == torch.float32 and cells <= 2**24) or (i0.dtype == torch.float64 and cells <= 2**31):
        buf = scratch(work, i0)
        f = into(torch.mul, i0, stride, out=buf(f"fidx{stride}")).add_(j0)
        out = buf(f"idx{stride}", torch.int32)
        return (f.to(torch.int32) if out is None else out.copy_(f)).view(-1)
    return (i0.long() * stride + j0.long()).reshape(-1)


def bilinear_local(
    grid: MapGrid, x: Tensor, y: Tensor, known_rows: slice | None = None, work: Workspace | None = None
) -> tuple[Tensor, Tensor | None]:
    """Bilinear heights (m) at local points (offsets from the map origin, metres) ``x``, ``y`` (same
    shape, contiguous) -> (heights of that shape in ``x``'s dtype, stencil_known). The arithmetic
    of :func:`height_at` without its input conversion and checks: the caller's points are finite
    and on the grid's device.

    ``known_rows`` (a slice of the first dimension): also return, for ``x[known_rows]``, whether all
    four cells of each point's bilinear stencil were measured (bool), from the same stencil index;
    None when not asked or when the map has no unknown cell. (:func:`known_at` is this and the
    point lying inside the map.) ``work``: scratch buffers to reuse (the results then live in them
    until the next query with the same workspace). Gathers with ``index_select``, one contiguous
    pass per stencil corner: several times faster than advanced indexing on CPU."""
    nx, ny = grid.shape
    fu, fv, i0, j0 = _stencil(grid, x, y, work)
    flat = grid.heights.reshape(-1)
    idx = _flat_index(i0, j0, ny, flat.numel(), work)
    buf = scratch(work, x, y)

    def corner(offset: int, name: str) -> Tensor:
        # flat[idx + offset] as a gather from the view flat[offset:]: no index arithmetic pass
        src = flat[offset:]
        if flat.dtype != x.dtype:
            return src.index_select(0, idx).view(x.shape).to(x.dtype)
        return into(torch.index_select, src, 0, idx, out=buf(name, shape=tuple(idx.shape))).view(x.shape)

    h00, h01, h10, h11 = corner(0, "h00"), corner(1, "h01"), corner(ny, "h10"), corner(ny + 1, "h11")
    # lerp(lerp(h00, h01, fv), lerp(h10, h11, fv), fu), in place (the gathered corners are ours)
    h = h00.lerp_(h01, fv).lerp_(h10.lerp_(h11, fv), fu)
    if known_rows is None or grid.all_known:
        return h, None
    i0k, j0k = i0[known_rows], j0[known_rows]
    kidx = _flat_index(i0k, j0k, ny - 1, flat.numel(), work)
    quad = grid.quad_known.reshape(-1).index_select(0, kidx)
    return h, quad.view(i0k.shape) > 0.5


def height_at(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Terrain height (m) at world points ``xy`` (..., 2) -> (...).

    Bilinear between cell centres, exact at cell centres, clamped to the edge cells off the map;
    unknown cells contribute their filled value (see :func:`known_at`). Tensor in -> tensor (in xy's
    float dtype) out; array in -> numpy float64 out."""
    grid, pts, np_out = _points(m, xy)
    return _out(_bilinear(grid, pts), np_out)


def _gradient(grid: MapGrid, pts: Tensor) -> tuple[Tensor, Tensor]:
    """Central-difference gradient (dh/dx, dh/dy) of the bilinear surface, step one cell.

    Points are first clamped to the square of cell centres, then the +-1-cell stencil is clamped
    to it too and divided by its true width, so the difference is one-sided at the edges and the
    gradient of a plane is exact everywhere."""
    nx, ny = grid.shape
    res = grid.resolution
    lo_x, lo_y = 0.5 * res, 0.5 * res  # pts are offsets from the origin (local_points)
    hi_x, hi_y = lo_x + (nx - 1) * res, lo_y + (ny - 1) * res
    x = pts[..., 0].clamp(lo_x, hi_x)
    y = pts[..., 1].clamp(lo_y, hi_y)
    xp, xm = (x + res).clamp(max=hi_x), (x - res).clamp(min=lo_x)
    yp, ym = (y + res).clamp(max=hi_y), (y - res).clamp(min=lo_y)
    stencil = torch.stack(
        [
            torch.stack([xp, y], -1),
            torch.stack([xm, y], -1),
            torch.stack([x, yp], -1),
            torch.stack([x, ym], -1),
        ],
        -2,
    )
    h = _bilinear(grid, stencil)
    gx = (h[..., 0] - h[..., 1]) / (xp - xm)
    gy = (h[..., 2] - h[..., 3]) / (yp - ym)
    return gx, gy


def surface_normal(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Upward unit surface normals (..., 3) at ``xy`` (..., 2), from central differences of the
    bilinear height (one cell either side; one-sided at the map edges). Off the map the normal of
    the nearest edge point is returned."""
    grid, pts, np_out = _points(m, xy)
    gx, gy = _gradient(grid, pts)
    n = torch.stack([-gx, -gy, torch.ones_like(gx)], -1)
    return _out(n / torch.linalg.vector_norm(n, dim=-1, keepdim=True), np_out)


def slope_at(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Terrain slope angle (rad, in [0, pi/2)) at ``xy`` (..., 2) -> (...): atan(|grad h|)."""
    grid, pts, np_out = _points(m, xy)
    gx, gy = _gradient(grid, pts)
    return _out(torch.atan(torch.hypot(gx, gy)), np_out)


def inside(m: ElevationMap | MapGrid, xy: Any, margin: float = 0.0) -> Tensor | np.ndarray:
    """Bool (...): ``xy`` (..., 2) lies within the map's outer cell edges shrunk by ``margin`` metres
    (closed interval; a negative margin grows the map)."""
    margin = float(margin)
    if not math.isfinite(margin):
        raise ValueError(f"margin must be finite, got {margin!r}")
    grid, pts, np_out = _points(m, xy)
    x0, x1, y0, y1 = local_bounds(grid)
    x, y = pts[..., 0], pts[..., 1]
    ok = (x >= x0 + margin) & (x <= x1 - margin) & (y >= y0 + margin) & (y <= y1 - margin)
    return _out(ok, np_out)


def known_at(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Bool (...): ``xy`` (..., 2) is inside the map and every cell of its bilinear stencil (the 2 x 2
    cells whose centres surround it, clamped at the edges) was measured, i.e. :func:`height_at` there
    uses no filled value."""
    grid, pts, np_out = _points(m, xy)
    x0, x1, y0, y1 = local_bounds(grid)
    x, y = pts[..., 0], pts[..., 1]
    ok = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    if not grid.all_known:
        nx, ny = grid.shape
        u, v = _centre_index(grid, pts)
        i0 = u.floor().clamp(max=nx - 2).long()
        j0 = v.floor().clamp(max=ny - 2).long()
        ok = ok & (grid.quad_known.reshape(-1)[i0 * (ny - 1) + j0] > 0.5)
    return _out(ok, np_out)
