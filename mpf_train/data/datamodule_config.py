"""The settings of :class:`mpf_train.data.datamodule.MPFDataModule` beyond its data, in four groups.

What the data is stays plain (top-level keys of ``configs/data/*.yaml``): the ``source``, the
store (``store_dir``, ``verify_cache``, ``store``: :class:`mpf_train.data.store.StoreParams`),
the sample layout (``sample``: :class:`mpf_train.data.samples.SampleParams`) and the paths the
source config reads (``data_dir``, ``path``). How it is served:

=================  ===============================================  ============================
group              fields                                           used by
=================  ===============================================  ============================
``loader``         ``batch_size``, ``eval_batch_size``,             every DataLoader (batch
                   ``episodes_per_batch``, ``num_workers``,          sizes, workers, the
                   ``pin_memory``, ``seed``                          training order)
``limits``         ``limit_train_samples``, ``limit_eval_samples``,  ``train_dataloader``,
                   ``limit_eval_episodes``                           ``val/test_dataloader``,
                                                                    ``episode_dataloader``
``episodes``       ``train_windows``, ``windows_per_batch``,         fine-tuning's windows,
                   ``episode_validation``, ``eval_episodes``         episode validation, what MPF
                                                                    rolls over in evaluation
``split_names``    ``train_split``, ``val_split``, ``test_split``    :meth:`MPFDataModule.split`
=================  ===============================================  ============================

In the Hydra config each group is a node with its own ``_target_`` (``data.limits.limit_eval_episodes``;
``split_names`` is not in the shipped files, its defaults serve them: ``+data.split_names.test_split=val``);
an unknown key in a group is an error naming it, a former top-level key (``data.batch_size``) is
named with its new place (:data:`MOVED_KEYS`). The fields keep their former names.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from models import config_groups
from models.config_groups import moved_keys


@dataclass(frozen=True)
class DataLoaderConfig:
    """Batches and loader processes.

    Attributes:
        batch_size: samples per training batch, the global batch (each of ``W`` processes takes
            ``batch_size / W``; a multiple is required).
        eval_batch_size: samples per evaluation batch (sample batches).
        episodes_per_batch: episodes per :class:`models.batch.EpisodeBatch` (evaluation).
        num_workers: DataLoader worker processes (0: assemble in the main process).
        pin_memory: the DataLoaders' ``pin_memory``.
        seed: the training order's seed (a permutation per epoch from ``(seed, epoch)``).
    """

    batch_size: int = 256
    eval_batch_size: int = 256
    episodes_per_batch: int = 16
    num_workers: int = 0
    pin_memory: bool = False
    seed: int = 0


@dataclass(frozen=True)
class DataLimitsConfig:
    """Smaller runs: use only part of a split, evenly spread over it (``None``: all of it).

    Attributes:
        limit_train_samples: training samples.
        limit_eval_samples: validation / test samples (sample batches).
        limit_eval_episodes: episodes MPF is evaluated on (``experiment=evaluate``, episode
            validation).
    """

    limit_train_samples: Optional[int] = None
    limit_eval_samples: Optional[int] = None
    limit_eval_episodes: Optional[int] = None


@dataclass(frozen=True)
class DataEpisodesConfig:
    """Episodes: fine-tuning's windows and what evaluation rolls MPF over.

    Attributes:
        train_windows: train on episode batches of windows of this many steps of the training
            episodes (``windows_per_batch`` each, shuffled) instead of sample batches
            (fine-tuning through the fuser); ``None``: sample batches.
        windows_per_batch: windows per training batch (the global batch, as ``batch_size``).
        episode_validation: validate on episode batches (MPF) instead of sample batches.
        eval_episodes: ``"track"`` (each agent's continuous track: the belief restarts only
            where a track starts) or ``"piece"`` (the store's episodes, cut at
            ``store.max_episode_len`` steps). Fine-tuning windows are cut from the pieces either way.
    """

    train_windows: Optional[int] = None
    windows_per_batch: int = 32
    episode_validation: bool = False
    eval_episodes: str = "track"


@dataclass(frozen=True)
class DataSplitNamesConfig:
    """The store splits that serve the three stages.

    Attributes:
        train_split, val_split, test_split: split names of the store (as the source names them).
    """

    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"


#: the groups, by the name of the :class:`mpf_train.data.datamodule.MPFDataModule` argument taking them
GROUPS: dict[str, type] = {
    "loader": DataLoaderConfig,
    "limits": DataLimitsConfig,
    "episodes": DataEpisodesConfig,
    "split_names": DataSplitNamesConfig,
}

#: the former top-level arguments (and ``data.`` keys) -> their place in the groups
MOVED_KEYS: dict[str, str] = moved_keys(GROUPS)


def as_group(value: Any, name: str) -> Any:
    """The group ``name`` from ``value``: ``None`` (the defaults), an instance of its class or a
    mapping of its fields (an unknown key is a ``TypeError`` naming it and, for a former
    top-level name, its new place)."""
    return config_groups.as_group(value, name, GROUPS, "MPFDataModule", MOVED_KEYS)


def groups_from_flat(**flat: Any) -> dict[str, Any]:
    """``{group: config}`` from former top-level settings (``batch_size=32`` ->
    ``loader=DataLoaderConfig(batch_size=32)``); the other keys (the data) pass through."""
    return config_groups.groups_from_flat(flat, GROUPS, MOVED_KEYS)


__all__ = ["DataLoaderConfig", "DataLimitsConfig", "DataEpisodesConfig", "DataSplitNamesConfig", "GROUPS", "MOVED_KEYS",
           "as_group", "groups_from_flat"]
