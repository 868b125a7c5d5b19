"""Evaluation of trained models: the paper's per-task metric and multi-step FKD accuracy.

- :func:`task_mse`: mean squared error on NORMALISED targets (the metric of VertiCoder's Table I):
  FKD -- the body-frame delta p_t -> p_{t+1} divided per dimension by the dataset's ``delta_scale``
  (max |delta| on the train split); IKD / BC -- the action a_t (already in [-1, 1]); PR -- the next
  patch in patch units ([-1, 1]). Every model is scored from its physical predictions with the same
  formula and the same ``delta_scale``, so the numbers are comparable across model families.
- :func:`multistep_errors`: from real dataset states, roll a ``Dynamics`` out with the recorded actions
  and compare with the recorded poses after h steps: position error (3-D Euclidean, m) and orientation
  error (angle of the relative rotation, degrees).
- :class:`ConstantVelocity`: the "keep doing what you did" baseline (repeats the last body-frame delta).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from vertiplan.data.cache import collate, episode_maps
from vertiplan.dynamics import check_actions, per_sample_states, rollout_each
from vertiplan.geometry import compose_delta, euler_to_matrix, pose_delta
from vertiplan.models.common import DELTA_SCALE_MIN
from vertiplan.types import ElevationMap, State

TASKS = ("fkd", "ikd", "bc", "pr")


def _kind(model: nn.Module) -> str:
    arch = model.arch() if hasattr(model, "arch") else {}
    return str(arch.get("kind", type(model).__name__.lower()))


def predict(model: nn.Module, task: str, batch: Mapping[str, Tensor]) -> Tensor:
    """Physical prediction of ``model`` for ``task`` on a WindowDataset batch.

    FKD: body-frame delta (B, 6); IKD / BC: action (B, 2); PR: next patch (B, 40, 40)."""
    kind = _kind(model)
    if kind == "e2e":
        if model.task != task:
            raise ValueError(f"this E2E model was trained for {model.task!r}, not {task!r}")
        return model.predict(*model._inputs(batch))
    if kind != task:
        raise ValueError(f"a {kind!r} model cannot be scored on task {task!r}")
    return model.predict_batch(dict(batch))


def _target(task: str, batch: Mapping[str, Tensor]) -> Tensor:
    if task == "fkd":
        return batch["target_delta"]
    if task in ("ikd", "bc"):
        return batch["target_action"]
    if task == "pr":
        return batch["next_patch"]
    raise ValueError(f"task must be one of {TASKS}, got {task!r}")


@torch.no_grad()
def task_mse(
    model: nn.Module,
    dataset: Dataset,
    task: str,
    delta_scale: Sequence[float] | Tensor | None = None,
    *,
    batch_size: int = 128,
    device: str | torch.device = "cpu",
) -> float:
    """Mean squared error on normalised targets over ``dataset`` (module docstring), eval mode.

    ``delta_scale`` (6,) (FKD only) is the dataset's train-split ``stats["delta_scale"]``. Samples may
    carry precomputed SWAE latents ("patch_latents", as :class:`vertiplan.data.cache.CachedWindows`
    serves them) instead of patches for VertiCoder heads: the same numbers, much faster."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    if len(dataset) == 0:
        raise ValueError("cannot evaluate on an empty dataset")
    if task == "fkd":
        if delta_scale is None:
            raise ValueError("FKD MSE needs the dataset's delta_scale")
        scale = torch.as_tensor(delta_scale, dtype=torch.float32).reshape(6).clamp_min(DELTA_SCALE_MIN)
    was = model.training
    model.eval()
    total, count = 0.0, 0
    try:
        for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate):
            batch = {k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in batch.items()}
            pred = predict(model, task, batch).float()
            err = pred - _target(task, batch).float()
            if task == "fkd":
                err = err / scale.to(err.device)
            total += float((err.double() ** 2).sum())
            count += err.numel()
    finally:
        model.train(was)
    return total / count


# ----------------------------------------------------------------------------------------------
# multi-step accuracy


class ConstantVelocity:
    """``Dynamics`` that ignores the actions and repeats the last body-frame delta p_{t-1} -> p_t
    (so it keeps the current speed, yaw rate and climb rate). The simplest baseline a learned FKD
    must beat."""

    name = "constant-velocity"

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)

    def rollout(self, state: State | list[State], actions: Tensor, map: Any = None) -> Tensor:
        check_actions(actions)
        states = per_sample_states(state, actions.shape[0])
        if states is not None:  # one start per sample
            return rollout_each(self.rollout, states, actions, map)
        K, H, _ = actions.shape
        poses = torch.as_tensor(state.poses, dtype=torch.float64)
        pose = poses[-1].expand(K, 6)
        if poses.shape[0] >= 2:
            delta = pose_delta(poses[-2], poses[-1]).expand(K, 6)
        else:
            delta = torch.zeros(K, 6, dtype=torch.float64)
        out = []
        for _ in range(H):
            pose = compose_delta(pose, delta)
            out.append(pose)
        return torch.stack(out, 1).to(self.device, torch.float32)


