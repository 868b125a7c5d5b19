"""Batched pose math in torch (any leading batch shape, any device, float32 or float64), and the
quaternion <-> Euler conversions in numpy (for recorded and simulated orientations).

Pose: (..., 6) = (x, y, z, roll, pitch, yaw), R = Rz(yaw) Ry(pitch) Rx(roll).

Pose delta (body frame): for consecutive poses p1 -> p2,
    delta[:3] = R(p1)^T (xyz2 - xyz1)          translation in p1's body frame
    delta[3:] = wrap(rpy2 - rpy1)               Euler-angle increments
so ``compose_delta(p1, pose_delta(p1, p2)) == p2`` exactly (up to angle wrapping). This is the
convention of the public VertiEncoder/TAL code: position increments live in the body frame (so they
do not depend on where the robot is or which way it faces), angle increments are plain differences.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles (rad) to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def euler_to_matrix(rpy: Tensor) -> Tensor:
    """(..., 3) roll, pitch, yaw (rad) -> (..., 3, 3) rotation matrix Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy.unbind(-1)
    cr, sr = torch.cos(r), torch.sin(r)
    cp, sp = torch.cos(p), torch.sin(p)
    cy, sy = torch.cos(y), torch.sin(y)
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def matrix_to_euler(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrix -> (..., 3) roll, pitch, yaw with pitch in [-pi/2, pi/2].

    At gimbal lock (|pitch| = pi/2) roll is set to 0 and yaw absorbs the rotation.
    """
    sp = (-R[..., 2, 0]).clamp(-1.0, 1.0)
    pitch = torch.asin(sp)
    cp = torch.sqrt(R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2)
    eps = 1e-6 if R.dtype == torch.float64 else 1e-5
    regular = cp > eps
    roll = torch.where(regular, torch.atan2(R[..., 2, 1], R[..., 2, 2]), torch.zeros_like(sp))
    yaw = torch.where(
        regular,
        torch.atan2(R[..., 1, 0], R[..., 0, 0]),
        torch.atan2(-R[..., 0, 1], R[..., 1, 1]),
    )
    return torch.stack([roll, pitch, yaw], -1)


def quat_to_euler(q: np.ndarray, scalar_first: bool = True, normalize: bool = False) -> np.ndarray:
    """(..., 4) quaternions -> (..., 3) roll, pitch, yaw (rad), R = Rz(yaw) Ry(pitch) Rx(roll).

    ``scalar_first``: (w, x, y, z) as MuJoCo stores them; False: (x, y, z, w) as ROS does.
    ``normalize``: divide by the norm first (ValueError for a zero quaternion); otherwise ``q`` must
    already be unit. Same convention as :func:`matrix_to_euler` (pitch in [-pi/2, pi/2]).
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = (
        (q[..., 0], q[..., 1], q[..., 2], q[..., 3])
        if scalar_first
        else (q[..., 3], q[..., 0], q[..., 1], q[..., 2])
    )
    if normalize:
        n = np.sqrt(w * w + x * x + y * y + z * z)
        if (n < 1e-9).any():
            raise ValueError("quaternions must be non-zero")
        w, x, y, z = w / n, x / n, y / n, z / n
    roll = np.arctan2(2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(-2.0 * (x * z - w * y), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def compose_delta(pose: Tensor, delta: Tensor) -> Tensor:
    """Apply a body-frame delta (..., 6) to poses (..., 6) -> (..., 6); angles wrapped."""
    R = euler_to_matrix(pose[..., 3:])
    xyz = pose[..., :3] + (R @ delta[..., :3].unsqueeze(-1)).squeeze(-1)
    rpy = wrap_angle(pose[..., 3:] + delta[..., 3:])
    return torch.cat([xyz, rpy], -1)


def pose_delta(p1: Tensor, p2: Tensor) -> Tensor:
    """Body-frame delta (..., 6) that takes poses p1 to p2 (inverse of :func:`compose_delta`)."""
    R = euler_to_matrix(p1[..., 3:])
    dxyz = (R.transpose(-1, -2) @ (p2[..., :3] - p1[..., :3]).unsqueeze(-1)).squeeze(-1)
    drpy = wrap_angle(p2[..., 3:] - p1[..., 3:])
    return torch.cat([dxyz, drpy], -1)


def up_vector(rpy: Tensor) -> Tensor:
    """(..., 3) roll, pitch, yaw -> (..., 3) world direction of the body's z axis."""
    r, p, y = rpy.unbind(-1)
    cr, sr = torch.cos(r), torch.sin(r)
    cp, sp = torch.cos(p), torch.sin(p)
    cy, sy = torch.cos(y), torch.sin(y)
    return torch.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], -1)


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw (R = Rz Ry Rx) -> (..., 4) unit quaternions (w, x, y, z) (numpy);
    the inverse of :func:`quat_to_euler`."""
    rpy = np.asarray(rpy, dtype=np.float64)
    hr, hp, hy = 0.5 * rpy[..., 0], 0.5 * rpy[..., 1], 0.5 * rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
