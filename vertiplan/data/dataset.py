"""`WindowDataset`: 20-step training windows over a vertiplan dataset folder, and its statistics.

Window at time t of an episode with poses p_0..p_T and actions a_0..a_{T-1} (a_k applied at p_k),
for k = t-19..t:

=====================  =============  ==============================================================
key                    shape          content
=====================  =============  ==============================================================
``patches``            (20, 40, 40)   terrain patch under p_k (:func:`vertiplan.terrain.extract_patches`)
``poses``              (20, 6)        p_k, absolute (x, y, z, roll, pitch, yaw)
``deltas``             (20, 6)        body-frame delta p_{k-1} -> p_k (:func:`vertiplan.geometry.pose_delta`),
                                      raw, un-normalised
``actions``            (20, 2)        a_k (the last one is a_t, the action applied at the current pose)
``target_delta``       (6,)           delta p_t -> p_{t+1} (FKD target)
``next_pose``          (6,)           p_{t+1}
``next_patch``         (40, 40)       patch under p_{t+1} (PR target)
``goal``               (2,)           (x, y) of p_{min(t+20, T)} (~2 s ahead) in the robot's heading
                                      frame at p_t (rotated by yaw only), for BC; the episode's
                                      ``bc_goals[t]`` where it has them (planner demonstrations)
``target_action``      (2,)           a_t (IKD / BC target); the episode's ``bc_actions[t]`` where it
                                      has them (DAgger relabelling: a BC-only label, not for IKD)
``patch_valid``        (20,) bool     extract_patches' valid flag of each window patch
``next_patch_valid``   () bool        same for ``next_patch``
``episode``, ``t``     () int64       where the window comes from
=====================  =============  ==============================================================

All float tensors are float32. With ``patches=False`` the three patch keys are left out.

Start of an episode: simulated episodes start at rest (``Simulator.reset`` lets the robot settle and
fills the State history with the rest pose and zero actions). With ``pad_start=True`` (default) the
windows of such episodes start at t = 0 and the missing history k < 0 is padded exactly like the
simulator's reset State: pose p_0, zero delta, zero action, the patch under p_0. So a model sees the
same inputs right after a reset in deployment as in training. Episodes that do not start at rest
(imported robot logs) and every episode with ``pad_start=False`` give windows t = 20..T-1, where
every delta is a real one. The last window is t = T-1 (its target p_T is the last pose).
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vertiplan.data.format import (
    Episode,
    EpisodeError,
    episode_name,
    load_episode,
    new_meta,
    read_meta,
    save_episode,
    terrain_map,
    write_meta,
    write_npz,
)
from vertiplan.geometry import pose_delta
from vertiplan.terrain import extract_patches
from vertiplan.types import HISTORY, RobotSpec

__all__ = [
    "WindowDataset",
    "load_stats",
    "compute_stats",
    "episode_patches",
    "episode_arrays",
    "write_dataset",
    "GOAL_STEPS",
]

GOAL_STEPS = 20
"""The BC goal is the pose this many steps (2 s) ahead, clipped at the episode's end."""


def episode_arrays(ep: Episode, goal_steps: int = GOAL_STEPS) -> dict[str, np.ndarray]:
    """Per-step arrays of one episode (float64):

    ``deltas`` (T+1, 6): deltas[k] = pose_delta(p_{k-1}, p_k), deltas[0] = 0 (at rest before p_0);
    ``goals`` (T, 2): goal of the window at t (see module docstring).
    """
    p = torch.as_tensor(ep.poses, dtype=torch.float64)
    d = torch.zeros_like(p)
    d[1:] = pose_delta(p[:-1], p[1:])
    T = ep.steps
    t = np.arange(T)
    g_idx = np.minimum(t + goal_steps, T)
    P = ep.poses
    dxy = P[g_idx, :2] - P[t, :2]
    c, s = np.cos(P[t, 5]), np.sin(P[t, 5])
    goals = np.stack([c * dxy[:, 0] + s * dxy[:, 1], -s * dxy[:, 0] + c * dxy[:, 1]], -1)
    if ep.bc_goals is not None:  # a demonstration's own goals (the task goal it drove to, pulled in)
        goals = np.asarray(ep.bc_goals, dtype=np.float64)
    return {"deltas": d.numpy(), "goals": goals}


