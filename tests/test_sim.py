"""Physical and API checks of the MuJoCo simulator (real MuJoCo, no mocks).

Test terrains are built here as ElevationMaps at 2 cm so that the file runs in a few seconds.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

import vertiplan as vp
from vertiplan.dynamics import Dynamics
from vertiplan.geometry import matrix_to_euler
from vertiplan.sim import OracleDynamics, Simulator
from vertiplan.sim.mjcf import ackermann_controls
from vertiplan.terrain.grid import fill_unknown

RES = 0.02


def grid(lx: float, ly: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centre coordinates X, Y (nx, ny) of a map of lx x ly metres with origin (0, 0)."""
    x = (np.arange(int(round(lx / RES))) + 0.5) * RES
    y = (np.arange(int(round(ly / RES))) + 0.5) * RES
    return np.meshgrid(x, y, indexing="ij")


def drive(sim: Simulator, action, seconds: float) -> np.ndarray:
    """Step ``action`` until a failure or ``seconds``; return the poses (T, 6) incl. the start."""
    poses = [sim.state.pose]
    for _ in range(int(round(seconds / vp.DT))):
        if sim.failure is not None:
            break
        poses.append(sim.step(action).pose)
    return np.asarray(poses)


def terrain_contacts(sim: Simulator) -> set[str]:
    """Names of robot geoms touching the terrain now."""
    names = set()
    for i in range(sim.data.ncon):
        c = sim.data.contact[i]
        a, b = sim.model.geom(c.geom1).name, sim.model.geom(c.geom2).name
        if "terrain" in (a, b):
            names.add(b if a == "terrain" else a)
    return names


def wheel_speed(sim: Simulator, name: str) -> float:
    return float(sim.data.qvel[sim.model.joint(f"wheel_{name}").dofadr[0]])


@pytest.fixture(scope="module")
def flat_sim() -> Simulator:
    return Simulator(vp.ElevationMap(np.zeros((300, 300)), RES))


# ----------------------------------------------------------------------------- terrain model
def test_hfield_matches_map_orientation_and_heights():
    # A tilted plane h = 0.1 x + 0.05 y + 0.2 tells x from y and the sign of each (row 0 is -y).
    X, Y = grid(2.0, 1.0)
    m = vp.ElevationMap(0.1 * X + 0.05 * Y + 0.2, RES, origin=(-1.0, 3.0))
    sim = Simulator(m)
    geomgroup = np.ones(6, dtype=np.uint8)
    geomid = np.zeros(1, dtype=np.int32)
    for x, y in [(-0.7, 3.2), (0.6, 3.2), (-0.7, 3.85), (0.4, 3.5)]:
        dist = mujoco.mj_ray(
            sim.model, sim.data, np.array([x, y, 5.0]), np.array([0, 0, -1.0]), geomgroup, 1, -1, geomid
        )
        want = 0.1 * (x + 1.0) + 0.05 * (y - 3.0) + 0.2
        assert sim.model.geom(geomid[0]).name == "terrain"
        assert 5.0 - dist == pytest.approx(want, abs=2e-3)
        assert float(sim.terrain_height(np.array([x, y]))) == pytest.approx(want, abs=1e-6)


def test_unknown_cells_take_the_nearest_known_height():
    h = np.zeros((10, 8))
    h[6:, :] = 0.3
    h[4, 3] = np.nan  # nearest known cells are at height 0 (x index 3 or 5? 3 and 5 both 0)
    h[8, 2] = np.nan  # inside the 0.3 block
    f, known = fill_unknown(h)
    assert f[4, 3] == 0.0 and f[8, 2] == pytest.approx(0.3)
    assert not np.isnan(f).any() and known.sum() == h.size - 2 and not known[4, 3]
    Simulator(vp.ElevationMap(h, RES))  # builds with NaN cells


def test_euler_convention_matches_geometry_module(flat_sim):
    sim = Simulator(vp.ElevationMap(np.zeros((60, 60)), RES))
    sim.reset((0.6, 0.6, 2.5))
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.normal(size=4)
        sim.data.qpos[3:7] = q / np.linalg.norm(q)
        mujoco.mj_kinematics(sim.model, sim.data)
        pose = sim.chassis_pose()
        ref = matrix_to_euler(torch.tensor(sim.data.xmat[sim._chassis].reshape(3, 3))).numpy()
        np.testing.assert_allclose(pose[3:], ref, atol=1e-9)