def state_at(poses: np.ndarray, actions: np.ndarray, t: int, history: int = 20) -> State:
    """The :class:`State` at step ``t`` of an episode (poses (T+1, 6), actions (T, 2) applied at
    poses[k]): ``State.poses`` = poses[t-19..t]; ``State.actions[k]`` is the action that ended at
    ``State.poses[k]``, i.e. episode action k-1 (zeros before the episode started)."""
    if not 0 <= t < poses.shape[0]:
        raise ValueError(f"t={t} outside the episode's {poses.shape[0]} poses")
    idx = np.arange(t - history + 1, t + 1)
    p = poses[np.clip(idx, 0, None)]
    a = np.zeros((history, 2))
    ok = idx - 1 >= 0
    a[ok] = actions[idx[ok] - 1]
    return State(pose=poses[t], poses=p, actions=a, time=t * 0.1)


@dataclass
class EpisodeData:
    """A held-out episode: ``poses`` (T+1, 6), ``actions`` (T, 2), its terrain ``map``; ``kind``
    ("rock", "flat", ...) as recorded by the collector."""

    poses: np.ndarray
    actions: np.ndarray
    map: ElevationMap
    name: str = ""
    kind: str = ""


def episodes_of(ds: Any) -> list[EpisodeData]:
    """Every episode of a :class:`vertiplan.data.WindowDataset` split as :class:`EpisodeData`, with
    its terrain map, name and kind."""
    maps = episode_maps(ds)
    return [EpisodeData(ep.poses, ep.actions, m, n, ep.kind) for ep, m, n in zip(ds.episodes, maps, ds.names)]


def rotation_error_deg(p: Tensor, q: Tensor) -> Tensor:
    """Angle (degrees) of R(p)^T R(q) for poses (..., 6)."""
    Rp, Rq = euler_to_matrix(p[..., 3:6].double()), euler_to_matrix(q[..., 3:6].double())
    rel = Rp.transpose(-1, -2) @ Rq
    c = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(c))


def start_points(
    episodes: Sequence[EpisodeData], horizon: int, n: int, seed: int = 0, history: int = 20
) -> list[tuple[int, int]]:
    """Up to ``n`` (episode, t) start points with a full history before t and ``horizon`` recorded
    steps after it, drawn at random (fixed seed) across all episodes."""
    cands = [
        (e, t) for e, ep in enumerate(episodes) for t in range(history - 1, ep.actions.shape[0] - horizon + 1)
    ]
    if not cands:
        raise ValueError(f"no episode is long enough for a {history}-step history and {horizon} steps")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cands), size=min(n, len(cands)), replace=False)
    return [cands[i] for i in sorted(pick)]


def multistep_errors(
    dynamics: Any,
    episodes: Sequence[EpisodeData],
    starts: Iterable[tuple[int, int]],
    horizons: Sequence[int] = (1, 5, 10, 20),
) -> dict[str, dict[int, float]]:
    """Mean position error (m) and orientation error (deg) of ``dynamics`` after each horizon.

    From each start (episode e, step t), ``dynamics.rollout(State at t, recorded actions a_t..
    a_{t+H-1}, map)`` is compared with the recorded poses p_{t+1}..p_{t+H}. Also returns the median
    position error ("pos_median_m")."""
    H = max(horizons)
    pos: dict[int, list[float]] = {h: [] for h in horizons}
    rot: dict[int, list[float]] = {h: [] for h in horizons}
    for e, t in starts:
        ep = episodes[e]
        state = state_at(ep.poses, ep.actions, t)
        acts = torch.as_tensor(ep.actions[t : t + H], dtype=torch.float32)[None].clamp(-1.0, 1.0)
        pred = dynamics.rollout(state, acts, ep.map)[0].double().cpu()
        true = torch.as_tensor(ep.poses[t + 1 : t + 1 + H], dtype=torch.float64)
        for h in horizons:
            pos[h].append(float(torch.linalg.norm(pred[h - 1, :3] - true[h - 1, :3])))
            rot[h].append(float(rotation_error_deg(pred[h - 1], true[h - 1])))
    if not pos[horizons[0]]:
        raise ValueError("no start points to evaluate")
    return {
        "pos_m": {h: float(np.mean(v)) for h, v in pos.items()},
        "pos_median_m": {h: float(np.median(v)) for h, v in pos.items()},
        "rot_deg": {h: float(np.mean(v)) for h, v in rot.items()},
        "n": len(pos[horizons[0]]),
    }
