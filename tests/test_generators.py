"""Terrain generators: determinism, geometry of each terrain, the rock testbed spec, sensor artifacts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

import vertiplan as vp
from vertiplan.terrain import GENERATORS, add_sensor_artifacts, generate

ALL = sorted(GENERATORS)


def test_registry_names() -> None:
    assert set(GENERATORS) == {
        "rock_testbed",
        "flat",
        "ramp",
        "step",
        "side_slope",
        "slope_course",
        "boulder_field",
        "cul_de_sac",
    }


@pytest.mark.parametrize("name", ALL)
def test_deterministic_floor_and_origin(name: str) -> None:
    a, b = generate(name, seed=7), generate(name, seed=7)
    assert isinstance(a, vp.ElevationMap)
    assert np.array_equal(a.heights, b.heights)
    assert a.origin == (0.0, 0.0)
    assert a.heights.dtype == np.float32 and np.isfinite(a.heights).all()
    assert a.heights.min() == 0.0  # floor at z = 0, nothing below it


@pytest.mark.parametrize("name", ["rock_testbed", "boulder_field", "slope_course"])
def test_seed_changes_random_terrains(name: str) -> None:
    assert not np.array_equal(generate(name, seed=1).heights, generate(name, seed=2).heights)


def _passable(m: vp.ElevationMap, start, goal, max_h: float = 0.1, half_width: float = 0.15) -> bool:
    """Is there a path for a disc of radius ``half_width`` over cells no higher than ``max_h``?"""
    occ = m.heights > max_h
    r = int(round(half_width / m.resolution))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    occ = ndimage.binary_dilation(occ, structure=(xx**2 + yy**2) <= r * r)
    lab, _ = ndimage.label(~occ)

    def cell(p):
        return int(p[0] / m.resolution), int(p[1] / m.resolution)

    a, b = lab[cell(start)], lab[cell(goal)]
    return bool(a != 0 and a == b)


@pytest.mark.parametrize("seed", range(6))
def test_rock_testbed_spec(seed: int) -> None:
    m = generate("rock_testbed", seed=seed)
    assert m.shape == (310, 130) and m.resolution == 0.01
    assert m.size == pytest.approx((3.1, 1.3))
    h = m.heights
    assert h.max() <= 0.6 + 1e-6
    assert h.max() >= 0.25  # real rocks, not pebbles
    x = (np.arange(m.shape[0]) + 0.5) * m.resolution
    y = (np.arange(m.shape[1]) + 0.5) * m.resolution
    # flat start zone x < 0.45 and goal zone x > 2.65 (the robot is placed there)
    assert np.all(h[x < 0.45] == 0.0) and np.all(h[x > 2.65] == 0.0)
    # the straight drive along y = 0.65 meets rocks that stop a 0.06 m-wheel robot
    on_line = h[(x > 0.3) & (x < 2.8)][:, np.argmin(np.abs(y - 0.65))]
    assert on_line.max() >= 0.15
    # dense: a good share of the rock bed is covered by rocks
    bed = h[(x > 0.45) & (x < 2.65)]
    assert (bed > 0.03).mean() > 0.3
    # ... and a careful path exists from start to goal
    assert _passable(m, (0.3, 0.65), (2.8, 0.65))
    # rounded rocks: no cliff steeper than the domes' flanks allow (no vertical walls between cells)
    assert np.abs(np.diff(h, axis=0)).max() < 0.06 and np.abs(np.diff(h, axis=1)).max() < 0.06


def test_rock_testbed_params() -> None:
    low = generate("rock_testbed", seed=0, max_height=0.2)
    assert 0.1 < low.heights.max() <= 0.2 + 1e-6
    sparse = generate("rock_testbed", seed=0, density=3.0)
    dense = generate("rock_testbed", seed=0, density=40.0)
    assert (sparse.heights > 0.03).mean() < (dense.heights > 0.03).mean()
    small = generate("rock_testbed", seed=0, length=2.0, width=1.0, resolution=0.02)
    assert small.shape == (100, 50)


def test_flat() -> None:
    m = generate("flat", length=2.0, width=1.0, resolution=0.05)
    assert m.shape == (40, 20) and not m.heights.any()


def test_ramp_slope_is_analytic() -> None:
    m = generate("ramp", slope_deg=20.0, run_in=1.0, length=4.0, width=1.0, resolution=0.02)
    x = (np.arange(m.shape[0]) + 0.5) * 0.02
    expect = math.tan(math.radians(20.0)) * np.clip(x - 1.0, 0, None)
    np.testing.assert_allclose(m.heights[:, 0], expect, atol=1e-5)
    assert np.all(m.heights == m.heights[:, :1])  # constant across y
    top = generate("ramp", slope_deg=10.0, run_in=0.5, ramp_length=1.0, length=3.0)
    assert top.heights.max() == pytest.approx(math.tan(math.radians(10.0)) * 1.0, abs=1e-5)
    down = generate("ramp", slope_deg=-15.0)
    assert down.heights.min() == 0.0 and down.heights[0, 0] > down.heights[-1, 0]


def test_step_height_and_position() -> None:
    m = generate("step", height=0.12, step_x=1.5, length=3.0, width=1.0, resolution=0.01)
    x = (np.arange(m.shape[0]) + 0.5) * 0.01
    assert np.all(m.heights[x < 1.5] == 0.0)
    np.testing.assert_allclose(m.heights[x >= 1.5], 0.12, atol=1e-7)


def test_side_slope_angle_grows_with_x() -> None:
    m = generate("side_slope", max_deg=40.0, run_in=1.0, length=6.0, width=2.0, resolution=0.02)
    h = m.heights
    slope_y = np.degrees(np.arctan(np.diff(h, axis=1).mean(axis=1) / m.resolution))
    x = (np.arange(m.shape[0]) + 0.5) * m.resolution
    assert np.all(slope_y[x < 1.0] == 0.0)
    assert np.all(np.diff(slope_y) >= -1e-4)  # grows monotonically along x
    assert slope_y[-1] == pytest.approx(40.0 * (x[-1] - 1.0) / 5.0, abs=0.1)
    assert np.all(h[:, 0] <= h[:, -1])


def test_boulder_field() -> None:
    m = generate("boulder_field", seed=3)
    assert m.shape == (500, 500) and m.resolution == 0.02
    assert 0.2 < m.heights.max() <= 0.5 + 1e-6
    lab, n = ndimage.label(m.heights > 0.02)
    assert n >= 10  # scattered, several separate boulders
    c = m.shape[0] // 2
    assert m.heights[c - 10 : c + 10, c - 10 : c + 10].max() == 0.0  # clear start spot in the middle


@pytest.mark.parametrize(
    "name,params,match",
    [
        ("nope", {}, r"unknown terrain generator 'nope'.*boulder_field.*rock_testbed"),
        ("step", {"height": -0.1}, "height must be a finite number >= 0"),
        ("rock_testbed", {"max_height": -1.0}, "max_height"),
        ("rock_testbed", {"bogus": 1}, r"unknown parameter\(s\) \['bogus'\].*density"),
        ("flat", {"resolution": 0.0}, "resolution"),
        ("flat", {"length": float("nan")}, "length"),
        ("flat", {"length": 1000.0, "width": 1000.0, "resolution": 0.01}, "cell limit"),
        ("ramp", {"slope_deg": 95.0}, "slope_deg"),
        ("step", {"step_x": 9.0}, "step_x"),
        ("side_slope", {"max_deg": -5.0}, "max_deg"),
        ("boulder_field", {"min_height": 0.9, "max_height": 0.5}, "min_height"),
        ("rock_testbed", {"length": 0.8}, "start_zone"),
        ("cul_de_sac", {"bottom_x": 7.0}, "must fit"),
        ("cul_de_sac", {"rock_height": -0.1}, "rock_height"),
        ("cul_de_sac", {"centre_y": 0.3}, "must fit"),
    ],
)
def test_bad_params(name: str, params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        generate(name, seed=0, **params)


def test_bad_seed() -> None:
    with pytest.raises(ValueError, match="seed"):
        generate("flat", seed=-1)


# --------------------------------------------------------------------------------------------- artifacts


def test_sensor_artifacts_fraction_noise_and_determinism() -> None:
    m = generate("rock_testbed", seed=1)
    a = add_sensor_artifacts(m, seed=5, hole_fraction=0.08, noise_std=0.01)
    b = add_sensor_artifacts(m, seed=5, hole_fraction=0.08, noise_std=0.01)
    c = add_sensor_artifacts(m, seed=6, hole_fraction=0.08, noise_std=0.01)
    assert np.array_equal(a.heights, b.heights, equal_nan=True)
    assert not np.array_equal(a.heights, c.heights, equal_nan=True)
    assert a.unknown_fraction == pytest.approx(0.08, abs=0.002)
    known = ~np.isnan(a.heights)
    resid = a.heights[known] - m.heights[known]
    assert resid.std() == pytest.approx(0.01, rel=0.05) and abs(resid.mean()) < 1e-3
    assert a.resolution == m.resolution and a.origin == m.origin and a.shape == m.shape
    clean = add_sensor_artifacts(m, seed=0, hole_fraction=0.0, noise_std=0.0)
    assert np.array_equal(clean.heights, m.heights)


def test_shadow_behind_tall_rock() -> None:
    """Occlusion shadows fall on the far side of a tall rock, as seen from the low-x edge."""
    h = np.zeros((200, 100), dtype=np.float32)
    xx, yy = np.meshgrid(np.arange(200), np.arange(100), indexing="ij")
    h[(xx - 60) ** 2 + (yy - 50) ** 2 <= 10**2] = 0.5  # a 0.5 m column, radius 0.1 m, at x = 0.6
    m = vp.ElevationMap(h, resolution=0.01)
    a = add_sensor_artifacts(m, seed=0, hole_fraction=0.1, noise_std=0.0, shadow_share=1.0, sensor_height=0.3)
    nan = np.isnan(a.heights)
    assert nan[75:90, 48:52].all()  # right behind the column
    assert nan.mean() == pytest.approx(0.1, abs=0.002)
    # with blobs only, that spot is a hole no more often than anywhere else (~10%, over seeds)
    spot = [
        np.isnan(add_sensor_artifacts(m, seed=s, hole_fraction=0.1, noise_std=0.0, shadow_share=0.0).heights)[
            75:90, 48:52
        ].mean()
        for s in range(10)
    ]
    assert np.mean(spot) < 0.3


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"hole_fraction": 1.0}, "hole_fraction"),
        ({"hole_fraction": -0.1}, "hole_fraction"),
        ({"noise_std": -1.0}, "noise_std"),
        ({"shadow_share": 2.0}, "shadow_share"),
    ],
)
def test_sensor_artifacts_validation(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        add_sensor_artifacts(generate("flat"), seed=0, **kw)


# --------------------------------------------------------------------------------------------- in MuJoCo


def _careful_path(m: vp.ElevationMap, start, goal, max_h: float = 0.06, cell: float = 0.02) -> np.ndarray:
    """Shortest path over cells no higher than ``max_h`` that keeps clear of rocks and map edges
    (Dijkstra on a coarse grid), smoothed: (N, 2) xy."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    f = int(round(cell / m.resolution))
    nx, ny = m.shape[0] // f, m.shape[1] // f
    h = m.heights[: nx * f, : ny * f].reshape(nx, f, ny, f).max(axis=(1, 3))
    clear = ndimage.distance_transform_edt(np.pad(h <= max_h, 1))[1:-1, 1:-1] * cell
    # The simulator ends an episode as soon as a wheel centre leaves the map: keep 0.2 m off the edges.
    ix, iy = np.meshgrid((np.arange(nx) + 0.5) * cell, (np.arange(ny) + 0.5) * cell, indexing="ij")
    edge = np.minimum.reduce([ix, iy, nx * cell - ix, ny * cell - iy])
    cost = 1.0 + 20.0 * np.clip(0.3 - clear, 0, None) / 0.3 + 100.0 * ((clear < 0.12) | (edge < 0.2))
    cost = cost.reshape(-1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    src, dst, w = [], [], []
    for dx, dy in [(1, 0), (0, 1), (1, 1), (1, -1)]:
        a = idx[max(0, -dx) : nx - max(0, dx), max(0, -dy) : ny - max(0, dy)].reshape(-1)
        b = idx[max(0, -dx) + dx : nx - max(0, dx) + dx, max(0, -dy) + dy : ny - max(0, dy) + dy].reshape(-1)
        wab = 0.5 * (cost[a] + cost[b]) * math.hypot(dx, dy)
        src += [a, b]
        dst += [b, a]
        w += [wab, wab]
    graph = csr_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(nx * ny,) * 2)
    s, g = idx[int(start[0] / cell), int(start[1] / cell)], idx[int(goal[0] / cell), int(goal[1] / cell)]
    _, pred = dijkstra(graph, indices=s, return_predecessors=True)
    path = [g]
    while path[-1] != s:
        path.append(pred[path[-1]])
    xy = (np.array([[i // ny, i % ny] for i in path[::-1]]) + 0.5) * cell
    return ndimage.uniform_filter1d(xy, 15, axis=0, mode="nearest")


def _drive(m: vp.ElevationMap, path: np.ndarray | None, max_steps: int = 200):
    """The library's pure pursuit along ``path`` (or straight at the goal when None) in MuJoCo."""
    from vertiplan.planners.pure_pursuit import PurePursuit
    from vertiplan.sim import Simulator

    sim = Simulator(m, seed=0)
    state = sim.reset((0.3, 0.65, 0.0))
    goal = vp.Goal(2.8, 0.65)
    pilot = PurePursuit(lookahead=0.3, speed=0.35 if path is not None else 0.6)
    if path is not None:
        pilot.set_path(path)
    tilt = 0.0
    for _ in range(max_steps):
        state = sim.step(pilot.plan(state, goal).actions[0])
        tilt = max(tilt, abs(state.pose[3]), abs(state.pose[4]))
        if sim.failure or goal.reached(state.pose):
            break
    return goal.reached(state.pose), sim.failure, math.degrees(tilt)


@pytest.mark.parametrize("seed", [0, 3])
def test_rock_testbed_in_simulator(seed: int) -> None:
    """In MuJoCo, the straight drive along y = 0.65 fails on the rocks, a careful path reaches the goal."""
    m = generate("rock_testbed", seed=seed)
    reached, failure, _ = _drive(m, None)
    assert not reached and failure in ("rollover", "stuck")
    reached, failure, tilt = _drive(m, _careful_path(m, (0.3, 0.65), (2.8, 0.65)))
    assert reached and failure is None and tilt < 30.0


def test_cul_de_sac_u_opens_towards_the_start() -> None:
    m = generate("cul_de_sac")
    assert m.shape == (300, 150) and m.resolution == 0.02

    def h(x, y):
        return float(m.heights[int(x / 0.02), int(y / 0.02)])

    assert h(3.4, 1.5) > 0.4  # the bottom of the U blocks the straight line at y = 1.5
    assert h(2.8, 0.8) > 0.4 and h(2.8, 2.2) > 0.4  # the two arms
    assert h(2.8, 1.5) == 0.0 and h(1.0, 1.5) == 0.0  # open inside and towards the start
    assert h(3.4, 0.3) == 0.0 and h(4.5, 1.5) == 0.0  # a way round outside the U
    # a disc the robot's size can get from the start to the goal (round an arm), not straight through
    assert _passable(m, (0.5, 1.5), (5.5, 1.5))


def test_slope_course_draws_ramps_up_and_down_and_side_slopes() -> None:
    kinds = set()
    for seed in range(24):
        m = generate("slope_course", seed=seed)
        h = m.heights.astype(np.float64)
        gx, gy = np.gradient(h, m.resolution)
        deg_x, deg_y = np.degrees(np.arctan(np.abs(gx).max())), np.degrees(np.arctan(np.abs(gy).max()))
        if deg_y > 1.0:  # a side slope: rises along +y, steepest at the far end in x
            assert 19.5 <= deg_y <= 50.5 and h[-1, -1] > h[0, -1]
            kinds.add("side")
        else:
            assert 9.5 <= deg_x <= 50.5  # a ramp of 10 deg to max_deg; up (far end high) or down
            kinds.add("up" if h[-1].mean() > h[0].mean() else "down")
    assert kinds == {"side", "up", "down"}
    with pytest.raises(ValueError, match="max_deg"):
        generate("slope_course", max_deg=85.0)
