"""Write a simulated run as the bag a robot would have recorded (ROS 1 .bag, ROS 2 .db3 or .mcap).

    from vertiplan.bag_writer import BagRecorder
    with BagRecorder("run.mcap") as bag:
        vp.sim.run_episode(sim, planner, goal, logger=bag)

Topics written (names configurable):

- ``map_topic`` (default ``/elevation_mapping/elevation_map_raw``): ``grid_map_msgs/GridMap``, layer
  ``elevation``, at ``map_rate`` (default 5 Hz): a robot-centric window of ``crop`` metres cut from the
  simulator's map around the robot, moved in whole cells (its cells are the simulator map's cells, so
  the heights agree exactly), stored as grid_map's circular buffer: a world cell keeps its storage slot
  while the window moves, so the start indices change from message to message as on a robot. Cells of
  the window outside the simulator's map are NaN (unknown).
- ``odom_topic`` (default ``/odom``): ``nav_msgs/Odometry`` at every control step (10 Hz), frame
  ``frame_id`` -> ``base_frame``; twist in the body frame, as ROS has it.
- ``cmd_topic`` (default ``/cmd_vel``): the command applied at each step, as ``geometry_msgs/Twist``
  (``cmd_type="twist"``: linear.x = throttle, angular.z = steering, the normalised ``direct``
  convention of :class:`vertiplan.bags.TwistMapping`) or ``ackermann_msgs/AckermannDriveStamped``
  (``cmd_type="ackermann"``: speed = throttle * max_speed m/s, steering_angle = steering * max_steer rad).

Every message of a control step carries the same stamp, ``start_time + state.time`` (header stamps
and bag log times agree), so :func:`vertiplan.bags.read_run` puts the recorded pose and command of a
step back on the same grid step. The bag is written under a temporary name and renamed on
:meth:`BagRecorder.close`; a run that raises leaves no half-written bag behind.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from vertiplan.bags import ACKERMANN, ODOMETRY, TWIST, bag_typestore
from vertiplan.checks import resolve_robot
from vertiplan.geometry import euler_to_matrix, euler_to_quat
from vertiplan.io import gridmap as _gm
from vertiplan.types import ElevationMap, RobotSpec, State

__all__ = ["BagRecorder", "crop_around", "DEFAULT_START_TIME"]

DEFAULT_START_TIME = 1_700_000_000.0
"""Stamp (s since the epoch) of simulated time 0 in exported bags (fixed: same seed, same bag)."""


def crop_around(
    m: ElevationMap, x: float, y: float, size: tuple[float, float]
) -> tuple[ElevationMap, tuple[int, int]]:
    """A ``size`` (m along x, m along y) window of ``m`` centred (to the cell) on (x, y), and its
    grid_map circular-buffer start indices (outer, inner).

    The window's cells are ``m``'s cells (origin moved by whole cells); cells outside ``m`` are NaN.
    Start index = (-first global cell index) mod window cells, so each world cell keeps its storage
    slot as the window moves. Raises ValueError when the window holds no known cell.
    """
    res = m.resolution
    nx, ny = (max(2, int(round(float(s) / res))) for s in size)
    NX, NY = m.shape
    gx = int(math.floor((x - m.origin[0]) / res)) - nx // 2
    gy = int(math.floor((y - m.origin[1]) / res)) - ny // 2
    out = np.full((nx, ny), np.nan, dtype=np.float32)
    x0, x1 = max(gx, 0), min(gx + nx, NX)
    y0, y1 = max(gy, 0), min(gy + ny, NY)
    if x1 > x0 and y1 > y0:
        out[x0 - gx : x1 - gx, y0 - gy : y1 - gy] = m.heights[x0:x1, y0:y1]
    origin = (m.origin[0] + gx * res, m.origin[1] + gy * res)
    crop = ElevationMap(out, resolution=res, origin=origin, frame_id=m.frame_id)
    return crop, ((-gx) % nx, (-gy) % ny)


class BagRecorder:
    """Episode logger (``run_episode(..., logger=BagRecorder(path))``) writing a robot-like bag.

    Args:
        path: .bag (ROS 1), .db3 or .mcap (ROS 2); replaced on close if it exists (``overwrite``).
        map_topic, odom_topic, cmd_topic: topic names.
        cmd_type: "twist" or "ackermann" (see the module docstring).
        map_rate: GridMap messages per simulated second (<= 10, the control rate).
        crop: (length x, width y) of the robot-centric map window, metres.
        frame_id, base_frame: the world and robot frames in the headers.
        start_time: stamp (s) of simulated time 0.
        robot: max_speed / max_steer for Ackermann commands (default: the simulator's, else V4W).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        map_topic: str = _gm.DEFAULT_TOPIC,
        odom_topic: str = "/odom",
        cmd_topic: str = "/cmd_vel",
        cmd_type: str = "twist",
        map_rate: float = 5.0,
        crop: tuple[float, float] = (3.0, 3.0),
        frame_id: str = "map",
        base_frame: str = "base_link",
        start_time: float = DEFAULT_START_TIME,
        robot: RobotSpec | None = None,
        overwrite: bool = True,
    ) -> None:
        p = Path(path)
        suffix = p.suffix.lower()
        if suffix not in _gm.BAG_SUFFIXES:
            raise ValueError(f"bag path must end in {', '.join(_gm.BAG_SUFFIXES)}, got {str(p)!r}")
        if p.exists() and not overwrite:
            raise FileExistsError(f"{str(p)!r} exists (pass overwrite=True to replace it)")
        if not p.parent.exists():
            raise ValueError(f"folder {str(p.parent)!r} for the bag does not exist")
        if cmd_type not in ("twist", "ackermann"):
            raise ValueError(f"cmd_type must be 'twist' or 'ackermann', got {cmd_type!r}")
        map_rate = float(map_rate)
        if not (0 < map_rate <= 10.0):
            raise ValueError(f"map_rate must be in (0, 10] Hz (the control rate is 10 Hz), got {map_rate}")
        if len(set((map_topic, odom_topic, cmd_topic))) != 3:
            raise ValueError("map_topic, odom_topic and cmd_topic must differ")
        self.path = p
        self.ros_version = 1 if suffix == ".bag" else 2
        self.store = bag_typestore(self.ros_version)
        self.map_store = _gm.gridmap_typestore(self.ros_version)
        self.cmd_type = cmd_type
        self.map_every = max(1, int(round(10.0 / map_rate)))
        self.crop = (float(crop[0]), float(crop[1]))
        self.frame_id, self.base_frame = str(frame_id), str(base_frame)
        self.start_ns = int(round(float(start_time) * 1e9))
        self.robot = robot
        self.topics = {"map": map_topic, "odom": odom_topic, "cmd": cmd_topic}
        self.counts = {"map": 0, "odom": 0, "cmd": 0}
        self._steps = 0
        self._last_ns = -1
        self._closed = False
        self._tmp = tempfile.mkdtemp(prefix=".vp_bag_", dir=p.parent)
        if self.ros_version == 1:
            self._file = Path(self._tmp) / ("run" + suffix)
            self._writer: Any = Writer1(self._file)
        else:
            plugin = StoragePlugin.SQLITE3 if suffix == ".db3" else StoragePlugin.MCAP
            self._file = Path(self._tmp) / "bag"
            self._writer = Writer2(self._file, version=9, storage_plugin=plugin)
        self._writer.open()
        cmd_msgtype = TWIST if cmd_type == "twist" else ACKERMANN
        self._conns = {
            "map": self._writer.add_connection(map_topic, _gm.GRIDMAP_TYPE, typestore=self.store),
            "odom": self._writer.add_connection(odom_topic, ODOMETRY, typestore=self.store),
            "cmd": self._writer.add_connection(cmd_topic, cmd_msgtype, typestore=self.store),
        }
        self._msgtypes = {"map": _gm.GRIDMAP_TYPE, "odom": ODOMETRY, "cmd": cmd_msgtype}

    # ----------------------------------------------------------------------------- messages
    def _write(self, kind: str, t_ns: int, msg: Any) -> None:
        store = self.map_store if kind == "map" else self.store
        ty = self._msgtypes[kind]
        raw = store.serialize_ros1(msg, ty) if self.ros_version == 1 else store.serialize_cdr(msg, ty)
        self._writer.write(self._conns[kind], t_ns, raw)
        self.counts[kind] += 1

    def _header(self, t_ns: int, frame: str) -> Any:
        T = self.store.types
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        if self.ros_version == 1:
            return T["std_msgs/msg/Header"](seq=self.counts["odom"], stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def _odometry(self, t_ns: int, pose: np.ndarray, velocity: np.ndarray | None) -> Any:
        T = self.store.types
        V3 = T["geometry_msgs/msg/Vector3"]
        w, qx, qy, qz = (float(v) for v in euler_to_quat(pose[3:6]))
        lin, ang = np.zeros(3), np.zeros(3)
        if velocity is not None:
            R = euler_to_matrix(torch.as_tensor(pose[3:6], dtype=torch.float64)).numpy()
            lin, ang = R.T @ velocity[:3], R.T @ velocity[3:6]  # ROS: twist in the child (body) frame
        return T[ODOMETRY](
            header=self._header(t_ns, self.frame_id),
            child_frame_id=self.base_frame,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](
                        x=float(pose[0]), y=float(pose[1]), z=float(pose[2])
                    ),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=w),
                ),
                covariance=np.zeros(36),
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=V3(*map(float, lin)), angular=V3(*map(float, ang))),
                covariance=np.zeros(36),
            ),
        )

    def _command(self, t_ns: int, action: np.ndarray, robot: RobotSpec) -> Any:
        T = self.store.types
        thr, steer = float(action[0]), float(action[1])
        if self.cmd_type == "twist":
            V3 = T["geometry_msgs/msg/Vector3"]
            return T[TWIST](linear=V3(x=thr, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=steer))
        drive = T["ackermann_msgs/msg/AckermannDrive"](
            steering_angle=steer * robot.max_steer,
            steering_angle_velocity=0.0,
            speed=thr * robot.max_speed,
            acceleration=0.0,
            jerk=0.0,
        )
        return T[ACKERMANN](header=self._header(t_ns, self.base_frame), drive=drive)

    # ------------------------------------------------------------------------------ logging
    def record(
        self, state: State, action: np.ndarray | None, m: ElevationMap | None, robot: RobotSpec | None = None
    ) -> None:
        """Record one control step: odometry of ``state``, the ``action`` applied from it (None: no
        command), and every ``map_every``-th step a map window of ``m`` around the robot."""
        if self._closed:
            raise ValueError("this BagRecorder is closed")
        t_ns = self.start_ns + int(round(state.time * 1e9))
        if t_ns <= self._last_ns:
            raise ValueError(f"state.time {state.time} s does not advance (bags are written in time order)")
        robot = resolve_robot(robot or self.robot)
        pose = np.asarray(state.pose, dtype=np.float64)
        if m is not None and self._steps % self.map_every == 0:
            try:
                crop, start = crop_around(m, pose[0], pose[1], self.crop)
            except ValueError:
                crop = None  # the window left the map entirely: a robot would publish nothing either
            if crop is not None:
                crop = crop.replace(frame_id=self.frame_id)
                self._write("map", t_ns, _gm._map_to_gridmap_msg(crop, self.ros_version, start, t_ns))
        self._write("odom", t_ns, self._odometry(t_ns, pose, state.velocity))
        if action is not None:
            self._write("cmd", t_ns, self._command(t_ns, np.asarray(action, dtype=np.float64), robot))
        self._last_ns = t_ns
        self._steps += 1

    def log_step(self, sim: Any, state: State, plan: Any, goal: Any) -> None:
        """``run_episode`` hook, before ``plan.actions[0]`` is applied."""
        self.record(state, plan.actions[0], getattr(sim, "map", None), getattr(sim, "robot", None))

    def log_result(self, result: Any) -> None:
        """``run_episode`` hook at the end: the final pose (odometry only; no command follows)."""
        poses = np.asarray(result.poses)
        if len(poses) and not self._closed:
            t = float(result.time)
            t_ns = self.start_ns + int(round(t * 1e9))
            if t_ns > self._last_ns:
                self._write("odom", t_ns, self._odometry(t_ns, poses[-1], None))
                self._last_ns = t_ns

    def close(self) -> Path:
        """Finish the bag and move it to ``path``; returns the path."""
        if self._closed:
            return self.path
        self._writer.close()
        try:
            if self.ros_version == 1:
                src = self._file
            else:
                # rosbag2 writes a bag directory; its storage file is a complete bag on its own
                files = [f for f in self._file.iterdir() if f.suffix == self.path.suffix.lower()]
                if len(files) != 1:
                    raise RuntimeError(f"rosbag2 writer produced {[f.name for f in self._file.iterdir()]}")
                src = files[0]
            os.replace(src, self.path)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop the bag being written (nothing is left at ``path``)."""
        if not self._closed:
            try:
                self._writer.close()
            except Exception:
                pass
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._closed = True

    def __enter__(self) -> BagRecorder:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
