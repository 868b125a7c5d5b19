"""Test helper: a dataset wrapper that adds TAL's inputs to each window sample (the library computes
them for a whole training set at once, in vertiplan.models.stages.tal_tensors)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from vertiplan.models.tal import TALConfig, tal_inputs
from vertiplan.types import ElevationMap


class TALWindows(torch.utils.data.Dataset):
    """Adds "tal_window" and "tal_offset" to each sample of ``base`` (a WindowDataset or any dataset
    of dict samples with absolute "poses" (20, 6)).

    ``map_of(index)`` returns sample ``index``'s terrain; when None, ``base`` must be a
    :class:`vertiplan.data.WindowDataset` and the map comes from the sample's "episode"
    (:func:`window_dataset_map_of`)."""

    def __init__(
        self, base: Any, map_of: Callable[[int], ElevationMap] | None = None, config: TALConfig | None = None
    ) -> None:
        self.base, self.config = base, config or TALConfig()
        self.map_of = map_of
        self._episode_map = window_dataset_map_of(base) if map_of is None else None

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, Any]:
        sample = dict(self.base[index])
        pose = torch.as_tensor(sample["poses"], dtype=torch.float32)[-1]
        if self.map_of is not None:
            m = self.map_of(index)
        else:
            if "episode" not in sample:
                raise ValueError("TALWindows without map_of needs samples with an 'episode' index")
            m = self._episode_map(int(sample["episode"]))
        window, offset = tal_inputs(m, pose, self.config)
        sample["tal_window"], sample["tal_offset"] = window, offset
        return sample


def window_dataset_map_of(ds: Any) -> Callable[[int], ElevationMap]:
    """``episode index -> ElevationMap`` for a :class:`vertiplan.data.WindowDataset` (maps regenerated
    from each episode's terrain reference once, then kept)."""
    from vertiplan.data.format import terrain_map

    if not hasattr(ds, "episodes"):
        raise ValueError(f"{type(ds).__name__} has no .episodes; pass map_of to TALWindows")
    cache: dict[int, ElevationMap] = {}

    def episode_map(e: int) -> ElevationMap:
        if e not in cache:
            m = terrain_map(ds.episodes[e])
            if m is None:
                raise ValueError(f"episode {e} of {ds!r} embeds only patches: TAL needs its map")
            cache[e] = m
        return cache[e]

    return episode_map