def episode_patches(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """(patches (T+1, 40, 40) float32, valid (T+1,) bool) under every pose of ``ep``, in one batched
    :func:`vertiplan.terrain.extract_patches` call on the (regenerated) terrain, or the embedded ones."""
    if ep.terrain.get("embedded") == "patches":
        assert ep.patches is not None
        return np.asarray(ep.patches, dtype=np.float32), np.ones(ep.poses.shape[0], dtype=bool)

    m = terrain_map(ep)
    patches, valid = extract_patches(m, np.asarray(ep.poses, dtype=np.float64))
    return patches.numpy().astype(np.float32, copy=False), valid.numpy()


class _Moments:
    """Running sum / sum of squares / min / max over rows (float64, exact order-independent enough)."""

    def __init__(self, dim: int | None) -> None:
        shape = () if dim is None else (dim,)
        self.n = 0
        self.s = np.zeros(shape)
        self.ss = np.zeros(shape)
        self.lo = np.full(shape, np.inf)
        self.hi = np.full(shape, -np.inf)

    def add(self, x: np.ndarray, axis: Any = 0) -> None:
        x = np.asarray(x, dtype=np.float64)
        if x.size == 0:
            return
        self.n += x.size if axis is None else x.shape[0]
        self.s = self.s + x.sum(axis=axis)
        self.ss = self.ss + (x * x).sum(axis=axis)
        self.lo = np.minimum(self.lo, x.min(axis=axis))
        self.hi = np.maximum(self.hi, x.max(axis=axis))

    def out(self, prefix: str) -> dict[str, Any]:
        if self.n == 0:
            raise ValueError(f"cannot compute {prefix} statistics: no training data")
        mean = self.s / self.n
        var = np.maximum(self.ss / self.n - mean * mean, 0.0)
        return {
            f"{prefix}_mean": mean,
            f"{prefix}_std": np.sqrt(var),
            f"{prefix}_min": self.lo,
            f"{prefix}_max": self.hi,
        }


def compute_stats(episodes: Iterable[Episode], patches: bool = True) -> dict[str, Any]:
    """Normalisation statistics over ``episodes`` (pass the TRAIN split only).

    Returns a JSON-able dict of lists / floats:
    ``delta_scale`` (6,) = max |delta| per dim over all real transitions p_k -> p_{k+1}, plus
    ``delta_mean/std/min/max`` (6,), ``action_mean/std/min/max`` (2,), ``pose_mean/std/min/max``
    (6,), ``goal_mean/std/min/max`` and ``goal_scale`` (2,) (max |goal|), ``patch_mean/std/min/max``
    (scalars over all patch cells) and ``patch_valid_fraction``, ``n_episodes``, ``n_steps``.
    Raises ValueError if there is no step at all.
    """
    dm, am, pm, gm = _Moments(6), _Moments(2), _Moments(6), _Moments(2)
    patch_m = _Moments(None)
    n_ep = n_valid = n_poses = 0
    for ep in episodes:
        arr = episode_arrays(ep)
        dm.add(arr["deltas"][1:])
        am.add(ep.actions)
        pm.add(ep.poses)
        gm.add(arr["goals"])
        if patches:
            pt, valid = episode_patches(ep)
            patch_m.add(pt, axis=None)
            n_valid += int(valid.sum())
            n_poses += int(valid.size)
        n_ep += 1
    stats: dict[str, Any] = {}
    stats.update(dm.out("delta"))
    stats["delta_scale"] = np.maximum(np.abs(dm.lo), np.abs(dm.hi))
    stats.update(am.out("action"))
    stats.update(pm.out("pose"))
    stats.update(gm.out("goal"))
    stats["goal_scale"] = np.maximum(np.abs(gm.lo), np.abs(gm.hi))
    if patches:
        stats.update({k: float(v) for k, v in patch_m.out("patch").items()})
        stats["patch_valid_fraction"] = n_valid / max(n_poses, 1)
    stats["n_episodes"] = n_ep
    stats["n_steps"] = am.n
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in stats.items()}


