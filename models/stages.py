"""Training one model stage (``vertiplan train STAGE``): :func:`train_from_folder` runs the loop the
stage's recipe names (:data:`vertiplan.models.recipes.STAGES`: what it trains, on what data, its
defaults, what it loads from earlier stages), :func:`train_stage` is the 1-step loop. The data of
each stage is :mod:`vertiplan.models.stage_data`, the setup around the loop (config, ``--init``,
checkpoint config) :mod:`vertiplan.models.stage_setup`, the models :mod:`vertiplan.models.registry`.

Speed-ups that do not change the result:
- ``swae`` trains on one patch per window (the patch under p_t): a window's 20 patches are the patches
  of 20 consecutive windows, so the whole window would feed every patch to the SWAE 20 times;
- VertiCoder keeps its SWAE frozen and in eval mode, so a patch's latent is a fixed function of the
  patch: the pretext and fine-tuned heads train on latents computed once per distinct patch
  ("patch_latents" in the batch, which the models read in place of the patches);
- a frozen head does not train its backbone, and the frozen backbone runs in eval mode (no masking,
  no dropout), so ctx is a fixed function of the window: it is computed once per window (and kept in
  ``cache_dir`` when given) and the head then trains on "ctx" in the batch, bit for bit the same loss.

Each stage writes ``OUT/model.safetensors`` + ``OUT/model.json`` (vertiplan.models.checkpoint) and the
resumable training state (vertiplan.models.train).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from vertiplan.data.cache import WindowCache, build_window_cache, episode_maps
from vertiplan.models.checkpoint import save_checkpoint
from vertiplan.models.multistep_train import train_multistep
from vertiplan.models.recipes import STAGES, TrainOptions, check_stage, stage_id
from vertiplan.models.registry import build_stage_module, load_trained
from vertiplan.models.stage_data import (
    encode_patches,
    open_windows,
    prepare_dataset,
    tal_tensors,
    window_ctx,
)
from vertiplan.models.stage_setup import (
    begin_run,
    checkpoint_config,
    ctx_cache_of,
    init_from,
    train_config,
)
from vertiplan.models.train import TrainResult, data_fingerprint, fit, seed_everything
from vertiplan.models.verticoder_latent_train import train_from_options

__all__ = [
    "begin_run",
    "checkpoint_config",
    "ctx_cache_of",
    "encode_patches",
    "init_from",
    "load_trained",
    "open_windows",
    "prepare_dataset",
    "stage_id",
    "tal_tensors",
    "train_config",
    "train_from_folder",
    "train_stage",
    "window_ctx",
]


def train_stage(
    stage: str,
    options: TrainOptions,
    data: Dataset | WindowCache,
    out: str | Path,
    *,
    stats: Mapping[str, Any] | None = None,
    maps: Sequence[Any] | None = None,
    data_hash: str | None = None,
    robot: Mapping[str, Any] | None = None,
    stop_after: int | None = None,
) -> TrainResult:
    """Build, train and export one stage (the CLI's work minus loading the dataset folder).

    ``data``: a window dataset (WindowDataset keys) or a :class:`WindowCache` of one (build it once
    with :func:`build_window_cache` to train several stages); ``stats``: the dataset's normalisation
    statistics; ``maps``: per-episode terrain (TAL); ``data_hash`` / ``robot``: recorded in the
    checkpoint (and keying the ctx cache). Returns the :class:`TrainResult` (``module`` is the
    trained model); the checkpoint is ``OUT/model``. ``stop_after``: see :func:`fit`."""
    check_stage(stage)
    cfg = begin_run(stage, options, out)
    t0 = time.perf_counter()
    cache = data if isinstance(data, WindowCache) else build_window_cache(data, progress=cfg.progress)
    if options.max_windows is not None:
        cache = cache.random_subset(options.max_windows, cfg.seed)
    seed_everything(cfg.seed)
    module = build_stage_module(stage, options, stats)
    if options.init:
        init_from(module, stage, options.init, options.backbone)
    ctx_path = ctx_cache_of(stage, module, options, data_hash, len(cache))
    dataset = prepare_dataset(stage, module, cache, maps=maps, progress=cfg.progress, ctx_cache=ctx_path)
    provenance = {"data_hash": data_hash, "robot": dict(robot) if robot is not None else None}
    ckpt_cfg = checkpoint_config(stage, options, cfg, module, provenance)
    res = fit(
        module,
        dataset,
        out,
        cfg,
        stage=stage_id(stage, options),
        export=lambda m, stem: save_checkpoint(stem, m, ckpt_cfg),
        meta={"data_hash": data_hash},
        stop_after=stop_after,
    )
    res.seconds = time.perf_counter() - t0
    return res


def train_from_folder(stage: str, data: str | Path, out: str | Path, options: TrainOptions) -> TrainResult:
    """Train ``stage`` on the train split of the dataset folder ``data`` (``vertiplan collect``) into
    ``out`` (what ``vertiplan train`` runs), by the loop its recipe names: the latent rollout's own
    (:mod:`vertiplan.models.verticoder_latent_train`), the multi-step loss of the forward models when
    ``options.horizon`` is given (:mod:`vertiplan.models.multistep_train`), else :func:`train_stage`."""
    check_stage(stage)
    if STAGES[stage].loop == "latent":
        return train_from_options(data, out, options)
    if options.branched and options.horizon is None:
        raise ValueError(f"--branched trains on the unrolled loss: {stage} needs --horizon N")
    if options.horizon is not None:
        return train_multistep(stage, data, out, options)
    windows = open_windows(data)
    return train_stage(
        stage,
        options,
        windows,
        out,
        stats=windows.stats,
        maps=episode_maps(windows) if STAGES[stage].data == "tal" else None,
        data_hash=data_fingerprint(data),
        robot=windows.meta.get("robot"),
    )
