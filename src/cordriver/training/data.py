"""The Lightning data module of stage 1: feature caches, scene-level splits, loaders.

The data is given as inputs (ScenarioNet files / folders / globs, ``synthetic:N[:SEED]``, or
in-memory scenes); :meth:`PlannerDataModule.prepare_data` builds their feature cache
(:func:`cordriver.model.data.build_cache`) once, on the first process of each node, into
``cache_root/features-<key>``, so that runs with the same data and feature config share it and
runs with other data never collide. :meth:`PlannerDataModule.setup` opens it (memory-mapped)
on every process and splits it by scene:

* ``val_data`` given: all of ``data`` trains, ``val_data`` validates (its own cache);
* otherwise, when every scene is a nuScenes scene name of an official split and both the
  official ``train`` and ``val`` sets are non-empty: the official split;
* otherwise a seeded scene-level split (:func:`cordriver.model.data.split_scenes`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader

from cordriver.errors import InputError
from cordriver.model.config import FEATURES_DEFAULT, NOISE_OFF, FeatureConfig, PerceptionNoise
from cordriver.model.data import (
    CorridorSource,
    FeatureDataset,
    build_cache,
    cache_key,
    nuscenes_official_split,
    resolve_inputs,
    split_indices,
    split_scenes,
)

logger = logging.getLogger(__name__)


def cache_folder(
    inputs: Sequence,
    cache_root: str | os.PathLike,
    config: FeatureConfig,
    noise: PerceptionNoise = NOISE_OFF,
    corridors: CorridorSource | None = None,
) -> Path:
    """``cache_root/features-<first 16 hex digits of the cache key>`` for these inputs."""
    corridors = corridors if corridors is not None else CorridorSource()
    jobs = resolve_inputs(list(inputs))
    if not jobs:
        raise InputError("no data inputs")
    key = cache_key([j.identity for j in jobs], config, noise, corridors.identity(), False)
    return Path(cache_root) / f"features-{key[:16]}"


class PlannerDataModule(pl.LightningDataModule):
    """Feature caches and scene-level train / val / test splits for stage-1 training.

    Args:
        data: the inputs (see :func:`cordriver.model.data.resolve_inputs`).
        cache_root: folder for the feature caches.
        feature_config: feature sizes and ranges.
        corridors: where the corridor targets come from (an annotation file, computed, none).
        val_data: separate validation inputs (then ``data`` is not split).
        noise: perception noise on the inputs.
        batch_size: samples per step (per process under DDP).
        val_fraction, test_fraction: scene fractions of the seeded split.
        split_seed: seed of the seeded split.
        seed: seed of the training shuffle.
        num_workers: DataLoader workers.
        build_workers: processes that build the cache.
        require_corridors: fail in :meth:`setup` when the training set has no corridor target
            (a preset with corridor losses and no annotations).
        progress: passed to :func:`~cordriver.model.data.build_cache`.
        command_balance: ``TrainConfig.command_balance`` of the training loader (0: plain shuffle).
    """

    def __init__(
        self,
        data: Sequence,
        cache_root: str | os.PathLike,
        feature_config: FeatureConfig = FEATURES_DEFAULT,
        corridors: CorridorSource | None = None,
        *,
        val_data: Sequence | None = None,
        noise: PerceptionNoise = NOISE_OFF,
        batch_size: int = 64,
        val_fraction: float = 0.1,
        test_fraction: float = 0.0,
        split_seed: int = 0,
        seed: int = 0,
        num_workers: int = 0,
        build_workers: int = 1,
        require_corridors: bool = False,
        progress=None,
        command_balance: float = 0.0,
    ) -> None:
        super().__init__()
        if not data:
            raise InputError("PlannerDataModule: no data inputs")
        if batch_size < 1:
            raise InputError(f"PlannerDataModule: batch_size must be >= 1, got {batch_size}")
        self.data = list(data)
        self.val_data = list(val_data) if val_data else None
        self.cache_root = Path(cache_root)
        self.feature_config = feature_config
        self.corridors = corridors if corridors is not None else CorridorSource()
        self.noise = noise
        self.batch_size = batch_size
        self.val_fraction, self.test_fraction = val_fraction, test_fraction
        self.split_seed, self.seed = split_seed, seed
        self.num_workers, self.build_workers = num_workers, build_workers
        self.require_corridors = require_corridors
        self.command_balance = float(command_balance)
        self.progress = progress
        self.train_set: FeatureDataset | None = None
        self.val_set: FeatureDataset | None = None
        self.test_set: FeatureDataset | None = None
        self.split_info: dict = {}
        self.build_summaries: list = []

    def has_validation(self) -> bool:
        """Whether :meth:`setup` will find a validation set (known before any cache is built)."""
        if self.val_data:
            return True
        if self.val_fraction <= 0:
            return False
        num_scenes = len(resolve_inputs(self.data))
        return num_scenes >= 2 + (self.test_fraction > 0)

    # -- caches ----------------------------------------------------------------------------
    def _folder(self, inputs: Sequence) -> Path:
        return cache_folder(inputs, self.cache_root, self.feature_config, self.noise, self.corridors)

    def prepare_data(self) -> None:
        """Build the feature cache(s); Lightning calls this on one process per node."""
        for inputs in [self.data] + ([self.val_data] if self.val_data else []):
            summary = build_cache(
                inputs,
                self._folder(inputs),
                self.feature_config,
                noise=self.noise,
                corridors=self.corridors,
                workers=self.build_workers,
                progress=self.progress,
            )
            self.build_summaries.append(summary)
            for report in summary.failed:
                logger.warning("skipped %s: %s", report.input, report.error)

    def setup(self, stage: str | None = None) -> None:
        """Open the caches and split them by scene (see the module docstring)."""
        if self.train_set is not None:
            return
        full = FeatureDataset(self._folder(self.data))
        if self.val_data:
            self.train_set, self.val_set = full, FeatureDataset(self._folder(self.val_data))
            self.split_info = {
                "method": "val_data",
                "train": sorted(set(full.scene_ids())),
                "val": sorted(set(self.val_set.scene_ids())),
                "test": [],
            }
        else:
            scene_ids = sorted(set(full.scene_ids()))
            official = nuscenes_official_split(scene_ids)
            if (
                sum(len(v) for v in official.values()) == len(scene_ids)
                and official["train"]
                and official["val"]
                and self.val_fraction > 0
            ):
                splits, method = official, "nuscenes_official"
            else:
                train_fraction = 1.0 - self.val_fraction - self.test_fraction
                splits = split_scenes(
                    scene_ids, (train_fraction, self.val_fraction, self.test_fraction), self.split_seed
                )
                method = f"seeded(seed={self.split_seed})"
            idx = split_indices(full, splits)
            self.train_set = full.subset(idx["train"])
            self.val_set = full.subset(idx["val"]) if len(idx["val"]) else None
            self.test_set = full.subset(idx["test"]) if len(idx.get("test", [])) else None
            self.split_info = {"method": method} | {k: list(v) for k, v in splits.items()}
        if len(self.train_set) == 0:
            raise InputError(f"PlannerDataModule: the training split is empty ({self.split_info})")
        if self.require_corridors and not bool(np.asarray(self.train_set.arrays["corridor_valid"]).any()):
            raise InputError(
                "the preset trains the corridor head but the training data has no corridor targets: "
                "pass --annotations FILE (cordriver annotate) or compute them on the fly"
            )
        logger.info(
            "split %s: %d train / %d val / %d test samples",
            self.split_info["method"],
            len(self.train_set),
            len(self.val_set) if self.val_set is not None else 0,
            len(self.test_set) if self.test_set is not None else 0,
        )

    # -- loaders ---------------------------------------------------------------------------
    def _loader(self, dataset: FeatureDataset, shuffle: bool, balance: float = 0.0) -> DataLoader:
        generator = torch.Generator().manual_seed(self.seed) if shuffle else None
        sampler = None
        if shuffle and balance > 0:
            weights = command_weights(np.asarray(dataset.arrays["command"])[dataset.indices], balance)
            sampler = torch.utils.data.WeightedRandomSampler(
                torch.from_numpy(weights), len(dataset), replacement=True, generator=generator
            )
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle and sampler is None,
            sampler=sampler,
            collate_fn=FeatureDataset.collate,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            generator=generator if sampler is None else None,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True, balance=self.command_balance)

    def val_dataloader(self) -> DataLoader | list:
        return [] if self.val_set is None else self._loader(self.val_set, shuffle=False)

    def test_dataloader(self) -> DataLoader | list:
        return [] if self.test_set is None else self._loader(self.test_set, shuffle=False)


def command_weights(command: np.ndarray, balance: float) -> np.ndarray:
    """Per-sample draw probabilities of command-balanced sampling (``TrainConfig.command_balance``).

    Args:
        command: ``(S,)`` logged command of each training sample.
        balance: ``beta`` in [0, 1]; a sample of a command with ``n_c`` samples gets weight
            ``n_c ** -beta`` (0: uniform; 1: every present command has the same total share).

    Returns:
        ``(S,)`` float64 probabilities summing to 1.
    """
    if not 0.0 <= balance <= 1.0:
        raise InputError(f"command_weights: balance must be in [0, 1], got {balance}")
    command = np.asarray(command, np.int64)
    if command.size == 0:
        return np.zeros(0)
    _, inverse, counts = np.unique(command, return_inverse=True, return_counts=True)
    w = counts[inverse].astype(np.float64) ** -balance
    return w / w.sum()


__all__ = ["PlannerDataModule", "cache_folder", "command_weights"]
