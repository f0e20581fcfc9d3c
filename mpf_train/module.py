"""``MPFModule``: the one LightningModule of the project.

It holds the learned predictor, the rule-hierarchy (RH) predictor, optionally the
constant-velocity predictor, and the fuser, all plain ``nn.Module`` s from ``models/``, and MPF
(:class:`models.fusion.MPF`) built from them. What a run does with it is the mode:

- ``experiment=train_learned``: ``training_step`` is the learned predictor's own loss on sample
  batches (:class:`models.batch.AgentBatch`); validation samples every predictor on the same
  batches (N = ``num_samples``);
- ``experiment=evaluate``: ``test_step`` on :class:`models.batch.EpisodeBatch` rolls MPF over
  whole episodes (the belief carried from step to step, Algorithm 1) and evaluates every
  predictor, the static mixture (belief held at ``b0``) and MPF on the same samples, keeping
  the per-scene values for the paper's tables (:mod:`mpf_train.report`);
- ``experiment=finetune_fuser`` (``train_mode="fused"``): ``training_step`` on episode windows
  ``[B, W]`` backpropagates the negative log-likelihood of the ground-truth futures under the
  fused mixture, ``-log sum_m b_m p_m(y)`` (each predictor's own density, the belief carried
  over the window from ``b0`` and differentiable in the one-step performance metric), plus
  ``elbo_weight`` times the learned predictor's own loss, into the groups of ``train_groups``
  (the learned predictor; the RH temperature, importance weight, rule scales and density
  spread; the fuser's eta, gamma and scale of Gamma); validation rolls MPF over episodes.

Logged names: ``<stage>/<metric>`` for the trained predictor (``train_predictor``, the learned
one), ``<stage>_<row>/<metric>`` for the others (``val_rh/minADE``, ``test_mpf/ADE``,
``test_static/FDE``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from torch import nn

from models.batch import AgentBatch, EpisodeBatch, Prediction
from models.shard import BatchShard
from models.fusion import MPF, Fuser, compact_episodes, sync_clock
from mpf_train.data.datamodule import global_batch_index
from mpf_train.metrics import ADE, FDE, MinADE, MinFDE, SCENE_METRICS, displacement_errors
from mpf_train.module_config import (
    MOVED_KEYS, MPFEvaluationConfig, MPFFinetuneConfig, MPFSamplingConfig, MPFTrainingConfig, as_group, flat_settings,
    groups_from_flat,
)
from mpf_train.plots import plot_predictions

METRICS = {"ADE": ADE, "FDE": FDE, "minADE": MinADE, "minFDE": MinFDE}
PREDICTOR_NAMES = ("learned", "rh", "cv")
STATIC, FUSED = "static", "mpf"


def _metric_dict() -> nn.ModuleDict:
    return nn.ModuleDict({name: cls() for name, cls in METRICS.items()})


class MPFModule(L.LightningModule):
    """The learned, RH and constant-velocity predictors and the fuser (see the module doc).

    Args (the parts):
        learned, rh, cv: the predictors (``None`` leaves one out; evaluation without a learned
            predictor needs no checkpoint).
        fuser: the :class:`models.fusion.Fuser`, or a factory ``num_predictors -> Fuser`` (the
            hydra config is a ``_partial_``); MPF fuses the predictors named in ``fused`` (at
            least two, in the order of the fuser's belief; default: learned and RH).
        num_samples: N, per predictor and for the fused prediction.
        optimizer / scheduler: hydra ``_partial_`` factories (params -> Optimizer, optimizer ->
            LRScheduler stepped after every optimiser step).

    Args (the settings, in groups of :mod:`mpf_train.module_config`, each a dataclass, a
    mapping of its fields or ``None`` for its defaults; every field documented there):
        sampling: :class:`MPFSamplingConfig` (``sample_kwargs``, ``non_iid``, ``max_batch``).
        training: :class:`MPFTrainingConfig` (``train_predictor``, ``grad_clip_value``).
        evaluation: :class:`MPFEvaluationConfig` (``eval_seed``, ``static_mixture``,
            ``num_plot_scenes``).
        finetune: :class:`MPFFinetuneConfig` (``train_mode``, ``learned_init``, ``elbo_weight``,
            ``train_groups``, ``scalar_lr``, ``evidence_gradient``).

    ``self.hparams`` (and so a checkpoint's ``hyper_parameters``) holds ``fused``,
    ``num_samples`` and every group's fields flat, under the names they had as arguments
    before the groups (``hparams.eval_seed``, ``hparams["train_mode"]``); :meth:`from_flat`
    builds the module from those names.
    """

    #: the former top-level arguments (and ``model.`` keys) -> their group (the config check names it)
    MOVED_KEYS = MOVED_KEYS

    def __init__(
        self,
        learned: nn.Module | None = None,
        rh: nn.Module | None = None,
        cv: nn.Module | None = None,
        fuser: Fuser | Callable[..., Fuser] | None = None,
        fused: Sequence[str] | None = None,
        num_samples: int = 20,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        sampling: MPFSamplingConfig | Mapping | None = None,
        training: MPFTrainingConfig | Mapping | None = None,
        evaluation: MPFEvaluationConfig | Mapping | None = None,
        finetune: MPFFinetuneConfig | Mapping | None = None,
    ):
        super().__init__()
        self.sampling_config, self.training_config = as_group(sampling, "sampling"), as_group(training, "training")
        self.evaluation_config, self.finetune_config = as_group(evaluation, "evaluation"), as_group(finetune, "finetune")
        # the settings flat, as before the groups; modules and the optimiser / scheduler partials stay
        # out of the checkpoint's hparams: they live in the hydra config, and pickled callables would
        # make `last.ckpt` unloadable with torch.load(weights_only=True)
        flat = {"fused": fused, "num_samples": num_samples,
                **flat_settings(sampling=self.sampling_config, training=self.training_config,
                                evaluation=self.evaluation_config, finetune=self.finetune_config)}
        for key in ("fused", "sample_kwargs"):  # plain containers: checkpoints load with weights_only=True
            if flat[key] is not None:
                flat[key] = _plain(flat[key])
        self.save_hyperparameters(flat)
        available = {n: p for n, p in zip(PREDICTOR_NAMES, (learned, rh, cv)) if p is not None}
        self._build_fusion(available, fuser, fused)
        self._set_modes(available)
        self.register_buffer("learned_step_offset", torch.zeros((), dtype=torch.long))
        if self.finetune_config.learned_init:
            if "learned" not in available:
                raise ValueError("model.finetune.learned_init given, but the module has no learned predictor")
            info = load_weights(self, self.finetune_config.learned_init, scope="learned")
            self.learned_step_offset.fill_(int(info.get("global_step") or 0))
        self._set_trainable(available)
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.metrics = nn.ModuleDict({
            stage: nn.ModuleDict({row: _metric_dict() for row in self.rows}) for stage in ("val", "test")
        })
        self._plot_cache: tuple[AgentBatch, Prediction] | None = None
        self._plot_source: torch.Tensor | None = None  # MPF: the predictor of each plotted sample
        self.last_figures: dict = {}
        self.validated_at_step: int | None = None
        self._reset_evaluation()

    @classmethod
    def from_flat(cls, **kwargs) -> "MPFModule":
        """The module of the former top-level arguments (``MPFModule.from_flat(rh=..., cv=...,
        train_mode="fused", scalar_lr=0.1)``; :data:`MOVED_KEYS` says where each went)."""
        return cls(**groups_from_flat(**kwargs))

    def _build_fusion(self, available: dict[str, nn.Module], fuser, fused: Sequence[str] | None) -> None:
        """MPF over the ``fused`` predictors (``self.mpf``; ``None`` when fewer than two are
        configured and none are named), the others in ``self.others``."""
        if not available:
            raise ValueError("MPFModule needs at least one predictor (learned, rh or cv)")
        if fused is None:
            fused = [n for n in ("learned", "rh") if n in available]
        fused = list(fused)
        if unknown := [n for n in fused if n not in available]:
            raise ValueError(f"model.fused names predictors that are not configured: {unknown} (have {sorted(available)})")
        sampling = self.sampling_config
        kwargs = {k: dict(v) for k, v in (sampling.sample_kwargs or {}).items() if k in available}
        self.mpf: MPF | None = None
        if len(fused) >= 2:
            if fuser is None:
                fuser = Fuser(num_predictors=len(fused))
            elif not isinstance(fuser, Fuser):  # a factory (hydra _partial_): the fuser is sized here
                fuser = fuser(num_predictors=len(fused))
            self.mpf = MPF({n: available[n] for n in fused}, fuser, self.hparams.num_samples,
                           {k: v for k, v in kwargs.items() if k in fused}, sampling.non_iid, sampling.max_batch,
                           self.finetune_config.evidence_gradient)
        elif len(fused) == 1:
            raise ValueError(f"model.fused needs at least two predictors, got {fused}")
        self.others = nn.ModuleDict({n: p for n, p in available.items() if n not in fused})
        self.predictor_names = [n for n in PREDICTOR_NAMES if n in available]
        self.sample_kwargs = kwargs

    def _set_modes(self, available: dict[str, nn.Module]) -> None:
        """``train_predictor`` (``None`` when its slot is empty) and ``train_mode``, checked."""
        train_predictor = self.training_config.train_predictor
        if train_predictor is not None and train_predictor not in available:
            train_predictor = None
        self.train_predictor = train_predictor
        ft = self.finetune_config
        if ft.train_mode not in ("learned", "fused"):
            raise ValueError(f"model.finetune.train_mode must be 'learned' or 'fused', got {ft.train_mode!r}")
        if unknown_groups := set(ft.train_groups) - {"learned", "rh", "fuser"}:
            raise ValueError(f"model.finetune.train_groups: unknown groups {sorted(unknown_groups)} (choose from learned, rh, fuser)")
        if ft.train_mode == "fused" and self.mpf is None:
            raise ValueError("model.finetune.train_mode=fused needs MPF: configure at least two predictors in model.fused")
        self.train_mode = ft.train_mode

    def _set_trainable(self, available: dict[str, nn.Module]) -> None:
        """``requires_grad`` on what the mode trains: the trained predictor (``learned`` mode) or
        the ``train_groups`` (``fused`` mode; without the ELBO the learned posterior is frozen)."""
        ft = self.finetune_config
        self.requires_grad_(False)
        if ft.train_mode == "learned":
            if self.trainable:
                self.predictor(self.train_predictor).requires_grad_(True)
            return
        for group in ft.train_groups:
            for p in self.parameter_group(group):
                p.requires_grad_(True)
        if "learned" in ft.train_groups and "learned" in available and ft.elbo_weight == 0:
            learned_net = self.predictor("learned")
            for name in ("q_z", "fut_lstm"):  # reached only by the ELBO: frozen, so every trained parameter has a gradient
                if hasattr(learned_net, name):
                    getattr(learned_net, name).requires_grad_(False)

    # ------------------------------------------------------------------ structure
    def predictor(self, name: str) -> nn.Module:
        if self.mpf is not None and name in self.mpf.predictors:
            return self.mpf.predictors[name]
        return self.others[name]

    @property
    def fuser(self) -> Fuser | None:
        return None if self.mpf is None else self.mpf.fuser

    @property
    def fused_names(self) -> list[str]:
        return [] if self.mpf is None else self.mpf.names

    @property
    def rows(self) -> list[str]:
        """Evaluated rows: every predictor, then the static mixture and MPF (when fusing)."""
        extra = ([STATIC] if self.hparams.static_mixture else []) + [FUSED]
        return self.predictor_names + (extra if self.mpf is not None else [])

    def parameter_group(self, group: str) -> list[nn.Parameter]:
        """The parameters of ``learned``, ``rh`` or ``fuser`` (those that exist here)."""
        if group == "fuser":
            return [] if self.mpf is None else list(self.mpf.fuser.parameters())
        if group in self.predictor_names:
            return list(self.predictor(group).parameters())
        return []

    @property
    def trainable(self) -> bool:
        if getattr(self, "train_mode", "learned") == "fused":
            return any(p.requires_grad for p in self.parameters())
        if self.train_predictor is None:
            return False
        p = self.predictor(self.train_predictor)
        return hasattr(p, "loss") and any(True for _ in p.parameters())

    def _prefix(self, stage: str, row: str) -> str:
        return stage if row == self.train_predictor else f"{stage}_{row}"

    def _global_batch(self, batch_idx: int) -> int:
        """The place of this process's ``batch_idx``-th evaluation batch in the whole split."""
        trainer = self._trainer
        if trainer is None:
            return int(batch_idx)
        return global_batch_index(batch_idx, trainer.global_rank, trainer.world_size)

    def _generator(self, batch_idx: int) -> torch.Generator | None:
        if self.hparams.eval_seed is None:
            return None
        seed = int(self.hparams.eval_seed) * 1_000_003 + self._global_batch(batch_idx)
        return torch.Generator(device=self.device).manual_seed(seed)

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        if isinstance(batch, (AgentBatch, EpisodeBatch)):
            return batch.to(device)
        return super().transfer_batch_to_device(batch, device, dataloader_idx)

    def sample(self, name: str, batch: AgentBatch, generator: torch.Generator | None = None, **kwargs) -> Prediction:
        """``num_samples`` samples of predictor ``name`` (its ``sample_kwargs`` applied, then
        ``kwargs``, e.g. ``density_steps``)."""
        return self.predictor(name).sample(batch, self.hparams.num_samples, generator=generator,
                                           **{**self.sample_kwargs.get(name, {}), **kwargs})

    def forward(self, batch: AgentBatch | EpisodeBatch, generator: torch.Generator | None = None):
        """MPF over an :class:`EpisodeBatch`; the trained (else first) predictor's samples for
        an :class:`AgentBatch`."""
        if isinstance(batch, EpisodeBatch):
            if self.mpf is None:
                raise ValueError("this MPFModule fuses nothing (model.fused has fewer than two predictors)")
            return self.mpf(batch, generator)
        return self.sample(self.train_predictor or self.predictor_names[0], batch, generator)

    # ------------------------------------------------------------------ training
    def training_step(self, batch: AgentBatch | EpisodeBatch, batch_idx: int):
        if not self.trainable:
            return None
        if self.train_mode == "fused":
            if not isinstance(batch, EpisodeBatch):
                raise TypeError("train_mode=fused trains on episode windows: set data.episodes.train_windows (experiment=finetune_fuser)")
            return self.fused_loss(batch)["loss"]
        # with learned_init the annealing schedules continue from the checkpoint's step
        out = self._own_loss(self.train_predictor, batch, int(self.learned_step_offset) + self.global_step)
        B = len(batch)
        for key in ("loss", "nll", "kl", "mi"):
            if key in out:
                self.log(f"train/{key}", out[key], batch_size=B, prog_bar=key == "loss")
        return out["loss"]

    def fused_loss(self, batch: EpisodeBatch, log: bool = True) -> dict[str, torch.Tensor]:
        """The fused mode's loss on episode windows ``batch``: ``fused_nll`` (minus the fused
        mixture's log-likelihood of the ground truth per observed future step, averaged over
        the valid steps) plus ``elbo_weight`` x the learned predictor's own loss ``elbo``."""
        T = batch.samples.horizon
        predictions = self.mpf.predict_episodes(batch, density_steps=T)
        out = self.mpf.fuse_episode(batch, predictions)
        samples = batch.samples
        fut_mask = samples.fut_mask
        valid = batch.mask & fut_mask.any(-1)
        ll = self.mpf.fused_log_likelihood(predictions, out.log_belief, torch.nan_to_num(samples.fut[..., :2]), fut_mask)
        per_step = ll / fut_mask.sum(-1).clamp(min=1).to(ll.dtype)
        n = int(valid.sum())
        fused_nll = -per_step[valid].mean() if n else ll.sum() * 0.0
        terms = {"fused_nll": fused_nll}
        loss = fused_nll
        learned_trains = "learned" in self.predictor_names and any(p.requires_grad for p in self.predictor("learned").parameters())
        if self.hparams.elbo_weight > 0 and learned_trains:
            compact, _ = compact_episodes(batch)
            step = int(self.learned_step_offset) + self.global_step  # the schedules continue
            elbo = self._own_loss("learned", compact, step, noise=False)["loss"]
            terms["elbo"] = elbo
            loss = loss + self.hparams.elbo_weight * elbo
        terms["loss"] = loss
        if log and self._trainer is not None:
            size = max(n, 1)
            for key, value in terms.items():
                self.log(f"train/{key}", value, batch_size=size, prog_bar=key == "loss")
            for key, value in self.learned_scalars().items():
                self.log(key, value, batch_size=size)
            self.log("train/belief_first", out.belief[..., 0][batch.mask].mean(), batch_size=size)
        return terms

    def _own_loss(self, name: str, batch: AgentBatch, step: int, noise: bool = True) -> dict[str, torch.Tensor]:
        """Predictor ``name``'s own ``loss(batch, step)``; ``shard=`` (:meth:`_training_shard`)
        is passed only when there is one, so a predictor whose loss takes no shard trains in
        one process as before."""
        shard = self._training_shard(step, noise)
        if shard is None:
            return self.predictor(name).loss(batch, step)
        return self.predictor(name).loss(batch, step, shard=shard)

    def _training_shard(self, step: int, noise: bool = True) -> BatchShard | None:
        """This process's share of the global training batch (:mod:`models.shard`): the loss's
        batch statistics summed over the processes and, with ``noise_seed`` (and ``noise``), the
        training noise drawn for the global batch from a generator seeded by ``(noise_seed,
        step)``. ``None`` in one process without ``noise_seed`` (the loss as it is)."""
        world = self.trainer.world_size if self._trainer is not None else 1
        seed = self.hparams.get("noise_seed")
        generator = None
        if noise and seed is not None:
            generator = torch.Generator(device=self.device).manual_seed(int(seed) * 1_000_003 + int(step))
        if world == 1 and generator is None:
            return None
        all_sum = (lambda t: self.trainer.strategy.reduce(t, reduce_op="sum")) if world > 1 else None
        return BatchShard(self.trainer.global_rank if world > 1 else 0, world, all_sum, generator)

    def learned_scalars(self) -> dict[str, float]:
        """The fuser's and the RH predictor's scalars (as trained in the fused mode)."""
        out = {}
        if self.mpf is not None:
            f = self.mpf.fuser
            out.update({"fuser/eta": float(f.eta.detach()), "fuser/gamma": float(f.gamma.detach()),
                        "fuser/scale": float(f.performance_metric.scale.detach())})
        if "rh" in self.predictor_names:
            rh = self.predictor("rh")
            for name in ("zeta", "density_sigma", "density_sigma_rate", "importance_weight"):
                if hasattr(rh, name):
                    out[f"rh/{name}"] = float(getattr(rh, name).detach())
        return out

    def configure_optimizers(self):
        if not self.trainable or self.optimizer_factory is None:
            return None
        learned_ids = {id(p) for p in self.parameter_group("learned")}
        trained = [p for p in self.parameters() if p.requires_grad]
        scalars = [p for p in trained if id(p) not in learned_ids]
        if self.train_mode == "fused" and scalars and self.hparams.scalar_lr is not None:
            groups = [{"params": [p for p in trained if id(p) in learned_ids]}, {"params": scalars, "lr": self.hparams.scalar_lr}]
            optimizer = self.optimizer_factory(params=[g for g in groups if g["params"]])
        else:
            optimizer = self.optimizer_factory(params=trained)
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer=optimizer)
        if isinstance(scheduler, torch.optim.lr_scheduler.CosineAnnealingLR) and scheduler.T_max <= 0:
            raise ValueError(f"scheduler=cosine decays over T_max = trainer.max_steps optimiser steps, got {scheduler.T_max}: "
                             "set trainer.max_steps (or use scheduler@model.scheduler=exponential)")
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        if gradient_clip_val is None and self.hparams.grad_clip_value:
            gradient_clip_val, gradient_clip_algorithm = self.hparams.grad_clip_value, "value"
        self.clip_gradients(optimizer, gradient_clip_val=gradient_clip_val, gradient_clip_algorithm=gradient_clip_algorithm)

    def components(self) -> dict:
        """What a checkpoint's weights mean: each predictor's class, the fused ones, and the
        fuser's class, performance metric class, update form and sampler (``checkpoint
        ["mpf_components"]``; :func:`load_weights` checks it)."""
        def name(obj) -> str:
            return f"{type(obj).__module__}.{type(obj).__qualname__}"

        out = {"predictors": {n: name(self.predictor(n)) for n in self.predictor_names}, "fused": list(self.fused_names)}
        if self.fuser is not None:
            out["fuser"] = {"class": name(self.fuser), "performance_metric": name(self.fuser.performance_metric),
                            "update": self.fuser.update_form, "sampler": self.fuser.sampler}
        return out

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """The global torch RNG state (history noise, dropout), so that a run resumed from this
        checkpoint draws what the uninterrupted run would have drawn; and :meth:`components`."""
        checkpoint["mpf_components"] = self.components()
        checkpoint["rng_state"] = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available() and self.device.type == "cuda":
            checkpoint["rng_state"]["cuda"] = torch.cuda.get_rng_state(self.device)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint.get("rng_state")
        if state is not None and self._trainer is not None and self.trainer.state.fn == "fit":
            torch.set_rng_state(state["torch"])
            if "cuda" in state and torch.cuda.is_available() and self.device.type == "cuda":
                torch.cuda.set_rng_state(state["cuda"], self.device)

    # ------------------------------------------------------------------ sample-level evaluation
    def _log_metrics(self, stage: str, row: str, prediction: Prediction, batch: AgentBatch, size: int,
                     errors: dict[str, torch.Tensor] | None = None) -> None:
        """Update and log ``row``'s metrics with ``(prediction, batch)``; ``errors``: their
        :func:`displacement_errors` when already computed (the four metrics share them)."""
        errors = displacement_errors(prediction, batch) if errors is None else errors
        for name, metric in self.metrics[stage][row].items():
            metric.update(prediction, batch, errors=errors)
            if self._trainer is None:  # used outside a Trainer (benchmarks, notebooks): nothing to log to
                continue
            self.log(f"{self._prefix(stage, row)}/{name}", metric, batch_size=size,
                     prog_bar=name == "minADE" and row in (self.train_predictor, FUSED))

    def _evaluate_samples(self, batch: AgentBatch, batch_idx: int, stage: str) -> Prediction:
        """Every predictor on one sample batch (no belief: a sample batch has no episodes)."""
        generator = self._generator(batch_idx)
        shown = self.train_predictor or self.predictor_names[0]
        predictions = {}
        for name in self.predictor_names:
            predictions[name] = self.sample(name, batch, generator)
            self._log_metrics(stage, name, predictions[name], batch, len(batch))
        return predictions[shown]

    # ------------------------------------------------------------------ episode evaluation (MPF)
    def _reset_evaluation(self) -> None:
        self._scene_chunks: list[tuple[int, dict[str, np.ndarray]]] = []  # (global batch index, values)
        self._timings: dict[str, float] = {}
        self._computed_steps = 0
        self.scene_table: dict[str, np.ndarray] = {}
        self.runtime: dict[str, float] = {}
        self.fallbacks: dict[str, dict[str, int]] = {}
        for name in getattr(self, "predictor_names", []):  # the planners' fallback counters, per evaluation
            reset = getattr(self.predictor(name), "reset_counters", None)
            if reset is not None:
                reset()

    def evaluate_episodes(self, batch: EpisodeBatch, batch_idx: int, stage: str = "test") -> tuple[dict[str, Prediction], torch.Tensor]:
        """Roll MPF over ``batch``, evaluate every row on its valid steps, keep the per-scene
        values; returns each row's samples ``[B, W, N, T, 2]`` and the predictor of each of
        MPF's samples ``[B, W, N]``."""
        if self.mpf is None:
            raise ValueError("episode evaluation needs MPF: configure at least two predictors in model.fused")
        generator = self._generator(batch_idx)
        timings = self._timings
        recording = self.cache_chunks is not None  # every predictor's one-step density too (prediction_cache)
        predictions = self.mpf.predict_episodes(batch, generator, timings, density_steps=1 if recording else None)
        if len(self.others):
            compact, index = compact_episodes(batch)
            for name in self.others:
                start = sync_clock(compact.device)
                extra = {"density_steps": 1} if recording else {}
                predictions[name] = self.sample(name, compact, generator, **extra).index(index)
                timings[name] = timings.get(name, 0.0) + sync_clock(compact.device) - start
        out = self.mpf.fuse_episode(batch, {n: predictions[n] for n in self.fused_names}, generator, timings)
        rows = {n: predictions[n] for n in self.predictor_names}
        if self.hparams.static_mixture:  # b0 with MPF's uniforms: common random numbers, so MPF - static is the belief's effect
            prior = self.mpf.fuser.initial_log_belief(batch.mask.shape, batch.mask.device)
            counts = self.mpf.fuser.sample_counts(prior, self.hparams.num_samples, uniforms=out.uniforms)
            rows[STATIC] = self.mpf.fuser.combine([predictions[n] for n in self.fused_names], counts)[0]
        rows[FUSED] = out.prediction
        self._computed_steps += int(batch.mask.sum())
        if recording:
            from mpf_train.prediction_cache import batch_arrays

            self.cache_chunks.append((self._global_batch(batch_idx),
                                      batch_arrays(batch, {n: predictions[n] for n in self.predictor_names},
                                                   self.fused_names, out.uniforms)))

        samples, mask = batch.samples, batch.mask
        flat_samples = samples.flatten()
        flat_mask = mask.reshape(-1)
        valid = flat_mask & flat_samples.fut_mask.any(-1)
        n_valid = int(valid.sum())
        B, W = mask.shape
        chunk = {
            "recording": flat_samples.recording[valid],
            "agent": flat_samples.agent[valid],
            "t": flat_samples.t[valid],
            "episode": batch.episode[:, None].expand(B, W).reshape(-1)[valid],
            "step": torch.arange(W, device=mask.device).expand(B, W).reshape(-1)[valid],
        }
        if flat_samples.lane_change is not None:  # the ground truth of the lane-change slice (results.json)
            chunk["lane_change"] = flat_samples.lane_change[valid]
        masked_samples = flat_samples.index(flat_mask)  # one copy of the valid steps' samples for every row
        for row, prediction in rows.items():
            flat = prediction.reshape(B * W)
            errors = displacement_errors(flat, flat_samples)  # per agent: the masked rows' are errors[flat_mask]
            self._log_metrics(stage, row, Prediction(flat.positions[flat_mask], flat.headings[flat_mask]),
                              masked_samples, n_valid, errors={k: v[flat_mask] for k, v in errors.items()})
            for key in SCENE_METRICS:
                chunk[f"{row}/{key}"] = errors[key][valid]
        belief = out.belief.reshape(B * W, -1)[valid]
        counts = out.counts.reshape(B * W, -1)[valid]
        for m, name in enumerate(self.fused_names):
            chunk[f"belief/{name}"] = belief[:, m]
            chunk[f"count/{name}"] = counts[:, m]
        chunk["updated"] = out.updated.reshape(-1)[valid]
        chunk["nan_gamma"] = out.nan_gamma.reshape(-1)[valid]  # updates that kept the belief for a NaN Gamma
        self._scene_chunks.append((self._global_batch(batch_idx), {k: v.detach().cpu().numpy() for k, v in chunk.items()}))
        return rows, out.source

    def _cache_plot(self, batch: AgentBatch, prediction: Prediction, batch_idx: int) -> None:
        if batch_idx == 0 and self.hparams.num_plot_scenes > 0:
            n = min(self.hparams.num_plot_scenes, len(batch))
            self._plot_cache = (batch.index(slice(0, n)).to("cpu"), _slice(prediction, n).to("cpu"))

    def validation_step(self, batch: AgentBatch | EpisodeBatch, batch_idx: int) -> None:
        self._evaluation_step(batch, batch_idx, "val")

    def test_step(self, batch: AgentBatch | EpisodeBatch, batch_idx: int) -> None:
        self._evaluation_step(batch, batch_idx, "test")

    def _evaluation_step(self, batch: AgentBatch | EpisodeBatch, batch_idx: int, stage: str) -> None:
        """Episode batches: MPF and every row (plotting MPF's samples of the first scenes of the
        longest episode); sample batches: every predictor."""
        if not isinstance(batch, EpisodeBatch):
            self._cache_plot(batch, self._evaluate_samples(batch, batch_idx, stage), batch_idx)
            return
        rows, source = self.evaluate_episodes(batch, batch_idx, stage)
        if batch_idx == 0:
            e = int(batch.lengths.argmax())
            n = min(self.hparams.num_plot_scenes, int(batch.lengths[e]))
            fused = rows[FUSED]
            self._cache_plot(batch.samples.index((e, slice(0, n))), Prediction(fused.positions[e, :n], fused.headings[e, :n]), 0)
            self._plot_source = source[e, :n].cpu()

    def on_test_epoch_start(self) -> None:
        self._reset_evaluation()

    def on_validation_epoch_start(self) -> None:
        self._reset_evaluation()

    def predict_step(self, batch: AgentBatch | EpisodeBatch, batch_idx: int, dataloader_idx: int = 0):
        return self(batch, self._generator(batch_idx))

    # ------------------------------------------------------------------ figures and epoch end
    def epoch_figures(self, stage: str) -> dict:
        """Sampled futures of the first evaluation scenes of the last epoch and the tree of
        every planner (a predictor with ``branch_distribution``: the paper's Fig. 3)."""
        cache, self._plot_cache = self._plot_cache, None
        if cache is None:
            return {}
        source, self._plot_source = self._plot_source, None
        figures = {f"{stage}/samples": plot_predictions(*cache, source=source, source_names=self.fused_names)}
        if stage == "val" and self.scene_table and self.fused_names:  # belief trajectories while fine-tuning
            from mpf_train.plots import plot_beliefs

            figures["val/beliefs"] = plot_beliefs(self.scene_table, self.fused_names[0])
        for name in self.predictor_names:
            predictor = self.predictor(name)
            if hasattr(predictor, "branch_distribution"):
                from mpf_train.rh_plot import plot_rh_tree

                with torch.no_grad():
                    dist = predictor.branch_distribution(cache[0].to(self.device))
                for i in range(len(cache[0])):
                    tag = f"{self._prefix(stage, name)}/tree" + (f"_{i}" if i else "")
                    figures[tag] = plot_rh_tree(cache[0], dist, i)
        return figures

    def _log_figures(self, stage: str) -> None:
        if self.trainer.sanity_checking or not self.trainer.is_global_zero:
            self._plot_cache = None
            return
        self.last_figures = self.epoch_figures(stage)
        for logger in self.loggers:
            if isinstance(logger, TensorBoardLogger):
                for tag, fig in self.last_figures.items():
                    logger.experiment.add_figure(tag, fig, global_step=self.global_step, close=False)

    def on_validation_epoch_end(self) -> None:
        if not self.trainer.sanity_checking:
            self.validated_at_step = self.global_step  # the weights these val/ metrics belong to
        self._finish_evaluation()
        self._log_figures("val")

    def on_test_epoch_end(self) -> None:
        self._finish_evaluation()
        self._log_figures("test")

    #: set to a list by ``mpf_train.run`` to record a prediction cache during ``test``
    #: (``mpf_train.prediction_cache``): ``(global batch index, arrays)`` per episode batch
    cache_chunks: list | None = None

    def _gather_evaluation(self) -> None:
        """Across processes: every process gets every process's per-scene chunks (in global
        batch order, as one process would have made them), the summed timings and step count."""
        trainer = self._trainer
        if trainer is None or trainer.world_size <= 1 or not torch.distributed.is_available() \
                or not torch.distributed.is_initialized():
            return
        local = (self._scene_chunks, self._timings, self._computed_steps, self.cache_chunks)
        gathered: list = [None] * torch.distributed.get_world_size()
        torch.distributed.all_gather_object(gathered, local)  # plain NumPy arrays, dicts and ints
        self._scene_chunks = sorted((c for chunks, _, _, _ in gathered for c in chunks), key=lambda c: c[0])
        if self.cache_chunks is not None:
            self.cache_chunks = sorted((c for *_, chunks in gathered for c in chunks), key=lambda c: c[0])
        self._timings = {}
        for _, timings, _, _ in gathered:
            for k, v in timings.items():
                self._timings[k] = self._timings.get(k, 0.0) + v
        self._computed_steps = sum(n for _, _, n, _ in gathered)

    def _finish_evaluation(self) -> None:
        """The per-scene table and the runtime of the epoch's episode evaluation (across
        processes: all of them, each scene once; runtime: process time per agent-step)."""
        self._gather_evaluation()
        if self._scene_chunks:
            chunks = [c for _, c in self._scene_chunks]
            self.scene_table = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
            self._scene_chunks = []
            steps = max(self._computed_steps, 1)
            self.runtime = {f"{k}_ms_per_agent_step": 1000.0 * v / steps for k, v in self._timings.items()}
            self.runtime["mpf_ms_per_agent_step"] = sum(
                self.runtime.get(f"{k}_ms_per_agent_step", 0.0) for k in [*self.fused_names, "fuser"])
            self.runtime["agent_steps"] = float(self._computed_steps)
        self._report_fallbacks()

    def _report_fallbacks(self) -> None:
        """``self.fallbacks``: per predictor with ``fallback_counts`` (the RH planner: lane-free
        agents, no feasible branch, route off the end of the map), summed over processes, and
        logged (TensorBoard: ``<stage>/<row>/fallback_<kind>``, counts and fractions of the agents)."""
        counts = {}
        for name in self.predictor_names:
            fn = getattr(self.predictor(name), "fallback_counts", None)
            if fn is not None:
                counts[name] = fn()
        trainer = self._trainer
        if counts and trainer is not None and trainer.world_size > 1 and torch.distributed.is_available() \
                and torch.distributed.is_initialized():
            gathered: list = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(gathered, counts)
            counts = {n: {k: sum(g[n][k] for g in gathered) for k in c} for n, c in counts.items()}
        self.fallbacks = counts
        if trainer is None or trainer.sanity_checking:
            return
        stage = "test" if trainer.testing else "val"
        for name, c in counts.items():
            seen = max(c.get("agents", 0), 1)
            for kind, value in c.items():
                if kind == "agents":
                    continue
                self.log(f"{self._prefix(stage, name)}/fallback_{kind}", float(value), sync_dist=False, rank_zero_only=True)
                self.log(f"{self._prefix(stage, name)}/fallback_{kind}_fraction", value / seen, sync_dist=False,
                         rank_zero_only=True)


LEARNED_PREFIXES = ("mpf.predictors.learned.", "others.learned.", "net.")  # MPFModule; earlier checkpoints: net.
LOAD_SCOPES = ("auto", "learned", "all")


#: the settings of ``model.`` a scope-"all" checkpoint replaces (its fine-tuned values), by config key,
#: with the state entries (under ``mpf.`` or ``others.``) that hold them and how to print them
CHECKPOINT_SETTINGS = {
    "fuser.eta": ("fuser.raw_eta", lambda v: float(torch.sigmoid(v))),
    "fuser.gamma": ("fuser.raw_gamma", None),
    "fuser.performance_metric.scale": ("fuser.performance_metric.log_scale", lambda v: float(v.exp())),
    "fuser.prior": ("fuser.log_prior", lambda v: [round(float(x), 4) for x in v.exp()]),
    "rh.boltzmann.temperature": ("rh.log_zeta", lambda v: float(v.exp())),
    "rh.boltzmann.importance_weight": ("rh.importance_weight", float),
    "rh.density.sigma": ("rh.log_density_sigma", lambda v: float(v.exp())),
    "rh.density.sigma_rate": ("rh.log_density_sigma_rate", lambda v: float(v.exp())),
    "rh.hierarchy": ("rh.hierarchy.", None),  # every rule's scale
    "rh.boltzmann.branch_prior": ("rh.branch_prior.", None),
}


def _state_keys(state: Mapping, entry: str) -> list[str]:
    """The state keys of a :data:`CHECKPOINT_SETTINGS` entry (``fuser.*`` under ``mpf.``; a
    predictor's under ``mpf.predictors.`` or ``others.``); an entry ending in ``.`` is a prefix."""
    head, _, rest = entry.partition(".")
    bases = ["mpf.fuser."] if head == "fuser" else [f"mpf.predictors.{head}.", f"others.{head}."]
    out = []
    for base in bases:
        full = base + rest
        out += [k for k in state if (k.startswith(full) if entry.endswith(".") else k == full)]
    return out


def explicit_model_keys(overrides) -> set[str]:
    """The keys under ``model.`` that command-line ``overrides`` (hydra's ``overrides.task``, a
    sweep's values included) set: ``model.fuser.eta=0.7`` -> ``fuser.eta``; a group choice
    ``fuser@model.fuser=likelihood`` -> ``fuser``."""
    keys = set()
    for o in overrides or []:
        key = str(o).split("=", 1)[0].lstrip("+~")
        target = key.split("@", 1)[1] if "@" in key else key
        if target.startswith("model."):
            keys.add(target[len("model."):])
    return keys


def _check_components(path: Path, recorded: dict | None, module: "MPFModule") -> list[str]:
    """Errors where the checkpoint's weights mean something else in ``module`` (another class of
    predictor or performance metric); returns notes where only a setting differs (update
    form, sampler): those come from the config."""
    if not recorded:
        return ["the checkpoint records no component classes (an older checkpoint): not checked"]
    mine = module.components()
    for name, cls in recorded.get("predictors", {}).items():
        if name in mine["predictors"] and mine["predictors"][name] != cls:
            raise ValueError(f"checkpoint {path}: its {name} predictor is {cls}, the config's {mine['predictors'][name]}: "
                             "its weights do not apply (load_scope=learned loads the learned predictor only)")
    theirs, ours = recorded.get("fuser"), mine.get("fuser")
    notes = []
    if theirs and ours:
        for key in ("class", "performance_metric"):
            if theirs[key] != ours[key]:
                raise ValueError(f"checkpoint {path}: its fuser's {key.replace('_', ' ')} is {theirs[key]}, the config's "
                                 f"{ours[key]}: the fine-tuned parameters of one do not apply to the other (choose the "
                                 "checkpoint's, or load_scope=learned to keep the config's fuser)")
        for key in ("update", "sampler"):
            if theirs[key] != ours[key]:
                notes.append(f"fuser {key}: {ours[key]} (config), the checkpoint was fine-tuned with {theirs[key]}")
    return notes


def load_weights(module: "MPFModule", ckpt_path: str, scope: str = "auto", keep: set[str] | frozenset = frozenset()) -> dict:
    """Initialise ``module`` from a checkpoint's weights (not its trainer state: that is
    resuming), read with ``weights_only=True``. ``scope="learned"``: the learned predictor
    only (the RH predictor and the fuser keep the config's values); ``"all"``: every
    predictor and the fuser (a fine-tuned checkpoint); ``"auto"``: ``"all"`` for a checkpoint of
    the fused mode, else ``"learned"``.

    With ``"all"`` the checkpoint's recorded components (:meth:`MPFModule.components`) must
    match the module's (another predictor or performance-metric class is an error naming
    both); the settings of :data:`CHECKPOINT_SETTINGS` whose config key is in ``keep`` (set on
    the command line: :func:`explicit_model_keys`) keep the config's value, the others take the
    checkpoint's. Returns ``{"global_step", "scope", "train_mode", "sources", "notes"}``:
    ``sources[key]`` = ``{"value", "from": "checkpoint" | "command line" | "config"}`` for
    each setting the module has. Errors name the file: missing, unreadable, or not fitting the
    model."""
    path = Path(ckpt_path)
    if scope not in LOAD_SCOPES:
        raise ValueError(f"load scope must be one of {LOAD_SCOPES}, got {scope!r}")
    from mpf_train.callbacks import read_checkpoint

    ckpt = read_checkpoint(path)
    state = ckpt["state_dict"]
    train_mode = (ckpt.get("hyper_parameters") or {}).get("train_mode", "learned")
    if scope == "auto":
        scope = "all" if train_mode == "fused" else "learned"
    info = {"global_step": int(ckpt.get("global_step") or 0), "scope": scope, "train_mode": train_mode,
            "sources": {}, "notes": []}
    if scope == "all":
        info["notes"] = _check_components(path, ckpt.get("mpf_components"), module)
        current = module.state_dict()
        kept = {key for key in CHECKPOINT_SETTINGS if any(key == e or key.startswith(e + ".") or e.startswith(key + ".")
                                                          for e in keep)}
        config_values = {k: current[k].clone() for key in kept for k in _state_keys(current, CHECKPOINT_SETTINGS[key][0])}
        try:
            module.load_state_dict({k: v for k, v in state.items() if k.startswith(("mpf.", "others."))} | {
                k: v for k, v in current.items() if not k.startswith(("mpf.", "others."))}, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"checkpoint {path} does not fit the model: {exc}") from exc
        after = module.state_dict()  # views of the module's tensors
        with torch.no_grad():
            for k, v in config_values.items():
                after[k].copy_(v)
        for key, (entry, show) in CHECKPOINT_SETTINGS.items():
            keys = _state_keys(after, entry)
            if keys:
                value = show(after[keys[0]]) if show is not None and len(keys) == 1 else None
                if key == "fuser.gamma":
                    value = float(module.fuser.gamma) if module.fuser is not None else None
                info["sources"][key] = {"value": value, "from": "command line" if key in kept else "checkpoint"}
        return info
    prefix = next((p for p in LEARNED_PREFIXES if any(k.startswith(p) for k in state)), None)
    if prefix is None:
        raise ValueError(f"checkpoint {path} holds no learned predictor (no key starts with one of {LEARNED_PREFIXES})")
    weights = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    try:
        module.predictor("learned").load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"checkpoint {path} does not fit the model: {exc}") from exc
    return info


def _plain(value):
    """OmegaConf containers (hydra passes them) as plain lists / dicts."""
    if isinstance(value, Mapping) or hasattr(value, "items"):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)) or type(value).__name__ == "ListConfig":
        return [_plain(v) for v in value]
    return value


def _slice(prediction: Prediction, n: int) -> Prediction:
    lw = None if prediction.log_weights is None else prediction.log_weights[:n]
    return Prediction(prediction.positions[:n], prediction.headings[:n], lw)


__all__ = ["MPFModule", "PREDICTOR_NAMES", "STATIC", "FUSED", "load_weights", "explicit_model_keys", "CHECKPOINT_SETTINGS"]
