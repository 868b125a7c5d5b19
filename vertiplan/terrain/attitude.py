"""Where a chassis sits on the terrain: z, roll and pitch of a robot resting on a map.

The heights under the four wheel contact points (+-wheelbase/2 along the heading, +-track/2 across)
give the slopes along and across the heading, s_x and s_y, hence the plane normal
n = (-s_x, -s_y, 1) / N (N = |(s_x, s_y, 1)|) in the heading frame, and
    pitch = -atan(s_x),  roll = atan2(s_y, sqrt(1 + s_x^2)),  z = mean wheel height + rest_height * N
which is the exact attitude of the chassis on a planar slope, with the chassis origin ``rest_height``
above the ground along the normal. :func:`rest_height_of` is the simulator's flat-ground rest height of
the chassis frame, ``robot.ground_clearance + robot.chassis_height / 2`` (0.11 m for the v4w; the
MuJoCo simulator reports 0.1100 m at rest on flat ground).
"""

from __future__ import annotations

import torch
from torch import Tensor

from vertiplan.terrain.grid import MapGrid, Workspace, bilinear_local, into, local_xy, scratch
from vertiplan.types import ElevationMap, RobotSpec

__all__ = ["rest_height_of", "terrain_attitude", "attitude_xy", "attitude_from_heights"]


_OFFSETS: dict[tuple, tuple[Tensor, Tensor]] = {}
"""(wheel x offsets, wheel y offsets) tensors per robot geometry, shape, dtype and device."""


def rest_height_of(robot: RobotSpec) -> float:
    """Height (m) of the chassis frame above flat ground at rest (what the simulator reports as z)."""
    return float(robot.ground_clearance + 0.5 * robot.chassis_height)


def terrain_attitude(
    grid: MapGrid | ElevationMap, xy: Tensor, yaw: Tensor, robot: RobotSpec, rest_height: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Chassis z, roll, pitch (each (...)) for a robot at ``xy`` (..., 2) heading ``yaw`` (...),
    resting on the plane through the terrain heights under its four wheel contact points."""
    if not bool(torch.isfinite(xy).all()):
        raise ValueError("xy contains non-finite values")
    # the grid's device, as height_at does (an ElevationMap's grid goes where the points are)
    g = MapGrid.from_map(grid, xy.device) if isinstance(grid, ElevationMap) else grid
    pts = xy.to(g.device)
    if not pts.is_floating_point():
        pts = pts.to(torch.float64)
    return attitude_xy(g, pts[..., 0], pts[..., 1], yaw.to(g.device), robot, rest_height)


def attitude_xy(
    grid: MapGrid,
    x: Tensor,
    y: Tensor,
    yaw: Tensor,
    robot: RobotSpec,
    rest_height: float,
    work: Workspace | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`terrain_attitude` for world ``x``, ``y``, ``yaw`` (same shape, finite, on the grid's
    device), the four wheel points in one (4, ...) batch and one bilinear pass; ``work``: scratch
    buffers to reuse (:class:`~vertiplan.terrain.grid.Workspace`; the results are fresh tensors)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    hl, ht = 0.5 * robot.wheelbase, 0.5 * robot.track
    # body-frame contact points: front-left, front-right, rear-left, rear-right
    shape = (4,) + (1,) * x.dim()
    key = (hl, ht, shape, x.dtype, x.device)
    if key not in _OFFSETS:
        if len(_OFFSETS) > 64:
            _OFFSETS.clear()
        with torch.inference_mode(False):  # normal tensors: later calls may run under autograd
            _OFFSETS[key] = (
                torch.tensor([hl, hl, -hl, -hl], dtype=x.dtype, device=x.device).view(shape),
                torch.tensor([ht, -ht, ht, -ht], dtype=x.dtype, device=x.device).view(shape),
            )
    bx, by = _OFFSETS[key]
    buf = scratch(work, x, y, yaw)
    shape4 = (4, *x.shape)
    tmp = into(torch.mul, s, by, out=buf("tmp", shape=shape4))
    wx = into(torch.mul, c, bx, out=buf("wx", shape=shape4)).add_(x).sub_(tmp)  # x + c bx - s by (commutes)
    wy = (
        into(torch.mul, s, bx, out=buf("wy", shape=shape4))
        .add_(y)
        .add_(into(torch.mul, c, by, out=buf("tmp", shape=shape4)))
    )
    h, _ = bilinear_local(grid, *local_xy(grid, wx, wy), work=work)  # (4, ...)
    return attitude_from_heights(h, robot, rest_height)


def attitude_from_heights(h: Tensor, robot: RobotSpec, rest_height: float) -> tuple[Tensor, Tensor, Tensor]:
    """Chassis z, roll, pitch (each (...)) from the terrain heights ``h`` (4, ...) (m) under the wheel
    contacts, front-left, front-right, rear-left, rear-right (module docstring)."""
    fl, fr, rl, rr = h
    s_x = ((fl + fr) - (rl + rr)) / (2.0 * robot.wheelbase)  # rise per metre along the heading
    s_y = ((fl + rl) - (fr + rr)) / (2.0 * robot.track)  # rise per metre towards the left
    sx2 = s_x * s_x
    norm = torch.sqrt(1.0 + sx2 + s_y * s_y)
    pitch = -torch.atan(s_x)  # nose up is negative pitch with R = Rz Ry Rx
    roll = torch.atan2(s_y, torch.sqrt(1.0 + sx2))  # left side up is positive roll
    z = h.mean(0) + rest_height * norm
    return z, roll, pitch
