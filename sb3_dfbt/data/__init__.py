"""Offline data: collection into Minari datasets, reading them, and windows over episodes."""

from sb3_dfbt.data.collect import (
    EpisodeRecorder,
    MixedDataset,
    collect_mixed,
    collect_policy,
    collect_random,
    train_sac_and_record,
)
from sb3_dfbt.data.episodes import Episode, split_episodes, split_train_val_test
from sb3_dfbt.data.minari_io import datasets_root, load_episodes, write_minari_dataset
from sb3_dfbt.data.windows import NormStats, WindowDataset

__all__ = [
    "Episode",
    "EpisodeRecorder",
    "MixedDataset",
    "NormStats",
    "WindowDataset",
    "collect_mixed",
    "collect_policy",
    "collect_random",
    "datasets_root",
    "load_episodes",
    "split_episodes",
    "split_train_val_test",
    "train_sac_and_record",
    "write_minari_dataset",
]
