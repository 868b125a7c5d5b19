"""Loading and saving elevation maps: :func:`load_map`, :func:`save_map`, :func:`describe_map`.

Formats (chosen by the file extension):

Formats (chosen by the file extension):

- ``.npz``: vertiplan's native format. Keys: ``heights`` (nx, ny) float32, ``resolution`` (),
  ``origin`` (2,), ``frame_id`` (), ``format_version`` (), and one ``layer:<name>`` (nx, ny) per
  extra layer. Read with ``allow_pickle=False`` (a map file can never run code).
- ``.npy``: a plain 2D height array indexed ``[ix, iy]`` (x and y ascending); it stores no geometry,
  so ``load_map(..., resolution=...)`` is required (and ``origin`` optional). Read-only.
- ``.bag`` (ROS 1), ``.db3`` (ROS 2 sqlite3), ``.mcap`` (ROS 2 mcap) or a ROS 2 bag directory:
  ``grid_map_msgs/GridMap`` messages, read and written with ``rosbags`` (no ROS install needed).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vertiplan.checks import check_map
from vertiplan.files import atomic_path
from vertiplan.io.errors import MapFormatError
from vertiplan.io.gridmap import BAG_SUFFIXES, DEFAULT_TOPIC, load_gridmap_bag, save_gridmap_bag
from vertiplan.types import ElevationMap

NPZ_FORMAT_VERSION = 1
"""Version of the native .npz layout written by :func:`save_map`."""

_LAYER_PREFIX = "layer:"


# --------------------------------------------------------------------------------------------------
# Public API


def load_map(
    path: str | os.PathLike,
    topic: str | None = None,
    layer: str = "elevation",
    index: int = -1,
    resolution: float | None = None,
    origin: tuple[float, float] = (0.0, 0.0),
) -> ElevationMap:
    """Load an elevation map from ``.npz``, ``.npy``, or a grid_map bag (``.bag``, ``.db3``, ``.mcap``
    or a ROS 2 bag directory).

    Args:
        path: the file (or ROS 2 bag directory).
        topic: bag topic holding ``grid_map_msgs/GridMap``; None picks the only GridMap topic.
        layer: the layer that becomes ``heights`` (the other layers go to ``ElevationMap.layers``).
        index: which GridMap message of the topic to take, in bag order; -1 = the last.
        resolution: cell size in metres, required for ``.npy`` (ignored otherwise).
        origin: (x, y) of the map's lower corner in metres, for ``.npy`` only.

    Returns:
        ElevationMap with ``heights[ix, iy]`` ascending in x and y, NaN for unknown cells.

    Raises:
        MapFormatError (a ValueError): unknown extension, missing keys/layer/topic, truncated or
        corrupt file, inconsistent layout. FileNotFoundError if ``path`` does not exist.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"map file {str(p)!r} does not exist")
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
        raise ValueError(f"index must be an integer, got {index!r}")
    suffix = p.suffix.lower()
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise MapFormatError(f"{str(p)!r} is a directory but not a ROS 2 bag (no metadata.yaml)")
        return load_gridmap_bag(p, topic, layer, int(index))
    if suffix == ".npz":
        return _load_npz(p, layer)
    if suffix == ".npy":
        return _load_npy(p, resolution, origin)
    if suffix in BAG_SUFFIXES:
        return load_gridmap_bag(p, topic, layer, int(index))
    raise MapFormatError(
        f"unknown map file extension {p.suffix!r} for {str(p)!r}; supported: .npz, .npy, "
        + ", ".join(BAG_SUFFIXES)
        + " or a ROS 2 bag directory"
    )


def save_map(
    m: ElevationMap,
    path: str | os.PathLike,
    *,
    topic: str = DEFAULT_TOPIC,
    start_index: tuple[int, int] = (0, 0),
    timestamp_ns: int = 0,
    overwrite: bool = True,
) -> Path:
    """Save ``m`` as ``.npz`` (native, lossless) or as one ``grid_map_msgs/GridMap`` message in a
    ROS 1 ``.bag``, ROS 2 ``.db3`` or ROS 2 ``.mcap`` file.

    Bags hold layer "elevation" (= ``m.heights``) followed by ``m.layers``; the map's frame becomes
    the header frame_id. ``start_index`` = (outer_start_index, inner_start_index) stores the data
    circularly shifted, as grid_map does after moving a map (the content is the same map).
    ``.npy`` is not a save target: it cannot hold the resolution (use .npz). The file is written to a
    temporary name and then renamed, so a failed save never leaves a half-written map behind.

    Returns the path written.
    """
    check_map(m, "save_map: m")
    p = Path(path)
    suffix = p.suffix.lower()
    if p.exists() and not overwrite:
        raise FileExistsError(f"{str(p)!r} exists (pass overwrite=True to replace it)")
    if p.is_dir():
        raise MapFormatError(f"{str(p)!r} is a directory; save_map writes a single file")
    if suffix == ".npy":
        raise MapFormatError(".npy holds no resolution or origin; save as .npz (native) instead")
    if suffix not in (".npz",) + BAG_SUFFIXES:
        raise MapFormatError(
            f"unknown map file extension {p.suffix!r} for {str(p)!r}; supported: .npz, "
            + ", ".join(BAG_SUFFIXES)
        )
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # name the target (atomic_path names it for the write itself)
        raise OSError(err.errno, f"cannot save the map to {str(p)!r}: {err.strerror or err}") from err
    with atomic_path(p, keep_suffix=True) as tmp:
        if suffix == ".npz":
            _save_npz(m, tmp)
        else:
            save_gridmap_bag(m, tmp, topic=topic, start_index=start_index, timestamp_ns=timestamp_ns)
    return p


# --------------------------------------------------------------------------------------------------
# .npz / .npy


