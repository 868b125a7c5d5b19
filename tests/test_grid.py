"""MapGrid and the batched map queries (height_at, surface_normal, slope_at, inside, known_at)."""

from __future__ import annotations

import gc
import math
import weakref

import numpy as np
import pytest
import torch

from vertiplan.terrain import MapGrid, height_at, inside, known_at, slope_at, surface_normal
from vertiplan.terrain import grid as grid_mod
from vertiplan.types import ElevationMap

RES = 0.05
ORIGIN = (-0.4, 0.7)


def _random_map(seed=0, nx=23, ny=17, nan_fraction=0.0):
    rng = np.random.default_rng(seed)
    h = rng.uniform(0.0, 0.6, (nx, ny)).astype(np.float32)
    if nan_fraction:
        h[rng.random((nx, ny)) < nan_fraction] = np.nan
    return ElevationMap(h, RES, ORIGIN)


def _centres(m):
    nx, ny = m.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return np.stack([m.origin[0] + (ix + 0.5) * m.resolution, m.origin[1] + (iy + 0.5) * m.resolution], -1)


def test_fill_takes_a_nearest_known_cell_and_known_mask():
    m = _random_map(seed=1, nan_fraction=0.35)
    g = MapGrid.from_map(m)
    h = m.heights
    filled = g.heights.numpy()
    assert np.isfinite(filled).all()
    np.testing.assert_array_equal(g.known.numpy(), np.isfinite(h))
    assert not g.all_known
    kx, ky = np.nonzero(np.isfinite(h))
    for ix, iy in zip(*np.nonzero(np.isnan(h))):
        d2 = (kx - ix) ** 2 + (ky - iy) ** 2
        nearest = d2 == d2.min()
        # Ties between equally near known cells may go either way; the value must be one of theirs.
        assert np.any(h[kx[nearest], ky[nearest]] == filled[ix, iy]), (ix, iy)
    known = np.isfinite(h)
    np.testing.assert_array_equal(filled[known], h[known])


def test_cache_same_object_and_weak():
    m = _random_map(seed=2)
    g1 = MapGrid.from_map(m)
    assert MapGrid.from_map(m, "cpu") is g1
    assert MapGrid.from_map(m, torch.device("cpu")) is g1
    assert MapGrid.from_map(g1) is g1 and g1.to("cpu") is g1
    other = m.replace(heights=m.heights + 1.0)
    assert MapGrid.from_map(other) is not g1
    n_before = len(grid_mod._CACHE)
    gone = weakref.ref(other)
    del other
    gc.collect()
    # other maps of earlier tests in this process may be collected here too: at least this one went
    assert gone() is None and len(grid_mod._CACHE) <= n_before - 1


def test_from_map_rejects_other_types():
    with pytest.raises(ValueError, match="ElevationMap"):
        MapGrid.from_map(np.zeros((4, 4)))


def test_height_exact_at_cell_centres():
    m = _random_map(seed=3)
    c = _centres(m)
    np.testing.assert_allclose(height_at(m, c), m.heights, rtol=0, atol=1e-6)
    # float32 tensors too (dtype preserved, tensor out).
    t = height_at(m, torch.as_tensor(c, dtype=torch.float32))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.shape == m.shape
    np.testing.assert_allclose(t.numpy(), m.heights, atol=1e-5)


def test_height_linear_between_centres_and_bilinear_inside_cells():
    m = _random_map(seed=4)
    h = m.heights.astype(np.float64)
    rng = np.random.default_rng(0)
    nx, ny = m.shape
    ix = rng.integers(0, nx - 1, 200)
    iy = rng.integers(0, ny - 1, 200)
    fu, fv = rng.random(200), rng.random(200)
    xy = np.stack(
        [ORIGIN[0] + (ix + 0.5 + fu) * RES, ORIGIN[1] + (iy + 0.5 + fv) * RES],
        -1,
    )
    want = (
        h[ix, iy] * (1 - fu) * (1 - fv)
        + h[ix + 1, iy] * fu * (1 - fv)
        + h[ix, iy + 1] * (1 - fu) * fv
        + h[ix + 1, iy + 1] * fu * fv
    )
    np.testing.assert_allclose(height_at(m, xy), want, atol=1e-6)
    # Along a segment between two x-neighbours the height is linear.
    seg = np.stack([ORIGIN[0] + (3.5 + fu) * RES, np.full(200, ORIGIN[1] + 5.5 * RES)], -1)
    np.testing.assert_allclose(height_at(m, seg), (1 - fu) * h[3, 5] + fu * h[4, 5], atol=1e-6)


def test_height_clamped_off_map():
    m = _random_map(seed=5)
    x0, x1, y0, y1 = m.bounds
    pts = np.array([[x0 - 5.0, y0 - 5.0], [x1 + 1.0, y1 + 1.0], [x0 - 1.0, y0 + 2.5 * RES]])
    np.testing.assert_allclose(
        height_at(m, pts), [m.heights[0, 0], m.heights[-1, -1], m.heights[0, 2]], atol=1e-6
    )


