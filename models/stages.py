"""Training one model stage (``vertiplan train STAGE``): the data each stage trains on, and the
checkpoint it writes. The stages, their defaults and their options are in
:mod:`vertiplan.models.registry`.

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

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from vertiplan.data.cache import (
    CachedWindows,
    PatchDataset,
    ProgressBar,
    WindowCache,
    build_window_cache,
    cached_rows,
    ctx_cache_path,
    iter_batches,
)
from vertiplan.models.registry import (
    HEAD_STAGES,
    STAGES,
    TrainOptions,
    build_stage_module,
    check_finished,
    check_stage,
    load_trained,
)
from vertiplan.models.train import (
    TrainConfig,
    TrainResult,
    count_parameters,
    fit,
    resolve_device,
    seed_everything,
)


def train_config(stage: str, options: TrainOptions) -> TrainConfig:
    """The training-loop settings of ``stage``: ``options`` where given, else the stage's defaults."""
    spec = STAGES[stage]

    def pick(value: Any, default: Any) -> Any:
        return default if value is None else value

    o = options
    return TrainConfig(
        epochs=pick(o.epochs, spec.epochs),
        batch_size=pick(o.batch_size, spec.batch_size),
        lr=pick(o.lr, spec.lr),
        weight_decay=pick(o.weight_decay, spec.weight_decay),
        warmup_frac=pick(o.warmup_frac, spec.warmup_frac),
        grad_clip=pick(o.grad_clip, 1.0),
        seed=o.seed,
        max_steps=o.max_steps,
        device=o.device,
        amp=o.amp,
        workers=o.workers,
        save_every=o.save_every,
        progress=o.progress,
    )


def stage_id(stage: str, options: TrainOptions) -> str:
    """The name stored in the training state: a resumed run must be the same stage and variant."""
    if stage == "e2e":
        return f"e2e-{options.task}"
    if stage in HEAD_STAGES:
        return f"{stage}-{'finetune' if options.finetune else 'frozen'}"
    return stage


# ----------------------------------------------------------------------------------------------
# the data of each stage


@torch.no_grad()
def encode_patches(swae: nn.Module, patches: Tensor, batch_size: int = 512, progress: bool = True) -> Tensor:
    """SWAE latents (U, d) of patches (U, 40, 40), eval mode, fp32."""
    was = swae.training
    swae.eval()
    out = []
    bar = ProgressBar(patches.shape[0], "SWAE latents", progress)
    for i in range(0, patches.shape[0], batch_size):
        out.append(swae.encode(patches[i : i + batch_size].float()))
        bar.update(out[-1].shape[0])
    bar.close()
    swae.train(was)
    return torch.cat(out)


@torch.no_grad()
def window_ctx(head: nn.Module, dataset: Dataset, batch_size: int = 256, progress: bool = True) -> Tensor:
    """ctx (N, d) of every window of ``dataset`` (windows with "patch_latents" or "patches") by a head
    model's backbone, in eval mode, with the head's own masking of a_t."""
    was = head.training
    head.eval()
    outs = []
    bar = ProgressBar(len(dataset), f"ctx for {head.kind}", progress)
    for batch in iter_batches(dataset, batch_size):
        outs.append(head.batch_ctx(batch).float())
        bar.update(outs[-1].shape[0])
    bar.close()
    head.train(was)
    return torch.cat(outs)


def tal_tensors(module: nn.Module, cache: WindowCache, maps: Sequence[Any]) -> dict[str, Tensor]:
    """TAL's "tal_window" (N, c, c) and "tal_offset" (N, 4) for every cached window, one batched
    :func:`vertiplan.models.tal.tal_inputs` call per episode (``maps[e]`` = terrain of episode e)."""
    from vertiplan.models.tal import tal_inputs

    if "episode" not in cache.small:
        raise ValueError("TAL needs each window's episode index (WindowDataset's 'episode' key)")
    ep = cache.small["episode"].long()
    pose = cache.small["poses"][:, -1]
    c = module.config.cells
    win = torch.empty(len(cache), c, c)
    off = torch.empty(len(cache), 4)
    for e in torch.unique(ep).tolist():
        sel = (ep == e).nonzero().squeeze(1)
        w, o = tal_inputs(maps[e], pose[sel], module.config)
        win[sel], off[sel] = w.float(), o.float()
    return {"tal_window": win, "tal_offset": off}


def prepare_dataset(
    stage: str,
    module: nn.Module,
    cache: WindowCache,
    *,
    maps: Sequence[Any] | None = None,
    progress: bool = True,
    ctx_cache: Path | None = None,
) -> Dataset:
    """The dataset ``module`` trains on for ``stage``, from a :class:`WindowCache`: the SWAE on the
    distinct patches; VertiCoder and fine-tuned heads on precomputed SWAE latents; frozen heads on
    precomputed ctx (read from / written to ``ctx_cache`` when given); E2E and WM-VCT on the last
    patch of each window; TAL on its map windows."""
    check_stage(stage)
    if stage == "swae":
        return PatchDataset(cache.patches)
    if stage == "verticoder" or stage in HEAD_STAGES:
        swae = module.backbone.swae if stage in HEAD_STAGES else module.swae
        lat = encode_patches(swae, cache.patches, progress=progress)
        latent_ds = CachedWindows(cache, latents=lat, next_patch=(stage == "pr"))
        if stage not in HEAD_STAGES or not module.frozen:
            return latent_ds
        ctx = cached_rows(ctx_cache, len(cache), lambda: window_ctx(module, latent_ds, progress=progress))
        return CachedWindows(cache, next_patch=(stage == "pr"), extra={"ctx": ctx})
    if stage in ("e2e", "wmvct"):
        return CachedWindows(cache, last_patch_only=True, next_patch=True)
    if maps is None:
        raise ValueError("stage 'tal' needs the terrain map of every episode")
    return CachedWindows(cache, extra=tal_tensors(module, cache, maps))


