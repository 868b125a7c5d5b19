"""The data each stage trains on in the 1-step loop (:func:`prepare_dataset`, by the recipe's
``data``), and the precomputations that make it cheap without changing the result (see
:mod:`vertiplan.models.stages`): SWAE latents once per distinct patch, a frozen head's ctx once per
window, TAL's map windows once per episode."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from vertiplan.data import WindowDataset
from vertiplan.data.cache import (
    CachedWindows,
    PatchDataset,
    ProgressBar,
    WindowCache,
    cached_rows,
    iter_batches,
)
from vertiplan.models.recipes import STAGES, check_stage
from vertiplan.models.tal import tal_inputs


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
    """The dataset ``module`` trains on for ``stage`` (its recipe's ``data``,
    :data:`~vertiplan.models.recipes.DATA`), from a :class:`WindowCache`: the SWAE on the distinct
    patches; VertiCoder and fine-tuned heads on precomputed SWAE latents; frozen heads on precomputed
    ctx (read from / written to ``ctx_cache`` when given); E2E and WM-VCT on the last patch of each
    window; TAL on its map windows."""
    check_stage(stage)
    data = STAGES[stage].data
    if data not in DATASETS:
        raise ValueError(f"stage {stage!r} trains on {data!r} data, which its own loop prepares")
    return DATASETS[data](stage, module, cache, maps, progress, ctx_cache)


def _patches(stage, module, cache, maps, progress, ctx_cache) -> Dataset:
    return PatchDataset(cache.patches)


def _latents(stage, module, cache, maps, progress, ctx_cache) -> Dataset:
    lat = encode_patches(module.swae, cache.patches, progress=progress)
    return CachedWindows(cache, latents=lat, next_patch=False)


def _head(stage, module, cache, maps, progress, ctx_cache) -> Dataset:
    lat = encode_patches(module.backbone.swae, cache.patches, progress=progress)
    latent_ds = CachedWindows(cache, latents=lat, next_patch=(stage == "pr"))
    if not module.frozen:
        return latent_ds
    ctx = cached_rows(ctx_cache, len(cache), lambda: window_ctx(module, latent_ds, progress=progress))
    return CachedWindows(cache, next_patch=(stage == "pr"), extra={"ctx": ctx})


def _last_patch(stage, module, cache, maps, progress, ctx_cache) -> Dataset:
    return CachedWindows(cache, last_patch_only=True, next_patch=True)


def _tal(stage, module, cache, maps, progress, ctx_cache) -> Dataset:
    if maps is None:
        raise ValueError("stage 'tal' needs the terrain map of every episode")
    return CachedWindows(cache, extra=tal_tensors(module, cache, maps))


DATASETS: dict[str, Callable[..., Dataset]] = {
    "patches": _patches,
    "latents": _latents,
    "head": _head,
    "last_patch": _last_patch,
    "tal": _tal,
}
"""A recipe's ``data`` -> ``make(stage, module, cache, maps, progress, ctx_cache)``: the dataset the
1-step loop trains on (``unrolled`` data is the multi-step loops' own)."""


def open_windows(data: str | Path, **kw: Any) -> WindowDataset:
    """The train split of the dataset folder ``data``, its patches sampled once per episode and kept
    on disk for the next stage (in memory when the folder is read-only)."""
    try:
        return WindowDataset(data, split="train", cache="disk", **kw)
    except OSError:  # read-only dataset folder
        return WindowDataset(data, split="train", **kw)
