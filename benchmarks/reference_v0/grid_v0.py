"""Frozen reference (commit 67187f5): the batched map queries of vertiplan/terrain/grid.py and
terrain_attitude of vertiplan/terrain/attitude.py, as the cost terms and the kinematic model used them.
MapGrid (the data) is shared with the live code."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vertiplan.terrain.grid import MapGrid, as_grid
from vertiplan.types import ElevationMap, RobotSpec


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
    return grid, _local(grid, pts), not is_tensor


def _local(grid: MapGrid, pts: Tensor) -> Tensor:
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


def _local_bounds(grid: MapGrid) -> tuple[float, float, float, float]:
    """The map's outer cell edges as offsets from its origin."""
    nx, ny = grid.shape
    return 0.0, nx * grid.resolution, 0.0, ny * grid.resolution


def _out(t: Tensor, as_numpy: bool) -> Tensor | np.ndarray:
    return t.cpu().numpy() if as_numpy else t


def _centre_index(grid: MapGrid, pts: Tensor) -> tuple[Tensor, Tensor]:
    """Continuous cell-centre indices (u along x, v along y), clamped to [0, n - 1], of points given
    as offsets from the map origin (:func:`_local`)."""
    nx, ny = grid.shape
    res = grid.resolution
    u = (pts[..., 0] / res - 0.5).clamp(0.0, nx - 1)
    v = (pts[..., 1] / res - 0.5).clamp(0.0, ny - 1)
    return u, v


def _bilinear(grid: MapGrid, pts: Tensor) -> Tensor:
    """Bilinear height over cell centres, edge-clamped; result in ``pts``' dtype. ``pts`` are offsets
    from the map origin (:func:`_local`)."""
    nx, ny = grid.shape
    u, v = _centre_index(grid, pts)
    i0 = u.floor().clamp(max=nx - 2)
    j0 = v.floor().clamp(max=ny - 2)
    fu = u - i0
    fv = v - j0
    flat = grid.heights.reshape(-1)
    idx = i0.long() * ny + j0.long()
    h00, h01 = flat[idx].to(pts.dtype), flat[idx + 1].to(pts.dtype)
    h10, h11 = flat[idx + ny].to(pts.dtype), flat[idx + ny + 1].to(pts.dtype)
    return torch.lerp(torch.lerp(h00, h01, fv), torch.lerp(h10, h11, fv), fu)


def height_at(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Terrain height (m) at world points ``xy`` (..., 2) -> (...).

    Bilinear between cell centres, exact at cell centres, clamped to the edge cells off the map;
    unknown cells contribute their filled value (see :func:`known_at`). Tensor in -> tensor (in xy's
    float dtype) out; array in -> numpy float64 out."""
    grid, pts, np_out = _points(m, xy)
    return _out(_bilinear(grid, pts), np_out)


def inside(m: ElevationMap | MapGrid, xy: Any, margin: float = 0.0) -> Tensor | np.ndarray:
    """Bool (...): ``xy`` (..., 2) lies within the map's outer cell edges shrunk by ``margin`` metres
    (closed interval; a negative margin grows the map)."""
    margin = float(margin)
    if not math.isfinite(margin):
        raise ValueError(f"margin must be finite, got {margin!r}")
    grid, pts, np_out = _points(m, xy)
    x0, x1, y0, y1 = _local_bounds(grid)
    x, y = pts[..., 0], pts[..., 1]
    ok = (x >= x0 + margin) & (x <= x1 - margin) & (y >= y0 + margin) & (y <= y1 - margin)
    return _out(ok, np_out)


def known_at(m: ElevationMap | MapGrid, xy: Any) -> Tensor | np.ndarray:
    """Bool (...): ``xy`` (..., 2) is inside the map and every cell of its bilinear stencil (the 2 x 2
    cells whose centres surround it, clamped at the edges) was measured, i.e. :func:`height_at` there
    uses no filled value."""
    grid, pts, np_out = _points(m, xy)
    x0, x1, y0, y1 = _local_bounds(grid)
    x, y = pts[..., 0], pts[..., 1]
    ok = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    if not grid.all_known:
        nx, ny = grid.shape
        u, v = _centre_index(grid, pts)
        i0 = u.floor().clamp(max=nx - 2).long()
        j0 = v.floor().clamp(max=ny - 2).long()
        ok = ok & (grid.quad_known.reshape(-1)[i0 * (ny - 1) + j0] > 0.5)
    return _out(ok, np_out)


def terrain_attitude(
    grid: MapGrid | ElevationMap, xy: Tensor, yaw: Tensor, robot: RobotSpec, rest_height: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Chassis z, roll, pitch (each (...)) for a robot at ``xy`` (..., 2) heading ``yaw`` (...),
    resting on the plane through the terrain heights under its four wheel contact points."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    hl, ht = 0.5 * robot.wheelbase, 0.5 * robot.track
    # body-frame contact points: front-left, front-right, rear-left, rear-right
    bx = torch.tensor([hl, hl, -hl, -hl], dtype=xy.dtype, device=xy.device)
    by = torch.tensor([ht, -ht, ht, -ht], dtype=xy.dtype, device=xy.device)
    wx = xy[..., 0:1] + c.unsqueeze(-1) * bx - s.unsqueeze(-1) * by
    wy = xy[..., 1:2] + s.unsqueeze(-1) * bx + c.unsqueeze(-1) * by
    h = height_at(grid, torch.stack([wx, wy], -1))  # (..., 4)
    fl, fr, rl, rr = h.unbind(-1)
    s_x = ((fl + fr) - (rl + rr)) / (2.0 * robot.wheelbase)  # rise per metre along the heading
    s_y = ((fl + rl) - (fr + rr)) / (2.0 * robot.track)  # rise per metre towards the left
    norm = torch.sqrt(1.0 + s_x * s_x + s_y * s_y)
    pitch = -torch.atan(s_x)  # nose up is negative pitch with R = Rz Ry Rx
    roll = torch.atan2(s_y, torch.sqrt(1.0 + s_x * s_x))  # left side up is positive roll
    z = h.mean(-1) + rest_height * norm
    return z, roll, pitch