# ----------------------------------------------------------------------------- flat ground
def test_reset_settles_at_rest_on_flat_ground(flat_sim):
    st = flat_sim.reset((3.0, 3.0, 0.7))
    r = flat_sim.robot
    assert st.time == 0.0 and flat_sim.time == 0.0 and flat_sim.failure is None
    assert st.poses.shape == (vp.HISTORY, 6) and st.actions.shape == (vp.HISTORY, 2)
    np.testing.assert_array_equal(st.poses, np.repeat(st.pose[None], vp.HISTORY, 0))
    assert not st.actions.any()
    assert st.pose[:2] == pytest.approx([3.0, 3.0], abs=2e-3)
    assert st.pose[5] == pytest.approx(0.7, abs=2e-3)
    # Chassis centre = clearance + half height above ground (suspension at its static sag).
    assert st.pose[2] == pytest.approx(r.ground_clearance + 0.5 * r.chassis_height, abs=5e-3)
    assert abs(st.pose[3]) < 1e-3 and abs(st.pose[4]) < 1e-3
    assert np.abs(st.velocity).max() < 1e-2
    assert st.sim_state is not None


@pytest.mark.parametrize("throttle", [0.5, 1.0, -0.4])
def test_straight_driving_reaches_commanded_speed(flat_sim, throttle):
    flat_sim.reset((3.0, 3.0, 0.0))
    poses = drive(flat_sim, [throttle, 0.0], 2.0)
    v = (poses[-1, 0] - poses[-11, 0]) / 1.0  # mean speed over the last second
    want = throttle * flat_sim.robot.max_speed
    assert v == pytest.approx(want, rel=0.03), f"speed {v:.3f} m/s, want {want:.3f}"
    assert abs(poses[-1, 1] - 3.0) < 0.01 and abs(poses[-1, 5]) < 0.01  # straight


@pytest.mark.parametrize("steering", [0.5, -1.0])
def test_steady_turn_matches_ackermann_yaw_rate(flat_sim, steering):
    flat_sim.reset((3.0, 3.0, 0.0))
    throttle = 0.4
    poses = drive(flat_sim, [throttle, steering], 3.0)
    yaw = np.unwrap(poses[:, 5])
    rate = (yaw[-1] - yaw[-11]) / 1.0
    r = flat_sim.robot
    want = throttle * r.max_speed * math.tan(steering * r.max_steer) / r.wheelbase
    assert np.sign(rate) == np.sign(steering)  # steering > 0 turns left (yaw grows)
    assert rate == pytest.approx(want, rel=0.06), f"yaw rate {rate:.3f} rad/s, Ackermann {want:.3f}"
    # State.velocity is the world-frame twist: its wz is the yaw rate, |v_xy| the (rear-axle-ish) speed
    vel = flat_sim.state.velocity
    assert vel[5] == pytest.approx(rate, rel=0.03)
    assert np.hypot(vel[0], vel[1]) == pytest.approx(throttle * r.max_speed, rel=0.1)


def test_robot_spec_parameters_reach_the_model():
    r = vp.RobotSpec(mass=6.0, max_speed=0.6, friction=0.8, wheel_torque=0.9, wheelbase=0.36)
    sim = Simulator(vp.ElevationMap(np.zeros((150, 100)), RES), robot=r)
    assert sim.model.body_mass.sum() == pytest.approx(6.0)
    assert sim.model.geom("tyre_fl").friction[0] == pytest.approx(0.8)
    assert sim.model.geom("terrain").friction[0] == pytest.approx(0.8)
    wheel_acts = [sim.model.actuator(f"wheel_{n}") for n in ("fl", "fr", "rl", "rr")]
    assert all(a.forcerange[1] == pytest.approx(0.9) for a in wheel_acts)
    front = sim.model.body("knuckle_fl").pos[0] - sim.model.body("knuckle_rl").pos[0]
    assert front == pytest.approx(0.36)
    sim.reset((1.0, 1.0, 0.0))
    poses = drive(sim, [1.0, 0.0], 2.0)
    assert (poses[-1, 0] - poses[-11, 0]) == pytest.approx(0.6, rel=0.03)  # full throttle = max_speed


