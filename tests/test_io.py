"""vertiplan.io: native .npz, plain .npy and grid_map bags (ROS 1 .bag, ROS 2 .db3 / .mcap) written
with rosbags' real writers, including circular-buffer start indices, NaN cells and malformed files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

import vertiplan as vp
from vertiplan.io import (
    GRIDMAP_TYPE,
    MapFormatError,
    gridmap_typestore,
    load_map,
    save_map,
    write_gridmap_bag,
)

BAG_EXTS = ["bag", "db3", "mcap"]


def _map(seed: int = 0, nx: int = 37, ny: int = 23, res: float = 0.05) -> vp.ElevationMap:
    rng = np.random.default_rng(seed)
    h = rng.uniform(-0.3, 0.8, size=(nx, ny)).astype(np.float32)
    h[rng.uniform(size=h.shape) < 0.1] = np.nan
    var = rng.uniform(0, 0.01, size=(nx, ny)).astype(np.float32)
    return vp.ElevationMap(h, resolution=res, origin=(1.25, -3.5), layers={"variance": var}, frame_id="odom")


def _same(a: vp.ElevationMap, b: vp.ElevationMap) -> None:
    assert a.shape == b.shape
    assert np.array_equal(a.heights, b.heights, equal_nan=True)
    assert a.resolution == pytest.approx(b.resolution, abs=1e-12)
    assert a.origin == pytest.approx(b.origin, abs=1e-9)
    assert a.frame_id == b.frame_id
    assert sorted(a.layers) == sorted(b.layers)
    for k in a.layers:
        assert np.array_equal(a.layers[k], b.layers[k], equal_nan=True)


# --------------------------------------------------------------------------------------------- npz / npy


def test_npz_round_trip_exact(tmp_path: Path) -> None:
    m = _map()
    p = save_map(m, tmp_path / "m.npz")
    _same(m, load_map(p))
    with np.load(p, allow_pickle=False) as z:
        assert {"heights", "resolution", "origin", "frame_id", "format_version", "layer:variance"} <= set(
            z.files
        )


def test_npz_layer_selection_and_missing_layer(tmp_path: Path) -> None:
    m = _map()
    p = save_map(m, tmp_path / "m.npz")
    v = load_map(p, layer="variance")
    assert np.array_equal(v.heights, m.layers["variance"])
    assert np.array_equal(v.layers["elevation"], m.heights, equal_nan=True)
    with pytest.raises(MapFormatError, match="no layer 'slope'.*variance"):
        load_map(p, layer="slope")


def test_npz_missing_key_pickle_version_truncated(tmp_path: Path) -> None:
    np.savez(tmp_path / "nores.npz", heights=np.zeros((3, 3)), origin=np.zeros(2))
    with pytest.raises(MapFormatError, match="missing key.*resolution"):
        load_map(tmp_path / "nores.npz")
    np.savez(tmp_path / "obj.npz", heights=np.array([None, 1], dtype=object), resolution=0.1, origin=[0, 0])
    with pytest.raises(MapFormatError, match="pickle"):
        load_map(tmp_path / "obj.npz")
    np.savez(tmp_path / "v9.npz", heights=np.zeros((3, 3)), resolution=0.1, origin=[0, 0], format_version=9)
    with pytest.raises(MapFormatError, match="format_version 9"):
        load_map(tmp_path / "v9.npz")
    good = save_map(_map(), tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(MapFormatError, match="not a readable .npz"):
        load_map(tmp_path / "cut.npz")


def test_npy_needs_resolution(tmp_path: Path) -> None:
    h = np.arange(12, dtype=np.float64).reshape(4, 3)
    np.save(tmp_path / "h.npy", h)
    with pytest.raises(ValueError, match="resolution="):
        load_map(tmp_path / "h.npy")
    m = load_map(tmp_path / "h.npy", resolution=0.2, origin=(1.0, 2.0))
    assert m.heights[3, 2] == 11 and m.resolution == 0.2 and m.origin == (1.0, 2.0)
    np.save(tmp_path / "h3.npy", np.zeros((2, 3, 4)))
    with pytest.raises(MapFormatError, match="2D"):
        load_map(tmp_path / "h3.npy", resolution=0.1)
    with pytest.raises(MapFormatError, match=r"\.npz"):
        save_map(m, tmp_path / "out.npy")


def test_unknown_extension_and_missing_file(tmp_path: Path) -> None:
    (tmp_path / "m.tif").write_bytes(b"xx")
    with pytest.raises(MapFormatError, match=r"unknown map file extension '\.tif'"):
        load_map(tmp_path / "m.tif")
    with pytest.raises(MapFormatError, match="unknown map file extension"):
        save_map(_map(), tmp_path / "m.png")
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "nope.npz")


# --------------------------------------------------------------------------------------------- bags


@pytest.mark.parametrize("ext", BAG_EXTS)
@pytest.mark.parametrize("start", [(0, 0), (11, 5), (36, 22)])
def test_bag_round_trip_cell_exact(tmp_path: Path, ext: str, start: tuple[int, int]) -> None:
    m = _map(seed=3)
    p = save_map(m, tmp_path / f"m.{ext}", start_index=start, topic="/grid")
    assert p.is_file()
    _same(m, load_map(p))  # the only GridMap topic is picked
    _same(m, load_map(p, topic="/grid"))
    v = load_map(p, layer="variance")
    assert np.array_equal(v.heights, m.layers["variance"])


def test_start_index_changes_storage_not_content(tmp_path: Path) -> None:
    """A non-zero start index must really shift the stored data (else the round trip proves nothing)."""
    m = _map(seed=4)
    from rosbags.highlevel import AnyReader

    raws = []
    for start in [(0, 0), (7, 3)]:
        p = save_map(m, tmp_path / f"s{start[0]}.bag", start_index=start)
        with AnyReader([p]) as r:
            (conn,) = r.connections
            msg = r.deserialize(next(r.messages())[2], conn.msgtype)
        assert (msg.outer_start_index, msg.inner_start_index) == start
        raws.append(np.asarray(msg.data[0].data))
        _same(m, load_map(p))
    assert not np.array_equal(raws[0], raws[1], equal_nan=True)


def _hand_built(
    ros_version: int,
    data: np.ndarray,
    rows: int,
    cols: int,
    outer: int,
    inner: int,
    res: float,
    center: tuple[float, float],
    labels=("column_index", "row_index"),
    dim_sizes=None,
):
    """A GridMap message built field by field (not by vertiplan's writer)."""
    T = gridmap_typestore(ros_version).types
    d0, d1 = dim_sizes or (cols, rows)
    layout = T["std_msgs/msg/MultiArrayLayout"](
        dim=[
            T["std_msgs/msg/MultiArrayDimension"](label=labels[0], size=d0, stride=rows * cols),
            T["std_msgs/msg/MultiArrayDimension"](label=labels[1], size=d1, stride=rows),
        ],
        data_offset=0,
    )
    arr = T["std_msgs/msg/Float32MultiArray"](layout=layout, data=data.astype(np.float32))
    stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    hdr = (
        T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="world")
        if ros_version == 1
        else T["std_msgs/msg/Header"](stamp=stamp, frame_id="world")
    )
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=center[0], y=center[1], z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    kw = dict(resolution=res, length_x=rows * res, length_y=cols * res, pose=pose)
    common = dict(
        layers=["elevation"], basic_layers=[], data=[arr], outer_start_index=outer, inner_start_index=inner
    )
    if ros_version == 1:
        return T[GRIDMAP_TYPE](info=T["grid_map_msgs/msg/GridMapInfo"](header=hdr, **kw), **common)
    return T[GRIDMAP_TYPE](header=hdr, info=T["grid_map_msgs/msg/GridMapInfo"](**kw), **common)


