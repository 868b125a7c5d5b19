"""In-memory caches of a window dataset for training several models on it, and an on-disk cache of
per-window tensors.

- :class:`WindowCache` (:func:`build_window_cache`): every window of a dataset read once, with each
  distinct terrain patch stored once (consecutive windows share all but one patch, so the cache is
  about T = 20 times smaller than the windows);
- :class:`CachedWindows`: a Dataset of windows served from a cache, with the patches, only the last
  patch, or precomputed per-patch latents instead of the patches (for models whose patch encoder is
  frozen);
- :class:`PatchDataset`: each distinct patch once (a patch autoencoder's training data);
- :func:`cached_rows` / :func:`ctx_cache_path`: a per-window tensor (e.g. a frozen backbone's ctx)
  computed once and kept in a safetensors file, keyed by what it depends on;
- :func:`collate`: stacks dict samples into a batch dict; :func:`episode_maps`: every episode's map.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from vertiplan.data.format import terrain_map
from vertiplan.files import atomic_path

SMALL_KEYS = ("poses", "deltas", "actions", "target_delta", "next_pose", "goal", "target_action", "episode")
"""The per-window tensors of a WindowDataset sample a :class:`WindowCache` keeps (all but patches)."""


def collate(samples: list[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack a list of dict samples into a batch dict (tensors stacked, other values listed)."""
    if not samples:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if isinstance(vals[0], Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], np.ndarray):
            out[k] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


def iter_batches(dataset: Dataset, batch_size: int, workers: int = 0) -> Iterator[dict[str, Any]]:
    """The samples of ``dataset`` in order, ``batch_size`` at a time, as :func:`collate` batches."""
    yield from DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers
    )


class ProgressBar:
    """A tqdm bar of ``total`` items, or nothing at all when ``enabled`` is False."""

    def __init__(self, total: int, desc: str, enabled: bool = True) -> None:
        self.bar = None
        if enabled:
            self.bar = tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@dataclass
class WindowCache:
    """A whole window dataset in memory with every distinct patch stored once.

    ``small``: per-window tensors (N, ...) of the :data:`SMALL_KEYS` the data has;
    ``patches`` (U, 40, 40): the distinct patches; ``index`` (N, T+1) int64: window i's patches are
    ``patches[index[i, :T]]`` and its next patch ``patches[index[i, T]]``. Consecutive windows share
    T-1 patches, so U is about N and the cache is ~T times smaller than the windows.
    """

    small: dict[str, Tensor]
    patches: Tensor
    index: Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def history(self) -> int:
        return int(self.index.shape[1]) - 1

    def subset(self, idx: Sequence[int] | Tensor) -> WindowCache:
        """The windows ``idx`` (sharing the patch store)."""
        idx = torch.as_tensor(idx, dtype=torch.int64)
        return WindowCache({k: v[idx] for k, v in self.small.items()}, self.patches, self.index[idx])

    def random_subset(self, n: int, seed: int) -> WindowCache:
        """At most ``n`` windows, a seeded random choice kept in order (same seed and data, same subset)."""
        if len(self) <= n:
            return self
        pick = torch.randperm(len(self), generator=torch.Generator().manual_seed(seed))[:n]
        return self.subset(pick.sort().values)


class _PatchStore:
    """Distinct patches by their exact bytes, in order of first appearance."""

    def __init__(self) -> None:
        self.seen: dict[bytes, int] = {}
        self.patches: list[Tensor] = []

    def indices(self, patches: Tensor) -> Tensor:
        """(B, J) int64 store indices of the patches (B, J, h, w), adding the new ones."""
        arr = patches.numpy()
        idx = torch.empty(patches.shape[:2], dtype=torch.int64)
        for i in range(arr.shape[0]):
            for j in range(arr.shape[1]):
                key = hashlib.blake2b(arr[i, j].tobytes(), digest_size=16).digest()
                k = self.seen.get(key)
                if k is None:
                    k = self.seen[key] = len(self.patches)
                    self.patches.append(patches[i, j].clone())
                idx[i, j] = k
        return idx