def test_ackermann_split_inner_wheel_steers_more():
    r = vp.RobotSpec.v4w()
    c = ackermann_controls(np.array([1.0, 1.0]), r)  # full left
    assert c[0] > r.max_steer > c[1] > 0  # left (inner) > bicycle angle > right (outer)
    R = r.wheelbase / math.tan(r.max_steer)
    assert math.tan(c[0]) == pytest.approx(r.wheelbase / (R - r.track / 2))
    assert math.tan(c[1]) == pytest.approx(r.wheelbase / (R + r.track / 2))
    assert c[4] < r.max_speed / r.wheel_radius < c[5]  # rear inner wheel slower than outer
    straight = ackermann_controls(np.array([0.5, 0.0]), r)
    np.testing.assert_allclose(straight, [0, 0] + [0.5 * r.max_speed / r.wheel_radius] * 4)


# ----------------------------------------------------------------------------- rocks and slopes
def test_rounded_015m_rock_is_climbed():
    X, Y = grid(3.0, 1.2)
    d = np.hypot((X - 1.5) / 0.3, (Y - 0.6) / 0.5)
    h = 0.15 * np.cos(np.minimum(d, 1.0) * np.pi / 2)  # smooth mound, 0.6 m long, across both tracks
    sim = Simulator(vp.ElevationMap(h, RES))
    sim.reset((0.5, 0.6, 0.0))
    poses = drive(sim, [0.5, 0.0], 4.5)
    assert sim.failure is None
    assert poses[:, 0].max() > 2.3  # crossed the rock (it ends at x = 1.8)
    assert poses[:, 2].max() > poses[0, 2] + 0.08  # and went over it, not around it


@pytest.mark.parametrize("shape", ["ellipsoid", "capsules"])
def test_tall_steep_rock_leaves_robot_stuck_with_spinning_wheels(shape):
    X, Y = grid(3.0, 1.2)
    d = np.hypot((X - 1.5) / 0.2, (Y - 0.6) / 0.5)
    h = 0.30 * np.sqrt(np.clip(1.0 - d**2, 0.0, 1.0))  # 0.30 m half-ellipsoid, near-vertical flank
    sim = Simulator(vp.ElevationMap(h, RES), chassis_shape=shape)
    sim.reset((0.6, 0.6, 0.0))
    poses = drive(sim, [1.0, 0.0], 8.0)
    assert sim.failure == "stuck"
    assert 3.0 <= sim.time <= 6.0
    assert poses[:, 0].max() < 1.35  # never got onto the rock (its flank starts at x = 1.3)
    assert abs(sim.state.pose[4]) < math.radians(15)
    # Wheels turning, body not moving: rear tyres spin at > half the commanded speed.
    w_cmd = sim.robot.max_speed / sim.robot.wheel_radius
    assert min(wheel_speed(sim, "rl"), wheel_speed(sim, "rr")) > 0.5 * w_cmd
    assert np.linalg.norm(sim.state.velocity[:2]) < 0.02


@pytest.mark.parametrize("shape", ["ellipsoid", "capsules"])
def test_narrow_rock_between_tyre_tracks_high_centres_robot(shape):
    X, Y = grid(3.0, 1.2)
    r = vp.RobotSpec.v4w()
    # A 0.15 m ridge, ~0.1 m wide (well inside the 0.215 m gap between the tyres), rising over 0.3 m.
    h = 0.15 * np.clip((X - 1.0) / 0.3, 0.0, 1.0) * np.exp(-0.5 * ((Y - 0.6) / 0.03) ** 2)
    assert (h[:, np.abs(Y[0] - 0.6) > 0.5 * (r.track - r.wheel_width)] < 0.01).all()
    sim = Simulator(vp.ElevationMap(h, RES), chassis_shape=shape)
    sim.reset((0.5, 0.6, 0.0))
    drive(sim, [0.5, 0.0], 10.0)
    assert sim.failure == "stuck"
    assert any(g.startswith("chassis_") for g in terrain_contacts(sim))  # resting on its belly
    assert sim.state.pose[2] > r.ground_clearance + 0.5 * r.chassis_height + 0.04  # lifted by the rock


