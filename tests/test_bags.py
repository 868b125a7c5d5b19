"""vertiplan.bags / vertiplan.bag_writer: GridMap streams, recorded state and commands on the control
grid, and simulated runs exported as bags; real rosbags reader and writer, all three formats, and
grid_map's own demo bags (read from the shared data folder, skipped with the reason where absent)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import vertiplan as vp
from vertiplan import bags
from vertiplan.bag_writer import DEFAULT_START_TIME, BagRecorder, crop_around
from vertiplan.geometry import euler_to_matrix, euler_to_quat, quat_to_euler

pytestmark = pytest.mark.usefixtures("one_thread")

FORMATS = (".bag", ".db3", ".mcap")
ROOT = Path(__file__).resolve().parents[1]


def _grid_map_demo() -> Path | None:
    env = os.environ.get("VERTIPLAN_GRID_MAP_DEMO")
    cands = [Path(env)] if env else []
    cands += [p / "shared" / "data" / "grid_map_demo" for p in (ROOT.parent, ROOT.parent.parent)]
    return next((c for c in cands if (c / "ros2").is_dir()), None)


DEMO = _grid_map_demo()
needs_demo = pytest.mark.skipif(
    DEMO is None,
    reason="grid_map demo bags not found (../shared/data/grid_map_demo or $VERTIPLAN_GRID_MAP_DEMO)",
)


# ------------------------------------------------------------------------------- real grid_map bags
@needs_demo
def test_ros2_demo_bag_streams_all_four_maps() -> None:
    got = list(bags.iter_maps(DEMO / "ros2", topic="/grid_map"))
    assert len(got) == 4
    stamps = [t for t, _ in got]
    assert stamps == sorted(stamps)
    for i, (_, m) in enumerate(got):
        ref = vp.load_map(DEMO / "ros2", topic="/grid_map", index=i)
        assert m.shape == ref.shape == (40, 120)
        np.testing.assert_array_equal(m.heights, ref.heights)
        assert m.origin == ref.origin and "color" in m.layers
    # the bare .db3 file reads the same as the directory
    db3 = next((DEMO / "ros2").glob("*.db3"))
    assert len(list(bags.iter_maps(db3))) == 4


@needs_demo
def test_ros1_demo_bag_stream_equals_static_loader() -> None:
    (t, m), *rest = list(bags.iter_maps(DEMO / "grid_map.bag"))
    assert not rest and t > 0
    np.testing.assert_array_equal(m.heights, vp.load_map(DEMO / "grid_map.bag").heights)
    with pytest.raises(ValueError, match="not a pose"):
        bags.read_poses(DEMO / "grid_map.bag", "/grid_map")


# -------------------------------------------------------------------------------- quaternions
def test_quaternion_euler_convention_matches_rotation_matrix() -> None:
    rng = np.random.default_rng(0)
    rpy = np.stack([rng.uniform(-1.2, 1.2, 50), rng.uniform(-1.4, 1.4, 50), rng.uniform(-3.1, 3.1, 50)], 1)
    R = euler_to_matrix(torch.as_tensor(rpy)).numpy()
    xyzw = Rotation.from_matrix(R).as_quat()  # independent conversion (scipy, x y z w)
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], 1)
    np.testing.assert_allclose(quat_to_euler(wxyz), rpy, atol=1e-9)
    q = euler_to_quat(rpy)
    np.testing.assert_allclose(np.abs((q * wxyz).sum(1)), 1.0, atol=1e-12)  # same rotation (+-q)


# ---------------------------------------------------------------------- hand-written pose/cmd bags
def _write(path: Path, topics: dict[str, str], msgs: list[tuple[str, int, object]]) -> None:
    """Write ``msgs`` [(topic, t_ns, message)] with the real rosbags writers."""
    import shutil
    import tempfile

    ros1 = path.suffix == ".bag"
    store = bags.bag_typestore(1 if ros1 else 2)
    if ros1:
        from rosbags.rosbag1 import Writer

        w = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        tmp = Path(tempfile.mkdtemp(dir=path.parent)) / "bag"
        plugin = StoragePlugin.MCAP if path.suffix == ".mcap" else StoragePlugin.SQLITE3
        w = Writer(tmp, version=9, storage_plugin=plugin)
    with w:
        conns = {t: w.add_connection(t, ty, typestore=store) for t, ty in topics.items()}
        for topic, t, msg in msgs:
            ty = topics[topic]
            raw = store.serialize_ros1(msg, ty) if ros1 else store.serialize_cdr(msg, ty)
            w.write(conns[topic], t, raw)
    if not ros1:
        shutil.move(str(next(tmp.glob(f"*{path.suffix}"))), str(path))


def _header(T, ros1: bool, t_ns: int, frame: str = "map"):
    stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    kw = dict(seq=0) if ros1 else {}
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **kw)


@pytest.mark.parametrize("ext", FORMATS)
def test_pose_types_commands_and_control_grid(tmp_path: Path, ext: str) -> None:
    ros1 = ext == ".bag"
    T = bags.bag_typestore(1 if ros1 else 2).types
    t0 = 1_600_000_000 * 10**9
    rng = np.random.default_rng(1)
    n = 12  # poses at 20 Hz for 0.55 s
    rpy = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), np.linspace(3.0, 3.5, n)], 1)
    xyz = np.stack([np.linspace(0, 0.5, n), np.linspace(1, 1.2, n), np.full(n, 0.1)], 1)
    q = euler_to_quat(rpy)
    msgs = []
    for i in range(n):
        t = t0 + i * 50_000_000
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=xyz[i, 0], y=xyz[i, 1], z=xyz[i, 2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[i, 1], y=q[i, 2], z=q[i, 3], w=q[i, 0]),
        )
        msgs.append(("/pose", t, T["geometry_msgs/msg/PoseStamped"](header=_header(T, ros1, t), pose=pose)))
        cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        msgs.append(
            (
                "/amcl",
                t,
                T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=_header(T, ros1, t), pose=cov),
            )
        )
    V3 = T["geometry_msgs/msg/Vector3"]
    # Twist (no header: bag time) at 0.1 s and 0.3 s; Ackermann at 0.2 s
    msgs.append(
        (
            "/cmd_vel",
            t0 + 100_000_000,
            T["geometry_msgs/msg/Twist"](linear=V3(0.5, 0, 0), angular=V3(0, 0, -0.25)),
        )
    )
    msgs.append(
        (
            "/cmd_vel",
            t0 + 300_000_000,
            T["geometry_msgs/msg/Twist"](linear=V3(2.0, 0, 0), angular=V3(0, 0, 0.5)),
        )
    )
    drive = T["ackermann_msgs/msg/AckermannDrive"](
        steering_angle=0.3, steering_angle_velocity=0.0, speed=0.5, acceleration=0.0, jerk=0.0
    )
    msgs.append(
        (
            "/ack",
            t0 + 200_000_000,
            T["ackermann_msgs/msg/AckermannDriveStamped"](
                header=_header(T, ros1, t0 + 200_000_000), drive=drive
            ),
        )
    )
    msgs.sort(key=lambda m: m[1])
    path = tmp_path / f"rec{ext}"
    topics = {
        "/pose": bags.POSE_STAMPED,
        "/amcl": bags.POSE_COV_STAMPED,
        "/cmd_vel": bags.TWIST,
        "/ack": bags.ACKERMANN,
    }
    _write(path, topics, msgs)

    for topic in ("/pose", "/amcl"):
        t_ns, P = bags.read_poses(path, topic)
        assert t_ns[0] == t0 and len(P) == n
        np.testing.assert_allclose(P[:, :3], xyz, atol=1e-12)
        np.testing.assert_allclose(np.remainder(P[:, 3:] - rpy + np.pi, 2 * np.pi) - np.pi, 0.0, atol=1e-9)

    ct, C, clipped = bags.read_commands(path, "/cmd_vel")
    np.testing.assert_allclose(C, [[0.5, -0.25], [1.0, 0.5]])  # direct mapping; 2.0 clipped
    assert clipped == 1
    robot = vp.RobotSpec.v4w()
    _, Cv, _ = bags.read_commands(path, "/cmd_vel", mapping=bags.TwistMapping(mode="velocity"))
    assert Cv[0, 0] == pytest.approx(0.5 / robot.max_speed)
    assert Cv[0, 1] == pytest.approx(math.atan(robot.wheelbase * -0.25 / 0.5) / robot.max_steer)
    _, Ca, _ = bags.read_commands(path, "/ack")
    np.testing.assert_allclose(Ca, [[0.5 / robot.max_speed, 0.3 / robot.max_steer]], atol=1e-6)

    run = bags.read_run(path, "/pose", "/cmd_vel", cmd_timeout=0.15)
    assert run.start_ns == t0 and len(run) == 6  # 0 .. 0.5 s every 0.1 s
    np.testing.assert_allclose(run.t, np.arange(6) * 0.1, atol=1e-12)
    # poses at 20 Hz: grid step k is pose 2k; yaw goes 3.0 -> 3.5 rad across +pi, kept wrapped
    np.testing.assert_allclose(run.poses[:, :3], xyz[::2], atol=1e-12)
    assert np.all(np.abs(run.poses[:, 5]) <= math.pi)
    # zero-order hold with a 0.15 s timeout: none, cmd1, cmd1, cmd2, cmd2, stale -> 0
    np.testing.assert_allclose(
        run.actions, [[0, 0], [0.5, -0.25], [0.5, -0.25], [1.0, 0.5], [1.0, 0.5], [0, 0]], atol=1e-12
    )
    s = run.state(3)
    assert s.poses.shape == (vp.HISTORY, 6) and s.actions.shape == (vp.HISTORY, 2)
    np.testing.assert_array_equal(s.pose, run.poses[3])
    np.testing.assert_array_equal(s.poses[-4:], run.poses[:4])
    np.testing.assert_array_equal(s.poses[0], run.poses[0])  # at rest before the run
    np.testing.assert_array_equal(s.actions[-3:], run.actions[:3])  # actions[j] ended at poses[j]
    np.testing.assert_array_equal(s.actions[:-3], 0.0)
    assert s.time == pytest.approx(0.3)
    assert run.state_at(0.34).time == pytest.approx(0.3)

    with pytest.raises(ValueError, match=r"several command .* topics"):
        bags.read_run(path, "/pose")
    with pytest.raises(ValueError, match="not a pose"):
        bags.read_poses(path, "/cmd_vel")
    with pytest.raises(ValueError, match="no topic '/nope'"):
        bags.read_commands(path, "/nope")
    with pytest.raises(ValueError, match="no grid_map_msgs/GridMap topic"):
        list(bags.iter_maps(path))
    with pytest.raises(ValueError, match="TwistMapping.mode"):
        bags.TwistMapping(mode="speed")


def test_resample_interpolates_the_short_way_round() -> None:
    t = np.array([0.0, 0.2, 0.4])
    P = np.zeros((3, 6))
    P[:, 0] = [0.0, 0.2, 0.6]
    P[:, 5] = [3.0, -3.0, -2.8]  # yaw crosses +-pi between the first two
    run = bags.resample(t, P, np.array([0.05]), np.array([[0.3, 0.1]]), cmd_timeout=None)
    np.testing.assert_allclose(run.poses[:, 0], [0.0, 0.1, 0.2, 0.4, 0.6], atol=1e-12)
    mid = run.poses[1, 5]
    assert abs(abs(mid) - math.pi) < 1e-9  # halfway between 3.0 and -3.0 through pi, not through 0
    np.testing.assert_allclose(run.actions, [[0, 0]] + [[0.3, 0.1]] * 4)
    with pytest.raises(ValueError, match="sorted"):
        bags.resample(t[::-1], P)


def test_not_a_bag_and_missing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        list(bags.iter_maps(tmp_path / "none.mcap"))
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="cannot open bag"):
        bags.read_poses(bad)
    other = tmp_path / "x.txt"
    other.write_text("hi")
    with pytest.raises(ValueError, match="not a bag"):
        list(bags.iter_maps(other))


# ------------------------------------------------------------------------ simulated runs as bags
class _Tee:
    def __init__(self, *loggers) -> None:
        self.loggers = loggers
        self.states: list[vp.State] = []

    def log_step(self, sim, state, plan, goal) -> None:
        self.states.append(state)
        for lg in self.loggers:
            lg.log_step(sim, state, plan, goal)

    def log_result(self, result) -> None:
        for lg in self.loggers:
            lg.log_result(result)


def test_crop_around_keeps_cells_and_storage_slots() -> None:
    m = vp.terrain.generate("rock_testbed", seed=1)
    c1, s1 = crop_around(m, 1.0, 0.6, (0.5, 0.4))
    c2, s2 = crop_around(m, 1.13, 0.57, (0.5, 0.4))
    assert c1.shape == (50, 40) and s1 != s2
    for c in (c1, c2):
        ix = np.rint((np.asarray(c.origin) - np.asarray(m.origin)) / m.resolution).astype(int)
        np.testing.assert_array_equal(c.heights, m.heights[ix[0] : ix[0] + 50, ix[1] : ix[1] + 40])
    edge, _ = crop_around(m, 0.05, 0.05, (0.5, 0.4))
    assert np.isnan(edge.heights[:10]).all() and np.isfinite(edge.heights[30:, 30:]).all()


@pytest.mark.parametrize("ext", FORMATS)
def test_simulated_run_exports_and_reads_back(tmp_path: Path, ext: str) -> None:
    m = vp.terrain.generate("rock_testbed", seed=2)
    sim = vp.sim.Simulator(m, seed=0)
    planner = vp.planners.make_planner("kinematic-mppi", map=m, seed=0, K=16, H=8)
    path = tmp_path / f"run{ext}"
    cmd_type = "ackermann" if ext == ".db3" else "twist"
    rec = BagRecorder(path, crop=(1.0, 0.8), cmd_type=cmd_type)
    tee = _Tee(rec)
    res = vp.sim.run_episode(
        sim, planner, vp.Goal(2.8, 0.65), max_time=1.5, start=(0.5, 0.65, 0.0), logger=tee
    )
    rec.close()
    T = len(res.actions)
    topics = vp.io.bag_topics(path)
    assert topics["/odom"] == ("nav_msgs/msg/Odometry", T + 1)
    assert topics["/cmd_vel"][1] == T
    assert topics["/elevation_mapping/elevation_map_raw"][1] == math.ceil(T / 2)  # 5 Hz

    # the map stream moves with the robot: a new origin and new start indices, heights = the sim map's
    from rosbags.highlevel import AnyReader

    with AnyReader([path], default_typestore=bags.bag_typestore(1 if ext == ".bag" else 2)) as r:
        conns = [c for c in r.connections if c.topic == "/elevation_mapping/elevation_map_raw"]
        starts = {
            (msg.outer_start_index, msg.inner_start_index)
            for msg in (r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns))
        }
    assert len(starts) > 1
    maps = list(bags.iter_maps(path))
    assert len({mm.origin for _, mm in maps}) > 1
    pad = 200  # the sim map surrounded by unknown cells: the window's reference
    padded = np.pad(m.heights, pad, constant_values=np.nan)
    for k, (t, mm) in enumerate(maps):
        assert t == pytest.approx(DEFAULT_START_TIME + 0.2 * k, abs=1e-6)
        ix = np.rint((np.asarray(mm.origin) - np.asarray(m.origin)) / m.resolution).astype(int) + pad
        np.testing.assert_array_equal(mm.heights, padded[ix[0] : ix[0] + 100, ix[1] : ix[1] + 80])
        pose = tee.states[2 * k].pose
        assert mm.bounds[0] < pose[0] < mm.bounds[1] and mm.bounds[2] < pose[1] < mm.bounds[3]

    # recorded state = the simulator's state, history included
    run = bags.read_run(path, "/odom", "/cmd_vel")
    assert len(run) == T + 1
    np.testing.assert_allclose(run.poses, res.poses, atol=1e-12)
    tol = 1e-6 if cmd_type == "ackermann" else 0.0  # AckermannDrive holds float32
    np.testing.assert_allclose(run.actions[:T], res.actions, atol=tol)
    for k in (0, 3, T - 1):
        s, ref = run.state(k), tee.states[k]
        np.testing.assert_allclose(s.poses, ref.poses, atol=1e-12)
        np.testing.assert_allclose(s.actions, ref.actions, atol=tol)
        assert s.time == pytest.approx(ref.time)


def test_recorder_bad_settings_and_abort(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="must end in"):
        BagRecorder(tmp_path / "run.rrd")
    with pytest.raises(ValueError, match="cmd_type"):
        BagRecorder(tmp_path / "run.mcap", cmd_type="joy")
    with pytest.raises(ValueError, match="map_rate"):
        BagRecorder(tmp_path / "run.mcap", map_rate=20)
    m = vp.terrain.generate("flat", seed=0, length=1.0, width=1.0)
    with pytest.raises(RuntimeError):
        with BagRecorder(tmp_path / "run.mcap") as rec:
            rec.record(vp.State.at_rest(np.array([0.5, 0.5, 0.1, 0, 0, 0])), np.zeros(2), m)
            raise RuntimeError("planner crashed")
    assert not (tmp_path / "run.mcap").exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no temporary left behind
    rec = BagRecorder(tmp_path / "ok.mcap")
    s = vp.State.at_rest(np.array([0.5, 0.5, 0.1, 0, 0, 0]))
    rec.record(s, np.zeros(2), m)
    with pytest.raises(ValueError, match="does not advance"):
        rec.record(s, np.zeros(2), m)
    rec.close()
    assert bags.read_run(tmp_path / "ok.mcap").info["n_commands"] == 1
