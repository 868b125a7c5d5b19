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

from vertiplan.terrain.grid import MapGrid, height_at
from vertiplan.types import ElevationMap, RobotSpec

__all__ = ["rest_height_of", "terrain_attitude"]


def rest_height_of(robot: RobotSpec) -> float:
    """Height (m) of the chassis frame above flat ground at rest (what the simulator reports as z)."""
    return float(robot.ground_clearance + 0.5 * robot.chassis_height)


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
