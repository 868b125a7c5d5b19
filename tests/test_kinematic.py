"""KinematicDynamics: exact planar Ackermann kinematics, terrain attitude, batching, and agreement
with the MuJoCo simulator (the real one, no mocks) on flat ground and on a ramp."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.dynamics import Dynamics
from vertiplan.models.kinematic import KinematicDynamics
from vertiplan.sim import Simulator
from vertiplan.terrain import rest_height_of

ROBOT = vp.RobotSpec.v4w()


def plane(slope_x: float = 0.0, slope_y: float = 0.0, lx: float = 6.0, ly: float = 6.0, res: float = 0.02):
    x = (np.arange(int(round(lx / res))) + 0.5) * res
    y = (np.arange(int(round(ly / res))) + 0.5) * res
    X, Y = np.meshgrid(x, y, indexing="ij")
    return vp.ElevationMap(slope_x * X + slope_y * Y + 1.0, res)


def const_actions(K: int, H: int, throttle: float, steer: float) -> torch.Tensor:
    return torch.tensor([throttle, steer], dtype=torch.float32).repeat(K, H, 1)


def test_is_a_dynamics_and_default_rest_height_is_the_spec_one():
    kd = KinematicDynamics()
    assert isinstance(kd, Dynamics)
    assert kd.name == "kinematic" and kd.device == torch.device("cpu")
    assert kd.rest_height == pytest.approx(ROBOT.ground_clearance + 0.5 * ROBOT.chassis_height)
    assert KinematicDynamics(rest_height=0.2).rest_height == 0.2
    with pytest.raises(ValueError, match="rest_height"):
        KinematicDynamics(rest_height=float("nan"))


def test_straight_drive_on_flat_ground_is_v_times_t():
    m = plane()
    yaw0 = 0.3
    state = vp.State.at_rest([1.0, 2.0, 1.11, 0.0, 0.0, yaw0])
    H, thr = 30, 0.7
    out = KinematicDynamics().rollout(state, const_actions(1, H, thr, 0.0), m)[0].double()
    t = torch.arange(1, H + 1, dtype=torch.float64) * vp.DT
    v = thr * ROBOT.max_speed
    torch.testing.assert_close(out[:, 0], 1.0 + v * t * math.cos(yaw0), atol=2e-5, rtol=0)
    torch.testing.assert_close(out[:, 1], 2.0 + v * t * math.sin(yaw0), atol=2e-5, rtol=0)
    torch.testing.assert_close(out[:, 5], torch.full((H,), yaw0, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(out[:, 2], torch.full((H,), 1.0 + rest_height_of(ROBOT), dtype=torch.float64))
    assert out[:, 3:5].abs().max() < 1e-5


def test_constant_turn_has_the_ackermann_yaw_rate_and_radius():
    m = plane()
    state = vp.State.at_rest([3.0, 3.0, 1.11, 0.0, 0.0, 0.0])
    thr, steer, H = 0.5, -0.8, 40
    out = KinematicDynamics().rollout(state, const_actions(1, H, thr, steer), m)[0].double()
    delta = steer * ROBOT.max_steer
    rate = thr * ROBOT.max_speed * math.tan(delta) / ROBOT.wheelbase
    expect = torch.tensor([rate * vp.DT * (h + 1) for h in range(H)], dtype=torch.float64)
    err = torch.remainder(out[:, 5] - expect + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-5
    # the rear axle turns on radius R = wheelbase / tan(delta) around the turn centre (right turn); the
    # chassis centre (the pose point, half a wheelbase ahead) on radius sqrt(R^2 + (wheelbase/2)^2)
    R = ROBOT.wheelbase / math.tan(abs(delta))
    centre = torch.tensor([3.0 - ROBOT.wheelbase / 2, 3.0 - R], dtype=torch.float64)
    dist = torch.linalg.vector_norm(out[:, :2] - centre, dim=-1)
    expect_r = math.hypot(R, ROBOT.wheelbase / 2)
    torch.testing.assert_close(dist, torch.full((H,), expect_r, dtype=torch.float64), atol=5e-5, rtol=0)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.5])
def test_attitude_and_height_follow_a_known_ramp(yaw):
    sx, sy = 0.25, -0.1
    m = plane(sx, sy)
    state = vp.State.at_rest([3.0, 3.0, 2.0, 0.0, 0.0, yaw])
    out = KinematicDynamics().rollout(state, const_actions(1, 10, 0.4, 0.0), m)[0].double()
    # slopes along / across the heading, then the plane's exact attitude
    c, s = math.cos(yaw), math.sin(yaw)
    along, across = sx * c + sy * s, -sx * s + sy * c
    pitch = -math.atan(along)
    roll = math.atan2(across, math.sqrt(1 + along**2))
    z = 1.0 + sx * out[:, 0] + sy * out[:, 1] + rest_height_of(ROBOT) * math.sqrt(1 + sx**2 + sy**2)
    torch.testing.assert_close(out[:, 2], z, atol=1e-4, rtol=0)
    assert (out[:, 3] - roll).abs().max() < 1e-4
    assert (out[:, 4] - pitch).abs().max() < 1e-4
    # the body's up axis is the plane normal
    up = vp.geometry.up_vector(out[:, 3:])
    n = torch.tensor([-sx, -sy, 1.0], dtype=torch.float64)
    torch.testing.assert_close(up, (n / n.norm()).expand_as(up), atol=1e-4, rtol=0)


def test_rollout_is_batched_and_deterministic():
    m = vp.terrain.generate("rock_testbed", seed=1)
    state = vp.State.at_rest([0.6, 0.65, 0.2, 0.0, 0.0, 0.1])
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(8, 15, 2, generator=g) * 2 - 1
    kd = KinematicDynamics()
    full = kd.rollout(state, actions, m)
    one = kd.rollout(state, actions[:1], m)
    assert full.shape == (8, 15, 6) and full.dtype == torch.float32 and torch.isfinite(full).all()
    torch.testing.assert_close(one[0], full[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(kd.rollout(state, actions, m), full, atol=0, rtol=0)


def test_bad_actions_raise():
    m = plane()
    state = vp.State.at_rest([3.0, 3.0, 1.1, 0.0, 0.0, 0.0])
    kd = KinematicDynamics()
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        kd.rollout(state, torch.full((2, 3, 2), 1.5), m)
    with pytest.raises(ValueError, match="shape"):
        kd.rollout(state, torch.zeros(3, 2), m)
    with pytest.raises(ValueError, match="non-finite"):
        kd.rollout(state, torch.full((1, 3, 2), float("nan")), m)


def drive(sim: Simulator, action, n: int) -> np.ndarray:
    return np.asarray([sim.step(np.asarray(action, dtype=float)).pose for _ in range(n)])


def test_agrees_with_the_simulator_on_flat_ground_turning():
    m = plane(lx=4.0, ly=3.0)
    sim = Simulator(m, seed=0)
    state = sim.reset((2.0, 0.8, 0.0))
    # at rest: the simulator's chassis z is the kinematic model's rest height above the ground
    assert state.pose[2] - 1.0 == pytest.approx(rest_height_of(ROBOT), abs=2e-3)
    action = [0.5, 0.6]
    drive(sim, action, 20)  # reach steady state
    start = sim.state
    pred = KinematicDynamics().rollout(start, const_actions(1, 20, *action), m)[0].numpy()
    real = drive(sim, action, 20)
    rate_sim = (np.unwrap(real[:, 5])[-1] - start.pose[5]) / 2.0
    rate_model = (np.unwrap(pred[:, 5])[-1] - start.pose[5]) / 2.0
    assert rate_model == pytest.approx(rate_sim, rel=0.06)
    assert np.linalg.norm(pred[-1, :2] - real[-1, :2]) < 0.04  # after 2 s of turning, ~1 m of arc
    assert np.abs(pred[:, 2] - real[:, 2]).max() < 3e-3


def test_agrees_with_the_simulator_on_a_ramp():
    slope = 12.0
    m = vp.terrain.generate("ramp", slope_deg=slope, run_in=1.0, length=5.0, width=2.0)
    sim = Simulator(m, seed=0)
    sim.reset((0.5, 1.0, 0.0))
    drive(sim, [0.6, 0.0], 25)  # 1.5 m: now on the slope
    start = sim.state
    assert start.pose[0] > 1.0 + 0.3
    pred = KinematicDynamics().rollout(start, const_actions(1, 10, 0.6, 0.0), m)[0].numpy()
    real = drive(sim, [0.6, 0.0], 10)
    assert abs(pred[-1, 4] - (-math.radians(slope))) < 1e-3  # the model sits exactly on the plane
    assert np.abs(pred[:, 4] - real[:, 4]).max() < math.radians(1.5)  # and the simulator nearly so
    assert np.abs(pred[:, 2] - real[:, 2]).max() < 0.01
    assert np.abs(pred[:, 3]).max() < 1e-3  # the simulator heads almost straight up the slope
