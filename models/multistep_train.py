"""Multi-step training of the E2E, TAL and WM-VCT forward models (``vertiplan train e2e|tal|wmvct
--horizon N``): the same unrolled loss as the VertiCoder latent rollout
(:func:`vertiplan.models.unrolled.unrolled_pose_loss`), so the models compare on
equal terms in the multi-step FKD table.

For every training window at step t of an episode:

- the model unrolls the N recorded actions a_t .. a_{t+N-1} from the recorded p_t (with the recorded
  last delta p_{t-1} -> p_t and a_{t-1}) through its own :meth:`unroll`, exactly its Dynamics rollout
  but differentiable, cropping each step's patch / map window under its OWN predicted pose from the
  episode's terrain (the latent model's batched multi-map crop,
  :class:`~vertiplan.models.multimap_crop.MultiMapCropper`; no teacher forcing);
- loss = the mean over the steps before the episode's end of Huber(position error / 5 cm) +
  Huber(wrapped angle error / 0.05 rad) + Huber(normalised per-step delta error), back-propagated
  through the whole unroll.

It is meant as a fine-tune of a 1-step-trained model (``--init``, e.g. the shipped
``models/weights/tal``). BatchNorm layers (E2E's ResNet) stay in eval mode: their running statistics
are those of the 1-step training, and a rollout runs them in eval mode anyway.

The checkpoint ``OUT/model`` is an ordinary checkpoint of the model's kind (``arch.kind`` e2e / tal /
wmvct, loadable by ``load_dynamics``), with ``train.horizon`` recording the loss it was trained on.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vertiplan.data import WindowDataset
from vertiplan.geometry import pose_delta
from vertiplan.models.checkpoint import save_checkpoint
from vertiplan.models.multimap_crop import MultiMapCropper
from vertiplan.models.recipes import MAX_HORIZON, MULTISTEP_KINDS, TrainOptions, stage_id
from vertiplan.models.registry import build_stage_module
from vertiplan.models.stage_setup import begin_run, init_from
from vertiplan.models.train import TrainResult, count_parameters, data_fingerprint, fit, seed_everything
from vertiplan.models.unrolled import (
    TensorRows,
    branched_futures,
    future_arrays,
    map_ids,
    unrolled_pose_loss,
)
from vertiplan.terrain.patches import PATCH_SHAPE

__all__ = [
    "MULTISTEP_KINDS",
    "BaselineMultiStep",
    "multistep_tensors",
    "start_arrays",
    "train_multistep",
]


class BaselineMultiStep(nn.Module):
    """A forward model (E2E / TAL / WM-VCT, anything with ``unroll(pose, delta, a_prev, actions,
    crop)`` and a ``delta_scale`` buffer) plus the multi-map cropper its unrolled loss crops from."""

    def __init__(self, model: nn.Module, cropper: MultiMapCropper, delta_weight: float = 1.0) -> None:
        super().__init__()
        if not hasattr(model, "unroll"):
            raise ValueError(f"{type(model).__name__} has no unroll(); it cannot train on a multi-step loss")
        self.model = model
        self.cropper = cropper
        self.delta_weight = float(delta_weight)

    def train(self, mode: bool = True) -> BaselineMultiStep:
        super().train(mode)
        for m in self.model.modules():  # keep the 1-step running statistics (module docstring)
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()
        return self

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        for k in ("pose0", "delta0", "a_prev", "actions", "poses", "mask", "map_id"):
            if k not in batch:
                raise ValueError(f"BaselineMultiStep.loss needs batch[{k!r}]")
        mid = batch["map_id"]
        pose0 = batch["pose0"]
        pred = self.model.unroll(
            pose0,
            batch["delta0"],
            batch["a_prev"],
            batch["actions"],
            lambda p, **kw: self.cropper(p, mid, **kw),
        )
        scale = self.model.delta_scale.clamp_min(1e-6)
        prev = torch.cat([pose0[:, None], pred[:, :-1]], 1)
        nd = pose_delta(prev, pred) / scale  # the model's own per-step deltas, normalised
        return unrolled_pose_loss(pred, nd, pose0, batch["poses"], batch["mask"], scale, self.delta_weight)


def start_arrays(dataset: Any) -> dict[str, Tensor]:
    """Per window of ``dataset`` (a WindowDataset, any ``patches`` setting): the recorded last delta
    p_{t-1} -> p_t ``delta0`` (N, 6) and a_{t-1} ``a_prev`` (N, 2), exactly the window's
    ``deltas[-1]`` and ``actions[-2]`` (what the models' 1-step losses and rollouts see; zeros at an
    at-rest start)."""
    ep_idx, ts = dataset.window_index()
    delta0 = np.zeros((len(ts), 6), np.float32)
    a_prev = np.zeros((len(ts), 2), np.float32)
    for i, (e, t) in enumerate(zip(ep_idx, ts)):
        ep = dataset.episodes[int(e)]
        t = int(t)
        if t >= 1:
            p = torch.as_tensor(ep.poses[t - 1 : t + 1], dtype=torch.float64)
            delta0[i] = pose_delta(p[0], p[1]).float().numpy()
            a_prev[i] = ep.actions[t - 1]
    return {"delta0": torch.as_tensor(delta0), "a_prev": torch.as_tensor(a_prev)}


def multistep_tensors(dataset: Any, horizon: int) -> dict[str, Tensor]:
    """Every per-window tensor the multi-step loss needs (see :meth:`BaselineMultiStep.loss`)."""
    fut = future_arrays(dataset, horizon)
    _, ep_map = map_ids(dataset)
    t = {k: fut[k] for k in ("pose0", "actions", "poses", "mask")}
    return {**t, **start_arrays(dataset), "map_id": ep_map[fut["episode"]]}


def train_multistep(stage: str, data: str | Path, out: str | Path, options: TrainOptions) -> TrainResult:
    """``vertiplan train e2e|tal|wmvct --horizon N``: build the stage's model (``--init`` loads the
    1-step-trained weights to fine-tune), train it on the N-step unrolled loss over the train split of
    ``data`` into ``out`` (resumable). Returns the :class:`~vertiplan.models.train.TrainResult` with
    ``module`` = the trained model."""
    if stage not in MULTISTEP_KINDS:
        raise ValueError(f"--horizon trains {MULTISTEP_KINDS} or verticoder-latent, not {stage!r}")
    horizon = int(options.horizon)
    if not 1 <= horizon <= MAX_HORIZON:
        raise ValueError(f"horizon must be in 1..{MAX_HORIZON}, got {options.horizon!r}")
    if stage == "e2e" and options.task != "fkd":
        raise ValueError(f"--horizon needs a forward model: e2e --task fkd, not {options.task!r}")
    if options.max_windows is not None:
        raise ValueError("--max-windows is not supported with --horizon; use --max-steps")
    cfg = begin_run(stage, options, out)
    t0 = time.perf_counter()
    ds = WindowDataset(data, split="train", patches=False)
    tensors = multistep_tensors(ds, horizon)
    grids, _ = map_ids(ds)
    data_hash, branched = data_fingerprint(data), None
    if options.branched:  # MPPI's samples at visited states join the windows as rows of their own
        rows, bgrids, branched = branched_futures(list(options.branched), horizon)
        rows["delta0"], rows["map_id"] = rows.pop("last_delta"), rows["map_id"] + len(grids)
        tensors = {k: torch.cat([v, rows[k].to(v.dtype)]) for k, v in tensors.items()}
        grids = [*grids, *bgrids]
        data_hash = f"{data_hash}+branched:{branched['digest']}"
    seed_everything(cfg.seed)
    model = build_stage_module(stage, options, ds.stats)
    if options.init:
        init_from(model, stage, options.init)
    trainee = BaselineMultiStep(model, MultiMapCropper(grids, PATCH_SHAPE))
    learn, total = count_parameters(model)
    ckpt_cfg = {
        "data_hash": data_hash,
        "robot": ds.meta.get("robot"),
        "stage": stage,
        "train": {**cfg.to_dict(), "horizon": horizon, "loss": "unrolled", "init": options.init}
        | ({"branched": branched} if branched else {}),
        "params": {"learnable": learn, "total": total},
    }
    res = fit(
        trainee,
        TensorRows(tensors),
        out,
        cfg,
        stage=f"{stage_id(stage, options)}-h{horizon}",
        export=lambda m, stem: save_checkpoint(stem, m.model, ckpt_cfg),
        meta={"data_hash": ckpt_cfg["data_hash"]},
    )
    res.module = trainee.model
    res.seconds = time.perf_counter() - t0
    return res
