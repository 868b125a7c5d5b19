"""grid_map_msgs/GridMap: message definitions, conversion to and from :class:`ElevationMap`, bags.

Bags (``.bag`` ROS 1, ``.db3`` ROS 2 sqlite3, ``.mcap`` ROS 2 mcap, or a ROS 2 bag directory) are read
and written with ``rosbags`` (no ROS install needed).

grid_map storage (see grid_map_core / GridMapRosConverter): every layer is an Eigen matrix
``M (rows, cols)`` sent column-major (``layout.dim[0].label == "column_index"``, ``dim[0].size ==
cols``, ``dim[1].size == rows``), so ``data[c * rows + r] == M[r, c]``. Rows run along x, columns
along y, and the grid index (0, 0) is the (+x, +y) corner: the cell of index (i, j) is centred at
``pose.position + (length_x / 2 - (i + 0.5) * res, length_y / 2 - (j + 0.5) * res)``. ``M`` is a 2D
circular buffer: index (i, j) is stored at ``M[(i + outer_start_index) % rows,
(j + inner_start_index) % cols]``. vertiplan's ``heights[ix, iy]`` ascends in x and y, so
``heights[ix, iy] = M[(rows - 1 - ix + outer) % rows, (cols - 1 - iy + inner) % cols]``, and
``origin = pose.position - length / 2``.
"""

from __future__ import annotations

import collections
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from vertiplan.io.errors import MapFormatError
from vertiplan.types import ElevationMap

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
DEFAULT_TOPIC = "/elevation_mapping/elevation_map_raw"
GRIDMAP_TYPE = "grid_map_msgs/msg/GridMap"


# --------------------------------------------------------------------------------------------------
# grid_map_msgs definitions (grid_map 1.6 / ROS 1 noetic and grid_map 2.x / ROS 2). ROS 1 keeps the
# header inside GridMapInfo; ROS 2 moved it to the top of GridMap.

_HEADER_FIELD = "# Header (time and frame)\n{} header\n\n"

GRIDMAP_INFO_MSG_ROS2 = """\
# Resolution of the grid [m/cell].
float64 resolution

# Length in x-direction [m].
float64 length_x

# Length in y-direction [m].
float64 length_y

# Pose of the grid map center in the frame defined in `header` [m].
geometry_msgs/Pose pose
"""
GRIDMAP_INFO_MSG_ROS1 = _HEADER_FIELD.format("Header") + GRIDMAP_INFO_MSG_ROS2

GRIDMAP_MSG_ROS1 = """\
# Grid map header
GridMapInfo info

# Grid map layer names.
string[] layers

# Grid map basic layer names (optional). The basic layers
# determine which layers from `layers` need to be valid
# in order for a cell of the grid map to be valid.
string[] basic_layers

# Grid map data.
std_msgs/Float32MultiArray[] data

# Row start index (default 0).
uint16 outer_start_index

# Column start index (default 0).
uint16 inner_start_index
"""
GRIDMAP_MSG_ROS2 = _HEADER_FIELD.format("std_msgs/Header") + GRIDMAP_MSG_ROS1

_TYPESTORES: dict[int, Any] = {}


def gridmap_typestore(ros_version: int) -> Any:
    """A rosbags ``Typestore`` (ROS 1 noetic or ROS 2 humble) with the grid_map_msgs types registered."""
    if ros_version not in (1, 2):
        raise ValueError(f"ros_version must be 1 or 2, got {ros_version!r}")
    if ros_version not in _TYPESTORES:
        store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
        info, msg = (
            (GRIDMAP_INFO_MSG_ROS1, GRIDMAP_MSG_ROS1)
            if ros_version == 1
            else (GRIDMAP_INFO_MSG_ROS2, GRIDMAP_MSG_ROS2)
        )
        types = {}
        types.update(get_types_from_msg(info, "grid_map_msgs/msg/GridMapInfo"))
        types.update(get_types_from_msg(msg, GRIDMAP_TYPE))
        store.register(types)
        _TYPESTORES[ros_version] = store
    return _TYPESTORES[ros_version]


