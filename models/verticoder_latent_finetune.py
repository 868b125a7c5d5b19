"""The fine-tuned variant of the latent rollout's training (``vertiplan train verticoder-latent
--finetune``): the backbone (transformer, tokens, input projections) and the cell trained together on
the same unrolled loss as :mod:`vertiplan.models.verticoder_latent_train`, the backbone at a lower
learning rate; its SWAE stays frozen and its latents of every distinct patch are computed once."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vertiplan.data.cache import WindowCache, build_window_cache
from vertiplan.models.checkpoint import checkpoint_paths, load_checkpoint, read_config
from vertiplan.models.common import DELTA_SCALE_MIN
from vertiplan.models.multimap_crop import MultiMapCropper
from vertiplan.models.recipes import STAGES
from vertiplan.models.stage_data import open_windows
from vertiplan.models.train import TrainResult, fit, seed_everything
from vertiplan.models.unrolled import TensorRows, check_horizon, future_arrays, map_ids, unrolled_pose_loss
from vertiplan.models.verticoder import VertiCoder
from vertiplan.models.verticoder_latent import (
    LatentCell,
    LatentConfig,
    LatentFT,
    backbone_of,
    build_cell,
    save_latent_ft,
)
from vertiplan.models.verticoder_latent_data import cached_latents, run_config, weights_sha

_LATENT = STAGES["verticoder-latent"]

BACKBONE_LR_SCALE = 0.3
"""The fine-tuned backbone's learning rate as a fraction of the cell's: it starts trained and moves
every window's ctx at once (with the default cell rate 1e-3 it gets 3e-4, the rate the shipped
fine-tuned FKD was trained at)."""


class FineTuneTrainee(nn.Module):
    """Backbone (transformer, tokens, input projections) + cell trained on the unrolled loss; the SWAE
    stays frozen and its latents of every distinct patch are precomputed (``latents`` (U, d), a plain
    attribute: data, not state). A batch's windows are ``idx`` (B, T) into ``latents`` with their
    recorded ``win_deltas`` (B, T, 6) and ``win_actions`` (B, T, 2) (the last one masked as in
    deployment), plus what :class:`MultiStepTrainee` needs except ``ctx``."""

    def __init__(
        self,
        model: LatentFT,
        cropper: MultiMapCropper,
        latents: Tensor,
        backbone_lr_scale: float = BACKBONE_LR_SCALE,
        delta_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.model = model
        self.cropper = cropper
        self.latents = latents
        self.backbone_lr_scale = float(backbone_lr_scale)
        self.delta_weight = float(delta_weight)
        bb = model.backbone
        bb.swae.requires_grad_(False)
        # the pretext's own output heads take no part in this loss: keep them out of the optimiser
        bb.next_patch_head.requires_grad_(False)
        bb.recon_head.requires_grad_(False)

    def lr_scale(self, name: str) -> float:
        """Read by :func:`vertiplan.models.train.make_optimizer`: the backbone at a lower rate."""
        return self.backbone_lr_scale if name.startswith("model.backbone.") else 1.0

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        for k in (
            "idx",
            "win_deltas",
            "win_actions",
            "pose0",
            "nd_prev",
            "actions",
            "poses",
            "mask",
            "map_id",
        ):
            if k not in batch:
                raise ValueError(f"FineTuneTrainee.loss needs batch[{k!r}]")
        bb, cell = self.model.backbone, self.model.cell
        lat = self.latents[batch["idx"]]
        x, _ = bb.embed(lat, batch["win_deltas"], batch["win_actions"], mask_last_action=True)
        ctx = bb.transformer(x)[:, 0]
        mid = batch["map_id"]
        pred, nd = cell.unroll(
            ctx, batch["pose0"], batch["nd_prev"], batch["actions"], lambda p: self.cropper(p, mid)
        )
        return unrolled_pose_loss(
            pred, nd, batch["pose0"], batch["poses"], batch["mask"], cell.scale(), self.delta_weight
        )


def train_latent_ft(
    data: str | Path,
    out: str | Path,
    backbone: str | Path,
    init: str | Path | None = None,
    *,
    horizon: int = _LATENT.horizon,
    epochs: int = _LATENT.finetune_epochs,
    batch_size: int = _LATENT.batch_size,
    lr: float = _LATENT.finetune_lr,
    backbone_lr_scale: float = BACKBONE_LR_SCALE,
    weight_decay: float = _LATENT.weight_decay,
    seed: int = 0,
    max_steps: int | None = None,
    threads: int | None = None,
    arch: dict[str, Any] | None = None,
    delta_weight: float = 1.0,
    progress: bool = False,
    stop_after: int | None = None,
) -> TrainResult:
    """Fine-tune ``backbone`` (a VertiCoder checkpoint stem: pretext or fine-tuned FKD) together with
    a latent cell on the N-step unrolled loss over the train split of ``data`` into ``out``
    (resumable, through :func:`vertiplan.models.train.fit`). ``init``: a ``verticoder-latent``
    checkpoint whose cell to start from; it must have been trained on this very backbone (sha256;
    ValueError otherwise). The cell's rate is ``lr``, the backbone's ``lr * backbone_lr_scale``; the
    SWAE stays frozen (its latents are computed once per distinct patch and cached in ``out``).
    Returns the :class:`~vertiplan.models.train.TrainResult` (``module`` = the
    :class:`~vertiplan.models.verticoder_latent.LatentFT`); the checkpoint is ``out/model``
    (self-contained; :func:`~vertiplan.models.verticoder_latent_train.export_latent_ft` ships it
    without the SWAE)."""
    horizon = check_horizon(horizon)
    if not (np.isfinite(backbone_lr_scale) and backbone_lr_scale > 0):
        raise ValueError(f"backbone_lr_scale must be a finite positive number, got {backbone_lr_scale!r}")
    if threads:
        torch.set_num_threads(int(threads))
    out = Path(out)
    bsha = _check_pair(backbone, init)
    ds = open_windows(data)
    t0 = time.perf_counter()
    fut = future_arrays(ds, horizon)
    cache = build_window_cache(ds, progress=progress)
    if len(cache) != fut["pose0"].shape[0]:
        raise RuntimeError(f"window cache has {len(cache)} windows, the dataset {fut['pose0'].shape[0]}")
    bb = backbone_of(backbone)
    lat = cached_latents(
        bb, cache, f"{bsha}:{cache.patches.shape[0]}", out / "latent_cache.safetensors", progress
    )
    print(f"[latent-ft] data ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    seed_everything(seed)
    model = LatentFT(bb, _start_cell(init, arch, bb))
    grids, ep_map = map_ids(ds)
    trainee = FineTuneTrainee(
        model, MultiMapCropper(grids, model.cell.config.patch_shape), lat, backbone_lr_scale, delta_weight
    )
    cfg, extra, dhash = run_config(
        data, ds, epochs, batch_size, lr, weight_decay, seed, max_steps, progress, horizon, delta_weight,
        frozen=False, backbone_lr_scale=float(backbone_lr_scale), backbone_init=str(backbone),
        backbone_init_sha256=bsha, init=None if init is None else str(init),
    )  # fmt: skip
    res = fit(
        trainee,
        TensorRows(_window_tensors(fut, cache, bb.delta_scale, ep_map)),
        out,
        cfg,
        stage=f"verticoder-latent-ft-h{horizon}",
        export=lambda m, stem: save_latent_ft(stem, m.model, extra),
        meta={"data_hash": dhash},
        stop_after=stop_after,
    )
    res.module = trainee.model
    return res


def _check_pair(backbone: str | Path, init: str | Path | None) -> str:
    """The backbone's weights sha256, after checking that both checkpoints exist and that the
    ``init`` cell (when given) was trained on this very backbone (ValueError otherwise)."""
    for what, stem in (("--backbone", backbone), ("--init", init)):
        if stem is not None and not checkpoint_paths(stem)[0].is_file():
            raise ValueError(
                f"{what} {stem}: no such checkpoint ({checkpoint_paths(stem)[0]} does not exist)"
            )
    bsha = weights_sha(backbone)
    if init is not None:
        ref = read_config(init).get("backbone") or {}
        if ref.get("sha256") != bsha:
            raise ValueError(
                f"--init {init} is a latent cell trained on another backbone than {backbone} (sha256 "
                "differs): a cell is only valid on the backbone whose ctx it learnt"
            )
    return bsha


def _start_cell(init: str | Path | None, arch: dict[str, Any] | None, bb: VertiCoder) -> LatentCell:
    """The cell a fine-tune starts from: the ``init`` checkpoint's, or a fresh one on ``bb``'s ctx
    (``arch`` overriding the default architecture; draws from the seeded RNG)."""
    if init is not None:
        if arch:
            raise ValueError("--arch does not apply with --init (the cell's architecture is the init's)")
        return load_checkpoint(init, build_cell, expect={"arch": {"kind": "verticoder-latent"}})
    cell_cfg = LatentConfig.from_dict({"d_ctx": bb.config.d_model, **(arch or {})})
    return LatentCell(cell_cfg, stats={"delta_scale": bb.delta_scale.tolist()})


def _window_tensors(
    fut: dict[str, Tensor], cache: WindowCache, delta_scale: Tensor, ep_map: Tensor
) -> dict[str, Tensor]:
    """Per window: the recorded future (:func:`~vertiplan.models.unrolled.future_arrays`), the window
    itself as indices into the distinct patches' latents with its deltas and actions, the last
    normalised delta and the episode map."""
    t = cache.history
    scale = delta_scale.clamp_min(DELTA_SCALE_MIN)
    tensors = {k: fut[k] for k in ("pose0", "actions", "poses", "mask")}
    tensors.update(
        idx=cache.index[:, :t].contiguous(),
        win_deltas=cache.small["deltas"].float(),
        win_actions=cache.small["actions"].float(),
        nd_prev=cache.small["deltas"][:, -1].float() / scale,
        map_id=ep_map[fut["episode"]],
    )
    return tensors
