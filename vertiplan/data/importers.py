"""Import public robot datasets into the vertiplan dataset format.

VertiEncoder / TAL layout (the public code of the VertiCoder authors): one pickle file holding
``{"bag_name": [names], "data": [per-bag dicts]}`` (a plain list of per-bag dicts, or a dict
``{bag name: per-bag dict}``, is accepted too). Each per-bag dict has, per 10 Hz sample,

- ``cmd_vel`` (N, 2): (throttle, steering) commands in [-1, 1];
- ``pose`` (N, 6) (x, y, z, roll, pitch, yaw), or (N, 7) (x, y, z, qx, qy, qz, qw);
- ``footprint``: N paths (relative to the pickle's folder, or absolute) of ``.npy`` height crops under
  the robot (absolute heights, metres; ``0.8 m`` along the heading x ``0.32 m`` across);

other keys (``pose_diff``, ``dt``, ``time``, ``motor_speed``, ...) are ignored. Each bag becomes one
episode that embeds its patches (there is no map): a footprint is made relative to the pose's z,
clipped to +-0.5 m, divided by 0.5 and resized to 40 x 40 (bilinear, antialiased), exactly the
public pipeline. The longer footprint axis is taken as the heading axis (transposed if needed);
``flip_across=True`` mirrors the across axis if your crops run left -> right instead of right -> left.
NaN cells take the mean of the crop's known cells. ``cmd_vel[k]`` is taken as the command applied at
``pose[k]`` (so actions = cmd_vel[:-1]). Imported episodes do not start at rest, so the loader builds
windows only from t = 20 on.

Unpickling runs code chosen by whoever wrote the file, so :func:`import_vertiencoder` refuses to
open a pickle unless called with ``trust=True``.
"""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from vertiplan.checks import resolve_robot
from vertiplan.data.dataset import write_dataset
from vertiplan.data.format import PATCH_SHAPE, Episode
from vertiplan.geometry import quat_to_euler
from vertiplan.types import DT, RobotSpec

__all__ = ["import_vertiencoder", "footprint_to_patch"]

CLIP = 0.5


def footprint_to_patch(footprint: np.ndarray, z: float, flip_across: bool = False) -> np.ndarray:
    """(h, w) absolute-height crop + robot z -> (40, 40) float32 patch in [-1, 1] (see module doc)."""
    a = np.asarray(footprint, dtype=np.float64)
    if a.ndim != 2 or min(a.shape) < 1:
        raise ValueError(f"footprint must be a 2D height array, got shape {a.shape}")
    if a.shape[0] < a.shape[1]:  # rows across, columns along the heading -> heading first
        a = a.T
    if flip_across:
        a = a[:, ::-1]
    known = np.isfinite(a)
    if not known.any():
        raise ValueError("footprint has no finite height")
    a = np.where(known, a, a[known].mean())
    rel = np.clip(a - float(z), -CLIP, CLIP) / CLIP
    t = torch.as_tensor(np.ascontiguousarray(rel), dtype=torch.float32)[None, None]
    out = F.interpolate(t, size=PATCH_SHAPE, mode="bilinear", align_corners=False, antialias=True)
    return out[0, 0].clamp(-1.0, 1.0).numpy()


def _bags(obj: Any) -> list[tuple[str, dict]]:
    if isinstance(obj, dict) and "data" in obj:
        data = list(obj["data"])
        names = list(obj.get("bag_name", [f"bag_{i}" for i in range(len(data))]))
        if len(names) != len(data):
            raise ValueError(f"pickle has {len(names)} bag names but {len(data)} data entries")
        return [(str(n), d) for n, d in zip(names, data)]
    if isinstance(obj, dict):
        return [(str(k), v) for k, v in obj.items()]
    if isinstance(obj, (list, tuple)):
        return [(f"bag_{i}", d) for i, d in enumerate(obj)]
    raise ValueError(f"unrecognised VertiEncoder pickle layout: top level is {type(obj).__name__}")


def _bag_episode(bag: str, d: Any, base: Path, source: str, flip_across: bool) -> Episode | None:
    """One bag of the pickle as an Episode (None, with a warning, when it has fewer than 2 samples);
    ValueError naming the bag for anything malformed."""
    if not isinstance(d, dict):
        raise ValueError(f"bag {bag!r}: expected a dict, got {type(d).__name__}")
    missing = [k for k in ("cmd_vel", "pose", "footprint") if k not in d]
    if missing:
        raise ValueError(f"bag {bag!r}: missing key(s) {missing} (has {sorted(d)})")
    cmd = np.asarray(d["cmd_vel"], dtype=np.float64)
    pose = np.asarray(d["pose"], dtype=np.float64)
    fps = list(d["footprint"])
    n = len(fps)
    if cmd.ndim != 2 or cmd.shape[1] < 2 or pose.ndim != 2 or pose.shape[1] not in (6, 7):
        raise ValueError(
            f"bag {bag!r}: cmd_vel must be (N, 2) and pose (N, 6) or (N, 7), got {cmd.shape} and {pose.shape}"
        )
    if not (cmd.shape[0] == pose.shape[0] == n):
        raise ValueError(
            f"bag {bag!r}: lengths differ: cmd_vel {cmd.shape[0]}, pose {pose.shape[0]}, footprint {n}"
        )
    if n < 2:
        warnings.warn(f"skipping bag {bag!r}: {n} sample(s), need at least 2", stacklevel=3)
        return None
    cmd = cmd[:, :2]
    if not np.isfinite(cmd).all() or np.abs(cmd).max() > 1.0 + 1e-6:
        raise ValueError(f"bag {bag!r}: cmd_vel must be finite (throttle, steering) in [-1, 1]")
    if pose.shape[1] == 7:
        pose = np.concatenate(
            [pose[:, :3], quat_to_euler(pose[:, 3:], scalar_first=False, normalize=True)], 1
        )
    if not np.isfinite(pose).all():
        raise ValueError(f"bag {bag!r}: pose contains non-finite values")
    return Episode(
        poses=pose,
        actions=cmd[:-1].astype(np.float32),
        failure="none",
        terrain={"embedded": "patches"},
        kind="imported",
        starts_at_rest=False,
        info={"bag_name": bag, "source": source},
        patches=_bag_patches(bag, fps, pose, base, flip_across),
    )


