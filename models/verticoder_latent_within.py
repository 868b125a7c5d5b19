"""Within-state fine-tuning of the latent rollout cell on branched MuJoCo rollouts (issue 21).

MPPI never asks a model where the robot will be; it asks which of K sequences, from ONE state, is
cheaper. An error shared by all K samples of a state moves every cost alike and changes no weight;
only the part of each sample's error that differs from its siblings' reorders them. The unrolled
loss (:func:`~vertiplan.models.unrolled.unrolled_pose_loss`) weighs both parts alike. Here a batch
holds whole states (all K samples of each, from :func:`~vertiplan.models.unrolled.branched_futures`)
and the loss adds, on top of the unrolled loss:

- ``within``: Huber of the per-sample pose error minus its state's mean error (position / 5 cm,
  angles / 0.05 rad, over the valid steps) -- the relative error alone;
- ``rank``: a pairwise logistic loss on the max tilt (max over the horizon of max(|roll|, |pitch|)):
  for every pair of siblings whose MuJoCo max tilt differs by more than ``RANK_MARGIN``, softplus of
  minus the predicted difference in the true order, over ``RANK_TAU`` -- the ranking the benchmark
  scores (max-tilt Spearman), made differentiable.

The cell starts from a trained latent checkpoint (``init``) on its frozen backbone; ctx comes from
each state's real 2 s history, as at plan time
(:func:`~vertiplan.models.verticoder_latent_data.branched_rows`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vertiplan.geometry import wrap_angle
from vertiplan.models.checkpoint import read_config
from vertiplan.models.multimap_crop import MultiMapCropper
from vertiplan.models.train import TrainConfig, TrainResult, fit, seed_everything
from vertiplan.models.unrolled import ANG_SCALE, POS_SCALE, TensorRows, check_horizon, unrolled_pose_loss
from vertiplan.models.verticoder_latent import LatentCell, load_latent, save_latent
from vertiplan.models.verticoder_latent_data import branched_rows, weights_sha

RANK_MARGIN = 0.02
"""rad: sibling pairs whose MuJoCo max tilts differ by less are not ordered by the rank loss."""
RANK_TAU = 0.02
"""rad: the logistic's scale on the predicted max-tilt difference."""

_PER_STATE = ("ctx", "pose0", "last_delta", "map_id")
_PER_SAMPLE = ("actions", "poses", "mask")


