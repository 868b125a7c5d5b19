"""Property tests (hypothesis) for vertiplan.geometry on random batches, float32 and float64."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vertiplan.geometry import (
    compose_delta,
    euler_to_matrix,
    matrix_to_euler,
    pose_delta,
    quat_to_euler,
    up_vector,
    wrap_angle,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-4, torch.float64: 1e-9}
SETTINGS = settings(max_examples=40, deadline=None)

batch_shapes = hnp.array_shapes(min_dims=1, max_dims=3, min_side=1, max_side=5)


def _angles(shape, lo=-math.pi, hi=math.pi):
    return hnp.arrays(np.float64, shape, elements=st.floats(lo, hi, allow_nan=False, width=64))


@st.composite
def rpy_batches(draw, pitch_margin=0.05):
    """(..., 3) roll, yaw in [-pi, pi], pitch at least ``pitch_margin`` away from +-pi/2."""
    shape = draw(batch_shapes)
    r = draw(_angles(shape))
    p = draw(_angles(shape, -math.pi / 2 + pitch_margin, math.pi / 2 - pitch_margin))
    y = draw(_angles(shape))
    return np.stack([r, p, y], -1)


@st.composite
def pose_batches(draw, pitch_margin=0.05, n=1):
    shape = draw(batch_shapes)
    out = []
    for _ in range(n):
        xyz = draw(hnp.arrays(np.float64, (*shape, 3), elements=st.floats(-50, 50, width=64)))
        r = draw(_angles(shape))
        p = draw(_angles(shape, -math.pi / 2 + pitch_margin, math.pi / 2 - pitch_margin))
        y = draw(_angles(shape))
        out.append(np.concatenate([xyz, np.stack([r, p, y], -1)], -1))
    return out


def _angle_close(a: torch.Tensor, b: torch.Tensor, tol: float) -> bool:
    # Compare angles modulo 2 pi (pi and -pi are the same heading).
    d = torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi
    return bool((d.abs() <= tol).all())


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(rpy=rpy_batches())
def test_euler_matrix_round_trip(dtype, rpy):
    t = torch.as_tensor(rpy, dtype=dtype)
    back = matrix_to_euler(euler_to_matrix(t))
    assert back.shape == t.shape and back.dtype == dtype
    # Near gimbal lock roll and yaw trade off with amplification 1/cos(pitch).
    tol = TOL[dtype] / math.cos(math.pi / 2 - 0.05)
    assert _angle_close(back, t, tol)
    assert bool((back[..., 1].abs() <= math.pi / 2 + 1e-6).all())


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(rpy=rpy_batches(pitch_margin=0.0))
def test_rotation_matrices_orthonormal(dtype, rpy):
    R = euler_to_matrix(torch.as_tensor(rpy, dtype=dtype))
    eye = torch.eye(3, dtype=dtype).expand_as(R)
    tol = TOL[dtype] * 10
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=tol)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=dtype), atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(rpy=rpy_batches(pitch_margin=0.0), lock=st.sampled_from([None, 1.0, -1.0]))
def test_matrix_euler_matrix_round_trip_including_gimbal_lock(dtype, rpy, lock):
    # From the matrix side the round trip holds everywhere, exactly at pitch = +-pi/2 too.
    if lock is not None:
        rpy = rpy.copy()
        rpy[..., 1] = lock * math.pi / 2
    R = euler_to_matrix(torch.as_tensor(rpy, dtype=dtype))
    R2 = euler_to_matrix(matrix_to_euler(R))
    assert torch.allclose(R2, R, atol=TOL[dtype] * 20)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(poses=pose_batches(n=2))
def test_compose_of_delta_round_trip(dtype, poses):
    p1, p2 = (torch.as_tensor(p, dtype=dtype) for p in poses)
    d = pose_delta(p1, p2)
    back = compose_delta(p1, d)
    assert back.shape == p1.shape
    scale = 1.0 + float(p1[..., :3].abs().max()) + float(p2[..., :3].abs().max())
    assert torch.allclose(back[..., :3], p2[..., :3], atol=TOL[dtype] * scale)
    assert _angle_close(back[..., 3:], p2[..., 3:], TOL[dtype] * 10)
    # Angle increments are wrapped.
    assert bool((d[..., 3:] >= -math.pi).all() and (d[..., 3:] < math.pi).all())


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(poses=pose_batches(n=2))
def test_delta_of_compose_round_trip(dtype, poses):
    p, d = (torch.as_tensor(x, dtype=dtype) for x in poses)
    d = torch.cat([d[..., :3], wrap_angle(d[..., 3:])], -1)
    back = pose_delta(p, compose_delta(p, d))
    scale = 1.0 + float(p[..., :3].abs().max()) + float(d[..., :3].abs().max())
    assert torch.allclose(back[..., :3], d[..., :3], atol=TOL[dtype] * scale)
    assert _angle_close(back[..., 3:], d[..., 3:], TOL[dtype] * 10)


def test_pose_delta_is_body_frame():
    # A robot facing +y that moves +1 m in world y moved +1 m forward in its body frame.
    p1 = torch.tensor([1.0, 2.0, 0.0, 0.0, 0.0, math.pi / 2], dtype=torch.float64)
    p2 = torch.tensor([1.0, 3.0, 0.5, 0.0, 0.0, math.pi / 2 + 0.1], dtype=torch.float64)
    d = pose_delta(p1, p2)
    assert torch.allclose(d, torch.tensor([1.0, 0.0, 0.5, 0.0, 0.0, 0.1], dtype=torch.float64), atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(a=hnp.arrays(np.float64, batch_shapes, elements=st.floats(-1e3, 1e3, width=64)))
def test_wrap_angle_range_and_equivalence(dtype, a):
    t = torch.as_tensor(a, dtype=dtype)
    w = wrap_angle(t)
    # Compared in the tensor's own dtype (float32 pi is slightly larger than math.pi).
    assert bool((w >= -math.pi).all()) and bool((w < math.pi).all())
    tol = TOL[dtype] * (1.0 + float(t.abs().max()))
    assert torch.allclose(torch.cos(w), torch.cos(t), atol=tol)
    assert torch.allclose(torch.sin(w), torch.sin(t), atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
@SETTINGS
@given(rpy=rpy_batches(pitch_margin=0.0))
def test_up_vector_is_matrix_z_column(dtype, rpy):
    t = torch.as_tensor(rpy, dtype=dtype)
    assert torch.allclose(up_vector(t), euler_to_matrix(t)[..., :, 2], atol=TOL[dtype])


def test_quat_to_euler_matches_matrix_to_euler_in_both_orders():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    want = matrix_to_euler(torch.as_tensor(R)).numpy()
    np.testing.assert_allclose(quat_to_euler(q), want, atol=1e-9)
    xyzw = 3.0 * np.concatenate([q[:, 1:], q[:, :1]], 1)  # ROS order, not unit
    np.testing.assert_allclose(quat_to_euler(xyzw, scalar_first=False, normalize=True), want, atol=1e-9)
    with pytest.raises(ValueError, match="non-zero"):
        quat_to_euler(np.zeros((1, 4)), normalize=True)
