"""Recorded runs in ROS bags: map streams, robot state and commands, resampled to the control grid.

    import vertiplan as vp
    for t, m in vp.bags.iter_maps("run.mcap", topic="/elevation_mapping/elevation_map_raw"):
        ...                                               # t: seconds, m: ElevationMap of that moment
    run = vp.bags.read_run("run.mcap", pose_topic="/odom", cmd_topic="/cmd_vel")
    state = run.state(k)                                  # vp.State at control step k, 20-step history
    plan = planner.plan(state, goal)                      # what the planner would have done then

Formats: ROS 1 ``.bag``, ROS 2 ``.db3`` (sqlite3) and ``.mcap``, or a ROS 2 bag directory, all read
with ``rosbags`` (no ROS install). GridMap messages are decoded by :mod:`vertiplan.io` (one decoder
for the static loader and the stream); a robot-centric map moves with the robot, so each message has
its own pose and circular-buffer start indices, and each yields its own ElevationMap.

Message types understood:

- maps: ``grid_map_msgs/GridMap`` (ROS 1 and ROS 2 layouts);
- poses: ``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped``, ``geometry_msgs/PoseWithCovarianceStamped``;
  the quaternion becomes (roll, pitch, yaw) in the project's R = Rz(yaw) Ry(pitch) Rx(roll) convention
  (:func:`vertiplan.geometry.quat_to_euler`);
- commands: ``geometry_msgs/Twist`` / ``TwistStamped`` (mapped by a :class:`TwistMapping`) and
  ``ackermann_msgs/AckermannDriveStamped`` (throttle = speed / ``robot.max_speed``, steering =
  steering_angle / ``robot.max_steer``).

Times: the header stamp of each message when it has a non-zero one (``clock="header"``), else the
time the bag logged it; ``clock="bag"`` always takes the log time. Stamps are kept in integer
nanoseconds as ROS keeps them (a float of seconds since the epoch is only good to ~0.2 us); a
:class:`RecordedRun` counts seconds from its first pose (``start_ns``).

Control grid (:func:`resample`): ``t[k] = t[0] + k * DT`` from the first to the last recorded pose.
Poses are interpolated linearly (angles along the shorter way round); the command at ``t[k]`` is the
last one received at or before ``t[k]`` (zero-order hold; none yet, or older than ``cmd_timeout``, is
(0, 0): robot base drivers stop on a stale command). ``actions[k]`` is the command applied from
``t[k]`` to ``t[k + 1]``, the convention of :class:`vertiplan.sim.EpisodeResult`. Before the first
recorded pose the robot is taken to have stood still there (the same at-rest history the simulator
starts from), so a State with its full 20-step history exists at every grid step.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from vertiplan.checks import resolve_robot
from vertiplan.geometry import quat_to_euler
from vertiplan.io import gridmap as _gm
from vertiplan.io.errors import MapFormatError
from vertiplan.types import DT, HISTORY, ElevationMap, RobotSpec, State

__all__ = [
    "POSE_TYPES",
    "CMD_TYPES",
    "TwistMapping",
    "RecordedRun",
    "iter_maps",
    "read_poses",
    "read_commands",
    "resample",
    "read_run",
    "bag_typestore",
    "MapStream",
    "iter_maps_ns",
]

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ACKERMANN = "ackermann_msgs/msg/AckermannDriveStamped"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED)
CMD_TYPES = (TWIST, TWIST_STAMPED, ACKERMANN)

ACKERMANN_DRIVE_MSG = """\
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
"""
ACKERMANN_STAMPED_MSG = """\
std_msgs/Header header
AckermannDrive drive
"""

_STORES: dict[int, Any] = {}


def bag_typestore(ros_version: int) -> Any:
    """A rosbags Typestore (ROS 1 noetic or ROS 2 humble) with grid_map_msgs and ackermann_msgs
    registered: the fallback for bags that carry no message definitions (old .db3) and the types the
    writer builds messages from."""
    if ros_version not in (1, 2):
        raise ValueError(f"ros_version must be 1 or 2, got {ros_version!r}")
    if ros_version not in _STORES:
        store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
        info, msg = (
            (_gm.GRIDMAP_INFO_MSG_ROS1, _gm.GRIDMAP_MSG_ROS1)
            if ros_version == 1
            else (_gm.GRIDMAP_INFO_MSG_ROS2, _gm.GRIDMAP_MSG_ROS2)
        )
        types: dict[str, Any] = {}
        types.update(get_types_from_msg(info, "grid_map_msgs/msg/GridMapInfo"))
        types.update(get_types_from_msg(msg, _gm.GRIDMAP_TYPE))
        types.update(get_types_from_msg(ACKERMANN_DRIVE_MSG, "ackermann_msgs/msg/AckermannDrive"))
        types.update(get_types_from_msg(ACKERMANN_STAMPED_MSG, ACKERMANN))
        store.register(types)
        _STORES[ros_version] = store
    return _STORES[ros_version]


def _canonical(msgtype: str) -> str:
    """ROS 1 names (``nav_msgs/Odometry``) -> the ROS 2 form rosbags uses (``nav_msgs/msg/Odometry``)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _check_clock(clock: str) -> None:
    if clock not in ("header", "bag"):
        raise ValueError(f"clock must be 'header' or 'bag', got {clock!r}")


