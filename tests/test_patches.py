"""extract_patches against a slow per-pose numpy reference, plus orientation and analytic checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vertiplan.terrain import MapGrid, extract_patches
from vertiplan.terrain import patches as patches_mod
from vertiplan.types import ElevationMap


def reference_patches(m, poses, length=0.8, width=0.32, shape=(40, 40)):
    """Per-pose, per-sample numpy loops, float64. Uses the MapGrid's filled heights (the fill rule is
    tested in test_grid.py) and the original NaN mask for validity."""
    filled = MapGrid.from_map(m).heights.numpy().astype(np.float64)
    known = np.isfinite(m.heights)
    nx, ny = filled.shape
    res = m.resolution
    ox, oy = m.origin
    x0, x1, y0, y1 = m.bounds
    ni, nj = shape
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    out = np.zeros((len(poses), ni, nj))
    valid = np.ones(len(poses), bool)
    for k, (x, y, z, _roll, _pitch, yaw) in enumerate(poses):
        c, s = math.cos(yaw), math.sin(yaw)
        for i in range(ni):
            a = -length / 2 + (i + 0.5) * length / ni  # body x, rear -> front
            for j in range(nj):
                b = -width / 2 + (j + 0.5) * width / nj  # body y, right -> left
                wx, wy = x + c * a - s * b, y + s * a + c * b
                if not (x0 <= wx <= x1 and y0 <= wy <= y1):
                    valid[k] = False
                u = min(max((wx - ox) / res - 0.5, 0.0), nx - 1)
                v = min(max((wy - oy) / res - 0.5, 0.0), ny - 1)
                i0, j0 = min(int(math.floor(u)), nx - 2), min(int(math.floor(v)), ny - 2)
                fu, fv = u - i0, v - j0
                h = (
                    filled[i0, j0] * (1 - fu) * (1 - fv)
                    + filled[i0 + 1, j0] * fu * (1 - fv)
                    + filled[i0, j0 + 1] * (1 - fu) * fv
                    + filled[i0 + 1, j0 + 1] * fu * fv
                )
                if not known[i0 : i0 + 2, j0 : j0 + 2].all():
                    valid[k] = False
                out[k, i, j] = min(max(h - z, -0.5), 0.5) / 0.5
    return out, valid


def _holey_map(seed=0, nx=120, ny=80, res=0.03, origin=(-0.6, 0.25)):
    rng = np.random.default_rng(seed)
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    h = 0.4 * np.sin(ix / 6.0) * np.cos(iy / 4.0) + rng.normal(0, 0.05, (nx, ny))
    h = (h - h.min()).astype(np.float32)
    # Two unknown blobs and a few scattered holes.
    h[(ix - 20) ** 2 + (iy - 30) ** 2 < 16] = np.nan
    h[45:52, 20:24] = np.nan
    h[(rng.random((nx, ny)) < 0.0015) & (ix >= 40)] = np.nan
    return ElevationMap(h, res, origin)


def _random_poses(m, n, seed, pad=0.5):
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = m.bounds
    return np.stack(
        [
            rng.uniform(x0 - pad, x1 + pad, n),
            rng.uniform(y0 - pad, y1 + pad, n),
            rng.uniform(-0.2, 0.8, n),
            rng.uniform(-0.5, 0.5, n),
            rng.uniform(-0.5, 0.5, n),
            rng.uniform(-math.pi, math.pi, n),
        ],
        -1,
    )


def test_matches_numpy_reference_on_random_maps_and_poses():
    m = _holey_map(seed=0)
    poses = _random_poses(m, 60, seed=1, pad=0.3)
    # Make sure both failure modes and clean patches are present.
    poses[0, :3] = [0.015, 0.625, 0.1]  # clean: inside, away from holes
    poses[0, 5] = 0.2
    poses[1, :2] = [-0.6 + 20.5 * 0.03, 0.25 + 30.5 * 0.03]  # on the round hole
    got, valid = extract_patches(m, poses)
    want, want_valid = reference_patches(m, poses)
    assert got.dtype == torch.float32 and got.shape == (60, 40, 40) and valid.dtype == torch.bool
    np.testing.assert_allclose(got.numpy(), want, atol=2e-4)
    np.testing.assert_array_equal(valid.numpy(), want_valid)
    assert want_valid[0] and not want_valid[1]
    assert 5 < want_valid.sum() < 55
    assert float(got.abs().max()) <= 1.0


def test_unknown_cells_alone_invalidate_a_patch():
    m = _holey_map(seed=2)
    g = MapGrid.from_map(m)
    centre = np.array([-0.6 + 48.5 * 0.03, 0.25 + 22 * 0.03])  # inside the rectangular hole
    poses = np.array([[*centre, 0.0, 0.0, 0.0, 0.0], [*centre, 0.0, 0.0, 0.0, 1.0]])
    _, valid = extract_patches(g, poses)
    assert not valid.any()
    # The same poses over the hole-free version of the map are valid.
    full = m.replace(heights=g.heights.numpy())
    _, valid_full = extract_patches(full, poses)
    assert valid_full.all()


def test_yaw_90_maps_forward_to_plus_y():
    # Asymmetric pattern around (xc, yc): a tall block at world +y (ahead of a robot facing +y) on
    # the world +x side (that robot's right).
    res = 0.01
    nx = ny = 200
    h = np.zeros((nx, ny), np.float32)
    xc = yc = 1.0
    h[100:130, 120:140] = 0.3  # x in [1.00, 1.30], y in [1.20, 1.40]
    m = ElevationMap(h, res)
    patch, valid = extract_patches(m, np.array([xc, yc, 0.0, 0.0, 0.0, math.pi / 2]))
    assert patch.shape == (40, 40) and bool(valid)
    p = patch.numpy()
    a = -0.4 + (np.arange(40) + 0.5) * 0.02  # body x of row i
    b = -0.16 + (np.arange(40) + 0.5) * 0.008  # body y of column j
    # Robot facing +y: world = (xc - b, yc + a).
    wx, wy = xc - b[None, :], yc + a[:, None]
    inside_block = (wx > 1.0 + res) & (wx < 1.3 - res) & (wy > 1.2 + res) & (wy < 1.4 - res)
    outside_block = (wx < 1.0 - res) | (wx > 1.3 + res) | (wy < 1.2 - res) | (wy > 1.4 + res)
    assert inside_block.sum() > 50
    np.testing.assert_allclose(p[inside_block], 0.6, atol=1e-6)
    np.testing.assert_allclose(p[outside_block], 0.0, atol=1e-6)
    # The block sits in the front rows (high i) and the right columns (low j).
    rows, cols = np.nonzero(p > 0.3)
    assert rows.min() > 25 and cols.max() < 20
    # At yaw = 0 the same block is ahead-left of a robot at (1.15, 1.0)... i.e. not in view at all
    # for a robot at (xc, yc) facing +x: it lies 0.2 m to the left, beyond the 0.16 m half width.
    p0, _ = extract_patches(m, np.array([xc, yc, 0.0, 0.0, 0.0, 0.0]))
    assert float(p0.abs().max()) == 0.0


def test_ramp_patch_is_analytic():
    slope = 0.4
    res = 0.02
    nx, ny = 150, 100
    cx = (np.arange(nx) + 0.5) * res
    m = ElevationMap(np.repeat((slope * cx)[:, None], ny, 1).astype(np.float32), res)
    a = -0.4 + (np.arange(40) + 0.5) * 0.02
    b = -0.16 + (np.arange(40) + 0.5) * 0.008
    poses = np.array(
        [
            [1.5, 1.0, 0.60, 0.1, -0.2, 0.0],
            [1.5, 1.0, 0.60, 0.0, 0.0, math.pi / 2],
            [1.5, 1.0, 0.55, 0.0, 0.0, 2.3],
            [1.5, 1.0, 0.0, 0.0, 0.0, -0.7],  # mostly clipped at +1
        ]
    )
    got, valid = extract_patches(m, poses)
    assert valid.all()
    for k, (x, _y, z, _r, _p, yaw) in enumerate(poses):
        wx = x + math.cos(yaw) * a[:, None] - math.sin(yaw) * b[None, :]
        want = np.clip(slope * wx - z, -0.5, 0.5) / 0.5
        np.testing.assert_allclose(got[k].numpy(), want, atol=1e-5)
    # Facing uphill (+x), height grows with i (rear -> front) and not with j.
    g0 = got[0].numpy()
    assert (np.diff(g0, axis=0) > 0).all() and np.abs(np.diff(g0, axis=1)).max() < 1e-5
    assert (got[3] == 1.0).float().mean() > 0.5


def test_batch_shapes_and_input_kinds():
    m = _holey_map(seed=3)
    poses = _random_poses(m, 24, seed=4, pad=0.0)
    flat, vflat = extract_patches(m, poses)
    nested, vnested = extract_patches(m, torch.as_tensor(poses.reshape(2, 3, 4, 6)))
    assert nested.shape == (2, 3, 4, 40, 40) and vnested.shape == (2, 3, 4)
    assert torch.equal(nested.reshape(24, 40, 40), flat) and torch.equal(vnested.reshape(24), vflat)
    single, vsingle = extract_patches(m, poses[5])
    assert single.shape == (40, 40) and vsingle.shape == () and torch.equal(single, flat[5])
    empty, vempty = extract_patches(m, np.zeros((0, 6)))
    assert empty.shape == (0, 40, 40) and vempty.shape == (0,)
    # float32 poses give the same patches up to float32 rounding of the coordinates.
    f32, v32 = extract_patches(m, torch.as_tensor(poses, dtype=torch.float32))
    np.testing.assert_allclose(f32.numpy(), flat.numpy(), atol=5e-3)
    # A MapGrid works the same as the map.
    via_grid, _ = extract_patches(MapGrid.from_map(m), poses)
    assert torch.equal(via_grid, flat)


def test_custom_shape_and_size_match_reference():
    m = _holey_map(seed=5)
    poses = _random_poses(m, 12, seed=6, pad=0.2)
    kw = dict(length=0.5, width=0.2, shape=(10, 7))
    got, valid = extract_patches(m, poses, **kw)
    want, want_valid = reference_patches(m, poses, **kw)
    assert got.shape == (12, 10, 7)
    np.testing.assert_allclose(got.numpy(), want, atol=2e-4)
    np.testing.assert_array_equal(valid.numpy(), want_valid)


def test_chunked_batches_equal_one_chunk(monkeypatch):
    m = _holey_map(seed=7)
    poses = _random_poses(m, 50, seed=8)
    whole, vwhole = extract_patches(m, poses)
    monkeypatch.setattr(patches_mod, "_CHUNK", 7)
    chunked, vchunked = extract_patches(m, poses)
    assert torch.equal(whole, chunked) and torch.equal(vwhole, vchunked)


def test_out_buffers_are_filled_and_returned():
    m = _holey_map(seed=14)
    poses = torch.as_tensor(_random_poses(m, 30, seed=15)).view(5, 6, 6)
    want, want_valid = extract_patches(m, poses)
    buf = (torch.full((5, 6, 40, 40), 7.0), torch.zeros((5, 6), dtype=torch.bool))
    got, valid = extract_patches(m, poses, out=buf)
    assert got is buf[0] and valid is buf[1]
    assert torch.equal(got, want) and torch.equal(valid, want_valid)
    with pytest.raises(ValueError, match="out patches"):
        extract_patches(m, poses, out=(torch.zeros(30, 40, 40), buf[1]))
    with pytest.raises(ValueError, match="out valid"):
        extract_patches(m, poses, out=(buf[0], torch.zeros((5, 6))))
    with pytest.raises(ValueError, match="pair"):
        extract_patches(m, poses, out=buf[0])


def test_poses_requiring_grad_are_accepted():
    m = _holey_map(seed=16)
    poses = torch.as_tensor(_random_poses(m, 4, seed=17)).requires_grad_(True)
    got, _ = extract_patches(m, poses)
    assert not got.requires_grad
    assert torch.equal(got, extract_patches(m, poses.detach())[0])


def test_off_map_patch_is_edge_clamped_and_invalid():
    m = _holey_map(seed=9)
    x0, _, y0, _ = m.bounds
    g = MapGrid.from_map(m)
    patch, valid = extract_patches(m, np.array([x0 - 3.0, y0 - 3.0, 0.0, 0.0, 0.0, 0.4]))
    assert not bool(valid)
    want = np.clip(float(g.heights[0, 0]), -0.5, 0.5) / 0.5
    np.testing.assert_allclose(patch.numpy(), want, atol=1e-6)


@pytest.mark.parametrize(
    "poses, match",
    [
        (np.zeros((3, 5)), r"\(\.\.\., 6\)"),
        (np.zeros(()), r"\(\.\.\., 6\)"),
        (np.array([[0.5, 0.5, 0.0, 0.0, 0.0, np.nan]]), "non-finite"),
        (np.array([[np.inf, 0.5, 0.0, 0.0, 0.0, 0.0]]), "non-finite"),
    ],
)
def test_bad_poses_raise(poses, match):
    m = _holey_map(seed=10)
    with pytest.raises(ValueError, match=match):
        extract_patches(m, poses)


def test_bad_parameters_raise():
    m = _holey_map(seed=11)
    pose = np.zeros(6)
    with pytest.raises(ValueError, match="length"):
        extract_patches(m, pose, length=0.0)
    with pytest.raises(ValueError, match="width"):
        extract_patches(m, pose, width=float("nan"))
    with pytest.raises(ValueError, match="shape"):
        extract_patches(m, pose, shape=(40,))
    with pytest.raises(ValueError, match="shape"):
        extract_patches(m, pose, shape=(0, 40))
    with pytest.raises(ValueError, match="map"):
        extract_patches(np.zeros((5, 5)), pose)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA path needs a GPU")
def test_cuda_matches_cpu():
    m = _holey_map(seed=12)
    poses = _random_poses(m, 300, seed=13)
    cpu, vcpu = extract_patches(m, poses)
    cuda, vcuda = extract_patches(m, torch.as_tensor(poses, device="cuda"))
    assert cuda.device.type == "cuda" and vcuda.device.type == "cuda"
    np.testing.assert_allclose(cuda.cpu().numpy(), cpu.numpy(), atol=1e-4)
    # Validity can differ only for a sample lying within float rounding of a cell edge.
    assert (vcuda.cpu() == vcpu).float().mean() > 0.98
