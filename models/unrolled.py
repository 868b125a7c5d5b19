"""The multi-step (unrolled) loss and its data, shared by every forward model trained on it (the
VertiCoder latent rollout, :mod:`vertiplan.models.verticoder_latent_train`; E2E / TAL / WM-VCT,
:mod:`vertiplan.models.multistep_train`): the loss of an N-step unroll against the recorded poses,
and the per-window arrays of the recorded future (actions, poses, the steps before the episode's end)
and of each window's episode map.

loss = mean over the valid steps (those before the episode's end) of
Huber((pos_pred - pos_true) / 5 cm) + Huber(wrap(rpy_pred - rpy_true) / 0.05 rad)
+ Huber(nd_pred - nd_true) (the normalised per-step delta, a short-range anchor).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vertiplan.data.branched import FAILURES, load_branched
from vertiplan.data.cache import episode_maps
from vertiplan.geometry import pose_delta, wrap_angle
from vertiplan.models.recipes import MAX_HORIZON
from vertiplan.terrain import MapGrid

POS_SCALE = 0.05
"""Position errors are divided by this (metres) inside the Huber loss."""
ANG_SCALE = 0.05
"""Angle errors are divided by this (radians, ~3 deg) inside the Huber loss."""


def check_horizon(horizon: Any) -> int:
    """``horizon`` as an int in 1..:data:`MAX_HORIZON` (ValueError otherwise)."""
    if not 1 <= int(horizon) <= MAX_HORIZON:
        raise ValueError(f"horizon must be in 1..{MAX_HORIZON}, got {horizon!r}")
    return int(horizon)


def unrolled_pose_loss(
    pred: Tensor,
    nd: Tensor,
    pose0: Tensor,
    true: Tensor,
    mask: Tensor,
    scale: Tensor,
    delta_weight: float = 1.0,
) -> tuple[Tensor, dict[str, float]]:
    """The multi-step loss of an N-step unroll (module docstring), shared by every forward model
    trained on it: ``pred`` (B, N, 6) predicted poses, ``nd`` (B, N, 6) the predicted per-step
    body-frame deltas divided by ``scale`` (6,), ``pose0`` (B, 6) the recorded start p_t, ``true``
    (B, N, 6) the recorded p_{t+1}..p_{t+N}, ``mask`` (B, N) the steps before the episode's end.
    Returns (loss, metrics incl. the mean position error at steps 10 and 20, m)."""
    mask = mask.float()
    prev = torch.cat([pose0[:, None], true[:, :-1]], 1)
    nd_true = pose_delta(prev, true) / scale
    pos = (pred[..., :3] - true[..., :3]) / POS_SCALE
    ang = wrap_angle(pred[..., 3:] - true[..., 3:]) / ANG_SCALE
    w = mask[..., None]
    denom = mask.sum().clamp_min(1.0) * 3

    def huber(e: Tensor) -> Tensor:
        return (F.huber_loss(e, torch.zeros_like(e), reduction="none", delta=1.0) * w).sum() / denom

    lp, la = huber(pos), huber(ang)
    ld = (F.huber_loss(nd, nd_true, reduction="none", delta=1.0) * w).sum() / (denom * 2)
    total = lp + la + delta_weight * ld
    with torch.no_grad():
        perr = (pred[..., :3] - true[..., :3]).norm(dim=-1)
        info = {"loss": float(total.detach()), "pos": float(lp), "ang": float(la), "delta": float(ld)}
        for h in (10, 20):
            if pred.shape[1] >= h and mask[:, h - 1].sum() > 0:
                sel = mask[:, h - 1] > 0
                info[f"pos{h}_m"] = float(perr[sel, h - 1].mean())
    return total, info


class TensorRows(torch.utils.data.Dataset):
    """Sample i = {k: v[i]} over a dict of equally long tensors."""

    def __init__(self, tensors: dict[str, Tensor]) -> None:
        lens = {k: int(v.shape[0]) for k, v in tensors.items()}
        if not lens or len(set(lens.values())) != 1:
            raise ValueError(f"need equally long tensors, got lengths {lens}")
        self.tensors, self.n = tensors, next(iter(lens.values()))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}


def future_arrays(dataset: Any, horizon: int) -> dict[str, Tensor]:
    """Per window of ``dataset`` (a WindowDataset): the recorded future -- ``pose0`` (N, 6) p_t,
    ``actions`` (N, H, 2) a_t..a_{t+H-1}, ``poses`` (N, H, 6) p_{t+1}..p_{t+H}, ``mask`` (N, H) bool
    (False past the episode's end; those steps hold copies of the last pose), ``episode`` (N,)."""
    ep_idx, ts = dataset.window_index()
    n = len(ts)
    pose0 = np.zeros((n, 6))
    acts = np.zeros((n, horizon, 2), np.float32)
    poses = np.zeros((n, horizon, 6))
    mask = np.zeros((n, horizon), bool)
    for i, (e, t) in enumerate(zip(ep_idx, ts)):
        ep = dataset.episodes[int(e)]
        steps = ep.actions.shape[0]
        k = min(horizon, steps - int(t))
        pose0[i] = ep.poses[t]
        acts[i, :k] = ep.actions[t : t + k]
        poses[i, :k] = ep.poses[t + 1 : t + 1 + k]
        poses[i, k:] = ep.poses[t + k]
        mask[i, :k] = True
    return {
        "pose0": torch.as_tensor(pose0, dtype=torch.float32),
        "actions": torch.as_tensor(acts).clamp(-1.0, 1.0),
        "poses": torch.as_tensor(poses, dtype=torch.float32),
        "mask": torch.as_tensor(mask),
        "episode": torch.as_tensor(ep_idx, dtype=torch.int64),
    }


def map_ids(dataset: Any) -> tuple[list[MapGrid], Tensor]:
    """Distinct terrain grids of ``dataset``'s episodes and each episode's index into them."""
    maps = episode_maps(dataset)
    grids: list[MapGrid] = []
    seen: dict[int, int] = {}
    ids = []
    for m in maps:
        if id(m) not in seen:
            seen[id(m)] = len(grids)
            grids.append(MapGrid.from_map(m))
        ids.append(seen[id(m)])
    return grids, torch.as_tensor(ids, dtype=torch.int64)


def branched_futures(
    paths: str | Path | Sequence[str | Path],
    horizon: int,
    per_state: Callable[[Any, MapGrid], dict[str, Tensor]] | None = None,
) -> tuple[dict[str, Tensor], list[MapGrid], dict[str, Any]]:
    """Training rows from branched MuJoCo rollouts (:mod:`vertiplan.data.branched`, train split
    only): every sample of every kept state is one row, as :func:`future_arrays` gives a window --
    ``pose0`` (N, 6) p_t, ``last_delta`` (N, 6) p_{t-1} -> p_t, ``a_prev`` (N, 2) a_{t-1}, the
    sample's first ``horizon`` ``actions`` and MuJoCo's ``poses`` (world frame), ``mask`` False from
    the step an ``off_map`` sample leaves the map, ``map_id`` into the returned grids (the distinct
    terrains). So a model learns from the K sequences MPPI weighs against each other at states a
    planner visited: the within-state contrast teleop windows never show. ``per_state(b, grid)``
    adds a model's own per-state tensors (1, ...) (the latent cell's ctx), repeated for the K rows.
    Returns (tensors, grids, a record of what was read: paths, digest, states, rows)."""
    plist = [paths] if isinstance(paths, (str, Path)) else list(paths)
    ds = load_branched(plist)
    held = sorted({m["config"]["split"] for m in ds.meta} - {"train"})
    if held:
        raise ValueError(f"branched training data must be of the train split, got {held} (it is for judging)")
    if not 1 <= horizon <= ds.H + ds.C:
        raise ValueError(f"horizon {horizon} exceeds the branched data's H + C = {ds.H + ds.C} steps")
    off_map = FAILURES.index("off_map")
    grids: list[MapGrid] = []
    seen: dict[str, int] = {}
    cols: dict[str, list[Tensor]] = {}
    for b in ds:
        key = json.dumps({k: b.terrain[k] for k in ("generator", "params", "seed")}, sort_keys=True)
        if key not in seen:
            seen[key] = len(grids)
            grids.append(MapGrid.from_map(b.map))
        K = b.actions.shape[0]
        hist = torch.as_tensor(b.state.poses[-2:], dtype=torch.float64)
        mask = torch.ones(K, horizon, dtype=torch.bool)
        for k in np.flatnonzero((b.failure == off_map) & (b.fail_step > 0)):
            mask[k, int(b.fail_step[k]) - 1 :] = False
        row = {
            "pose0": hist[-1].float().expand(K, 6),
            "last_delta": pose_delta(hist[0], hist[1]).float().expand(K, 6),
            "a_prev": torch.as_tensor(b.state.actions[-1], dtype=torch.float32).expand(K, 2),
            "actions": torch.as_tensor(b.actions[:, :horizon], dtype=torch.float32).clamp(-1.0, 1.0),
            "poses": torch.as_tensor(b.poses[:, :horizon], dtype=torch.float32),
            "mask": mask,
            "map_id": torch.full((K,), seen[key], dtype=torch.int64),
        }
        if per_state is not None:
            row.update({k: v.expand(K, *v.shape[1:]) for k, v in per_state(b, grids[seen[key]]).items()})
        for k, v in row.items():
            cols.setdefault(k, []).append(v)
    out = {k: torch.cat(v) for k, v in cols.items()}
    record = {"paths": [str(q) for q in plist], "digest": ds.digest, "states": len(ds)}
    record["rows"] = len(out["mask"])
    return out, grids, record


def last_deltas(dataset: Any) -> Tensor:
    """Per window of ``dataset``: the last real body-frame delta p_{t-1} -> p_t (N, 6) (zero at an
    at-rest start)."""
    ep_idx, ts = dataset.window_index()
    out = torch.zeros(len(ts), 6)
    for i, (e, t) in enumerate(zip(ep_idx, ts)):
        ep = dataset.episodes[int(e)]
        if t >= 1:
            p = torch.as_tensor(ep.poses[t - 1 : t + 1], dtype=torch.float64)
            out[i] = pose_delta(p[0], p[1]).float()
    return out