# --------------------------------------------------------------------------------------------------
# grid_map conversion (pure numpy, no rosbags): message fields <-> ElevationMap


def gridmap_layer_to_array(
    data: np.ndarray,
    dims: list[tuple[str, int, int]],
    data_offset: int,
    rows: int,
    cols: int,
    outer_start_index: int,
    inner_start_index: int,
    name: str = "layer",
) -> np.ndarray:
    """Turn one grid_map layer (a Float32MultiArray) into vertiplan's ``[ix, iy]`` layout.

    Args:
        data: the flat float32 payload.
        dims: ``layout.dim`` as (label, size, stride) tuples.
        data_offset: ``layout.data_offset``.
        rows, cols: map size in cells along x and y (from ``info.length / resolution``).
        outer_start_index, inner_start_index: circular-buffer start (rows, columns).

    Returns:
        (rows, cols) float32 array, ``out[ix, iy]`` ascending in x and y.
    """
    if len(dims) != 2:
        raise MapFormatError(f"layer {name!r}: layout has {len(dims)} dims, grid_map layers have 2")
    labels = (dims[0][0], dims[1][0])
    if labels == ("row_index", "column_index"):
        col_major = False
        n_rows, n_cols = dims[0][1], dims[1][1]
    elif labels in (("column_index", "row_index"), ("", "")):
        # grid_map writes column-major (Eigen's default); unlabeled layouts follow that convention.
        col_major = True
        n_cols, n_rows = dims[0][1], dims[1][1]
    else:
        raise MapFormatError(
            f"layer {name!r}: unknown layout labels {labels}; expected ('column_index', 'row_index') "
            "or ('row_index', 'column_index')"
        )
    if (n_rows, n_cols) != (rows, cols):
        raise MapFormatError(
            f"layer {name!r}: layout is {n_rows} rows x {n_cols} cols but info.length/resolution gives "
            f"{rows} x {cols}"
        )
    n = rows * cols
    if data_offset < 0 or data.size - data_offset != n:
        raise MapFormatError(
            f"layer {name!r}: data has {data.size} values (data_offset {data_offset}) but the layout "
            f"needs rows*cols = {rows}*{cols} = {n}"
        )
    flat = np.asarray(data[data_offset:], dtype=np.float32)
    # storage matrix M[r, c]
    storage = flat.reshape(cols, rows).T if col_major else flat.reshape(rows, cols)
    if not (0 <= outer_start_index < rows and 0 <= inner_start_index < cols):
        raise MapFormatError(
            f"start index ({outer_start_index}, {inner_start_index}) is outside the {rows} x {cols} map"
        )
    # unwrap the circular buffer: logical index (i, j) lives at M[(i + outer) % rows, (j + inner) % cols]
    logical = np.roll(storage, shift=(-outer_start_index, -inner_start_index), axis=(0, 1))
    # grid_map index (0, 0) is the (+x, +y) corner: flip both axes to ascend in x and y
    return np.ascontiguousarray(logical[::-1, ::-1])


def array_to_gridmap_layer(
    arr: np.ndarray, outer_start_index: int = 0, inner_start_index: int = 0
) -> tuple[np.ndarray, list[tuple[str, int, int]]]:
    """Inverse of :func:`gridmap_layer_to_array`: ``arr[ix, iy]`` -> (flat column-major data, dims)."""
    rows, cols = arr.shape
    logical = np.asarray(arr, dtype=np.float32)[::-1, ::-1]
    storage = np.roll(logical, shift=(outer_start_index, inner_start_index), axis=(0, 1))
    flat = np.ascontiguousarray(storage.T).reshape(-1)  # column-major
    dims = [("column_index", cols, rows * cols), ("row_index", rows, rows)]
    return flat, dims