def _save_npz(m: ElevationMap, path: Path) -> None:
    arrays: dict[str, np.ndarray] = {
        "heights": np.asarray(m.heights, dtype=np.float32),
        "resolution": np.asarray(m.resolution, dtype=np.float64),
        "origin": np.asarray(m.origin, dtype=np.float64),
        "frame_id": np.asarray(m.frame_id, dtype=np.str_),
        "format_version": np.asarray(NPZ_FORMAT_VERSION, dtype=np.int64),
    }
    for name, layer in m.layers.items():
        arrays[_LAYER_PREFIX + name] = np.asarray(layer, dtype=np.float32)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _npz_version(path: Path, raw: np.ndarray) -> int:
    """The .npz ``format_version``: a scalar integer >= 1, else MapFormatError naming the file."""
    if raw.shape != () or raw.dtype.kind not in "iu" or int(raw) < 1:
        raise MapFormatError(
            f"{str(path)!r}: format_version must be a positive integer scalar, got {raw.tolist()!r} "
            f"(dtype {raw.dtype})"
        )
    return int(raw)


def _load_npz(path: Path, layer: str) -> ElevationMap:
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError as err:  # object arrays refused without pickle
        raise MapFormatError(f"{str(path)!r}: cannot read .npz without pickle ({err})") from None
    except Exception as err:  # zipfile.BadZipFile, EOFError, OSError, zlib.error, ...
        raise MapFormatError(
            f"{str(path)!r} is not a readable .npz file ({type(err).__name__}: {err})"
        ) from None
    missing = [k for k in ("heights", "resolution", "origin") if k not in data]
    if missing:
        raise MapFormatError(
            f"{str(path)!r} is missing key(s) {missing} (a vertiplan .npz map has heights, resolution, "
            f"origin, frame_id, format_version; found {sorted(data)})"
        )
    version = _npz_version(path, data["format_version"]) if "format_version" in data else NPZ_FORMAT_VERSION
    if version > NPZ_FORMAT_VERSION:
        raise MapFormatError(
            f"{str(path)!r} has format_version {version}; this vertiplan reads up to {NPZ_FORMAT_VERSION}"
        )
    heights = data["heights"]
    if heights.dtype.kind not in "fiu":
        raise MapFormatError(f"{str(path)!r}: heights has non-numeric dtype {heights.dtype}")
    try:
        if data["resolution"].shape != () or data["resolution"].dtype.kind not in "fiu":
            raise ValueError(f"resolution must be one number, got {data['resolution'].tolist()!r}")
        resolution = float(data["resolution"])
        if data["origin"].dtype.kind not in "fiu":
            raise ValueError(f"origin must be numbers, got dtype {data['origin'].dtype}")
        origin = tuple(float(v) for v in np.asarray(data["origin"], dtype=np.float64).reshape(-1))
    except (TypeError, ValueError) as err:
        raise MapFormatError(f"{str(path)!r}: bad resolution/origin ({err})") from None
    frame_id = data["frame_id"] if "frame_id" in data else np.asarray("map")
    if frame_id.shape != () or frame_id.dtype.kind != "U":
        raise MapFormatError(f"{str(path)!r}: frame_id must be one string, got {frame_id.tolist()!r}")
    frame_id = str(frame_id)
    layers = {k[len(_LAYER_PREFIX) :]: v for k, v in data.items() if k.startswith(_LAYER_PREFIX)}
    if layer != "elevation":
        if layer not in layers:
            raise MapFormatError(
                f"{str(path)!r} has no layer {layer!r}; available: {['elevation'] + sorted(layers)}"
            )
        layers["elevation"] = heights
        heights = layers.pop(layer)
    try:
        return ElevationMap(heights, resolution=resolution, origin=origin, layers=layers, frame_id=frame_id)
    except ValueError as err:
        raise MapFormatError(f"{str(path)!r}: {err}") from None


def _load_npy(path: Path, resolution: float | None, origin: tuple[float, float]) -> ElevationMap:
    if resolution is None:
        raise ValueError(
            f"{str(path)!r} is a plain .npy height array with no geometry: pass resolution= (metres "
            "per cell), and origin= if the map does not start at (0, 0)"
        )
    try:
        heights = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise MapFormatError(f"{str(path)!r}: not a plain numeric .npy array ({err})") from None
    except Exception as err:
        raise MapFormatError(
            f"{str(path)!r} is not a readable .npy file ({type(err).__name__}: {err})"
        ) from None
    if heights.ndim != 2 or heights.dtype.kind not in "fiu":
        raise MapFormatError(
            f"{str(path)!r}: expected a 2D numeric (nx, ny) height array, got shape {heights.shape} "
            f"dtype {heights.dtype}"
        )
    try:
        return ElevationMap(heights, resolution=resolution, origin=origin)
    except ValueError as err:
        raise MapFormatError(f"{str(path)!r}: {err}") from None


def describe_map(m: ElevationMap) -> str:
    """Human-readable summary of a map (what ``vertiplan map info`` prints)."""
    nx, ny = m.shape
    lx, ly = m.size
    lo, hi = m.height_range()
    x0, x1, y0, y1 = m.bounds
    lines = [
        f"size:       {lx:g} m x {ly:g} m",
        f"cells:      {nx} x {ny} = {nx * ny}",
        f"resolution: {m.resolution:g} m",
        f"origin:     ({m.origin[0]:g}, {m.origin[1]:g})  bounds x [{x0:g}, {x1:g}] y [{y0:g}, {y1:g}]",
        f"height:     [{lo:.4f}, {hi:.4f}] m",
        f"unknown:    {m.unknown_fraction:.2%}",
        f"frame_id:   {m.frame_id}",
        f"layers:     {['elevation (heights)'] + list(m.layers)}",
    ]
    return "\n".join(lines)