def within_state_loss(pred: Tensor, true: Tensor, mask: Tensor) -> Tensor:
    """Huber of each sample's pose error minus its state's mean error: ``pred`` / ``true`` (B, K, N, 6)
    poses, ``mask`` (B, K, N) valid steps. Position / :data:`POS_SCALE`, angles / :data:`ANG_SCALE`."""
    err = torch.cat(
        [(pred[..., :3] - true[..., :3]) / POS_SCALE, wrap_angle(pred[..., 3:] - true[..., 3:]) / ANG_SCALE],
        -1,
    )
    w = mask.to(err.dtype)[..., None]
    mean = (err * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp_min(1.0)
    rel = (err - mean) * w
    return F.huber_loss(rel, torch.zeros_like(rel), reduction="sum", delta=1.0) / (w.sum() * 6).clamp_min(1.0)


def max_tilt(poses: Tensor, mask: Tensor) -> Tensor:
    """Max over the valid steps of max(|roll|, |pitch|): ``poses`` (..., N, 6), ``mask`` (..., N) -> (...)."""
    tilt = poses[..., 3:5].abs().amax(-1)
    return torch.where(mask, tilt, torch.zeros_like(tilt)).amax(-1)


def tilt_rank_loss(pred: Tensor, true: Tensor, mask: Tensor) -> Tensor:
    """Pairwise logistic ranking loss of the siblings' max tilt (module docstring); shapes as
    :func:`within_state_loss`. Zero when no pair of siblings differs by :data:`RANK_MARGIN`."""
    tp, tt = max_tilt(pred, mask), max_tilt(true, mask)  # (B, K)
    dt = tt[:, :, None] - tt[:, None, :]
    dp = tp[:, :, None] - tp[:, None, :]
    pairs = (dt > RANK_MARGIN).to(dp.dtype)
    return (F.softplus(-dp / RANK_TAU) * pairs).sum() / pairs.sum().clamp_min(1.0)


class WithinStateTrainee(nn.Module):
    """The cell plus its cropper; a batch is B whole states: ``ctx`` (B, d), ``pose0`` / ``nd_prev``
    (B, 6), ``map_id`` (B,), ``actions`` (B, K, N, 2), ``poses`` (B, K, N, 6), ``mask`` (B, K, N)."""

    def __init__(
        self, cell: LatentCell, cropper: MultiMapCropper, within_weight: float, rank_weight: float
    ) -> None:
        super().__init__()
        self.cell, self.cropper = cell, cropper
        self.within_weight, self.rank_weight = float(within_weight), float(rank_weight)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        B, K, N = batch["mask"].shape
        rep = {k: batch[k].repeat_interleave(K, 0) for k in ("ctx", "pose0", "nd_prev", "map_id")}
        actions, true, mask = (batch[k].reshape(B * K, *batch[k].shape[2:]) for k in _PER_SAMPLE)
        pred, nd = self.cell.unroll(
            rep["ctx"], rep["pose0"], rep["nd_prev"], actions, lambda p: self.cropper(p, rep["map_id"])
        )
        total, info = unrolled_pose_loss(pred, nd, rep["pose0"], true, mask, self.cell.scale())
        grouped = (pred.reshape(B, K, N, 6), batch["poses"], batch["mask"])
        if self.within_weight:
            lw = within_state_loss(*grouped)
            total = total + self.within_weight * lw
            info["within"] = float(lw.detach())
        if self.rank_weight:
            lr = tilt_rank_loss(*grouped)
            total = total + self.rank_weight * lr
            info["rank"] = float(lr.detach())
        info["loss"] = float(total.detach())
        return total, info


def grouped_rows(rows: dict[str, Tensor], states: int) -> dict[str, Tensor]:
    """:func:`~vertiplan.models.unrolled.branched_futures` rows (K per state, in state order) as one
    row per state: per-state tensors once, per-sample ones (states, K, ...). ValueError when the
    states do not all hold the same K."""
    n = int(rows["mask"].shape[0])
    if states < 1 or n % states:
        raise ValueError(f"{n} branched rows do not split into {states} states of equal K")
    K = n // states
    out = {k: rows[k][::K].contiguous() for k in _PER_STATE}
    out.update({k: rows[k].reshape(states, K, *rows[k].shape[1:]) for k in _PER_SAMPLE})
    return out


def train_latent_within(
    branched: Sequence[str | Path],
    out: str | Path,
    init: str | Path,
    backbone: str | Path,
    *,
    within_weight: float = 1.0,
    rank_weight: float = 0.0,
    horizon: int = 20,
    epochs: int = 5,
    states_per_batch: int = 8,
    lr: float = 3e-4,
    seed: int = 0,
    threads: int | None = None,
    progress: bool = False,
) -> TrainResult:
    """Fine-tune the latent checkpoint ``init`` (on ``backbone``, frozen: the same weights, sha256
    checked) on the ``branched`` folders (train split) into ``out`` (resumable; checkpoint
    ``out/model``), batches of ``states_per_batch`` whole states. Returns the fit's TrainResult."""
    check_horizon(horizon)
    if threads:
        torch.set_num_threads(int(threads))
    if weights_sha(backbone) != read_config(init)["backbone"]["sha256"]:
        raise ValueError(f"{backbone} is not the backbone {init} was trained on (sha256 differs)")
    _, cell = load_latent(init)
    cell = cell.float()
    rows, grids, record = branched_rows(list(branched), backbone, int(horizon), progress=progress)
    data = grouped_rows(rows, int(record["states"]))
    data["nd_prev"] = data.pop("last_delta") / cell.scale().detach()
    seed_everything(seed)
    trainee = WithinStateTrainee(
        cell, MultiMapCropper(grids, cell.config.patch_shape), within_weight, rank_weight
    )
    cfg = TrainConfig(epochs=epochs, batch_size=states_per_batch, lr=lr, weight_decay=0.0, seed=seed,
                      device="cpu", amp="off", progress=progress)  # fmt: skip
    extra: dict[str, Any] = {
        "stage": "verticoder-latent",
        "train": {
            **cfg.to_dict(),
            "horizon": int(horizon),
            "within_weight": float(within_weight),
            "rank_weight": float(rank_weight),
            "init": str(init),
            "branched": record,
        },  # fmt: skip
    }

    def export(m: nn.Module, stem: Path) -> None:
        save_latent(stem, m.cell if hasattr(m, "cell") else m, backbone, extra)

    dhash = f"branched:{record['digest']}|init:{weights_sha(init)}"
    res = fit(trainee, TensorRows(data), out, cfg, stage=f"verticoder-latent-within-h{int(horizon)}",
              export=export, meta={"data_hash": dhash})  # fmt: skip
    res.module = trainee.cell
    return res