def _cells_from_length(length: float, resolution: float, axis: str) -> int:
    n = length / resolution
    k = int(round(n))
    if k < 1 or abs(n - k) > 1e-3:
        raise MapFormatError(
            f"info.length_{axis} = {length} is not a whole number of cells of resolution {resolution}"
        )
    return k


def _gridmap_msg_to_map(msg: Any, layer: str, where: str, is_ros1: bool) -> ElevationMap:
    info = msg.info
    header = info.header if is_ros1 else msg.header  # ROS 1 keeps the header inside GridMapInfo
    frame_id = header.frame_id or "map"
    res = float(info.resolution)
    if not math.isfinite(res) or res <= 0:
        raise MapFormatError(f"{where}: info.resolution must be positive and finite, got {res}")
    rows = _cells_from_length(float(info.length_x), res, "x")
    cols = _cells_from_length(float(info.length_y), res, "y")
    q = info.pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    # grid_map has no rotation; identity (or the all-zero default some tools leave) is accepted
    if not (np.allclose(quat, [0, 0, 0, 1], atol=1e-6) or np.allclose(quat, 0.0)):
        raise MapFormatError(
            f"{where}: info.pose.orientation {quat.tolist()} is not identity; rotated maps are not supported"
        )
    layers = list(msg.layers)
    if len(layers) != len(msg.data):
        raise MapFormatError(f"{where}: {len(layers)} layer names but {len(msg.data)} data arrays")
    if layer not in layers:
        raise MapFormatError(f"{where}: no layer {layer!r}; available layers: {layers}")
    arrays = {}
    for name, arr in zip(layers, msg.data):
        dims = [(str(d.label), int(d.size), int(d.stride)) for d in arr.layout.dim]
        arrays[name] = gridmap_layer_to_array(
            np.asarray(arr.data),
            dims,
            int(arr.layout.data_offset),
            rows,
            cols,
            int(msg.outer_start_index),
            int(msg.inner_start_index),
            name=name,
        )
    heights = arrays.pop(layer)
    pos = info.pose.position
    origin = (float(pos.x) - float(info.length_x) / 2.0, float(pos.y) - float(info.length_y) / 2.0)
    try:
        return ElevationMap(heights, resolution=res, origin=origin, layers=arrays, frame_id=frame_id)
    except ValueError as err:
        raise MapFormatError(f"{where}: {err}") from None


def _map_to_gridmap_msg(
    m: ElevationMap, ros_version: int, start_index: tuple[int, int], stamp_ns: int
) -> Any:
    store = gridmap_typestore(ros_version)
    T = store.types
    nx, ny = m.shape
    outer, inner = (int(s) for s in start_index)
    if not (0 <= outer < nx and 0 <= inner < ny):
        raise ValueError(f"start_index {start_index} must lie inside the {nx} x {ny} map")
    if "elevation" in m.layers:
        raise ValueError("map has an extra layer named 'elevation', which clashes with heights")
    names = ["elevation"] + list(m.layers)
    data = []
    for name in names:
        arr = m.heights if name == "elevation" else m.layers[name]
        flat, dims = array_to_gridmap_layer(arr, outer, inner)
        layout = T["std_msgs/msg/MultiArrayLayout"](
            dim=[T["std_msgs/msg/MultiArrayDimension"](label=lb, size=s, stride=st) for lb, s, st in dims],
            data_offset=0,
        )
        data.append(T["std_msgs/msg/Float32MultiArray"](layout=layout, data=flat))
    stamp = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
    if ros_version == 1:
        header = T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=m.frame_id)
    else:
        header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=m.frame_id)
    lx, ly = nx * m.resolution, ny * m.resolution
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=m.origin[0] + lx / 2, y=m.origin[1] + ly / 2, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    # ROS 1 keeps the header inside GridMapInfo, ROS 2 at the top of GridMap
    info_header, msg_header = ({"header": header}, {}) if ros_version == 1 else ({}, {"header": header})
    info = T["grid_map_msgs/msg/GridMapInfo"](
        resolution=m.resolution, length_x=lx, length_y=ly, pose=pose, **info_header
    )
    return T[GRIDMAP_TYPE](
        **msg_header,
        info=info,
        layers=names,
        basic_layers=[],
        data=data,
        outer_start_index=outer,
        inner_start_index=inner,
    )