def build_window_cache(dataset: Dataset, *, progress: bool = True, workers: int = 0) -> WindowCache:
    """Read every window of ``dataset`` (WindowDataset keys, with patches) once; patches are
    deduplicated by their exact bytes."""
    store = _PatchStore()
    small: dict[str, list[Tensor]] = {}
    index: list[Tensor] = []
    bar = ProgressBar(len(dataset), "reading windows", progress)
    for batch in iter_batches(dataset, 256, workers):
        if "patches" not in batch or "next_patch" not in batch:
            raise ValueError("the dataset has no patches (WindowDataset(..., patches=True) is needed)")
        allp = torch.cat([batch["patches"], batch["next_patch"][:, None]], 1).float().contiguous()
        index.append(store.indices(allp))
        for k in SMALL_KEYS:
            if k in batch:
                small.setdefault(k, []).append(batch[k])
        bar.update(allp.shape[0])
    bar.close()
    if not index:
        raise ValueError("the dataset is empty")
    return WindowCache(
        {k: torch.cat(v) for k, v in small.items()}, torch.stack(store.patches), torch.cat(index)
    )


class PatchDataset(Dataset):
    """Each distinct patch once, as {"patches": (40, 40)} (a patch autoencoder's training data)."""

    def __init__(self, patches: Tensor) -> None:
        self.patch = patches

    def __len__(self) -> int:
        return int(self.patch.shape[0])

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {"patches": self.patch[i]}


class CachedWindows(Dataset):
    """Windows served from a :class:`WindowCache`, as WindowDataset samples.

    ``latents`` (U, d), one per distinct patch: samples carry "patch_latents" (T, d) and
    "next_latent" (d,) (models with a frozen patch encoder read them in place of the patches);
    ``with_patches``: "patches" (T, 40, 40) and "next_patch"; ``last_patch_only``: "patches" is the
    patch under p_t repeated T times (a broadcast view, for models that read only ``patches[:, -1]``);
    ``next_patch``: add "next_patch"; ``extra``: more per-window tensors (N, ...) to add (e.g. "ctx")."""

    def __init__(
        self,
        cache: WindowCache,
        *,
        latents: Tensor | None = None,
        with_patches: bool = False,
        last_patch_only: bool = False,
        next_patch: bool = False,
        extra: Mapping[str, Tensor] | None = None,
    ) -> None:
        self.cache, self.latents = cache, latents
        self.with_patches, self.last_only, self.next_patch = with_patches, last_patch_only, next_patch
        self.extra = dict(extra or {})

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        c, t = self.cache, self.cache.history
        s = {k: v[i] for k, v in c.small.items()}
        idx = c.index[i]
        if self.latents is not None:
            s["patch_latents"] = self.latents[idx[:t]]
            s["next_latent"] = self.latents[idx[t]]
        if self.with_patches:
            s["patches"] = c.patches[idx[:t]]
        elif self.last_only:
            s["patches"] = c.patches[idx[t - 1]].expand(t, *c.patches.shape[1:])
        if self.next_patch or self.with_patches:
            s["next_patch"] = c.patches[idx[t]]
        for k, v in self.extra.items():
            s[k] = v[i]
        return s


def cached_rows(path: Path | None, n: int, compute: Callable[[], Tensor]) -> Tensor:
    """A per-window tensor (n, ...): read from ``path`` (safetensors, key "ctx") when it holds one of
    ``n`` rows, else ``compute()``, written to ``path`` (atomically) when a path is given."""
    if path is not None and path.is_file():
        rows = load_file(str(path))["ctx"]
        if rows.shape[0] == n:
            return rows
    rows = compute()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({"ctx": rows.contiguous()}, str(tmp))
    return rows


def ctx_cache_path(
    cache_dir: str | Path | None, backbone_sha256: str, mask_last_action: bool, data_hash: str | None, n: int
) -> Path | None:
    """Where a frozen backbone's ctx over a dataset is cached: keyed by the backbone's weights hash,
    the data, the masking (IKD/BC hide a_t) and the number of windows. None without a cache dir or
    without a data hash (data of unknown identity is never cached)."""
    if cache_dir is None or data_hash is None:
        return None
    key = f"{backbone_sha256}|{data_hash}|{int(mask_last_action)}|{n}"
    return Path(cache_dir) / f"ctx-{hashlib.sha256(key.encode()).hexdigest()[:20]}.safetensors"


def episode_maps(dataset: Any) -> list[Any]:
    """The terrain map of every episode of a WindowDataset (each distinct terrain generated once)."""
    cache: dict[str, Any] = {}
    maps = []
    for ep in dataset.episodes:
        key = json.dumps(ep.terrain, sort_keys=True)
        if key not in cache or ep.terrain.get("embedded"):
            cache[key] = terrain_map(ep)
        maps.append(cache[key])
    return maps