def _write_raw(
    path: Path, topic: str, msgs: list, ros_version: int, extra_string_topic: bool = False
) -> None:
    """Write with rosbags' Writer directly (independent of vertiplan's bag writer)."""
    store = gridmap_typestore(ros_version)
    if ros_version == 1:
        with Writer1(path) as w:
            c = w.add_connection(topic, GRIDMAP_TYPE, typestore=store)
            for k, msg in enumerate(msgs):
                w.write(c, k + 1, store.serialize_ros1(msg, GRIDMAP_TYPE))
            if extra_string_topic:
                s = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
                w.write(
                    s,
                    9,
                    store.serialize_ros1(store.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"),
                )
        return
    plugin = StoragePlugin.MCAP if path.suffix == ".mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w:  # a ROS 2 bag directory
        c = w.add_connection(topic, GRIDMAP_TYPE, typestore=store)
        for k, msg in enumerate(msgs):
            w.write(c, k + 1, store.serialize_cdr(msg, GRIDMAP_TYPE))


@pytest.mark.parametrize("ros_version,name", [(1, "raw.bag"), (2, "raw_db3"), (2, "raw.mcap")])
def test_hand_built_message_layout(tmp_path: Path, ros_version: int, name: str) -> None:
    """Known pattern, known start index, column-major by hand: checks the grid_map convention itself
    (index (0, 0) = (+x, +y) corner, rows along x, circular buffer), not just writer/reader symmetry."""
    rows, cols, outer, inner, res, center = 5, 4, 2, 3, 0.1, (10.0, -4.0)
    logical = np.array([[100.0 * i + j for j in range(cols)] for i in range(rows)])  # value of index (i, j)
    logical[1, 2] = np.nan
    storage = np.empty((rows, cols))
    for i in range(rows):
        for j in range(cols):
            storage[(i + outer) % rows, (j + inner) % cols] = logical[i, j]
    data = np.array([storage[r, c] for c in range(cols) for r in range(rows)])  # column-major
    msg = _hand_built(ros_version, data, rows, cols, outer, inner, res, center)
    path = tmp_path / name
    _write_raw(path, "/elevation_mapping/elevation_map_raw", [msg], ros_version)
    m = load_map(path)
    assert m.shape == (rows, cols) and m.frame_id == "world"
    assert m.origin == pytest.approx((center[0] - rows * res / 2, center[1] - cols * res / 2))
    for i in range(rows):
        for j in range(cols):
            # grid_map position of index (i, j)
            px = center[0] + rows * res / 2 - (i + 0.5) * res
            py = center[1] + cols * res / 2 - (j + 0.5) * res
            ix = math.floor((px - m.origin[0]) / res)
            iy = math.floor((py - m.origin[1]) / res)
            got = m.heights[ix, iy]
            if np.isnan(logical[i, j]):
                assert np.isnan(got)
            else:
                assert got == logical[i, j], (i, j, ix, iy)
    # +x,+y corner holds index (0, 0)
    assert m.heights[-1, -1] == 0.0 and m.heights[0, 0] == 100.0 * (rows - 1) + cols - 1


def test_row_major_layout_is_honoured(tmp_path: Path) -> None:
    rows, cols = 3, 4
    logical = np.arange(rows * cols, dtype=np.float64).reshape(rows, cols)
    msg = _hand_built(
        2,
        logical.reshape(-1),
        rows,
        cols,
        0,
        0,
        0.5,
        (0.0, 0.0),
        labels=("row_index", "column_index"),
        dim_sizes=(rows, cols),
    )
    write_gridmap_bag(tmp_path / "rm.mcap", "/map", [(1, msg)], ros_version=2)
    m = load_map(tmp_path / "rm.mcap")
    assert np.array_equal(m.heights, logical[::-1, ::-1])


def test_index_picks_message(tmp_path: Path) -> None:
    base = _map(seed=5)
    msgs = []
    for k in range(3):
        mk = base.replace(heights=np.nan_to_num(base.heights) + k)
        from vertiplan.io.gridmap import _map_to_gridmap_msg

        msgs.append((k * 10**9, _map_to_gridmap_msg(mk, 1, (3, 2), k * 10**9)))
    p = tmp_path / "three.bag"
    write_gridmap_bag(p, "/map", msgs, ros_version=1)
    ref = np.nan_to_num(base.heights)
    for index, k in [(0, 0), (1, 1), (2, 2), (-1, 2), (-3, 0)]:
        assert np.array_equal(load_map(p, index=index).heights, ref + k), index
    with pytest.raises(MapFormatError, match="index 3 but topic '/map' has 3"):
        load_map(p, index=3)
    with pytest.raises(MapFormatError, match="index -4"):
        load_map(p, index=-4)


def test_wrong_topic_missing_layer_several_topics(tmp_path: Path) -> None:
    m = _map()
    p = save_map(m, tmp_path / "m.bag", topic="/elev")
    with pytest.raises(MapFormatError, match=r"no topic '/nope'.*'/elev'"):
        load_map(p, topic="/nope")
    with pytest.raises(MapFormatError, match=r"no layer 'traversability'.*\['elevation', 'variance'\]"):
        load_map(p, layer="traversability")
    # two GridMap topics + a String topic
    msg = _hand_built(1, np.zeros(6), 2, 3, 0, 0, 0.1, (0.0, 0.0))
    q = tmp_path / "two.bag"
    store = gridmap_typestore(1)
    with Writer1(q) as w:
        for t in ("/a", "/b"):
            c = w.add_connection(t, GRIDMAP_TYPE, typestore=store)
            w.write(c, 1, store.serialize_ros1(msg, GRIDMAP_TYPE))
        s = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(
            s, 2, store.serialize_ros1(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
        )
    with pytest.raises(MapFormatError, match=r"several GridMap topics.*'/a', '/b'"):
        load_map(q)
    assert load_map(q, topic="/b").shape == (2, 3)
    with pytest.raises(MapFormatError, match="carries std_msgs/msg/String"):
        load_map(q, topic="/chatter")


def test_bag_without_gridmap(tmp_path: Path) -> None:
    store = gridmap_typestore(2)
    p = tmp_path / "s"
    with Writer2(p, version=9) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(
            c, 1, store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String")
        )
    with pytest.raises(MapFormatError, match=r"no grid_map_msgs/GridMap topic.*'/chatter'"):
        load_map(p)  # a ROS 2 bag directory


@pytest.mark.parametrize("ext", BAG_EXTS)
def test_truncated_and_corrupt_bags(tmp_path: Path, ext: str) -> None:
    good = save_map(_map(), tmp_path / f"good.{ext}").read_bytes()
    for frac in (0.5, 0.9):
        cut = tmp_path / f"cut{int(frac * 10)}.{ext}"
        cut.write_bytes(good[: int(len(good) * frac)])
        with pytest.raises(MapFormatError, match=r"cut"):
            load_map(cut)
    junk = tmp_path / f"junk.{ext}"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(MapFormatError, match="junk"):
        load_map(junk)


def test_inconsistent_layout_sizes(tmp_path: Path) -> None:
    rows, cols = 4, 3
    # data one value short
    msg = _hand_built(1, np.zeros(rows * cols - 1), rows, cols, 0, 0, 0.1, (0.0, 0.0))
    _write_raw(tmp_path / "short.bag", "/m", [msg], 1)
    with pytest.raises(MapFormatError, match=r"11 values.*rows\*cols = 4\*3 = 12"):
        load_map(tmp_path / "short.bag")
    # layout dims disagree with info.length / resolution
    msg = _hand_built(1, np.zeros(rows * cols), rows, cols, 0, 0, 0.1, (0.0, 0.0), dim_sizes=(4, 3))
    _write_raw(tmp_path / "dims.bag", "/m", [msg], 1)
    with pytest.raises(MapFormatError, match="layout is 3 rows x 4 cols"):
        load_map(tmp_path / "dims.bag")
    # start index outside the map
    msg = _hand_built(1, np.zeros(rows * cols), rows, cols, 4, 0, 0.1, (0.0, 0.0))
    _write_raw(tmp_path / "start.bag", "/m", [msg], 1)
    with pytest.raises(MapFormatError, match=r"start index \(4, 0\)"):
        load_map(tmp_path / "start.bag")


def test_save_refuses_bad_start_index_and_overwrite(tmp_path: Path) -> None:
    m = _map()
    with pytest.raises(ValueError, match="start_index"):
        save_map(m, tmp_path / "m.bag", start_index=(m.shape[0], 0))
    assert not (tmp_path / "m.bag").exists()  # nothing half-written
    save_map(m, tmp_path / "m.db3")
    with pytest.raises(FileExistsError):
        save_map(m, tmp_path / "m.db3", overwrite=False)
    save_map(m.replace(frame_id="new"), tmp_path / "m.db3")  # default overwrites
    assert load_map(tmp_path / "m.db3").frame_id == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["m.db3"]  # no temp leftovers


def test_lazy_top_level_exports(tmp_path: Path) -> None:
    m = _map()
    vp.save_map(m, tmp_path / "m.mcap")
    _same(m, vp.load_map(tmp_path / "m.mcap"))


def test_ros1_definitions_match_grid_map_md5() -> None:
    """The registered .msg text hashes to the md5sums of the real grid_map_msgs package (ROS 1), so our
    bags are readable by ROS tools and real bags pass rosbags' hash check against our types."""
    store = gridmap_typestore(1)
    assert store.generate_msgdef(GRIDMAP_TYPE)[1] == "95681e052b1f73bf87b7eb984382b401"
    assert store.generate_msgdef("grid_map_msgs/msg/GridMapInfo")[1] == "43ee5430e1c253682111cb6bedac0ef9"
