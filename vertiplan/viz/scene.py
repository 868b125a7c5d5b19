"""The scene: the terrain mesh, the robot (static geometry + pose), the goal, the global path, the
steering target, a traversability layer and driven/recorded paths (world frame, metres)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import rerun as rr
import torch

from vertiplan.checks import check_map, resolve_robot
from vertiplan.geometry import euler_to_matrix
from vertiplan.terrain import height_at, rest_height_of
from vertiplan.types import ElevationMap, Goal, RobotSpec
from vertiplan.viz.colors import TRAIL_RGBA, cost_colors, height_colors

__all__ = [
    "map_mesh_arrays",
    "mesh_normals",
    "log_map",
    "log_robot",
    "log_pose",
    "log_goal",
    "log_global_path",
    "log_target",
    "log_traversability",
    "log_path",
]


# ------------------------------------------------------------------------------------------------ map
def map_mesh_arrays(
    m: ElevationMap, max_vertices: int = 20000
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Triangle mesh of an elevation map, downsampled to at most ``max_vertices`` vertices.

    Cells are averaged in ``s x s`` blocks (NaN-aware; a block with no known cell is unknown), the
    smallest ``s`` that fits. One vertex per known (block) cell centre; each 2 x 2 group of known
    vertices gives two triangles, so unknown cells leave holes instead of being drawn at a made-up height.

    Returns:
        vertices (V, 3) float32 (x, y, z) m, triangles (T, 3) uint32, colours (V, 4) uint8, stride s.
    """
    check_map(m)
    if max_vertices < 4:
        raise ValueError(f"max_vertices must be >= 4, got {max_vertices}")
    h = np.asarray(m.heights, dtype=np.float64)
    nx, ny = h.shape
    s = max(1, math.ceil(math.sqrt(nx * ny / max_vertices)))
    while math.ceil(nx / s) * math.ceil(ny / s) > max_vertices:
        s += 1
    bx, by = math.ceil(nx / s), math.ceil(ny / s)
    if s > 1:
        pad = np.full((bx * s, by * s), np.nan)
        pad[:nx, :ny] = h
        blocks = pad.reshape(bx, s, by, s)
        known = np.isfinite(blocks)
        n = known.sum((1, 3))
        hb = np.where(n > 0, np.where(known, blocks, 0.0).sum((1, 3)) / np.maximum(n, 1), np.nan)
        # block centre = mean of the centres of its cells that exist (edge blocks may be partial)
        cx = np.array([(min((i + 1) * s, nx) + i * s) / 2.0 for i in range(bx)])
        cy = np.array([(min((j + 1) * s, ny) + j * s) / 2.0 for j in range(by)])
    else:
        hb = h
        cx, cy = np.arange(nx) + 0.5, np.arange(ny) + 0.5
    xs = m.origin[0] + cx * m.resolution
    ys = m.origin[1] + cy * m.resolution
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    ok = np.isfinite(hb)
    index = np.full(hb.shape, -1, dtype=np.int64)
    index[ok] = np.arange(int(ok.sum()))
    verts = np.stack([X[ok], Y[ok], hb[ok]], -1).astype(np.float32)
    a, b = index[:-1, :-1], index[1:, :-1]  # quad corners (i, j), (i+1, j), (i, j+1), (i+1, j+1)
    c, d = index[:-1, 1:], index[1:, 1:]
    quad = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # counter-clockwise seen from above (+z): normals point up
    t1 = np.stack([a[quad], b[quad], d[quad]], -1)
    t2 = np.stack([a[quad], d[quad], c[quad]], -1)
    tris = np.concatenate([t1, t2], 0).astype(np.uint32)
    lo, hi = m.height_range()
    return verts, tris, height_colors(verts[:, 2], lo, hi), s


def mesh_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unit vertex normals (V, 3) float32: area-weighted sum of the normals of the triangles (T, 3) around
    each vertex (so the viewer shades the terrain's relief); (0, 0, 1) for a vertex in no triangle."""
    v = np.asarray(verts, dtype=np.float64)
    t = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], face)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def log_map(
    rec: rr.RecordingStream, m: ElevationMap, path: str = "world/map", max_vertices: int = 20000
) -> int:
    """Log ``m`` as a static Mesh3D at ``path`` (height colours, vertex normals); returns the stride used."""
    verts, tris, colors, s = map_mesh_arrays(m, max_vertices)
    mesh = rr.Mesh3D(
        vertex_positions=verts,
        triangle_indices=tris,
        vertex_normals=mesh_normals(verts, tris),
        vertex_colors=colors,
    )
    rec.log(path, mesh, static=True)
    return s


# ---------------------------------------------------------------------------------------------- robot
def _rotation(pose: np.ndarray) -> np.ndarray:
    return euler_to_matrix(torch.as_tensor(np.asarray(pose[3:6], dtype=np.float64))).numpy()