def test_plane_normals_and_slope_everywhere():
    a, b = 0.3, -0.7
    m0 = _random_map(seed=6)
    c = _centres(m0)
    m = ElevationMap((a * c[..., 0] + b * c[..., 1] + 1.0).astype(np.float32), RES, ORIGIN)
    rng = np.random.default_rng(1)
    x0, x1, y0, y1 = m.bounds
    # Interior, edges (one-sided differences) and off the map.
    xy = np.stack([rng.uniform(x0 - 0.3, x1 + 0.3, 500), rng.uniform(y0 - 0.3, y1 + 0.3, 500)], -1)
    n = surface_normal(m, xy)
    want = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    np.testing.assert_allclose(n, np.broadcast_to(want, n.shape), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(slope_at(m, xy), math.atan(math.hypot(a, b)), atol=1e-4)
    # A flat map: straight up, zero slope.
    flat = ElevationMap(np.zeros((5, 4), np.float32), 0.1)
    np.testing.assert_allclose(surface_normal(flat, np.array([[0.2, 0.2]])), [[0.0, 0.0, 1.0]])


def test_normal_tilts_away_from_uphill():
    # h = x^2 (curved): at x > 0 the surface rises with x, so the normal points towards -x.
    m0 = _random_map(seed=7)
    c = _centres(m0)
    m = ElevationMap((c[..., 0] ** 2).astype(np.float32), RES, ORIGIN)
    n = surface_normal(m, torch.tensor([[0.3, 1.0], [-0.2, 1.0]], dtype=torch.float64))
    assert n[0, 0] < 0 and n[1, 0] > 0
    # central difference of x^2 is exact: slope 2x.
    np.testing.assert_allclose((-n[:, 0] / n[:, 2]).numpy(), [0.6, -0.4], atol=1e-4)


def test_inside_bounds_and_margin():
    m = _random_map(seed=8)
    x0, x1, y0, y1 = m.bounds
    eps = 1e-6
    pts = np.array(
        [[x0, y0], [x1, y1], [x0 - eps, 0.9], [x1 + eps, 0.9], [0.0, y0 - eps], [0.0, y1 + eps], [0.0, 1.0]]
    )
    np.testing.assert_array_equal(inside(m, pts), [True, True, False, False, False, False, True])
    np.testing.assert_array_equal(inside(m, pts, margin=0.1), [False] * 6 + [True])
    assert bool(inside(m, np.array([x0 - 0.05, 1.0]), margin=-0.1))
    with pytest.raises(ValueError, match="margin"):
        inside(m, pts, margin=float("nan"))


def test_known_at_uses_the_bilinear_stencil():
    h = np.zeros((12, 10), np.float32)
    h[5, 4] = np.nan
    m = ElevationMap(h, RES, ORIGIN)
    rng = np.random.default_rng(2)
    x0, x1, y0, y1 = m.bounds
    xy = np.stack([rng.uniform(x0 - 0.1, x1 + 0.1, 3000), rng.uniform(y0 - 0.1, y1 + 0.1, 3000)], -1)
    u = (xy[:, 0] - ORIGIN[0]) / RES - 0.5
    v = (xy[:, 1] - ORIGIN[1]) / RES - 0.5
    on_map = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    # The unknown cell (5, 4) is in the stencil of every point whose centre indices lie in (4, 6) x (3, 5).
    touches = (u > 4) & (u < 6) & (v > 3) & (v < 5)
    np.testing.assert_array_equal(known_at(m, xy), on_map & ~touches)
    assert touches.sum() > 20 and (on_map & ~touches).sum() > 1000
    # A fully known map: known == inside.
    full = _random_map(seed=9)
    np.testing.assert_array_equal(known_at(full, xy), inside(full, xy))


def test_tensor_in_tensor_out_and_mapgrid_equivalent():
    m = _random_map(seed=10, nan_fraction=0.1)
    g = MapGrid.from_map(m)
    xy = torch.rand(4, 3, 2, dtype=torch.float64) + torch.tensor([-0.3, 0.8], dtype=torch.float64)
    for fn in (height_at, slope_at, known_at, inside):
        r1, r2 = fn(m, xy), fn(g, xy)
        assert isinstance(r1, torch.Tensor) and r1.shape == (4, 3)
        assert torch.equal(r1, r2)
    assert surface_normal(g, xy).shape == (4, 3, 3)
    assert isinstance(height_at(m, xy.numpy().tolist()), np.ndarray)


@pytest.mark.parametrize("bad", [np.zeros((3, 3)), np.zeros(3), np.array([[np.nan, 0.0]])])
def test_bad_points_raise(bad):
    m = _random_map(seed=11)
    for fn in (height_at, surface_normal, inside, known_at):
        with pytest.raises(ValueError, match="xy"):
            fn(m, bad)