def _stats_tensors(stats: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in stats.items():
        if isinstance(v, list):
            out[k] = torch.tensor(v, dtype=torch.float32)
        elif isinstance(v, float):
            out[k] = torch.tensor(v, dtype=torch.float32)
        else:
            out[k] = v
    return out


def load_stats(root: str | Path) -> dict[str, Any]:
    """Train-split normalisation statistics of the dataset at ``root`` (vectors and float scalars
    as float32 tensors, counts as ints); see :func:`compute_stats` for the keys."""
    meta = read_meta(root)
    if not meta.get("stats"):
        raise ValueError(f"{root}/meta.json holds no normalisation statistics")
    return _stats_tensors(meta["stats"])


def _pad(x: torch.Tensor, repeat: bool = False) -> torch.Tensor:
    """Prepend HISTORY - 1 rows: copies of row 0 (``repeat``) or zeros."""
    first = x[:1] if repeat else torch.zeros_like(x[:1])
    return torch.cat([first.expand(HISTORY - 1, *x.shape[1:]), x], 0)


class WindowDataset(Dataset):
    """Torch Dataset of 20-step windows of a dataset folder (see the module docstring for keys).

    Args:
        root: dataset folder (``meta.json`` + ``episodes/``).
        split: "train" or "test" (or any split named in meta.json).
        patches: include "patches" / "next_patch"; False skips all terrain work (poses/actions only).
        cache: True keeps each episode's patches in memory (computed once per episode in one batched
            call); "disk" also stores them in ``root/patch_cache/`` (checked against the episode's
            poses) so the next process reads instead of re-sampling; False recomputes per sample.
        strict: a corrupt / truncated / inconsistent episode raises ValueError (EpisodeError) naming
            the file; with False (default) it is reported in a warning and skipped.
        pad_start: pad the history of at-rest starts (see module docstring).
        drop_invalid: leave out windows whose 21 patches are not all valid (off-map samples).
        episodes: optional subset of episode names to use (within the split).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        patches: bool = True,
        cache: bool | str = True,
        *,
        strict: bool = False,
        pad_start: bool = True,
        drop_invalid: bool = False,
        episodes: Sequence[str] | None = None,
    ) -> None:
        self.root = Path(root)
        self.meta = read_meta(self.root)
        splits = self.meta.get("splits", {})
        if split not in splits:
            raise ValueError(f"unknown split {split!r}; {self.root} has {sorted(splits)}")
        if cache not in (True, False, "disk"):
            raise ValueError(f"cache must be True, False or 'disk', got {cache!r}")
        self.split = split
        self.use_patches = bool(patches)
        self.cache = cache
        self.stats = _stats_tensors(self.meta.get("stats", {}))
        names = list(splits[split])
        if episodes is not None:
            unknown = sorted(set(episodes) - set(names))
            if unknown:
                raise ValueError(f"episodes {unknown} are not in split {split!r}")
            names = [n for n in names if n in set(episodes)]
        self._load_episodes(names, strict)

        # Per episode, every per-step array is stored front-padded with PAD = HISTORY - 1 rows that
        # repeat the at-rest state (pose p_0, zero delta, zero action, patch under p_0), so the window
        # at t is the plain slice [t, t + HISTORY) and its targets sit at row t + HISTORY.
        self._poses: list[torch.Tensor] = []
        self._deltas: list[torch.Tensor] = []
        self._actions: list[torch.Tensor] = []
        self._goals: list[torch.Tensor] = []
        self._labels: list[torch.Tensor | None] = []
        self._patches: list[torch.Tensor | None] = []
        self._valid: list[torch.Tensor | None] = []
        ep_idx, ts = [], []
        for e, ep in enumerate(self.episodes):
            arr = episode_arrays(ep)
            self._poses.append(_pad(torch.as_tensor(ep.poses, dtype=torch.float32), repeat=True))
            self._deltas.append(_pad(torch.as_tensor(arr["deltas"], dtype=torch.float32)))
            self._actions.append(_pad(torch.as_tensor(ep.actions, dtype=torch.float32)))
            self._goals.append(torch.as_tensor(arr["goals"], dtype=torch.float32))
            bl = ep.bc_actions
            self._labels.append(None if bl is None else torch.as_tensor(bl, dtype=torch.float32))
            pt = valid = None
            if self.use_patches and (cache or drop_invalid):
                pt, valid = self._episode_patches(e)
            self._patches.append(_pad(pt, repeat=True) if cache and pt is not None else None)
            self._valid.append(_pad(valid, repeat=True) if cache and valid is not None else None)
            T = ep.steps
            t0 = 0 if (pad_start and ep.starts_at_rest) else HISTORY
            t = np.arange(t0, T)
            if drop_invalid and self.use_patches and t.size:
                assert valid is not None
                v = valid.numpy()
                ok = np.array([v[max(0, i - HISTORY + 1) : i + 2].all() for i in t], dtype=bool)
                t = t[ok]
            ep_idx.append(np.full(t.size, e, dtype=np.int64))
            ts.append(t.astype(np.int64))
        self._ep_idx = np.concatenate(ep_idx) if ep_idx else np.zeros(0, np.int64)
        self._t = np.concatenate(ts) if ts else np.zeros(0, np.int64)

    def _load_episodes(self, names: Sequence[str], strict: bool) -> None:
        """Fill ``episodes`` / ``names`` (loaded) and ``skipped`` (unreadable; raises when ``strict``)."""
        self.skipped: list[str] = []
        self.episodes: list[Episode] = []
        self.names: list[str] = []
        for name in names:
            try:
                ep = load_episode(self.root / "episodes" / f"{name}.npz")
            except EpisodeError as exc:
                if strict:
                    raise
                warnings.warn(f"skipping episode {name}: {exc}", stacklevel=3)
                self.skipped.append(name)
                continue
            self.episodes.append(ep)
            self.names.append(name)

    def _episode_patches(self, e: int) -> tuple[torch.Tensor, torch.Tensor]:
        ep, name = self.episodes[e], self.names[e]
        if self.cache == "disk" and ep.terrain.get("embedded") != "patches":
            cdir = self.root / "patch_cache"
            path = cdir / f"{name}.npz"
            key = hashlib.sha1(np.ascontiguousarray(ep.poses).tobytes()).hexdigest()
            try:
                with np.load(path, allow_pickle=False) as z:
                    if str(z["poses_sha1"]) == key:
                        return torch.from_numpy(z["patches"]), torch.from_numpy(z["valid"])
            except FileNotFoundError:
                pass
            except Exception as exc:  # a corrupt cache is only a cache: recompute it
                warnings.warn(f"recomputing patch cache {path}: {exc}", stacklevel=3)
            pt, valid = episode_patches(ep)
            cdir.mkdir(exist_ok=True)
            write_npz(path, {"patches": pt, "valid": valid, "poses_sha1": np.array(key)})
            return torch.from_numpy(pt), torch.from_numpy(valid)
        pt, valid = episode_patches(ep)
        return torch.from_numpy(pt), torch.from_numpy(valid)

    def window_index(self) -> tuple[np.ndarray, np.ndarray]:
        """(episode (N,), t (N,)) int64 of every window, in window order: window i is step
        ``t[i]`` of ``self.episodes[episode[i]]`` (what ``self[i]["episode"]`` / ``["t"]`` hold)."""
        return self._ep_idx.copy(), self._t.copy()

    def __len__(self) -> int:
        return int(self._t.size)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"window {i} out of range for {n} windows")
        i = int(i) % n
        e, t = int(self._ep_idx[i]), int(self._t[i])
        w = slice(t, t + HISTORY)  # padded rows of k = t-19..t
        nxt = t + HISTORY  # padded row of k = t+1
        P, D, A = self._poses[e], self._deltas[e], self._actions[e]
        sample = {
            "poses": P[w].clone(),
            "deltas": D[w].clone(),
            "actions": A[w].clone(),
            "target_delta": D[nxt].clone(),
            "next_pose": P[nxt].clone(),
            "goal": self._goals[e][t].clone(),
            "target_action": A[nxt - 1].clone() if self._labels[e] is None else self._labels[e][t].clone(),
            "episode": torch.tensor(e, dtype=torch.int64),
            "t": torch.tensor(t, dtype=torch.int64),
        }
        if self.use_patches:
            pt, valid = self._patches[e], self._valid[e]
            if pt is None or valid is None:
                pt, valid = self._window_patches(e, t)
                sample["patches"], sample["next_patch"] = pt[:HISTORY], pt[HISTORY]
                sample["patch_valid"], sample["next_patch_valid"] = valid[:HISTORY], valid[HISTORY]
            else:
                sample["patches"], sample["next_patch"] = pt[w].clone(), pt[nxt].clone()
                sample["patch_valid"], sample["next_patch_valid"] = valid[w].clone(), valid[nxt].clone()
        return sample

    def _window_patches(self, e: int, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Uncached: patches under the 20 window poses and p_{t+1} only."""
        ep = self.episodes[e]
        idx = np.append(np.maximum(np.arange(t - HISTORY + 1, t + 1), 0), t + 1)
        if ep.terrain.get("embedded") == "patches":
            assert ep.patches is not None
            return torch.from_numpy(np.asarray(ep.patches[idx], np.float32)), torch.ones(
                idx.size, dtype=torch.bool
            )

        pt, valid = extract_patches(terrain_map(ep), ep.poses[idx])
        return pt.float(), valid

    def __repr__(self) -> str:
        return (
            f"WindowDataset({self.root}, split={self.split!r}: {len(self)} windows from "
            f"{len(self.episodes)} episodes"
            + (f", {len(self.skipped)} skipped" if self.skipped else "")
            + ")"
        )


def write_dataset(
    root: str | Path,
    episodes: Sequence[Episode],
    splits: Sequence[str],
    *,
    source: dict[str, Any] | None = None,
    robot: dict[str, float] | None = None,
    records: Sequence[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Write ``episodes`` (with their split names, "train" / "test") as a complete dataset folder:
    ``episodes/ep_XXXXX.npz`` in order, plus ``meta.json`` with train-only statistics.

    ``records`` optionally adds fields to each episode's meta.json record. Returns the meta dict.
    """
    if len(episodes) != len(splits):
        raise ValueError(f"got {len(episodes)} episodes but {len(splits)} split names")
    bad = sorted(set(splits) - {"train", "test"})
    if bad:
        raise ValueError(f"split names must be 'train' or 'test', got {bad}")
    root = Path(root)
    (root / "episodes").mkdir(parents=True, exist_ok=True)
    recs = []
    for i, (ep, split) in enumerate(zip(episodes, splits)):
        name = episode_name(i)
        save_episode(root / "episodes" / f"{name}.npz", ep)
        rec = {"name": name, "kind": ep.kind, "steps": ep.steps, "failure": ep.failure, "terrain": ep.terrain}
        rec.update(records[i] if records is not None else {})
        rec["split"] = split
        recs.append(rec)
    meta = new_meta(robot or RobotSpec.v4w().to_dict(), source or {"type": "custom"})
    train = [ep for ep, s in zip(episodes, splits) if s == "train"]
    meta.update(
        episodes=recs,
        splits={s: [r["name"] for r in recs if r["split"] == s] for s in ("train", "test")},
        stats=compute_stats(train) if train else {},
        complete=True,
    )
    write_meta(root, meta)
    return meta
