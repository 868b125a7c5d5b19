"""Core value types: validation at construction, conventions, round trips."""

import math

import numpy as np
import pytest

import vertiplan as vp


def test_elevation_map_geometry():
    m = vp.ElevationMap(np.zeros((310, 130)), resolution=0.01, origin=(1.0, -2.0))
    assert m.shape == (310, 130)
    assert m.size == pytest.approx((3.1, 1.3))
    assert m.bounds == pytest.approx((1.0, 4.1, -2.0, -0.7))
    assert m.heights.dtype == np.float32
    assert not m.heights.flags.writeable


def test_elevation_map_does_not_freeze_callers_array():
    a = np.zeros((4, 4), np.float32)
    m = vp.ElevationMap(a, 0.1)
    a[0, 0] = 5.0  # still writable, and the map keeps its own copy
    assert m.heights[0, 0] == 0.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"heights": np.zeros(5), "resolution": 0.1}, "heights"),
        ({"heights": np.zeros((1, 5)), "resolution": 0.1}, "heights"),
        ({"heights": np.full((3, 3), np.nan), "resolution": 0.1}, "all NaN"),
        ({"heights": np.full((3, 3), np.inf), "resolution": 0.1}, "inf"),
        ({"heights": np.zeros((3, 3)), "resolution": float("nan")}, "resolution"),
        ({"heights": np.zeros((3, 3)), "resolution": -0.1}, "resolution"),
        ({"heights": np.zeros((3, 3)), "resolution": 0.1, "origin": (0.0, float("inf"))}, "origin"),
        ({"heights": np.zeros((3, 3)), "resolution": 0.1, "origin": (0.0,)}, "origin"),
        ({"heights": np.zeros((3, 3)), "resolution": 0.1, "layers": {"var": np.zeros((2, 2))}}, "var"),
    ],
)
def test_elevation_map_rejects_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        vp.ElevationMap(**kwargs)


def test_elevation_map_stats_ignore_nan():
    h = np.zeros((4, 4))
    h[0, 0] = np.nan
    h[1, 1] = 0.5
    m = vp.ElevationMap(h, 0.1)
    assert m.unknown_fraction == pytest.approx(1 / 16)
    assert m.height_range() == pytest.approx((0.0, 0.5))


def test_robot_spec_defaults_and_round_trip():
    r = vp.RobotSpec.v4w()
    assert (r.wheelbase, r.track, r.wheel_radius, r.max_steer) == (0.32, 0.26, 0.06, 0.6)
    assert vp.RobotSpec.from_dict(r.to_dict()) == r
    with pytest.raises(ValueError, match="mass"):
        vp.RobotSpec(mass=-1.0)
    with pytest.raises(ValueError, match="bogus"):
        vp.RobotSpec.from_dict({"bogus": 1.0})


def test_state_at_rest_and_validation():
    s = vp.State.at_rest([0.3, 0.65, 0.11, 0.0, 0.0, 0.2])
    assert s.poses.shape == (vp.HISTORY, 6) and s.actions.shape == (vp.HISTORY, 2)
    assert np.array_equal(s.poses[-1], s.pose)
    assert not s.actions.any()
    with pytest.raises(ValueError, match="State.pose"):
        vp.State(pose=np.zeros(5), poses=np.zeros((20, 6)), actions=np.zeros((20, 2)))
    with pytest.raises(ValueError, match="history"):
        vp.State(pose=np.zeros(6), poses=np.zeros((20, 6)), actions=np.zeros((19, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        vp.State(pose=np.full(6, np.nan), poses=np.zeros((20, 6)), actions=np.zeros((20, 2)))


def test_goal():
    g = vp.Goal(2.8, 0.65)
    assert g.tolerance == 0.2
    assert g.reached(np.array([2.7, 0.7, 0, 0, 0, 0]))
    assert not g.reached(np.array([2.5, 0.65, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="Goal.x"):
        vp.Goal(math.nan, 0.0)
    with pytest.raises(ValueError, match="tolerance"):
        vp.Goal(0.0, 0.0, tolerance=0.0)


def test_plan_shapes_checked():
    p = vp.Plan(actions=np.zeros((10, 2)), poses=np.zeros((10, 6)), cost=1.0)
    assert p.cost == 1.0 and p.info == vp.PlanInfo()
    with pytest.raises(ValueError, match="Plan.actions"):
        vp.Plan(actions=np.zeros((10, 3)), poses=np.zeros((10, 6)), cost=1.0)