def test_steepening_side_slope_ends_in_rollover():
    X, Y = grid(4.0, 2.0)
    theta = np.radians(60.0 * np.clip((X - 0.5) / 3.0, 0.0, 1.0))  # 0 deg at x=0.5 to 60 at x=3.5
    h = np.tan(theta) * (Y - 1.0)
    h -= h.min()
    # Grippy tyres (mu 1.2: sliding starts at 50 deg) so that tipping (~46 deg) comes first; with
    # mu = 1.0 the robot slides downhill at 45 deg instead (and then noses over).
    sim = Simulator(vp.ElevationMap(h, RES), robot=vp.RobotSpec(friction=1.2))
    sim.reset((0.4, 1.0, 0.0))
    poses = drive(sim, [0.4, 0.0], 15.0)
    assert sim.failure == "rollover"
    assert abs(sim.state.pose[3]) > math.radians(60)  # rolled (not pitched) over
    slope_at_failure = 60.0 * np.clip((poses[-1, 0] - 0.5) / 3.0, 0.0, 1.0)
    assert 40.0 < slope_at_failure < 52.0  # tips near its static tip angle (~46 deg), not at 60
    assert abs(poses[-1, 1] - 1.0) < 0.3  # tipped over, did not slide down the slope first
    with pytest.raises(RuntimeError, match="rollover"):
        sim.step([0.4, 0.0])


def test_driving_off_the_map_edge_is_off_map():
    sim = Simulator(vp.ElevationMap(np.zeros((100, 60)), RES))
    sim.reset((1.0, 0.6, 0.0))
    poses = drive(sim, [0.6, 0.0], 5.0)
    assert sim.failure == "off_map"
    # flagged on the step the front wheel centres left the map (x_max = 2.0)
    half_l = 0.5 * sim.robot.wheelbase
    assert poses[-1, 0] + half_l > 2.0 and poses[-2, 0] + half_l <= 2.0
    with pytest.raises(RuntimeError, match="off_map"):
        sim.step([0.0, 0.0])
    sim.reset((1.0, 0.6, 0.0))  # reset starts a new episode
    assert sim.failure is None


@pytest.mark.parametrize("slope_deg", [20.0, 40.0])
def test_reset_on_a_side_slope_lands_on_four_wheels(slope_deg):
    X, Y = grid(2.0, 2.0)
    sim = Simulator(vp.ElevationMap(np.tan(np.radians(slope_deg)) * Y, RES))
    st = sim.reset((1.0, 1.0, 0.0))
    assert sim.failure is None
    # body roll = slope + a few degrees of suspension lean (downhill springs carry more load)
    assert math.degrees(st.pose[3]) == pytest.approx(slope_deg, abs=5.0)
    assert abs(st.pose[1] - 1.0) < 0.05  # braked wheels hold it (friction 1.0 holds up to 45 deg)
    assert terrain_contacts(sim) >= {"tyre_fl", "tyre_fr", "tyre_rl", "tyre_rr"}


def test_stuck_needs_commanded_throttle():
    # Standing still with zero throttle for longer than the window is not "stuck".
    sim = Simulator(vp.ElevationMap(np.zeros((60, 60)), RES))
    sim.reset((0.6, 0.6, 0.0))
    drive(sim, [0.0, 0.5], 4.0)
    assert sim.failure is None and sim.time == pytest.approx(4.0)