# --------------------------------------------------------------------------------------------------
# bag I/O (rosbags)


def write_gridmap_bag(
    path: str | os.PathLike, topic: str, messages: list[tuple[int, Any]], ros_version: int
) -> None:
    """Write GridMap message objects ``[(timestamp_ns, msg), ...]`` (built with
    :func:`gridmap_typestore` types) to a new bag at ``path`` (.bag = ROS 1; .db3 / .mcap = ROS 2)."""
    p = Path(path)
    suffix = p.suffix.lower()
    store = gridmap_typestore(ros_version)
    if suffix == ".bag":
        if ros_version != 1:
            raise ValueError(".bag files are ROS 1: build the messages with gridmap_typestore(1)")
        with Writer1(p) as w:
            conn = w.add_connection(topic, GRIDMAP_TYPE, typestore=store)
            for t, msg in messages:
                w.write(conn, int(t), store.serialize_ros1(msg, GRIDMAP_TYPE))
        return
    if suffix not in (".db3", ".mcap"):
        raise MapFormatError(f"unknown bag extension {p.suffix!r}; use .bag, .db3 or .mcap")
    if ros_version != 2:
        raise ValueError(f"{suffix} files are ROS 2: build the messages with gridmap_typestore(2)")
    plugin = StoragePlugin.SQLITE3 if suffix == ".db3" else StoragePlugin.MCAP
    # rosbag2's writer makes a bag *directory*; the storage file inside it is a complete bag on its
    # own (rosbags reads bare .db3 / .mcap files), so keep only that file.
    with tempfile.TemporaryDirectory(prefix=".vp_bag_", dir=p.parent) as tmp:
        bagdir = Path(tmp) / "bag"
        with Writer2(bagdir, version=9, storage_plugin=plugin) as w:
            conn = w.add_connection(topic, GRIDMAP_TYPE, typestore=store)
            for t, msg in messages:
                w.write(conn, int(t), store.serialize_cdr(msg, GRIDMAP_TYPE))
        files = [f for f in bagdir.iterdir() if f.suffix == suffix]
        if len(files) != 1:
            raise RuntimeError(f"rosbag2 writer produced {[f.name for f in bagdir.iterdir()]}")
        shutil.move(str(files[0]), str(p))


