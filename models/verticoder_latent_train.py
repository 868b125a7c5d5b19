"""Training of the VertiCoder latent rollout (:mod:`vertiplan.models.verticoder_latent`) on an unrolled
multi-step error.

For every training window at step t of an episode (the WindowDataset's windows):

- ctx = backbone(window with a_t masked) -- the backbone is FROZEN, so ctx is computed once for all
  windows (SWAE latents of each distinct patch once, then the transformer) and cached on disk;
- the cell unrolls the N recorded actions a_t .. a_{t+N-1} (N = ``horizon``, up to 20) from the
  recorded pose p_t, cropping the coarse patch under its OWN predicted pose at every step from the
  episode's terrain (as in deployment: no teacher forcing of poses or patches);
- loss = mean over the valid steps (those before the episode's end) of
  Huber((pos_pred - pos_true) / 5 cm) + Huber(wrap(rpy_pred - rpy_true) / 0.05 rad)
  + Huber(nd_pred - nd_true) (the normalised per-step delta, a short-range anchor)
  (:func:`vertiplan.models.unrolled.unrolled_pose_loss`).

Training goes through :func:`vertiplan.models.train.fit` (resumable from ``OUT/train_state``; the
exported checkpoint is ``OUT/model``); the command is ``vertiplan train verticoder-latent``, and
:func:`export_latent` copies a run into models/weights/ (models/weights/TRAIN.sh). The
``--finetune`` variant (backbone and cell together) is :mod:`vertiplan.models.verticoder_latent_finetune`;
the per-window data and ctx cache :mod:`vertiplan.models.verticoder_latent_data`; the batched
multi-map crop :mod:`vertiplan.models.multimap_crop`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from vertiplan.models.checkpoint import load_checkpoint, read_config
from vertiplan.models.multimap_crop import MultiMapCropper
from vertiplan.models.recipes import MAX_HORIZON, STAGES, TrainOptions, stage_defaults
from vertiplan.models.registry import check_finished
from vertiplan.models.stage_data import open_windows
from vertiplan.models.train import TrainResult, fit, seed_everything
from vertiplan.models.unrolled import (
    ANG_SCALE,
    POS_SCALE,
    TensorRows,
    check_horizon,
    future_arrays,
    map_ids,
    unrolled_pose_loss,
)
from vertiplan.models.verticoder import DELTA_SCALE_MIN
from vertiplan.models.verticoder_latent import (
    LatentCell,
    LatentConfig,
    backbone_of,
    build_cell,
    load_latent,
    load_latent_ft,
    save_latent,
    save_latent_ft,
)
from vertiplan.models.verticoder_latent_data import (
    branched_rows,
    cached_latents,
    prepare,
    run_config,
    weights_sha,
    window_contexts,
)
from vertiplan.models.verticoder_latent_finetune import (
    BACKBONE_LR_SCALE,
    FineTuneTrainee,
    train_latent_ft,
)
from vertiplan.terrain import MapGrid

__all__ = [
    "ANG_SCALE",
    "BACKBONE_LR_SCALE",
    "FT_EPOCHS",
    "FT_LR",
    "MAX_HORIZON",
    "POS_SCALE",
    "FineTuneTrainee",
    "MultiMapCropper",
    "MultiStepTrainee",
    "TensorRows",
    "cached_latents",
    "export_latent",
    "export_latent_ft",
    "future_arrays",
    "map_ids",
    "prepare",
    "train_from_options",
    "train_latent",
    "train_latent_ft",
    "unrolled_pose_loss",
    "window_contexts",
]

_LATENT = STAGES["verticoder-latent"]
FT_EPOCHS = _LATENT.finetune_epochs
"""Default epochs of a ``--finetune`` run (it starts from a trained cell and backbone; the recipe's)."""
FT_LR = _LATENT.finetune_lr
"""Default cell learning rate of a ``--finetune`` run (the backbone's is :data:`BACKBONE_LR_SCALE` of it)."""


class MultiStepTrainee(nn.Module):
    """The cell plus what its loss needs (the cropper is data, not parameters)."""

    def __init__(self, cell: LatentCell, cropper: MultiMapCropper, delta_weight: float = 1.0) -> None:
        super().__init__()
        self.cell = cell
        self.cropper = cropper
        self.delta_weight = float(delta_weight)

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        for k in ("ctx", "pose0", "nd_prev", "actions", "poses", "mask", "map_id"):
            if k not in batch:
                raise ValueError(f"MultiStepTrainee.loss needs batch[{k!r}]")
        mid = batch["map_id"]
        pred, nd = self.cell.unroll(
            batch["ctx"], batch["pose0"], batch["nd_prev"], batch["actions"], lambda p: self.cropper(p, mid)
        )
        return unrolled_pose_loss(
            pred, nd, batch["pose0"], batch["poses"], batch["mask"], self.cell.scale(), self.delta_weight
        )


_ROW_KEYS = ("ctx", "pose0", "last_delta", "actions", "poses", "mask", "map_id")


def _with_branched(
    tensors: dict[str, Tensor],
    grids: list[MapGrid],
    branched: Sequence[str | Path],
    backbone: str | Path,
    horizon: int,
    progress: bool,
) -> tuple[dict[str, Tensor], list[MapGrid], dict[str, Any]]:
    """The windows' rows plus every sample of the ``branched`` folders as a row of its own (their
    maps appended after the windows' maps); returns (rows, grids, the branched record for the run)."""
    rows, bgrids, record = branched_rows(list(branched), backbone, horizon, progress=progress)
    rows["map_id"] = rows["map_id"] + len(grids)
    merged = {k: torch.cat([tensors[k], rows[k].to(tensors[k].dtype)]) for k in _ROW_KEYS}
    return merged, [*grids, *bgrids], record


def train_latent(
    data: str | Path,
    out: str | Path,
    backbone: str | Path,
    *,
    horizon: int = _LATENT.horizon,
    epochs: int = _LATENT.epochs,
    batch_size: int = _LATENT.batch_size,
    lr: float = _LATENT.lr,
    weight_decay: float = _LATENT.weight_decay,
    seed: int = 0,
    max_steps: int | None = None,
    threads: int | None = None,
    arch: dict[str, Any] | None = None,
    delta_weight: float = 1.0,
    progress: bool = False,
    stop_after: int | None = None,
    branched: Sequence[str | Path] = (),
) -> TrainResult:
    """Train a latent rollout cell on the dataset folder ``data`` (train split) into ``out``
    (resumable); ``backbone``: a VertiCoder checkpoint stem (pretext or fine-tuned FKD), kept frozen.
    ``branched``: branched-rollout folders whose samples join the windows as rows of their own
    (:func:`~vertiplan.models.verticoder_latent_data.branched_rows`; train split only).
    Returns :class:`vertiplan.models.train.TrainResult`; the checkpoint is ``out/model``."""
    check_horizon(horizon)
    if threads:
        torch.set_num_threads(int(threads))
    out = Path(out)
    ds = open_windows(data)
    t = prepare(ds, backbone, out, int(horizon), progress=progress)
    bb = backbone_of(backbone)
    seed_everything(seed)
    cfg_arch = LatentConfig.from_dict({"d_ctx": bb.config.d_model, **(arch or {})})
    cell = LatentCell(cfg_arch, stats={"delta_scale": bb.delta_scale.tolist()})
    scale = bb.delta_scale.clamp_min(DELTA_SCALE_MIN)
    grids, _ = map_ids(ds)
    tensors = {k: t[k] for k in _ROW_KEYS}
    extra_train: dict[str, Any] = {}
    if branched:
        tensors, grids, extra_train["branched"] = _with_branched(
            tensors, grids, branched, backbone, int(horizon), progress
        )
    trainee = MultiStepTrainee(cell, MultiMapCropper(grids, cfg_arch.patch_shape), delta_weight)
    tensors["nd_prev"] = tensors.pop("last_delta") / scale
    dataset = TensorRows(tensors)
    cfg, extra, dhash = run_config(
        data,
        ds,
        epochs,
        batch_size,
        lr,
        weight_decay,
        seed,
        max_steps,
        progress,
        horizon,
        delta_weight,
        frozen=True,
        **extra_train,
    )
    if branched:  # a resumed run must see the same rows: the branched files join the fingerprint
        dhash = f"{dhash}+branched:{extra_train['branched']['digest']}"
        extra["data_hash"] = dhash

    def export(m: nn.Module, stem: Path) -> None:
        inner = m.cell if hasattr(m, "cell") else m
        save_latent(stem, inner, backbone, extra)

    res = fit(
        trainee,
        dataset,
        out,
        cfg,
        stage=f"verticoder-latent-h{int(horizon)}",
        export=export,
        meta={"data_hash": dhash},
        stop_after=stop_after,
    )
    res.module = trainee.cell
    return res


def train_from_options(data: str | Path, out: str | Path, options: TrainOptions) -> TrainResult:
    """``vertiplan train verticoder-latent``: a :class:`~vertiplan.models.recipes.TrainOptions` ->
    :func:`train_latent` (``--finetune``: :func:`train_latent_ft`), the recipe's defaults where an
    option is None (:func:`~vertiplan.models.recipes.stage_defaults`)."""
    if not options.backbone:
        raise ValueError("verticoder-latent needs --backbone (a VertiCoder or fine-tuned FKD checkpoint)")
    d = stage_defaults("verticoder-latent", options)
    kw = dict(
        horizon=d["horizon"],
        epochs=d["epochs"],
        batch_size=d["batch_size"],
        lr=d["lr"],
        weight_decay=d["weight_decay"],
        seed=options.seed,
        max_steps=options.max_steps,
        threads=options.threads,
        arch=options.arch_kw() or None,
        progress=options.progress,
    )
    if options.branched:
        if options.finetune:
            raise ValueError(
                "verticoder-latent --branched trains the cell on a frozen backbone, not --finetune"
            )
        return train_latent(data, out, options.backbone, branched=tuple(options.branched), **kw)
    if options.finetune:  # backbone + cell together
        return train_latent_ft(data, out, options.backbone, options.init, **kw)
    if options.init:
        raise ValueError("verticoder-latent --init starts a fine-tune run: it needs --finetune")
    return train_latent(data, out, options.backbone, **kw)


def export_latent(
    run_stem: str | Path, dest_stem: str | Path, backbone_stem: str | Path | None = None
) -> None:
    """Copy a trained latent checkpoint to ``dest_stem`` in fp16 (for models/weights/), pointing at
    ``backbone_stem`` (default: the backbone it was trained with), which must be the SAME weights
    (sha256 checked: a latent cell is only valid on the backbone whose ctx it was trained on)."""
    cfg = read_config(run_stem)
    load_latent(run_stem)  # checks that the backbone it names is there and unchanged
    trained_with = Path(cfg["backbone"]["stem"])
    if not trained_with.is_absolute():
        trained_with = Path(run_stem).parent / trained_with
    target = Path(backbone_stem) if backbone_stem is not None else trained_with
    if weights_sha(target) != cfg["backbone"]["sha256"]:
        raise ValueError(f"{target} is not the backbone {run_stem} was trained on (sha256 differs)")
    cell = load_checkpoint(run_stem, build_cell)
    keep = {k: v for k, v in cfg.items() if k in ("stage", "data_hash", "robot", "train")}
    save_latent(dest_stem, cell, target, {**keep, "exported_from": str(run_stem)}, dtype="fp16")


def export_latent_ft(run_stem: str | Path, dest_stem: str | Path, swae_stem: str | Path) -> int:
    """Copy a finished fine-tuned latent run (``RUN/model``) to ``dest_stem`` in fp16 without its
    frozen SWAE, which it then takes from ``swae_stem`` (checked equal now, by sha256 on load).
    Returns the weights file's size in bytes."""
    check_finished(run_stem)
    model = load_latent_ft(run_stem)
    keep = {k: v for k, v in read_config(run_stem).items() if k in ("stage", "data_hash", "robot", "train")}
    save_latent_ft(
        dest_stem, model, {**keep, "exported_from": str(run_stem)}, dtype="fp16", swae_stem=swae_stem
    )
    dest = Path(dest_stem)
    return dest.with_name(dest.name + ".safetensors").stat().st_size
