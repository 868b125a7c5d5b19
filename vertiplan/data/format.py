"""On-disk dataset format of vertiplan driving data (format version 1).

A dataset is one folder::

    DIR/
      meta.json              what the dataset is (see below), written last, atomically
      episodes/
        ep_00000.npz         one driving episode per file
        ep_00001.npz
        ...
      patch_cache/           optional: patches precomputed by WindowDataset(cache="disk")

``meta.json`` (UTF-8 JSON, sorted keys, no timestamps so the same seed gives the same bytes):

- ``format`` = "vertiplan-dataset", ``version`` = 1, ``complete`` (False while ``vertiplan collect`` is
  still running; loaders refuse an incomplete dataset);
- ``dt`` (0.1 s), ``history`` (20), ``robot`` (:meth:`RobotSpec.to_dict`);
- ``source``: how it was made (``"sim"`` with the collect settings: seed, minutes, generator names and
  params, policy settings; or ``"import:vertiencoder"``);
- ``episodes``: one record per episode (name, kind, split, steps, failure, terrain reference);
- ``splits``: ``{"train": [names], "test": [names]}`` (simulated data: test episodes drive on
  held-out terrain seeds, i.e. terrain the training split never saw);
- ``stats``: normalisation statistics computed on the train split only
  (see :func:`vertiplan.data.dataset.compute_stats`).

Each ``episodes/ep_XXXXX.npz`` holds plain arrays (no pickled objects, ``allow_pickle=False``):

==================  ================  ====================================================================
key                 shape / dtype     meaning
==================  ================  ====================================================================
``poses``           (T+1, 6) float64  (x, y, z, roll, pitch, yaw) after 0, 1, ..., T control steps
``actions``         (T, 2) float32    (throttle, steering); ``actions[k]`` is applied AT ``poses[k]``
                                      and moves the robot to ``poses[k+1]``
``failure``         () str            how it ended: "none" (reached the length limit / end of a bag),
                                      "rollover", "stuck" or "off_map"
``info``            () str            JSON: ``kind`` ("rock", "flat", "imported"), ``terrain`` (the
                                      terrain reference), ``starts_at_rest``, seeds, start pose, ...
``velocities``      (T+1, 6) float32  optional world twist (vx, vy, vz, wx, wy, wz) at each pose
``map_heights``     (nx, ny) float32  optional embedded map (with ``map_resolution`` (), ``map_origin``
                                      (2,)), used when ``terrain`` is ``{"embedded": "map"}``
``patches``         (T+1, 40, 40)     optional embedded patches under each pose (float32, values in
                                      [-1, 1]), used when ``terrain`` is ``{"embedded": "patches"}``
                                      (imported real data, where no map exists)
==================  ================  ====================================================================

Terrain reference: simulated episodes store ``{"generator": name, "seed": s, "params": {...}}``
and the map is regenerated deterministically with ``vertiplan.terrain.generate(name, seed=s,
**params)`` (a 3.1 x 1.3 m testbed at 1 cm is 160 kB of floats; regenerating keeps each episode
small and the dataset tied to the exact generator settings).

Why npz: the data are a few small dense arrays per episode that every model reads whole; npz is
numpy-native (no extra dependency), one self-contained file per episode (so an episode is written
atomically with ``os.replace`` and a killed run never leaves a half-written episode behind), has a
CRC per member (so truncation and bit rot are detected instead of half-read), and can be written
byte-for-byte deterministically (we write the zip ourselves with a fixed 1980-01-01 timestamp,
``np.savez`` would embed the wall-clock time). zarr's chunked, appendable stores would only pay off
for one huge array read in slices, which is not how training reads driving episodes.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vertiplan.files import atomic_write_bytes, atomic_write_text
from vertiplan.machine import library_versions
from vertiplan.terrain import generate
from vertiplan.types import DT, HISTORY, ElevationMap

FORMAT_NAME = "vertiplan-dataset"
FORMAT_VERSION = 1
FAILURES = ("none", "rollover", "stuck", "off_map")
PATCH_SHAPE = (40, 40)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamp: same data -> same bytes

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FAILURES",
    "Episode",
    "EpisodeError",
    "episode_name",
    "save_episode",
    "load_episode",
    "read_meta",
    "write_meta",
    "write_npz",
    "reference_map",
    "terrain_map",
    "new_meta",
]


class EpisodeError(ValueError):
    """An episode file is missing, truncated, corrupt or inconsistent; the message names the file."""


@dataclass
class Episode:
    """One driving episode in memory (see the module docstring for the meaning of each field).

    ``poses`` (T+1, 6) metres / radians; ``actions`` (T, 2) in [-1, 1] with ``actions[k]`` applied at
    ``poses[k]``; ``failure`` one of :data:`FAILURES`; ``terrain`` the terrain reference;
    ``info`` free JSON-able extras.
    """

    poses: np.ndarray
    actions: np.ndarray
    failure: str = "none"
    terrain: dict[str, Any] = field(default_factory=dict)
    kind: str = "sim"
    starts_at_rest: bool = True
    info: dict[str, Any] = field(default_factory=dict)
    velocities: np.ndarray | None = None
    map: ElevationMap | None = None
    patches: np.ndarray | None = None
    bc_goals: np.ndarray | None = None
    bc_actions: np.ndarray | None = None

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return int(self.actions.shape[0])

    @property
    def duration(self) -> float:
        """Simulated / recorded seconds, T * DT."""
        return self.steps * DT

    def validate(self, where: str = "episode") -> None:
        """Raise :class:`EpisodeError` (naming ``where``) unless every field is consistent."""
        p, a = self.poses, self.actions
        if p.ndim != 2 or p.shape[1] != 6 or p.shape[0] < 2:
            raise EpisodeError(f"{where}: poses must have shape (T+1, 6) with T >= 1, got {p.shape}")
        if a.shape != (p.shape[0] - 1, 2):
            raise EpisodeError(
                f"{where}: actions must have shape (T, 2) = {(p.shape[0] - 1, 2)}, got {a.shape}"
            )
        if not np.isfinite(p).all():
            raise EpisodeError(f"{where}: poses contain non-finite values")
        if not np.isfinite(a).all() or np.abs(a).max(initial=0.0) > 1.0 + 1e-6:
            raise EpisodeError(f"{where}: actions must be finite and in [-1, 1]")
        if self.failure not in FAILURES:
            raise EpisodeError(f"{where}: failure must be one of {FAILURES}, got {self.failure!r}")
        if self.velocities is not None and self.velocities.shape != p.shape:
            raise EpisodeError(f"{where}: velocities must have shape {p.shape}, got {self.velocities.shape}")
        for name in ("bc_goals", "bc_actions"):
            arr = getattr(self, name)
            if arr is None:
                continue
            if arr.shape != a.shape:
                raise EpisodeError(f"{where}: {name} must have shape {a.shape}, got {arr.shape}")
            if not np.isfinite(arr).all():
                raise EpisodeError(f"{where}: {name} contain non-finite values")
        if self.bc_actions is not None and np.abs(self.bc_actions).max(initial=0.0) > 1.0 + 1e-6:
            raise EpisodeError(f"{where}: bc_actions must be in [-1, 1]")
        self._validate_terrain(where)
        if self.patches is not None:
            want = (p.shape[0], *PATCH_SHAPE)
            if self.patches.shape != want:
                raise EpisodeError(f"{where}: patches must have shape {want}, got {self.patches.shape}")
            if not np.isfinite(self.patches).all():
                raise EpisodeError(f"{where}: patches contain non-finite values")

    def _validate_terrain(self, where: str) -> None:
        t = self.terrain
        if "generator" in t:
            if not isinstance(t.get("seed"), int) or not isinstance(t.get("params", {}), dict):
                raise EpisodeError(f"{where}: terrain reference needs an int seed and a params dict: {t}")
        elif t.get("embedded") == "map":
            if self.map is None:
                raise EpisodeError(f"{where}: terrain says embedded map but the file holds none")
        elif t.get("embedded") == "patches":
            if self.patches is None:
                raise EpisodeError(f"{where}: terrain says embedded patches but the file holds none")
        else:
            raise EpisodeError(f"{where}: unknown terrain reference {t!r}")


def episode_name(index: int) -> str:
    """File stem of episode ``index``: ``ep_00042``."""
    return f"ep_{int(index):05d}"


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` as a deflated .npz readable by ``np.load``, atomically and deterministically
    (fixed member timestamps and order, so the same arrays always give the same bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    atomic_write_bytes(path, buf.getvalue())


def save_episode(path: str | Path, ep: Episode) -> None:
    """Validate ``ep`` and write it to ``path`` (.npz) atomically; raises ValueError if invalid."""
    path = Path(path)
    ep.validate(str(path))
    info = dict(ep.info)
    info.update(kind=ep.kind, terrain=ep.terrain, starts_at_rest=bool(ep.starts_at_rest))
    arrays: dict[str, np.ndarray] = {
        "poses": np.asarray(ep.poses, dtype=np.float64),
        "actions": np.asarray(ep.actions, dtype=np.float32),
        "failure": np.array(ep.failure),
        "info": np.array(json.dumps(info, sort_keys=True)),
    }
    if ep.velocities is not None:
        arrays["velocities"] = np.asarray(ep.velocities, dtype=np.float32)
    if ep.map is not None:
        arrays["map_heights"] = np.asarray(ep.map.heights, dtype=np.float32)
        arrays["map_resolution"] = np.array(ep.map.resolution, dtype=np.float64)
        arrays["map_origin"] = np.asarray(ep.map.origin, dtype=np.float64)
    if ep.patches is not None:
        arrays["patches"] = np.asarray(ep.patches, dtype=np.float32)
    for name in ("bc_goals", "bc_actions"):
        if getattr(ep, name) is not None:
            arrays[name] = np.asarray(getattr(ep, name), dtype=np.float32)
    write_npz(path, arrays)


def load_episode(path: str | Path) -> Episode:
    """Read and fully validate one episode file.

    Every member is read completely (so zip CRCs are checked) before anything is returned: a
    truncated or corrupt file raises :class:`EpisodeError` naming the file, never a half-read episode.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise EpisodeError(f"{path}: episode file is missing") from None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, KeyError) as exc:
        raise EpisodeError(f"{path}: unreadable episode file (truncated or corrupt): {exc}") from exc
    for key in ("poses", "actions", "failure", "info"):
        if key not in arrays:
            raise EpisodeError(f"{path}: episode file lacks the {key!r} array (has {sorted(arrays)})")
    try:
        info = json.loads(str(arrays["info"]))
    except json.JSONDecodeError as exc:
        raise EpisodeError(f"{path}: 'info' is not valid JSON: {exc}") from exc
    if not isinstance(info, dict):
        raise EpisodeError(f"{path}: 'info' must be a JSON object")
    m = None
    if "map_heights" in arrays:
        try:
            m = ElevationMap(
                arrays["map_heights"],
                resolution=float(arrays["map_resolution"]),
                origin=tuple(arrays["map_origin"]),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise EpisodeError(f"{path}: bad embedded map: {exc}") from exc
    ep = Episode(
        poses=np.asarray(arrays["poses"], dtype=np.float64),
        actions=np.asarray(arrays["actions"], dtype=np.float32),
        failure=str(arrays["failure"]),
        terrain=info.pop("terrain", {}),
        kind=str(info.pop("kind", "sim")),
        starts_at_rest=bool(info.pop("starts_at_rest", True)),
        info=info,
        velocities=arrays.get("velocities"),
        map=m,
        patches=arrays.get("patches"),
        bc_goals=arrays.get("bc_goals"),
        bc_actions=arrays.get("bc_actions"),
    )
    ep.validate(str(path))
    return ep


_MAP_CACHE: dict[str, ElevationMap] = {}
_MAP_CACHE_SIZE = 16


def reference_map(ref: dict[str, Any]) -> ElevationMap:
    """The map of a terrain reference ``{"generator", "seed", "params"}``, generated once per process
    (cached by the reference; callers must not modify it)."""
    key = json.dumps(ref, sort_keys=True)
    m = _MAP_CACHE.get(key)
    if m is None:
        m = generate(ref["generator"], seed=int(ref["seed"]), **ref.get("params", {}))
        if len(_MAP_CACHE) >= _MAP_CACHE_SIZE:
            _MAP_CACHE.pop(next(iter(_MAP_CACHE)))
        _MAP_CACHE[key] = m
    return m


def terrain_map(ep: Episode) -> ElevationMap | None:
    """The ElevationMap an episode drove on: regenerated from its reference (cached per process),
    the embedded map, or None for episodes that embed only patches."""
    t = ep.terrain
    if "generator" in t:
        return reference_map(t)
    if t.get("embedded") == "map":
        return ep.map
    return None


def new_meta(robot: dict[str, float], source: dict[str, Any]) -> dict[str, Any]:
    """Skeleton of a ``meta.json`` (complete=False, no episodes yet)."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "complete": False,
        "dt": DT,
        "history": HISTORY,
        "robot": dict(robot),
        "source": source,
        # physics and numerics versions: a dataset made with another MuJoCo is other ground truth
        "versions": library_versions(("mujoco", "numpy", "torch")),
        "episodes": [],
        "splits": {"train": [], "test": []},
        "stats": {},
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        if not math.isfinite(v):
            raise ValueError(f"meta.json cannot hold non-finite number {v}")
        return v
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_meta(root: str | Path, meta: Mapping[str, Any]) -> None:
    """Write ``root/meta.json`` atomically (sorted keys, deterministic bytes)."""
    text = json.dumps(_jsonable(dict(meta)), sort_keys=True, indent=1) + "\n"
    atomic_write_text(Path(root) / "meta.json", text)


def read_meta(root: str | Path, require_complete: bool = True) -> dict[str, Any]:
    """Read and check ``root/meta.json``; ValueError if missing, not a vertiplan dataset, of an
    unsupported version, or (with ``require_complete``) an unfinished collection."""
    path = Path(root) / "meta.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{root} is not a vertiplan dataset: {path} does not exist") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is unreadable or not JSON: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a {FORMAT_NAME} metadata file")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format version {meta.get('version')}, this vertiplan reads {FORMAT_VERSION}"
        )
    if require_complete and not meta.get("complete", False):
        raise ValueError(
            f"{root} is an unfinished collection (meta.json complete=false); rerun the same "
            "`vertiplan collect` command to resume it"
        )
    return meta
