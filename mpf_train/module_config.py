"""The settings of :class:`mpf_train.module.MPFModule` beyond its parts, in four groups.

The parts stay plain arguments of the module (and top-level keys of ``configs/model/mpf.yaml``):
the predictors ``learned``, ``rh``, ``cv``, the ``fuser``, which predictors are ``fused``, the
number of samples ``num_samples`` (N), the ``optimizer`` and ``scheduler`` factories. The
groups:

==============  =============================================  ==================================
group           fields                                         used by
==============  =============================================  ==================================
``sampling``    ``sample_kwargs``, ``non_iid``, ``max_batch``  MPF and every predictor's ``sample``
``training``    ``train_predictor``, ``grad_clip_value``,      ``training_step`` (train_learned),
                ``noise_seed``                                 ``configure_gradient_clipping``
``evaluation``  ``eval_seed``, ``static_mixture``,             validation / test: the generators,
                ``num_plot_scenes``                            the evaluated rows, the figures
``finetune``    ``train_mode``, ``learned_init``,              ``experiment=finetune_fuser``: the
                ``elbo_weight``, ``train_groups``,             fused loss, what trains, the
                ``scalar_lr``, ``evidence_gradient``           optimiser's groups, the initial weights
==============  =============================================  ==================================

In the Hydra config each group is a node with its own ``_target_`` (``model.finetune.scalar_lr``);
an unknown key in a group is an error naming it, a former top-level key
(``model.scalar_lr``) is named with its new place (:data:`MOVED_KEYS`). A checkpoint records
the settings flat, under their former names, as before (``checkpoint["hyper_parameters"]
["train_mode"]``): :func:`flat_settings`, and :func:`groups_from_flat` back.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

from models import config_groups
from models.config_groups import moved_keys


@dataclass(frozen=True)
class MPFSamplingConfig:
    """How the predictors are sampled (inside MPF and on their own).

    Attributes:
        sample_kwargs: extra ``sample`` arguments per predictor slot (``{"learned": {"mode":
            "z_sample"}}``); ``None``: none.
        non_iid: MPF's handling of samples marked not i.i.d. (``log_weights``, e.g. mode
            ``per_z``): ``"resample"`` (by their weights) or ``"error"``.
        max_batch: MPF calls each predictor on at most this many samples at a time (agents;
            ``None``: all at once).
    """

    sample_kwargs: Optional[Mapping[str, Mapping]] = None
    non_iid: str = "resample"
    max_batch: Optional[int] = 256


@dataclass(frozen=True)
class MPFTrainingConfig:
    """Training the learned predictor on its own loss (``experiment=train_learned``).

    Attributes:
        train_predictor: the predictor slot trained with its own ``loss`` (every other
            parameter is frozen in this mode; ``None`` or an absent slot: nothing trains). Its
            metrics are logged as ``<stage>/<metric>``, the others' as ``<stage>_<row>/<metric>``.
        grad_clip_value: gradients are clipped by this value unless the Trainer sets its own
            clipping (``None`` / 0: no clipping).
        noise_seed: where the training noise (history noise, dropout, feedback draws) comes
            from. ``None``: each process's global RNG (seeded by ``seed``). An int: a generator
            seeded by ``(noise_seed, optimiser step)`` draws it for the whole global batch and
            each process keeps its own rows (:mod:`models.shard`), so a sample's noise does not
            depend on the number of processes: with it, W processes train as one process does
            (the loss's batch statistics are global in either case), up to float rounding.
    """

    train_predictor: Optional[str] = "learned"
    grad_clip_value: Optional[float] = 1.0
    noise_seed: Optional[int] = None


@dataclass(frozen=True)
class MPFEvaluationConfig:
    """Validation and test.

    Attributes:
        eval_seed: evaluation samples come from generators seeded by ``(eval_seed, global batch
            index)``, so a checkpoint's metrics depend neither on what ran before nor on the
            number of processes (``None``: the global RNG).
        static_mixture: also evaluate the fused samples with the belief held at ``b0`` (the
            ``static`` row).
        num_plot_scenes: scenes in the sampled-futures figure (and RH trees) per epoch.
    """

    eval_seed: Optional[int] = 0
    static_mixture: bool = True
    num_plot_scenes: int = 4


@dataclass(frozen=True)
class MPFFinetuneConfig:
    """Fine-tuning end to end through the fuser (``experiment=finetune_fuser``).

    Attributes:
        train_mode: ``"learned"`` (the learned predictor's own loss on sample batches) or
            ``"fused"`` (the fused likelihood on episode windows).
        learned_init: a checkpoint whose learned-predictor weights initialise the module
            (weights only; the learned model's annealing schedules continue from its step).
        elbo_weight: weight of the learned predictor's own loss in the fused mode (0: none;
            its posterior network is then frozen).
        train_groups: what the fused mode trains: any of ``learned``, ``rh``, ``fuser``; the
            others keep their values bit for bit.
        scalar_lr: learning rate of the RH and fuser parameters (``None``: the optimiser's own).
        evidence_gradient: let the fused loss's gradient reach the predictions that the
            performance metric scores (off by default; see :class:`models.fusion.MPF`).
    """

    train_mode: str = "learned"
    learned_init: Optional[str] = None
    elbo_weight: float = 0.1
    train_groups: Sequence[str] = ("learned", "rh", "fuser")
    scalar_lr: Optional[float] = 0.01
    evidence_gradient: bool = False


#: the groups, by the name of the :class:`mpf_train.module.MPFModule` argument taking them
GROUPS: dict[str, type] = {
    "sampling": MPFSamplingConfig,
    "training": MPFTrainingConfig,
    "evaluation": MPFEvaluationConfig,
    "finetune": MPFFinetuneConfig,
}

#: the former top-level arguments (and ``model.`` keys) -> their place in the groups
MOVED_KEYS: dict[str, str] = moved_keys(GROUPS)


def as_group(value: Any, name: str) -> Any:
    """The group ``name`` from ``value``: ``None`` (the defaults), an instance of its class or a
    mapping of its fields (an unknown key is a ``TypeError`` naming it and, for a former
    top-level name, its new place)."""
    return config_groups.as_group(value, name, GROUPS, "MPFModule", MOVED_KEYS)


def flat_settings(**groups: Any) -> dict[str, Any]:
    """Every group's fields under their own (the former top-level) names."""
    return config_groups.flat_settings(GROUPS, **groups)


def groups_from_flat(**flat: Any) -> dict[str, Any]:
    """``{group: config}`` from former top-level settings (``scalar_lr=0.1`` ->
    ``finetune=MPFFinetuneConfig(scalar_lr=0.1)``); other keys (the parts) pass through."""
    return config_groups.groups_from_flat(flat, GROUPS, MOVED_KEYS)


__all__ = ["MPFSamplingConfig", "MPFTrainingConfig", "MPFEvaluationConfig", "MPFFinetuneConfig", "GROUPS", "MOVED_KEYS",
           "as_group", "flat_settings", "groups_from_flat"]