class _Bag:
    """An open bag (AnyReader) with the fallback typestore and clear errors; use as a context manager."""

    def __init__(self, path: str | os.PathLike) -> None:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"bag {str(p)!r} does not exist")
        if p.is_dir() and not (p / "metadata.yaml").exists():
            raise MapFormatError(f"{str(p)!r} is a directory but not a ROS 2 bag (no metadata.yaml)")
        if not p.is_dir() and p.suffix.lower() not in _gm.BAG_SUFFIXES:
            raise MapFormatError(
                f"{str(p)!r} is not a bag: expected {', '.join(_gm.BAG_SUFFIXES)} or a ROS 2 bag directory"
            )
        self.path = p
        self.where = str(p)
        self.is_ros1 = p.suffix.lower() == ".bag"
        self.fallback = bag_typestore(1 if self.is_ros1 else 2)
        try:
            self.reader = AnyReader([p], default_typestore=self.fallback)
            self.reader.open()
        except Exception as err:  # ReaderError, sqlite / mcap / struct errors on truncated or corrupt files
            raise MapFormatError(f"cannot open bag {self.where!r}: {type(err).__name__}: {err}") from None

    def __enter__(self) -> _Bag:
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self.reader.close()
        except Exception:
            pass

    def topics(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for c in self.reader.connections:
            out.setdefault(c.topic, _canonical(c.msgtype))
        return out

    def pick_topic(self, topic: str | None, accepted: tuple[str, ...], what: str) -> str:
        """``topic`` checked against the bag (exists, carries one of ``accepted``); None picks the only
        topic of an accepted type."""
        topics = self.topics()
        matching = sorted(t for t, ty in topics.items() if ty in accepted)
        listing = ", ".join(f"{t} [{ty}]" for t, ty in sorted(topics.items())) or "none"
        if topic is None:
            if len(matching) != 1:
                why = f"no {what} topic" if not matching else f"several {what} topics {matching}"
                raise MapFormatError(f"{self.where}: {why}; pass the topic (topics: {listing})")
            return matching[0]
        if topic not in topics:
            raise MapFormatError(f"{self.where}: no topic {topic!r} (topics: {listing})")
        if topics[topic] not in accepted:
            raise MapFormatError(
                f"{self.where}: topic {topic!r} carries {topics[topic]}, not a {what} message "
                f"({', '.join(accepted)})"
            )
        return topic

    def messages(self, topic: str) -> Iterator[tuple[int, str, Any]]:
        """(log time ns, msgtype, decoded message) of every message on ``topic``, in bag order."""
        conns = [c for c in self.reader.connections if c.topic == topic]
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as err:
                raise MapFormatError(
                    f"{self.where}: bag is truncated or corrupt while reading {topic!r} "
                    f"({type(err).__name__}: {err})"
                ) from None
            msg = _gm._deserialize(self.reader, self.fallback, raw, conn.msgtype, self.is_ros1, self.where)
            yield int(t), _canonical(conn.msgtype), msg


def _stamp_ns(msg: Any, log_ns: int, clock: str) -> int:
    if clock == "header":
        header = getattr(msg, "header", None)
        if header is None and hasattr(msg, "info"):  # ROS 1 GridMap keeps the header in info
            header = getattr(msg.info, "header", None)
        stamp = getattr(header, "stamp", None)
        if stamp is not None:
            ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
            if ns > 0:
                return ns
    return int(log_ns)


# ------------------------------------------------------------------------------------------ map streams
def iter_maps(
    path: str | os.PathLike, topic: str | None = None, layer: str = "elevation", *, clock: str = "header"
) -> Iterator[tuple[float, ElevationMap]]:
    """Every ``grid_map_msgs/GridMap`` message of ``topic`` as ``(time s, ElevationMap)``, in bag order.

    Args:
        path: .bag, .db3, .mcap or a ROS 2 bag directory.
        topic: the GridMap topic; None picks the only one.
        layer: the layer that becomes ``heights`` (the others go to ``ElevationMap.layers``).
        clock: "header" (the message stamp, the bag's log time where the stamp is zero) or "bag".

    Each message is decoded on its own (its pose, size and circular-buffer start indices), by the same
    decoder as :func:`vertiplan.io.load_map`. Raises MapFormatError (a ValueError) naming the problem.
    The time is seconds since the epoch (float); :func:`iter_maps_ns` gives the exact integer stamp.
    """
    for ns, m in iter_maps_ns(path, topic, layer, clock=clock):
        yield ns * 1e-9, m


def iter_maps_ns(
    path: str | os.PathLike, topic: str | None = None, layer: str = "elevation", *, clock: str = "header"
) -> Iterator[tuple[int, ElevationMap]]:
    """:func:`iter_maps` with the stamps in integer nanoseconds."""
    _check_clock(clock)
    with _Bag(path) as bag:
        topic = bag.pick_topic(topic, (_gm.GRIDMAP_TYPE,), "grid_map_msgs/GridMap")
        for k, (log_ns, _ty, msg) in enumerate(bag.messages(topic)):
            m = _gm._gridmap_msg_to_map(msg, layer, f"{bag.where} topic {topic!r} message {k}", bag.is_ros1)
            yield _stamp_ns(msg, log_ns, clock), m


class MapStream:
    """The maps of a topic, held in time order, answering "which map did the robot have at time t?".

    ``stamps_ns`` (N,) int64, ``maps`` N ElevationMaps; :meth:`at` returns the index of the latest map
    stamped at or before a stamp (-1 before the first).
    """

    def __init__(self, stamps_ns: Any, maps: list[ElevationMap]) -> None:
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if len(t) != len(maps):
            raise ValueError(f"{len(t)} times but {len(maps)} maps")
        order = np.argsort(t, kind="stable")
        self.stamps_ns = t[order]
        self.maps = [maps[i] for i in order]

    @classmethod
    def read(
        cls,
        path: str | os.PathLike,
        topic: str | None = None,
        layer: str = "elevation",
        clock: str = "header",
    ) -> MapStream:
        times, maps = [], []
        for t, m in iter_maps_ns(path, topic, layer, clock=clock):
            times.append(t)
            maps.append(m)
        if not maps:
            raise MapFormatError(f"{path}: the map topic has no message")
        return cls(times, maps)

    def __len__(self) -> int:
        return len(self.maps)

    def at(self, stamp_ns: int) -> int:
        """Index of the latest map stamped at or before ``stamp_ns``, -1 if none yet."""
        return int(np.searchsorted(self.stamps_ns, int(stamp_ns), side="right")) - 1


# ------------------------------------------------------------------------------------- robot state
def _pose_of(msgtype: str, msg: Any) -> tuple[Any, Any]:
    if msgtype == ODOMETRY:
        return msg.pose.pose.position, msg.pose.pose.orientation
    if msgtype == POSE_COV_STAMPED:
        return msg.pose.pose.position, msg.pose.pose.orientation
    return msg.pose.position, msg.pose.orientation


def read_poses(
    path: str | os.PathLike, topic: str | None = None, *, clock: str = "header"
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``topic`` (Odometry, PoseStamped or PoseWithCovarianceStamped) -> ``t_ns`` (N,) int64
    stamps and ``poses`` (N, 6) = (x, y, z, roll, pitch, yaw), sorted by time. A zero quaternion raises."""
    _check_clock(clock)
    ts, rows = [], []
    with _Bag(path) as bag:
        topic = bag.pick_topic(topic, POSE_TYPES, "pose (Odometry / PoseStamped / PoseWithCovarianceStamped)")
        for k, (log_ns, ty, msg) in enumerate(bag.messages(topic)):
            p, q = _pose_of(ty, msg)
            quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
            if not (np.isfinite(quat).all() and np.linalg.norm(quat) > 1e-9):
                raise ValueError(f"{bag.where} topic {topic!r} message {k}: orientation quaternion is {quat}")
            rows.append([p.x, p.y, p.z, *quat_to_euler(quat, scalar_first=False, normalize=True)])
            ts.append(_stamp_ns(msg, log_ns, clock))
    if not rows:
        raise ValueError(f"{path}: pose topic {topic!r} has no message")
    t = np.asarray(ts, dtype=np.int64)
    P = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(P).all():
        raise ValueError(f"{path}: pose topic {topic!r} has non-finite positions")
    order = np.argsort(t, kind="stable")
    return t[order], P[order]


@dataclass(frozen=True)
class TwistMapping:
    """How a ``geometry_msgs/Twist`` command becomes (throttle, steering) in [-1, 1].

    ``mode="direct"`` (default; the teleop convention of the Verti-Wheelers data, whose ``cmd_vel``
    carries the normalised commands): throttle = ``linear.x / throttle_scale``, steering =
    ``angular.z / steering_scale``.

    ``mode="velocity"`` (a velocity command, m/s and rad/s): throttle = ``linear.x / max_speed``,
    steering = ``atan(wheelbase * angular.z / linear.x) / max_steer`` (the bicycle model's steering
    angle for that yaw rate; 0 when ``|linear.x| < min_speed``); ``max_speed``, ``wheelbase`` and
    ``max_steer`` default to the robot's (:class:`vertiplan.RobotSpec`).

    Values beyond [-1, 1] are clipped (the robot saturates them too) and counted in
    ``RecordedRun.info["clipped_commands"]``.
    """

    mode: str = "direct"
    throttle_scale: float = 1.0
    steering_scale: float = 1.0
    max_speed: float | None = None
    wheelbase: float | None = None
    max_steer: float | None = None
    min_speed: float = 0.05

    def __post_init__(self) -> None:
        if self.mode not in ("direct", "velocity"):
            raise ValueError(f"TwistMapping.mode must be 'direct' or 'velocity', got {self.mode!r}")
        for name in ("throttle_scale", "steering_scale", "min_speed"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TwistMapping.{name} must be a positive number, got {v!r}")

    def __call__(self, vx: float, wz: float, robot: RobotSpec) -> tuple[float, float]:
        if self.mode == "direct":
            return vx / self.throttle_scale, wz / self.steering_scale
        vmax = self.max_speed or robot.max_speed
        wb = self.wheelbase or robot.wheelbase
        smax = self.max_steer or robot.max_steer
        steer = 0.0 if abs(vx) < self.min_speed else math.atan(wb * wz / vx) / smax
        return vx / vmax, steer


def read_commands(
    path: str | os.PathLike,
    topic: str | None = None,
    *,
    mapping: TwistMapping | None = None,
    robot: RobotSpec | None = None,
    clock: str = "header",
) -> tuple[np.ndarray, np.ndarray, int]:
    """Commands of ``topic`` (Twist, TwistStamped or AckermannDriveStamped) -> ``t_ns`` (M,) int64 stamps,
    ``actions`` (M, 2) (throttle, steering) clipped to [-1, 1], and how many were clipped."""
    _check_clock(clock)
    robot = resolve_robot(robot)
    mapping = mapping or TwistMapping()
    ts, rows = [], []
    with _Bag(path) as bag:
        topic = bag.pick_topic(topic, CMD_TYPES, "command (Twist / TwistStamped / AckermannDriveStamped)")
        for log_ns, ty, msg in bag.messages(topic):
            if ty == ACKERMANN:
                a = (msg.drive.speed / robot.max_speed, msg.drive.steering_angle / robot.max_steer)
            else:
                tw = msg.twist if ty == TWIST_STAMPED else msg
                a = mapping(float(tw.linear.x), float(tw.angular.z), robot)
            rows.append(a)
            ts.append(_stamp_ns(msg, log_ns, clock))
    t = np.asarray(ts, dtype=np.int64)
    A = np.asarray(rows, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(A).all():
        raise ValueError(f"{path}: command topic {topic!r} has non-finite commands")
    clipped = int((np.abs(A) > 1.0 + 1e-6).any(1).sum())
    order = np.argsort(t, kind="stable")
    return t[order], np.clip(A[order], -1.0, 1.0), clipped


# ------------------------------------------------------------------------------------ control grid
MAX_POSE_GAP = 10.0
"""Longest gap (s) between consecutive recorded poses that :func:`resample` accepts by default.
Odometry arrives at 10-100 Hz; a longer gap is lost data or a clock glitch (one stamp a day ahead
turned a 30 s run into an 864,000-step replay whose default goal was the glitched pose), so it is
refused, naming where it is. ``vertiplan replan --max-pose-gap S`` (``max_pose_gap=``) raises it."""
MAX_REPLAY_STEPS = 360_000
"""Most control steps (0.1 s) of a recorded run's grid: 10 hours. Bounds memory and replay time."""


@dataclass
class RecordedRun:
    """A recorded run on the 0.1 s control grid (see the module docstring for the conventions).

    ``t`` (T,) seconds since ``start_ns`` (the stamp of the first grid step), ``t[k] = k * DT``;
    ``poses`` (T, 6); ``actions`` (T, 2): the command applied from ``t[k]``; ``velocity`` (T, 6):
    world-frame (vx, vy, vz) and Euler-angle rates from finite differences. ``info``: source
    topics, raw message counts, ``clipped_commands``, ``max_pose_gap`` (s, the longest gap between
    recorded poses).
    """

    t: np.ndarray
    poses: np.ndarray
    actions: np.ndarray
    velocity: np.ndarray
    start_ns: int = 0
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def stamp_ns(self, k: int) -> int:
        """Stamp (ns) of grid step ``k``."""
        return self.start_ns + int(round(float(self.t[k]) * 1e9))

    def index_at(self, t: float) -> int:
        """Grid step at time ``t`` (s since ``start_ns``): the last step at or before it (clamped)."""
        k = int(math.floor((float(t) - self.t[0]) / DT + 1e-6))
        return min(max(k, 0), len(self.t) - 1)

    def state(self, k: int, history: int = HISTORY) -> State:
        """The :class:`vertiplan.State` at grid step ``k`` (negative counts from the end): pose
        ``poses[k]``, the last ``history`` poses and the actions that ended at them
        (``State.actions[j]`` was applied at ``State.poses[j - 1]``), padded at rest before the run;
        ``time`` = seconds since the run's first grid step."""
        n = len(self.t)
        if not -n <= int(k) < n:
            raise IndexError(f"step {k} outside the run's {n} control steps")
        k = int(k) % n
        idx = np.arange(k - history + 1, k + 1)
        poses = self.poses[np.maximum(idx, 0)]
        aidx = idx - 1
        actions = np.where((aidx >= 0)[:, None], self.actions[np.maximum(aidx, 0)], 0.0)
        return State(
            pose=self.poses[k].copy(),
            poses=poses,
            actions=actions,
            time=float(self.t[k] - self.t[0]),
            velocity=self.velocity[k].copy(),
        )

    def state_at(self, t: float) -> State:
        """:meth:`state` at the grid step of time ``t`` (s since ``start_ns``)."""
        return self.state(self.index_at(t))


def _interp_poses(t_src: np.ndarray, P: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.empty((len(t), 6))
    for d in range(3):
        out[:, d] = np.interp(t, t_src, P[:, d])
    ang = np.unwrap(P[:, 3:], axis=0)  # interpolate the shorter way round (yaw crossing +-pi)
    for d in range(3):
        out[:, 3 + d] = np.interp(t, t_src, ang[:, d])
    out[:, 3:] = np.remainder(out[:, 3:] + math.pi, 2 * math.pi) - math.pi
    return out


def resample(
    pose_t: np.ndarray,
    poses: np.ndarray,
    cmd_t: np.ndarray | None = None,
    cmds: np.ndarray | None = None,
    *,
    cmd_timeout: float | None = 0.5,
    t_start: float | None = None,
    t_end: float | None = None,
    max_pose_gap: float = MAX_POSE_GAP,
) -> RecordedRun:
    """Put recorded poses (N, 6) at times (N,) and commands (M, 2) at times (M,) on the control grid.

    The grid runs from ``t_start`` (default: the first pose) to ``t_end`` (default: the last pose)
    every DT. A grid time between poses takes the linear interpolation; the command in force at a grid
    time is the last one at or before it (1 us tolerance for clock rounding), (0, 0) before the first
    and when the last is older than ``cmd_timeout`` seconds (None: held forever).

    ValueError, before anything is allocated, when two consecutive poses are more than
    ``max_pose_gap`` seconds apart (:data:`MAX_POSE_GAP`; ``math.inf`` accepts any gap) or the grid
    would exceed :data:`MAX_REPLAY_STEPS` steps.
    """
    pose_t = np.asarray(pose_t, dtype=np.float64).reshape(-1)
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 6 or len(P) != len(pose_t) or len(P) < 1:
        raise ValueError(f"poses must be (N, 6) with N >= 1 times, got {P.shape} and {pose_t.shape}")
    if np.any(np.diff(pose_t) < 0):
        raise ValueError("pose times must be sorted")
    t0 = pose_t[0] if t_start is None else float(t_start)
    t1 = pose_t[-1] if t_end is None else float(t_end)
    if t1 < t0:
        raise ValueError(f"empty time range [{t0}, {t1}]")
    gaps = np.diff(pose_t)
    if len(gaps) and float(gaps.max()) > max_pose_gap:
        i = int(gaps.argmax())
        raise ValueError(
            f"the recorded poses jump {gaps[i]:.3g} s between pose {i} (t={pose_t[i]:.2f} s) and pose "
            f"{i + 1} (t={pose_t[i + 1]:.2f} s), more than {max_pose_gap:g} s: lost odometry or a clock "
            "glitch; trim the bag, or raise the bound (--max-pose-gap)"
        )
    n = int(math.floor((t1 - t0) / DT + 1e-6)) + 1
    if n > MAX_REPLAY_STEPS:
        raise ValueError(
            f"the recorded run spans {t1 - t0:.1f} s = {n:,} control steps, more than {MAX_REPLAY_STEPS:,} "
            "(vertiplan.bags.MAX_REPLAY_STEPS); trim the bag"
        )
    t = t0 + DT * np.arange(n)
    grid_poses = _interp_poses(pose_t, P, t)
    actions = np.zeros((n, 2))
    n_cmd = 0
    if cmd_t is not None and cmds is not None and len(cmd_t):
        ct = np.asarray(cmd_t, dtype=np.float64).reshape(-1)
        C = np.asarray(cmds, dtype=np.float64).reshape(-1, 2)
        if len(C) != len(ct):
            raise ValueError(f"{len(ct)} command times but {len(C)} commands")
        n_cmd = len(C)
        i = np.searchsorted(ct, t + 1e-6, side="right") - 1
        ok = i >= 0
        if cmd_timeout is not None:
            ok &= (t - ct[np.maximum(i, 0)]) <= float(cmd_timeout) + 1e-6
        actions[ok] = C[i[ok]]
    vel = np.zeros((n, 6))
    if n > 1:
        d = np.diff(grid_poses, axis=0)
        d[:, 3:] = np.remainder(d[:, 3:] + math.pi, 2 * math.pi) - math.pi
        vel[1:] = d / DT  # backward difference: the velocity the robot arrived with
    info = dict(
        n_poses=len(P),
        n_commands=n_cmd,
        max_pose_gap=float(gaps.max()) if len(gaps) else 0.0,
    )
    return RecordedRun(t=t, poses=grid_poses, actions=actions, velocity=vel, info=info)


def read_run(
    path: str | os.PathLike,
    pose_topic: str | None = None,
    cmd_topic: str | None = None,
    *,
    mapping: TwistMapping | None = None,
    robot: RobotSpec | None = None,
    clock: str = "header",
    cmd_timeout: float | None = 0.5,
    max_pose_gap: float = MAX_POSE_GAP,
) -> RecordedRun:
    """Read poses and (optionally) commands from a bag and put them on the control grid
    (:func:`read_poses`, :func:`read_commands`, :func:`resample`). ``cmd_topic=None`` picks the only
    command topic if there is one, else the run has no commands (all (0, 0), ``info["n_commands"] = 0``)."""
    pt_ns, P = read_poses(path, pose_topic, clock=clock)
    start_ns = int(pt_ns[0])
    pt = (pt_ns - start_ns) * 1e-9  # exact small integers -> seconds since the run's start
    ct, C, clipped = None, None, 0
    with _Bag(path) as bag:
        has_cmd = cmd_topic is not None or any(ty in CMD_TYPES for ty in bag.topics().values())
    if has_cmd:
        ct_ns, C, clipped = read_commands(path, cmd_topic, mapping=mapping, robot=robot, clock=clock)
        ct = (ct_ns - start_ns) * 1e-9
    run = resample(pt, P, ct, C, cmd_timeout=cmd_timeout, max_pose_gap=max_pose_gap)
    run.start_ns = start_ns
    run.info.update(path=str(path), pose_topic=pose_topic, cmd_topic=cmd_topic, clipped_commands=clipped)
    return run
