"""Driving data: the on-disk dataset format, simulated collection, the training-window loader and
the importer for public VertiEncoder/TAL data. See :mod:`vertiplan.data.format` for the format."""

from vertiplan.data.dataset import (
    GOAL_STEPS,
    WindowDataset,
    compute_stats,
    episode_patches,
    load_stats,
    write_dataset,
)
from vertiplan.data.format import Episode, EpisodeError, load_episode, read_meta, save_episode
from vertiplan.data.importers import import_vertiencoder
from vertiplan.data.policy import TeleopConfig, TeleopPolicy, sample_start_pose

__all__ = [
    "GOAL_STEPS",
    "WindowDataset",
    "compute_stats",
    "episode_patches",
    "load_stats",
    "write_dataset",
    "Episode",
    "EpisodeError",
    "load_episode",
    "read_meta",
    "save_episode",
    "TeleopConfig",
    "TeleopPolicy",
    "sample_start_pose",
    "import_vertiencoder",
]

# (The collector is `vertiplan.data.collect.collect`: the submodule's name, so it is not re-exported here.)