# ----------------------------------------------------------------------------------------------
# training a stage


def init_from(module: nn.Module, stage: str, path: str, backbone: str | None = None) -> None:
    """Copy the weights of the finished checkpoint ``path`` into ``module`` (same architecture).
    ``backbone``: the stage's ``--backbone``; a head stored without its backbone must have been
    trained on that one (its backbone weights are copied too, so another would be silently replaced)."""
    from vertiplan.models.checkpoint import read_config

    check_finished(path)
    cfg = read_config(path)
    if cfg.get("head_only") and backbone is not None:
        if read_config(backbone).get("weights_sha256") != cfg.get("backbone_sha256"):
            raise ValueError(
                f"--init {path} is a head trained on the backbone {cfg['backbone_weights']!r}, "
                f"not on --backbone {backbone}; pass that backbone"
            )
    if cfg.get("head_only") or cfg.get("without_swae"):
        # a shipped head stored without its backbone / SWAE (models/weights/verticoder_<kind>) loads
        # with the checkpoint it names beside it, so a fine-tune can start from the shipped weights
        from vertiplan.models.export import load_head

        source = load_head(path)
    else:
        source = load_trained(path)
    missing, unexpected = module.load_state_dict(source.state_dict(), strict=False)
    if missing or unexpected:
        raise ValueError(
            f"--init {path} does not fit the {stage} model (missing {missing[:5]}, "
            f"unexpected {unexpected[:5]})"
        )


def _ctx_cache_of(
    stage: str, module: nn.Module, options: TrainOptions, data_hash: str | None, n: int
) -> Path | None:
    """Where a frozen head's ctx is cached (None: not cached)."""
    if stage not in HEAD_STAGES or options.finetune or options.cache_dir is None:
        return None
    from vertiplan.models.checkpoint import read_config

    sha = read_config(options.backbone)["weights_sha256"]
    return ctx_cache_path(options.cache_dir, sha, bool(module.mask_last_action), data_hash, n)


def _checkpoint_config(
    stage: str, options: TrainOptions, cfg: TrainConfig, module: nn.Module, provenance: Mapping[str, Any]
) -> dict[str, Any]:
    """What a stage's checkpoint config records besides ``arch`` / ``stats`` (which
    ``save_checkpoint`` takes from the module): the stage, data hash, robot, training settings."""
    learn, total = count_parameters(module)
    extra = {
        **provenance,
        "stage": stage,
        "train": {**cfg.to_dict(), "device": str(resolve_device(cfg.device))},
        "params": {"learnable": learn, "total": total},
    }
    if stage in HEAD_STAGES:
        extra["backbone_checkpoint"] = str(options.backbone)
    if stage == "verticoder":
        extra["swae_checkpoint"] = str(options.swae)
    return extra


def begin_run(stage: str, options: TrainOptions, out: str | Path) -> TrainConfig:
    """What every training run does first: its TrainConfig, the ``--resume`` check (``out`` must
    hold a training state to continue from) and the torch thread count."""
    cfg = train_config(stage, options)
    if options.resume and not (Path(out) / "train_state.json").is_file():
        raise ValueError(f"--resume: {out} holds no training state to continue from")
    if options.threads:
        torch.set_num_threads(int(options.threads))
    return cfg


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
    from vertiplan.models.checkpoint import save_checkpoint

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
    ctx_path = _ctx_cache_of(stage, module, options, data_hash, len(cache))
    dataset = prepare_dataset(stage, module, cache, maps=maps, progress=cfg.progress, ctx_cache=ctx_path)
    provenance = {"data_hash": data_hash, "robot": dict(robot) if robot is not None else None}
    ckpt_cfg = _checkpoint_config(stage, options, cfg, module, provenance)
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
    ``out`` (what ``vertiplan train`` runs)."""
    from vertiplan.data import WindowDataset
    from vertiplan.data.cache import episode_maps
    from vertiplan.models.train import data_fingerprint

    check_stage(stage)
    if stage == "verticoder-latent":  # its own loop (vertiplan.models.verticoder_latent_train)
        from vertiplan.models.verticoder_latent_train import train_from_options

        return train_from_options(data, out, options)
    if options.horizon is not None:  # the multi-step (unrolled) loss of the forward models
        from vertiplan.models.multistep_train import train_multistep

        return train_multistep(stage, data, out, options)
    try:  # patches sampled once per episode and kept on disk for the next stage
        windows = WindowDataset(data, split="train", cache="disk")
    except OSError:  # read-only dataset folder
        windows = WindowDataset(data, split="train")
    return train_stage(
        stage,
        options,
        windows,
        out,
        stats=windows.stats,
        maps=episode_maps(windows) if stage == "tal" else None,
        data_hash=data_fingerprint(data),
        robot=windows.meta.get("robot"),
    )