def save_gridmap_bag(
    m: ElevationMap, path: Path, *, topic: str, start_index: tuple[int, int], timestamp_ns: int
) -> None:
    """``m`` as one GridMap message on ``topic`` in a new bag at ``path`` (ROS version by extension)."""
    ros_version = 1 if path.suffix.lower() == ".bag" else 2
    msg = _map_to_gridmap_msg(m, ros_version, start_index, timestamp_ns)
    write_gridmap_bag(path, topic, [(timestamp_ns, msg)], ros_version)


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """Topics of a bag (.bag, .db3, .mcap or ROS 2 directory): ``{topic: (msgtype, message count)}``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"bag {str(p)!r} does not exist")
    try:
        with AnyReader([p], default_typestore=gridmap_typestore(1 if p.suffix.lower() == ".bag" else 2)) as r:
            return {t: (info.msgtype or "?", int(info.msgcount)) for t, info in sorted(r.topics.items())}
    except Exception as err:
        raise MapFormatError(f"cannot open bag {str(p)!r}: {type(err).__name__}: {err}") from None


def is_gridmap_type(msgtype: str) -> bool:
    return msgtype in (GRIDMAP_TYPE, "grid_map_msgs/GridMap")


def load_gridmap_bag(path: Path, topic: str | None, layer: str, index: int) -> ElevationMap:
    """The ``layer`` of GridMap message ``index`` of ``topic`` in the bag at ``path`` (see ``load_map``)."""
    where = str(path)
    is_ros1 = path.suffix.lower() == ".bag"
    fallback = gridmap_typestore(1 if is_ros1 else 2)
    try:
        reader = AnyReader([path], default_typestore=fallback)
        reader.open()
    except MapFormatError:
        raise
    except Exception as err:  # ReaderError, sqlite / mcap / struct errors on truncated or corrupt files
        raise MapFormatError(f"cannot open bag {where!r}: {type(err).__name__}: {err}") from None
    try:
        topic = _gridmap_topic(reader, topic, where)
        conn, raw = _nth_message(reader, topic, index, where)
        msg = _deserialize(reader, fallback, raw, conn.msgtype, is_ros1, where)
    finally:
        try:
            reader.close()
        except Exception:
            pass
    return _gridmap_msg_to_map(msg, layer, f"{where} topic {topic!r}", is_ros1)


def _gridmap_topic(reader: Any, topic: str | None, where: str) -> str:
    """The GridMap topic to read: ``topic`` (checked), or the bag's only GridMap topic when None."""
    topics: dict[str, str] = {}
    for c in reader.connections:
        topics.setdefault(c.topic, c.msgtype)
    gridmap_topics = sorted(t for t, ty in topics.items() if is_gridmap_type(ty))
    if topic is None:
        if len(gridmap_topics) != 1:
            what = "no grid_map_msgs/GridMap topic" if not gridmap_topics else "several GridMap topics"
            raise MapFormatError(
                f"{where}: {what}; pass topic= one of {gridmap_topics or '[]'} (all topics: {sorted(topics)})"
            )
        return gridmap_topics[0]
    if topic not in topics:
        raise MapFormatError(
            f"{where}: no topic {topic!r}; GridMap topics: {gridmap_topics}, all topics: {sorted(topics)}"
        )
    if not is_gridmap_type(topics[topic]):
        raise MapFormatError(
            f"{where}: topic {topic!r} carries {topics[topic]}, not grid_map_msgs/GridMap; "
            f"GridMap topics: {gridmap_topics}"
        )
    return topic


def _nth_message(reader: Any, topic: str, index: int, where: str) -> tuple[Any, bytes]:
    """(connection, raw bytes) of message ``index`` of ``topic`` (negative: from the end)."""
    conns = [c for c in reader.connections if c.topic == topic]
    chosen = None
    count = 0
    # keep only what `index` needs: the i-th message, or the last |index| messages
    tail: collections.deque = collections.deque(maxlen=max(1, -index)) if index < 0 else collections.deque()
    try:
        for conn, _t, raw in reader.messages(connections=conns):
            if index >= 0:
                if count == index:
                    chosen = (conn, raw)
                    count += 1
                    break
            else:
                tail.append((conn, raw))
            count += 1
    except Exception as err:
        raise MapFormatError(
            f"{where}: bag is truncated or corrupt while reading {topic!r} ({type(err).__name__}: {err})"
        ) from None
    if index < 0:
        if count < -index:
            raise MapFormatError(f"{where}: index {index} but topic {topic!r} has {count} message(s)")
        chosen = tail[0]
    elif chosen is None:
        raise MapFormatError(f"{where}: index {index} but topic {topic!r} has {count} message(s)")
    return chosen


def _deserialize(reader: Any, fallback: Any, raw: bytes, msgtype: str, is_ros1: bool, where: str) -> Any:
    try:
        if msgtype in reader.typestore.fielddefs:
            return reader.deserialize(raw, msgtype)
        # bag without a definition for this type (old .db3): use the registered grid_map types
        return fallback.deserialize_ros1(raw, msgtype) if is_ros1 else fallback.deserialize_cdr(raw, msgtype)
    except Exception as err:
        raise MapFormatError(
            f"{where}: cannot decode {msgtype} message ({type(err).__name__}: {err})"
        ) from None