# ----------------------------------------------------------------------------- determinism, state
def _random_actions(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.cumsum(rng.normal(scale=0.3, size=(n, 2)), axis=0)
    return np.clip(a, -1, 1) * [1.0, 1.0]


def _bumpy_map() -> vp.ElevationMap:
    X, Y = grid(3.0, 1.6)
    return vp.ElevationMap(0.05 + 0.05 * np.sin(3 * X) * np.cos(4 * Y), RES)


def test_same_seed_and_actions_give_the_same_trajectory():
    m = _bumpy_map()
    acts = np.abs(_random_actions(3, 25)) * [0.6, 1.0]
    runs = []
    for _ in range(2):
        sim = Simulator(m, seed=7)
        sim.reset((1.0, 0.8, 0.2))
        runs.append(np.array([sim.step(a).pose for a in acts]))
    np.testing.assert_array_equal(runs[0], runs[1])
    # friction jitter is drawn from the seed: same seed same result, another seed differs
    jit = []
    for seed in (1, 1, 2):
        sim = Simulator(m, seed=seed, friction_jitter=0.3)
        sim.reset((1.0, 0.8, 0.2))
        jit.append(np.array([sim.step(a).pose for a in acts]))
    np.testing.assert_array_equal(jit[0], jit[1])
    assert np.abs(jit[0] - jit[2]).max() > 1e-6


def test_history_alignment_after_steps():
    sim = Simulator(_bumpy_map())
    st0 = sim.reset((1.0, 0.8, 0.0))
    acts = [np.array([0.3, 0.1 * k]) for k in range(1, 4)]
    states = [sim.step(a) for a in acts]
    st = states[-1]
    np.testing.assert_array_equal(st.poses[-1], st.pose)
    np.testing.assert_array_equal(st.actions[-3:], np.array(acts))  # actions[k] ended at poses[k]
    np.testing.assert_array_equal(st.poses[-4], st0.pose)
    np.testing.assert_array_equal(st.poses[-2], states[-2].pose)
    assert not st.actions[:-3].any()
    assert st.time == pytest.approx(0.3) and sim.time == pytest.approx(0.3)


def test_physics_state_round_trip_reproduces_the_future():
    sim = Simulator(_bumpy_map())
    sim.reset((1.0, 0.8, 0.0))
    for _ in range(5):
        sim.step([0.5, 0.3])
    saved = sim.get_physics_state()
    a = [np.array([0.6, -0.4 + 0.1 * k]) for k in range(8)]
    first = np.array([sim.step(x).pose for x in a])
    sim.set_physics_state(saved)
    np.testing.assert_array_equal(sim.chassis_pose(), sim.state.poses[-9])
    second = np.array([sim.step(x).pose for x in a])
    np.testing.assert_array_equal(first, second)
    with pytest.raises(ValueError, match="shape"):
        sim.set_physics_state(saved[:-1])


# ----------------------------------------------------------------------------- bad input
def test_bad_actions_and_poses_raise_value_error():
    sim = Simulator(vp.ElevationMap(np.zeros((60, 60)), RES))
    with pytest.raises(RuntimeError, match="reset"):
        sim.step([0.0, 0.0])
    sim.reset((0.6, 0.6, 0.0))
    for bad, msg in [
        ([1.2, 0.0], r"\[-1, 1\]"),
        ([0.0, -1.01], r"\[-1, 1\]"),
        ([np.nan, 0.0], "non-finite"),
        ([0.1, 0.2, 0.3], "shape"),
        ("go", "numeric"),
    ]:
        with pytest.raises(ValueError, match=msg):
            sim.step(bad)
    assert sim.time == 0.0  # rejected actions did not advance time
    with pytest.raises(ValueError, match="outside the map"):
        sim.reset((5.0, 0.6, 0.0))
    with pytest.raises(ValueError, match="edge"):
        sim.reset((0.05, 0.6, 0.0))
    with pytest.raises(ValueError, match=r"\(x, y, yaw\)"):
        sim.reset((0.6, 0.6))
    with pytest.raises(ValueError, match="physics_dt"):
        Simulator(sim.map, physics_dt=0.003)
    with pytest.raises(ValueError, match="ElevationMap"):
        Simulator(np.zeros((10, 10)))
    with pytest.raises(ValueError, match="chassis_shape"):
        Simulator(sim.map, chassis_shape="box")


# ----------------------------------------------------------------------------- oracle
def test_rollout_in_chunks_equals_one_call(monkeypatch):
    import vertiplan.sim.simulator as simmod

    sim = Simulator(_bumpy_map(), n_threads=1)
    sim.reset((1.0, 0.8, 0.3))
    acts = np.stack([np.abs(_random_actions(s, 4)) * [0.7, 1.0] for s in range(5)])
    whole = sim.rollout(acts)
    monkeypatch.setattr(simmod, "ROLLOUT_CHUNK_STEPS", 400)  # 2 sequences of 200 steps per call
    np.testing.assert_array_equal(sim.rollout(acts), whole)


def test_rollout_matches_stepping_and_leaves_sim_untouched():
    sim = Simulator(_bumpy_map(), n_threads=2)
    sim.reset((1.0, 0.8, 0.3))
    sim.step([0.4, 0.2])
    acts = np.stack([np.abs(_random_actions(s, 12)) * [0.7, 1.0] for s in range(3)])
    before = sim.get_physics_state()
    poses = sim.rollout(acts)
    assert poses.shape == (3, 12, 6)
    np.testing.assert_array_equal(sim.get_physics_state(), before)
    assert np.abs(poses[0] - poses[1]).max() > 1e-3  # different actions, different futures
    stepped = np.array([sim.step(a).pose for a in acts[1]])
    np.testing.assert_allclose(poses[1], stepped, atol=1e-9)
    # from an explicit earlier state (State.sim_state)
    again = sim.rollout(acts[:1], physics_state=before)
    np.testing.assert_allclose(again[0], poses[0], atol=1e-9)
    with pytest.raises(ValueError, match=r"\(K, H, 2\)"):
        sim.rollout(acts[0])
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        sim.rollout(acts * 2.0)
    with pytest.raises(ValueError, match="physics_state"):
        sim.rollout(acts, physics_state=before[:5])


def test_oracle_dynamics_implements_the_protocol():
    sim = Simulator(_bumpy_map(), n_threads=1)
    st = sim.reset((1.0, 0.8, 0.0))
    oracle = OracleDynamics(sim)
    assert isinstance(oracle, Dynamics)
    acts = torch.zeros(2, 5, 2)
    acts[1, :, 0] = 0.5
    out = oracle.rollout(st, acts, sim.map)
    assert out.dtype == torch.float32 and out.shape == (2, 5, 6)
    assert float(out[1, -1, 0] - st.pose[0]) > 0.15  # drives forward ~0.25 m in 0.5 s
    assert float((out[0, -1, :2] - torch.tensor(st.pose[:2])).abs().max()) < 0.01
    with pytest.raises(ValueError, match="own map"):
        oracle.rollout(st, acts, _bumpy_map())
    with pytest.raises(ValueError, match="sim_state"):
        oracle.rollout(vp.State.at_rest(st.pose), acts, sim.map)
    # one start per sample (the Dynamics list form): the same as one rollout per start
    for _ in range(3):
        st2 = sim.step(np.array([0.6, 0.3]))
    both = oracle.rollout([st, st2], acts, sim.map)
    one = torch.cat([oracle.rollout(st, acts[:1], sim.map), oracle.rollout(st2, acts[1:], sim.map)])
    torch.testing.assert_close(both, one, atol=1e-6, rtol=0)
    assert float((both[1, -1, :2] - out[1, -1, :2]).abs().max()) > 0.01  # the starts really differ
    with pytest.raises(ValueError, match="one per sample"):
        oracle.rollout([st], acts, sim.map)


def test_fine_map_collides_against_a_2cm_hfield_over_the_same_extent():
    # A 1 cm map of a tilted plane: the collision hfield is resampled to <= 2 cm spacing, covers the
    # same cell-centre box, and still matches the plane (bilinear resampling is exact on a plane).
    x = (np.arange(151) + 0.5) * 0.01
    y = (np.arange(81) + 0.5) * 0.01
    X, Y = np.meshgrid(x, y, indexing="ij")
    m = vp.ElevationMap(0.1 * X - 0.05 * Y + 0.1, 0.01, origin=(0.5, -0.2))
    fine = Simulator(m, collision_resolution=None)
    coarse = Simulator(m)
    assert (fine.model.hfield_ncol[0], fine.model.hfield_nrow[0]) == (151, 81)
    assert (coarse.model.hfield_ncol[0], coarse.model.hfield_nrow[0]) == (76, 41)
    np.testing.assert_allclose(coarse.model.hfield_size[0][:2], fine.model.hfield_size[0][:2])
    geomgroup, geomid = np.ones(6, dtype=np.uint8), np.zeros(1, dtype=np.int32)
    for px, py in [(0.6, -0.1), (1.9, 0.5), (1.234, 0.217)]:
        d = mujoco.mj_ray(
            coarse.model,
            coarse.data,
            np.array([px, py, 5.0]),
            np.array([0, 0, -1.0]),
            geomgroup,
            1,
            -1,
            geomid,
        )
        assert 5.0 - d == pytest.approx(0.1 * (px - 0.5) - 0.05 * (py + 0.2) + 0.1, abs=2e-3)
    with pytest.raises(ValueError, match="collision_resolution"):
        Simulator(m, collision_resolution=0.0)
    with pytest.raises(ValueError, match="tyre_shape"):
        Simulator(m, tyre_shape="box")
