"""Datasets over the store and the LightningDataModule.

- :class:`SampleDataset`: agent-centric samples; a DataLoader with ``batch_size=B`` hands
  the whole index list to ``__getitems__`` so a batch is assembled in one vectorised call and
  arrives as an :class:`AgentBatch` (shuffled for training, in order for evaluation).
- :class:`EpisodeDataset`: whole episodes in order; batches are :class:`EpisodeBatch`
  ``[B, W]`` (``W`` the longest episode in the batch), for the fuser and the evaluation.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Mapping

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from models.batch import AgentBatch, EpisodeBatch
from mpf_train.data.raw import DataError, Source
from mpf_train.data.samples import SampleAssembler, SampleParams
from mpf_train.data.datamodule_config import (
    MOVED_KEYS, DataEpisodesConfig, DataLimitsConfig, DataLoaderConfig, DataSplitNamesConfig, as_group, groups_from_flat,
)
from mpf_train.data.store import Store, StoreParams, StoreSplit, get_or_build

log = logging.getLogger(__name__)


def _passthrough(batch):
    """DataLoader collate for datasets whose ``__getitems__`` already returns a batch."""
    return batch


class SampleDataset(Dataset):
    """Samples of one split (optionally a subset ``ids`` of the split's sample ids)."""

    def __init__(self, split: StoreSplit, params: SampleParams | None = None, ids: np.ndarray | None = None) -> None:
        self.assembler = SampleAssembler(split, params)
        self.ids = None if ids is None else np.asarray(ids, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.assembler) if self.ids is None else len(self.ids)

    def _ids(self, idx) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        return idx if self.ids is None else self.ids[idx]

    def __getitems__(self, indices) -> AgentBatch:
        return self.assembler.assemble(self._ids(indices))

    def __getitem__(self, index: int) -> AgentBatch:
        return self.assembler.assemble(self._ids([index]))


def episode_windows(episodes: np.ndarray, window: int) -> np.ndarray:
    """Consecutive windows of at most ``window`` steps covering every episode ``[E, 2]``
    ``(first sample, length)`` once: ``[n, 2]`` rows of the same form, in order."""
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    start, length = episodes[:, 0], episodes[:, 1]
    pieces = -(-length // window)  # ceil
    ep = np.repeat(np.arange(len(episodes)), pieces)
    j = np.arange(int(pieces.sum())) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    first = start[ep] + j * window
    return np.stack((first, np.minimum(window, length[ep] - j * window)), -1).astype(np.int64)


class ShardedBatchSampler(Sampler[list[int]]):
    """Evaluation batches of one process: the dataset cut into consecutive global batches of
    ``batch_size`` indices (the last one shorter), process ``rank`` of ``world_size`` taking
    global batches ``rank, rank + world_size, ...`` in order. Every index is served exactly
    once across the processes (no padding, unlike ``DistributedSampler``), and a batch's
    contents do not depend on the number of processes; its global index is
    :func:`global_batch_index` of the local one."""

    def __init__(self, num_items: int, batch_size: int, rank: int = 0, world_size: int = 1) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, world_size = {world_size})")
        self.num_items, self.batch_size, self.rank, self.world_size = int(num_items), int(batch_size), int(rank), int(world_size)

    @property
    def num_global_batches(self) -> int:
        return -(-self.num_items // self.batch_size)

    def __len__(self) -> int:
        return len(range(self.rank, self.num_global_batches, self.world_size))

    def __iter__(self):
        for k in range(self.rank, self.num_global_batches, self.world_size):
            yield list(range(k * self.batch_size, min((k + 1) * self.batch_size, self.num_items)))


class EpochSampler(Sampler[int]):
    """The training order: a permutation of ``num_items`` per epoch from a generator seeded by
    ``(seed, epoch)`` (epoch 0: ``seed`` itself, the order of ``RandomSampler`` with a
    generator seeded by ``seed``); across processes each takes every ``world_size``-th item of
    it (truncated to a multiple of ``world_size``). ``set_epoch`` (called by the Trainer) picks
    the epoch; ``start_at(epoch, n)`` makes the next pass start after the first ``n`` items of
    that epoch's share, so a run resumed mid-epoch sees exactly the batches it had not yet
    seen."""

    def __init__(self, num_items: int, seed: int = 0, rank: int = 0, world_size: int = 1) -> None:
        self.num_items, self.seed, self.rank, self.world_size = int(num_items), int(seed), int(rank), int(world_size)
        self.epoch = 0
        self._skip = 0

    def set_epoch(self, epoch: int) -> None:
        if int(epoch) != self.epoch:
            self._skip = 0  # a skip applies to the epoch it was set for only
        self.epoch = int(epoch)

    def start_at(self, epoch: int, items: int) -> None:
        self.epoch, self._skip = int(epoch), int(items)

    def _order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed + 1_000_003 * self.epoch)
        perm = torch.randperm(self.num_items, generator=g)
        usable = self.num_items - self.num_items % self.world_size
        return perm[:usable][self.rank :: self.world_size].tolist()

    def __len__(self) -> int:  # the whole epoch's share, also when resuming (the Trainer's batch count goes on)
        return self.num_items // self.world_size

    def __iter__(self):
        order = self._order()[self._skip :]
        self._skip = 0
        return iter(order)


def global_batch_index(local_index: int, rank: int = 0, world_size: int = 1) -> int:
    """The global index of the ``local_index``-th batch that :class:`ShardedBatchSampler`
    gives process ``rank`` (the evaluation seeds come from it, so they do not depend on the
    number of processes)."""
    return int(local_index) * int(world_size) + int(rank)


def track_rows(samples: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """``[R, 2]`` ``(first sample, length)`` of the agents' continuous tracks: the store's
    episodes (``[E, 2]``, cut at ``max_episode_len``) joined wherever the next one continues the
    previous (the same recording and agent, the next time step). ``samples [S, 3]`` are the
    split's ``(recording, agent, t)``."""
    ep = np.asarray(episodes, dtype=np.int64)
    if len(ep) == 0:
        return ep.reshape(0, 2)
    s = np.asarray(samples, dtype=np.int64)
    first, last = s[ep[:, 0]], s[ep[:, 0] + ep[:, 1] - 1]
    cont = np.zeros(len(ep), dtype=bool)
    cont[1:] = ((ep[1:, 0] == ep[:-1, 0] + ep[:-1, 1]) & (first[1:, 0] == last[:-1, 0]) & (first[1:, 1] == last[:-1, 1])
                & (first[1:, 2] == last[:-1, 2] + 1))
    track = np.cumsum(~cont) - 1
    starts = np.flatnonzero(~cont)
    return np.stack((ep[starts, 0], np.bincount(track, weights=ep[:, 1]).astype(np.int64)), -1)


class EpisodeDataset(Dataset):
    """Episodes of one split (optionally a subset ``ids`` of the split's episode ids), each a
    run of consecutive samples of one agent; every sample of the split is in exactly one.
    ``rows [n, 2]`` (``(first sample, length)``, e.g. :func:`episode_windows`) replaces the
    split's episodes (fine-tuning trains on windows of them)."""

    def __init__(self, split: StoreSplit, params: SampleParams | None = None, ids: np.ndarray | None = None,
                 rows: np.ndarray | None = None) -> None:
        self.assembler = SampleAssembler(split, params)
        self.split = split
        self.ids = None if ids is None else np.asarray(ids, dtype=np.int64)
        self.rows = None if rows is None else np.asarray(rows, dtype=np.int64)

    def __len__(self) -> int:
        n = self.split.num_episodes if self.rows is None else len(self.rows)
        return n if self.ids is None else len(self.ids)

    def __getitems__(self, indices) -> EpisodeBatch:
        ep = np.asarray(indices, dtype=np.int64)
        ep = ep if self.ids is None else self.ids[ep]
        rows = (self.split["episodes"] if self.rows is None else self.rows)[ep]
        start, length = rows[:, 0], rows[:, 1]
        W = int(length.max())
        step = np.arange(W)
        mask = step[None] < length[:, None]
        # the valid samples are assembled once; a padded step repeats its episode's last sample
        offset = np.concatenate(([0], np.cumsum(length)[:-1]))
        compact = self.assembler.assemble((start[:, None] + step[None])[mask])
        pos = offset[:, None] + np.minimum(step[None], length[:, None] - 1)
        samples = compact.index(torch.from_numpy(pos))
        return EpisodeBatch(samples=samples, mask=torch.from_numpy(mask), episode=torch.from_numpy(ep))

    def __getitem__(self, index: int) -> EpisodeBatch:
        return self.__getitems__([index])


class MPFDataModule(L.LightningDataModule):
    """Builds (or reuses) the store of ``source`` and serves samples and episodes.

    Args (the data):
        source: a data source (``mpf_train.data.raw.Source``), e.g. ``SumoSource``.
        store_dir: folder of cached stores.
        store: :class:`StoreParams` keyword arguments (history, horizon, lanes, episodes).
        sample: :class:`SampleParams` keyword arguments (neighbours, lanes per sample).
        verify_cache: check every file's CRC32 when opening a cached store.
        data_dir, path: where a real dataset / a user's files live; only read by the source
            config (``${data.data_dir}``), accepted here so the data configs can name them.

    Args (how it is served, in groups of :mod:`mpf_train.data.datamodule_config`, each a
    dataclass, a mapping of its fields or ``None`` for its defaults; every field documented there):
        loader: :class:`DataLoaderConfig` (``batch_size``, ``eval_batch_size``,
            ``episodes_per_batch``, ``num_workers``, ``pin_memory``, ``seed``).
        limits: :class:`DataLimitsConfig` (``limit_train_samples``, ``limit_eval_samples``,
            ``limit_eval_episodes``: only n, evenly spread).
        episodes: :class:`DataEpisodesConfig` (``train_windows``, ``windows_per_batch``,
            ``episode_validation``, ``eval_episodes``: ``"track"`` or ``"piece"``).
        split_names: :class:`DataSplitNamesConfig` (``train_split``, ``val_split``, ``test_split``).

    Every field is also a plain attribute of the module (``dm.batch_size``,
    ``dm.limit_eval_episodes``); :meth:`from_flat` takes the former flat keyword arguments.
    """

    #: the former top-level arguments (and ``data.`` keys) -> their group (the config check names it)
    MOVED_KEYS = MOVED_KEYS

    def __init__(
        self,
        source: Source,
        store_dir: str = "data/store",
        store: dict | None = None,
        sample: dict | None = None,
        verify_cache: bool = True,
        loader: DataLoaderConfig | Mapping | None = None,
        limits: DataLimitsConfig | Mapping | None = None,
        episodes: DataEpisodesConfig | Mapping | None = None,
        split_names: DataSplitNamesConfig | Mapping | None = None,
        data_dir: str | None = None,
        path: str | None = None,
    ) -> None:
        super().__init__()
        self.source = source
        self.store_dir = Path(store_dir)
        self.store_params = StoreParams(**(store or {}))
        self.sample_params = SampleParams(**(sample or {}))
        self.verify_cache = verify_cache
        self.loader_config, self.limits_config = as_group(loader, "loader"), as_group(limits, "limits")
        self.episodes_config, self.split_names_config = as_group(episodes, "episodes"), as_group(split_names, "split_names")
        if self.episodes_config.eval_episodes not in ("track", "piece"):
            raise ValueError(f"data.episodes.eval_episodes must be 'track' or 'piece', got {self.episodes_config.eval_episodes!r}")
        for group in (self.loader_config, self.limits_config, self.episodes_config):  # the attributes the methods read
            for f in dataclasses.fields(group):
                setattr(self, f.name, getattr(group, f.name))
        names = self.split_names_config
        self.split_names = {"train": names.train_split, "val": names.val_split, "test": names.test_split}
        self.episode_test: str | None = None
        self.store: Store | None = None
        self._verified = False
        self._check_split_gaps()

    @classmethod
    def from_flat(cls, source: Source, **kwargs) -> "MPFDataModule":
        """The DataModule of the former flat keyword arguments (``MPFDataModule.from_flat(source,
        batch_size=32, limit_eval_episodes=8)``; :data:`MOVED_KEYS` says where each went)."""
        return cls(source, **groups_from_flat(**kwargs))

    def _check_split_gaps(self) -> None:
        """Sources that cut splits from one timeline (``splits`` windows in s, ``dt``): windows
        closer than history + future steps would let a sample of one split see frames of the
        next, so they are an error (naming the two splits and both numbers)."""
        windows = getattr(self.source, "splits", None)
        dt = getattr(self.source, "dt", None)
        if not isinstance(windows, dict) or not dt or not all(
                isinstance(v, (list, tuple)) and len(v) == 2 for v in windows.values()):
            return
        need = (self.store_params.history_steps + self.store_params.horizon) * float(dt)
        spans = sorted((float(v[0]), float(v[1]), k) for k, v in windows.items())
        for (_, a1, a), (b0, _, b) in zip(spans, spans[1:]):
            if b0 - a1 < need - 1e-9:
                raise DataError(f"the {a!r} and {b!r} split windows are {b0 - a1:g} s apart, less than history + future = "
                                f"({self.store_params.history_steps} + {self.store_params.horizon}) x {float(dt):g} s = {need:g} s: "
                                "move them apart (data.source.splits)")

    # ------------------------------------------------------------------ store
    def prepare_data(self) -> None:
        """Build the store, or open the cached one and check its checksums (``verify_cache``).
        Under a Trainer this runs once per node (local rank 0) before any rank's ``setup``; a
        store this module has already checked (an earlier ``prepare_data`` or ``setup``, e.g. the
        pipeline's second Trainer) is not read again."""
        if self.store is not None and self._verified:
            return
        self.store = get_or_build(self.source, self.store_dir, self.store_params, verify=self.verify_cache)
        self._verified = True

    def setup(self, stage: str | None = None) -> None:
        """Open the store. Its checksums are checked here only when ``prepare_data`` has not
        checked them: not in this process and not (under a Trainer, which runs ``prepare_data``
        on each node's rank 0 first) by this node's rank 0. Shapes and the manifest are always
        checked."""
        if self.store is None:
            trainer = getattr(self, "trainer", None)
            verify = self.verify_cache and not (self._verified or trainer is not None)
            self.store = get_or_build(self.source, self.store_dir, self.store_params, verify=verify)
            self._verified = self._verified or verify

    def open_store(self) -> None:
        """Open the store to read its manifest (its splits) before a Trainer exists, without
        reading every file's bytes: the checksums are left to ``prepare_data`` (each node's rank 0
        under the Trainer that follows) or to a later ``setup``."""
        if self.store is None:
            self.store = get_or_build(self.source, self.store_dir, self.store_params, verify=False)

    def _process(self) -> tuple[int, int]:
        """``(rank, world size)`` of this process under the attached Trainer (``(0, 1)`` without)."""
        trainer = getattr(self, "trainer", None)
        return (int(trainer.global_rank), int(trainer.world_size)) if trainer is not None else (0, 1)

    def split(self, which: str) -> StoreSplit:
        """The store split serving ``which`` (``train``/``val``/``test`` or a split name); a
        split the store does not have is a :class:`DataError` naming the ones it has."""
        self.setup()
        name = self.split_names.get(which, which)
        if name not in self.store.split_names:
            hint = f" (data.split_names.{which}_split)" if which in self.split_names else ""
            raise DataError(f"the store {self.store.path} has no split {name!r}{hint}; it has {self.store.split_names}: "
                            "define it in the data source (its splits / desired_data) or choose one of those")
        return self.store.split(name)

    def _nonempty(self, ds: Dataset, which: str, what: str = "samples") -> Dataset:
        """``ds``, or a :class:`DataError` when the split has nothing to serve (like the train split)."""
        if len(ds) == 0:
            raise DataError(
                f"the {self.split_names.get(which, which)!r} split ({which}) of {self.store.path} has no {what}: its tracks are "
                f"shorter than {self.store_params.min_history_steps} history + {self.store_params.horizon} future steps, or it "
                "has no recordings long enough; enlarge it in the data source or point data.split_names."
                f"{which}_split at another split")
        return ds

    def stats(self) -> dict[str, dict]:
        self.setup()
        return self.store.stats()

    # ------------------------------------------------------------------ datasets
    def sample_dataset(self, which: str, limit: int | None = None) -> SampleDataset:
        split = self.split(which)
        # a limit takes samples evenly spread over the split (the index is sorted by agent)
        ids = None if limit is None or limit >= split.num_samples else np.linspace(0, split.num_samples - 1, num=limit).astype(np.int64)
        return SampleDataset(split, self.sample_params, ids)

    def episode_dataset(self, which: str, limit: int | None = None) -> EpisodeDataset:
        """The split's evaluation episodes (``eval_episodes``: whole tracks or the store's
        pieces); ``limit`` takes that many, evenly spread."""
        split = self.split(which)
        rows = track_rows(split["samples"], split["episodes"]) if self.eval_episodes == "track" else None
        n = split.num_episodes if rows is None else len(rows)
        ids = None if limit is None or limit >= n else np.linspace(0, n - 1, num=limit).astype(np.int64)
        return EpisodeDataset(split, self.sample_params, ids, rows=rows)

    def _loader(self, dataset: Dataset, batch_size: int, shuffle: bool) -> DataLoader:
        """Training (``shuffle``): :class:`EpochSampler` (a seeded order per epoch, each process
        its share, resumed mid-epoch where the checkpoint stopped), incomplete last batch dropped;
        ``batch_size`` is the global batch: each of ``W`` processes takes ``batch_size / W`` (a
        multiple is required), so that the processes' batch ``k`` together is the one-process
        batch ``k``. Evaluation:
        :class:`ShardedBatchSampler` (in order; across processes every item exactly once).
        The Trainers of ``mpf_train.run`` keep these samplers (``use_distributed_sampler=False``)."""
        rank, world = self._process()
        common = dict(collate_fn=_passthrough, num_workers=self.num_workers, pin_memory=self.pin_memory,
                      persistent_workers=self.num_workers > 0)
        if not shuffle:
            sampler = ShardedBatchSampler(len(dataset), batch_size, rank, world)
            if world > 1 and sampler.num_global_batches < world:
                # a process without a batch would never join the metrics' end-of-epoch reduction
                raise DataError(f"{len(dataset)} evaluation items make {sampler.num_global_batches} batches of {batch_size}, "
                                f"fewer than the {world} processes: lower data.loader.eval_batch_size / data.loader.episodes_per_batch "
                                "or use fewer devices")
            return DataLoader(dataset, batch_sampler=sampler, **common)
        if batch_size % world:
            raise DataError(f"the training batch of {batch_size} (data.loader.batch_size / data.episodes.windows_per_batch: the global batch) "
                            f"is not a multiple of the {world} processes")
        batch_size //= world  # each process its share of every global batch (EpochSampler: every world-th item)
        sampler = EpochSampler(len(dataset), self.seed, rank, world)
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.fit_loop.restarting:  # resumed from a checkpoint saved mid-epoch
            done = int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)
            sampler.start_at(trainer.current_epoch, done * batch_size)
        # its own generator: creating the iterator (each epoch, and on resuming) then draws the
        # workers' base seed from it, not from the global RNG that the training noise uses
        loader_rng = torch.Generator().manual_seed(self.seed + 1)
        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, drop_last=True, generator=loader_rng, **common)

    def window_dataset(self, which: str = "train") -> EpisodeDataset:
        split = self.split(which)
        return EpisodeDataset(split, self.sample_params, rows=episode_windows(split["episodes"], int(self.train_windows)))

    def train_dataloader(self) -> DataLoader:
        if self.train_windows:
            ds = self.window_dataset("train")
            if len(ds) == 0:
                raise DataError(f"the {self.split_names['train']!r} split of {self.store.path} has no episodes")
            return self._loader(ds, min(self.windows_per_batch, len(ds)), shuffle=True)
        ds = self.sample_dataset("train", self.limit_train_samples)
        if len(ds) == 0:
            raise DataError(
                f"the {self.split_names['train']!r} split of {self.store.path} has no samples: its tracks are shorter than "
                f"{self.store_params.min_history_steps} history + {self.store_params.horizon} future steps"
            )
        return self._loader(ds, min(self.batch_size, len(ds)), shuffle=True)

    def val_dataloader(self) -> DataLoader:
        if self.episode_validation:
            return self.episode_dataloader("val")
        ds = self._nonempty(self.sample_dataset("val", self.limit_eval_samples), "val")
        return self._loader(ds, self.eval_batch_size, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        """Sample batches of the test split, or, when ``episode_test`` names a split (set by
        ``experiment=evaluate``), that split's episodes for MPF."""
        if self.episode_test is not None:
            return self.episode_dataloader(self.episode_test)
        ds = self._nonempty(self.sample_dataset("test", self.limit_eval_samples), "test")
        return self._loader(ds, self.eval_batch_size, shuffle=False)

    def episode_dataloader(self, which: str = "val") -> DataLoader:
        """Episodes of ``which`` in order, ``episodes_per_batch`` per :class:`EpisodeBatch`."""
        ds = self.episode_dataset(which, self.limit_eval_episodes)
        if len(ds) == 0:
            raise DataError(f"the {self.split_names.get(which, which)!r} split of {self.store.path} has no episodes to evaluate")
        return self._loader(ds, self.episodes_per_batch, shuffle=False)
