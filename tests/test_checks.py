"""vertiplan.checks: the one input-type check every entry point uses (maps, robots, goals, states)."""

import re

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.checks import (
    check_goal,
    check_map,
    check_nonneg,
    check_positive,
    check_state,
    check_type,
    public_name,
    resolve_robot,
)
from vertiplan.terrain import MapGrid


def _map() -> vp.ElevationMap:
    return vp.ElevationMap(np.zeros((20, 10)), resolution=0.05)


def _state() -> vp.State:
    return vp.State(pose=np.zeros(6), poses=np.zeros((vp.HISTORY, 6)), actions=np.zeros((vp.HISTORY, 2)))


def test_public_name_is_the_shortest_exporting_package():
    from vertiplan.sim import Simulator

    assert public_name(vp.ElevationMap) == "vertiplan.ElevationMap"  # defined in vertiplan.types
    assert public_name(MapGrid) == "vertiplan.terrain.MapGrid"  # defined in vertiplan.terrain.grid
    assert public_name(Simulator) == "vertiplan.sim.Simulator"  # defined in vertiplan.sim.simulator
    assert public_name(torch.Tensor) == "torch.Tensor"

    class Local:
        pass

    # a class no package exports keeps its full module path
    assert public_name(Local) == f"{__name__}.{Local.__qualname__}"


def test_checks_return_their_argument():
    m, g, s, r = _map(), vp.Goal(1.0, 0.5), _state(), vp.RobotSpec.v4w()
    assert check_map(m) is m
    assert check_goal(g) is g
    assert check_state(s) is s
    assert resolve_robot(r) is r
    assert check_type(m, (vp.ElevationMap, MapGrid), "map") is m


def test_resolve_robot_defaults_to_v4w():
    assert resolve_robot(None) == vp.RobotSpec.v4w()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: check_map(np.zeros((4, 4))), "map must be a vertiplan.ElevationMap, got ndarray"),
        (lambda: check_map("a.npz", "save_map: m"), "save_map: m must be a vertiplan.ElevationMap, got str"),
        (lambda: check_goal((1.0, 2.0)), "goal must be a vertiplan.Goal, got tuple"),
        (lambda: check_state(np.zeros(6), "state[3]"), "state[3] must be a vertiplan.State, got ndarray"),
        (lambda: resolve_robot({"wheelbase": 0.3}), "robot must be a vertiplan.RobotSpec, got dict"),
        (
            lambda: check_type(None, (vp.ElevationMap, MapGrid), "CostContext.map"),
            "CostContext.map must be a vertiplan.ElevationMap or vertiplan.terrain.MapGrid, got NoneType",
        ),
        (
            lambda: check_type(3, vp.Planner, "planner", what="vertiplan.Planner (plan, set_map, reset)"),
            "planner must be a vertiplan.Planner (plan, set_map, reset), got int",
        ),
    ],
)
def test_wrong_type_is_a_value_error_naming_argument_class_and_type_received(call, message):
    with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
        call()


def test_number_checks_return_floats_and_name_the_bad_value():
    assert check_positive("resolution", 1) == 1.0 and isinstance(check_positive("r", np.float32(0.5)), float)
    assert check_nonneg("height", 0) == 0.0
    for bad in (0.0, -1.0, float("nan"), float("inf"), None, "abc"):
        with pytest.raises(ValueError, match=r"^resolution must be a finite positive number, got "):
            check_positive("resolution", bad)
    for bad in (-1e-9, float("nan"), None, "abc"):
        with pytest.raises(ValueError, match=r"^height must be a finite number >= 0, got "):
            check_nonneg("height", bad)
    # the core types and the generators report through them
    with pytest.raises(ValueError, match=r"^Goal.tolerance must be a finite positive number, got -1"):
        vp.Goal(1.0, 1.0, tolerance=-1)
    with pytest.raises(ValueError, match=r"^length must be a finite positive number, got 'x'"):
        vp.terrain.generate("step", length="x")


def test_entry_points_report_through_the_helper(tmp_path):
    """A few of the places that use it: same message shape, and checks that did not exist before
    (a planner's robot) now refuse a wrong type at construction instead of failing later."""
    from vertiplan.models.kinematic import KinematicDynamics
    from vertiplan.planners.pure_pursuit import PurePursuit

    with pytest.raises(ValueError, match=r"^robot must be a vertiplan\.RobotSpec, got str$"):
        PurePursuit(robot="v4w")
    with pytest.raises(ValueError, match=r"^robot must be a vertiplan\.RobotSpec, got dict$"):
        KinematicDynamics(robot={})
    with pytest.raises(
        ValueError, match=r"^map must be a vertiplan\.ElevationMap or vertiplan\.terrain\.MapGrid"
    ):
        vp.terrain.extract_patches(np.zeros((40, 40)), np.zeros((1, 6)))
    with pytest.raises(ValueError, match=r"^save_map: m must be a vertiplan\.ElevationMap, got ndarray$"):
        vp.save_map(np.zeros((4, 4)), tmp_path / "m.npz")
    assert not (tmp_path / "m.npz").exists()
