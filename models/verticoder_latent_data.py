"""What the latent rollout's training runs (:mod:`vertiplan.models.verticoder_latent_train`) train on
and record: the frozen backbone's ctx of every window and the SWAE latents of every distinct patch,
each computed once and cached in the run's folder; the stage's TrainConfig and checkpoint metadata."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from vertiplan.data.cache import build_window_cache
from vertiplan.models.checkpoint import checkpoint_paths, file_sha256
from vertiplan.models.stage_data import encode_patches
from vertiplan.models.train import TrainConfig, data_fingerprint
from vertiplan.models.unrolled import branched_futures, future_arrays, last_deltas, map_ids
from vertiplan.models.verticoder import VertiCoder
from vertiplan.models.verticoder_latent import backbone_of, state_window, window_ctx
from vertiplan.terrain.grid import MapGrid


def weights_sha(stem: str | Path) -> str:
    """sha256 of the weights file of the checkpoint ``stem``."""
    return file_sha256(checkpoint_paths(stem)[0])


@torch.no_grad()
def window_contexts(
    backbone: VertiCoder, cache: Any, batch_size: int = 256, progress: bool = False
) -> Tensor:
    """ctx (N, d) of every window of a :class:`~vertiplan.models.stages.WindowCache`, a_t masked
    (:func:`~vertiplan.models.verticoder_latent.window_ctx`), fp32, eval mode: each distinct patch
    goes through the SWAE once."""
    bb = backbone.eval()
    lat = encode_patches(bb.swae, cache.patches, progress=progress)
    t = cache.history
    out = []
    for i in range(0, len(cache), batch_size):
        idx = cache.index[i : i + batch_size, :t]
        acts = cache.small["actions"][i : i + batch_size]
        x, _ = bb.embed(lat[idx], cache.small["deltas"][i : i + batch_size], acts, mask_last_action=True)
        out.append(bb.transformer(x)[:, 0])
    return torch.cat(out)


def prepare(
    dataset: Any, backbone_stem: str | Path, out: Path, horizon: int, progress: bool = False
) -> dict[str, Tensor]:
    """All per-window training tensors (ctx cached in ``out/ctx_cache.safetensors``, keyed by the
    backbone's sha256, the window count and the data's fingerprint: an out folder reused on other data
    of the same size recomputes, it never trains on another dataset's ctx)."""
    fut = future_arrays(dataset, horizon)
    n = fut["pose0"].shape[0]
    key = f"{weights_sha(backbone_stem)}:{n}:{data_fingerprint(dataset.root)}"
    path = out / "ctx_cache.safetensors"
    ctx = None
    if path.is_file():
        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("key") == key:
                ctx = load_file(str(path))["ctx"]
    cache = None
    if ctx is None:
        t0 = time.perf_counter()
        cache = build_window_cache(dataset, progress=progress)
        ctx = window_contexts(backbone_of(backbone_stem), cache, progress=progress)
        out.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        save_file({"ctx": ctx.contiguous()}, str(tmp), metadata={"key": key})
        tmp.replace(path)
        print(f"[latent] ctx of {n} windows in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    # the last real delta of each window (p_{t-1} -> p_t; zero at an at-rest start), normalised later
    deltas = cache.small["deltas"][:, -1] if cache is not None else last_deltas(dataset)
    _, ep_map = map_ids(dataset)
    return {**fut, "ctx": ctx.float(), "last_delta": deltas.float(), "map_id": ep_map[fut["episode"]]}


@torch.no_grad()
def branched_rows(
    paths: Any, backbone_stem: str | Path, horizon: int, progress: bool = False
) -> tuple[dict[str, Tensor], list[MapGrid], dict[str, Any]]:
    """:func:`~vertiplan.models.unrolled.branched_futures` rows with each state's ctx, as a plan
    computes it: the backbone on the state's real 2 s history, a_t masked."""
    bb = backbone_of(backbone_stem).eval()
    cpu = torch.device("cpu")

    def ctx(b: Any, grid: MapGrid) -> dict[str, Tensor]:
        p, d, a, _, _ = state_window(b.state, grid, bb.config.history, cpu)
        return {"ctx": window_ctx(bb, p, d, a).float()}

    t0 = time.perf_counter()
    rows, grids, record = branched_futures(paths, horizon, ctx)
    if progress:
        print(
            f"[latent] {record['rows']} branched rows of {record['states']} states in "
            f"{time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
        )
    return rows, grids, record


@torch.no_grad()
def cached_latents(backbone: VertiCoder, cache: Any, key: str, path: Path, progress: bool = False) -> Tensor:
    """SWAE latents (U, d) of the cache's distinct patches, computed once and kept in ``path``
    (reused while its metadata ``key`` matches: the SWAE is frozen, so they never change)."""
    if path.is_file():
        with safe_open(str(path), "pt") as f:
            if (f.metadata() or {}).get("key") == key:
                return load_file(str(path))["latents"]
    t0 = time.perf_counter()
    lat = encode_patches(backbone.swae, cache.patches, progress=progress).float().contiguous()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({"latents": lat}, str(tmp), metadata={"key": key})
    tmp.replace(path)
    print(
        f"[latent-ft] SWAE latents of {lat.shape[0]} patches in {time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
        flush=True,
    )
    return lat


def run_config(
    data: str | Path,
    ds: Any,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    max_steps: int | None,
    progress: bool,
    horizon: int,
    delta_weight: float,
    **train: Any,
) -> tuple[TrainConfig, dict, str | None]:
    """The latent stage's TrainConfig (CPU, fp32), the checkpoint metadata both of its variants
    store (``train`` adds the variant's own keys after the shared ones) and the data fingerprint."""
    cfg = TrainConfig(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        seed=seed,
        max_steps=max_steps,
        device="cpu",
        amp="off",
        progress=progress,
    )
    dhash = data_fingerprint(data)
    extra = {
        "stage": "verticoder-latent",
        "data_hash": dhash,
        "robot": ds.meta.get("robot"),
        "train": {**cfg.to_dict(), "horizon": int(horizon), "delta_weight": float(delta_weight), **train},
    }
    return cfg, extra, dhash