def _bag_patches(bag: str, fps: list[Any], pose: np.ndarray, base: Path, flip_across: bool) -> np.ndarray:
    """(N, 40, 40) patches from the bag's footprint .npy files (relative paths from ``base``)."""
    patches = np.empty((len(fps), *PATCH_SHAPE), dtype=np.float32)
    for k, fp in enumerate(fps):
        p = Path(fp)
        p = p if p.is_absolute() else base / p
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"bag {bag!r}: cannot read footprint {p}: {exc}") from exc
        try:
            patches[k] = footprint_to_patch(arr, pose[k, 2], flip_across=flip_across)
        except ValueError as exc:
            raise ValueError(f"bag {bag!r}: footprint {p}: {exc}") from exc
    return patches


def _unpickle(pickle_path: Path) -> Any:
    """The object in a trusted pickle; ValueError naming the file when it is not a readable pickle."""
    try:
        with open(pickle_path, "rb") as f:
            return pickle.load(f)  # the caller checked trust=True
    except FileNotFoundError:
        raise
    except Exception as e:  # UnpicklingError, EOFError, an unknown class (AttributeError/ImportError), ...
        raise ValueError(
            f"{pickle_path} is not a readable VertiEncoder pickle ({type(e).__name__}: {e})"
        ) from None


def _test_bags(n_bags: int, test_fraction: float, seed: int) -> set[int]:
    """Indices of the test bags: about ``test_fraction`` of ``n_bags``, at least one of two or more,
    never all, chosen by ``seed``."""
    n_test = (
        0 if test_fraction <= 0 or n_bags < 2 else min(n_bags - 1, max(1, int(round(test_fraction * n_bags))))
    )
    return set(np.random.default_rng(seed).permutation(n_bags)[:n_test].tolist())


def import_vertiencoder(
    pickle_path: str | Path,
    out: str | Path,
    *,
    trust: bool = False,
    test_fraction: float = 0.1,
    seed: int = 0,
    flip_across: bool = False,
    robot: RobotSpec | None = None,
) -> dict[str, Any]:
    """Convert a VertiEncoder/TAL pickle (see module docstring) into a dataset folder ``out``.

    ``trust`` must be True: unpickling executes code from the file. Bags are split into train / test
    (about ``test_fraction`` of the bags, at least one when there are two or more, chosen by ``seed``).
    Bags with fewer than 2 samples are skipped with a warning; inconsistent lengths, out-of-range
    commands, missing or bad footprint files raise ValueError naming the bag.
    Returns a summary dict (episodes, steps, train/test counts, skipped bags).
    """
    pickle_path = Path(pickle_path)
    if not trust:
        raise ValueError(
            f"refusing to unpickle {pickle_path}: loading a pickle runs arbitrary code chosen by "
            "whoever wrote the file. Pass trust=True (CLI: --trust) only for files from a source you trust."
        )
    if not 0.0 <= float(test_fraction) < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    out = Path(out)
    if (out / "meta.json").exists() or (out.exists() and any(out.iterdir())):
        raise ValueError(f"--out {out} must be a new or empty folder")
    obj = _unpickle(pickle_path)
    base = pickle_path.parent
    bags = _bags(obj)
    episodes: list[tuple[str, Episode]] = []
    skipped = []
    for bag, d in bags:
        ep = _bag_episode(bag, d, base, pickle_path.name, flip_across)
        if ep is None:
            skipped.append(bag)
        else:
            episodes.append((bag, ep))
    if not episodes:
        raise ValueError(f"{pickle_path}: no bag with at least 2 samples")

    n_bags = len(episodes)
    test_ids = _test_bags(n_bags, test_fraction, seed)
    meta = write_dataset(
        out,
        [ep for _, ep in episodes],
        ["test" if i in test_ids else "train" for i in range(n_bags)],
        source={
            "type": "import:vertiencoder",
            "file": pickle_path.name,
            "seed": int(seed),
            "test_fraction": test_fraction,
        },
        robot=resolve_robot(robot).to_dict(),
        records=[{"bag_name": bag} for bag, _ in episodes],
    )
    records, splits = meta["episodes"], meta["splits"]
    steps = sum(r["steps"] for r in records)
    return {
        "out": str(out),
        "episodes": len(records),
        "steps": steps,
        "minutes": steps * DT / 60.0,
        "train_episodes": len(splits["train"]),
        "test_episodes": len(splits["test"]),
        "skipped_bags": skipped,
    }