def log_robot(rec: rr.RecordingStream, robot: RobotSpec | None = None, path: str = "world/robot") -> None:
    """Log the robot's static geometry (chassis box, body axes) under ``path`` (body frame)."""
    robot = resolve_robot(robot)
    half = [robot.chassis_length / 2, robot.chassis_width / 2, robot.chassis_height / 2]
    rec.log(
        f"{path}/body",
        rr.Boxes3D(half_sizes=[half], colors=[(60, 130, 230, 255)], fill_mode="solid"),
        static=True,
    )
    # wheels: axles along body y, touching the ground when the chassis frame is at its rest height
    hx, hy = 0.5 * robot.wheelbase, 0.5 * robot.track
    zc = robot.wheel_radius - rest_height_of(robot)
    s = math.sqrt(0.5)
    rec.log(
        f"{path}/wheels",
        rr.Cylinders3D(
            lengths=[robot.wheel_width] * 4,
            radii=[robot.wheel_radius] * 4,
            centers=[[hx, hy, zc], [hx, -hy, zc], [-hx, hy, zc], [-hx, -hy, zc]],
            quaternions=[[s, 0.0, 0.0, s]] * 4,  # xyzw: +90 deg about x takes the cylinder's z axis to y
            colors=[(30, 30, 30, 255)] * 4,
            fill_mode="solid",
        ),
        static=True,
    )
    # from the top of the chassis, the x (heading) arrow reaching well past the front bumper: inside the
    # box, or starting at its centre, it would be hidden by the body
    L, top = robot.chassis_length, 0.5 * robot.chassis_height + 0.01
    rec.log(
        f"{path}/axes",
        rr.Arrows3D(
            origins=[[0, 0, top]] * 3,
            vectors=[[0.85 * L, 0, 0], [0, 0.35 * L, 0], [0, 0, 0.35 * L]],
            colors=[(240, 30, 30), (40, 210, 40), (60, 110, 255)],
            radii=[0.012, 0.007, 0.007],
        ),
        static=True,
    )


def log_pose(rec: rr.RecordingStream, pose: np.ndarray, path: str = "world/robot") -> None:
    """Log the robot's pose (6,) (x, y, z, roll, pitch, yaw) as a Transform3D at the current time."""
    pose = np.asarray(pose, dtype=np.float64).reshape(6)
    rec.log(path, rr.Transform3D(translation=pose[:3], mat3x3=_rotation(pose)))


def log_goal(rec: rr.RecordingStream, goal: Goal, z: float = 0.0, path: str = "world/goal") -> None:
    """Log ``goal`` as a Points3D at (x, y, z) with radius = its tolerance."""
    rec.log(
        path,
        rr.Points3D(
            [[goal.x, goal.y, z]], radii=[goal.tolerance], colors=[(250, 60, 200, 160)], labels=["goal"]
        ),
    )


def log_global_path(
    rec: rr.RecordingStream, waypoints: np.ndarray, m: ElevationMap | None, path: str = "world/global_path"
) -> None:
    """Log a global path's (N, 3) (x, y, yaw) waypoints as one strip, 3 cm above the map surface."""
    xy = np.asarray(waypoints, dtype=np.float64)[:, :2]
    z = np.zeros(len(xy))
    if m is not None:
        z = np.nan_to_num(np.asarray(height_at(m, xy), dtype=np.float64), nan=0.0)
    pts = np.concatenate([xy, z[:, None] + 0.03], 1).astype(np.float32)
    rec.log(path, rr.LineStrips3D([pts], colors=[(180, 60, 255, 255)], radii=0.005, labels=["global path"]))


def log_target(rec: rr.RecordingStream, xy: np.ndarray, z: float, path: str = "world/target") -> None:
    """Log the point (x, y) the planner steers at, ``z`` m high."""
    pt = np.array([[float(xy[0]), float(xy[1]), z]], dtype=np.float32)
    rec.log(path, rr.Points3D(pt, colors=[(255, 220, 0, 255)], radii=0.03, labels=["target"]))


def log_traversability(
    rec: rr.RecordingStream, tm: Any, m: ElevationMap | None, path: str = "world/traversability"
) -> None:
    """Log a :class:`vertiplan.traversability.TraversabilityMap` as static coloured points (one per
    cell, cheapest heading; hard-at-every-heading cells red), 2 cm above the map surface."""
    xs, ys = tm.centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], -1)
    z = np.zeros(len(xy))
    if m is not None:
        z = np.nan_to_num(np.asarray(height_at(m, xy), dtype=np.float64), nan=0.0)
    cost = tm.min_cost().ravel()
    colors = cost_colors(cost / max(float(tm.hard_cost), 1e-9), alpha=160)
    hard = tm.hard_all().ravel()
    colors[hard] = (220, 30, 30, 200)
    pts = np.concatenate([xy, z[:, None] + 0.02], 1).astype(np.float32)
    rec.log(path, rr.Points3D(pts, colors=colors, radii=0.4 * tm.resolution), static=True)


def log_path(
    rec: rr.RecordingStream,
    poses: np.ndarray,
    path: str = "world/path",
    color: tuple[int, int, int, int] = TRAIL_RGBA,
    label: str = "driven",
    static: bool = False,
) -> None:
    """Log a driven path (T, 6) as one strip (orange; ``color``/``label`` for a recorded path)."""
    pts = np.asarray(poses, dtype=np.float32).reshape(-1, 6)[:, :3]
    rec.log(path, rr.LineStrips3D([pts], colors=[color], radii=0.006, labels=[label]), static=static)
