"""LightningModule that trains and evaluates one predictor (``net.loss`` / ``net.sample``)."""
from __future__ import annotations

from typing import Any, Callable

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from torch import nn

from models.batch import AgentBatch, EpisodeBatch, Prediction
from mpf_train.metrics import ADE, FDE, MinADE, MinFDE

METRICS = {"ADE": ADE, "FDE": FDE, "minADE": MinADE, "minFDE": MinFDE}


def _metric_dict() -> nn.ModuleDict:
    return nn.ModuleDict({name: cls() for name, cls in METRICS.items()})


class LearnedPredictorModule(L.LightningModule):
    """Trains ``net`` with ``net.loss(batch, step)`` and evaluates ``net.sample``.

    - ``net``: an nn.Module with ``sample(batch, num_samples, mode=...)`` and, to be trained,
      ``loss(batch, step) -> {"loss", "nll", "kl", ...}``. A net without ``loss`` or without
      trainable parameters (e.g. ``ConstantVelocity``) is for ``trainer.validate`` /
      ``trainer.test`` only: no optimiser is configured and training steps are skipped.
    - ``optimizer``: ``params -> Optimizer`` (a hydra ``_partial_``); ``scheduler``:
      ``optimizer -> LRScheduler``, stepped after every optimiser step.
    - ``sample_mode``: passed as ``mode=`` to ``net.sample`` (``None`` for predictors without
      modes, e.g. the RH predictor).
    - ``eval_seed``: evaluation samples are drawn from generators seeded by
      ``(eval_seed, batch index, predictor)``, so the metrics of a checkpoint do not depend on
      what ran before (``None``: the global RNG).
    - ``grad_clip_value``: gradients are clipped by value in :meth:`configure_gradient_clipping`
      unless the Trainer sets its own ``gradient_clip_val`` (then the Trainer's wins).
    - ``baselines``: ``{name: predictor}`` evaluated on the same batches with the same N,
      logged as ``val_<name>/...`` (e.g. ``cv`` for constant velocity, ``rh`` for the
      rule-hierarchy predictor); they are not trained here.
    - Logs ``train/loss|nll|kl|mi``, ``val/{ADE,FDE,minADE,minFDE}`` (N = ``num_samples``),
      ``val_<name>/...``, ``test/...``, ``test_<name>/...``; with a TensorBoard logger, a
      figure ``val/samples`` of the first ``num_plot_scenes`` validation scenes per epoch and,
      for a planner baseline (one with ``branch_distribution``), ``val_<name>/tree``.
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        num_samples: int = 20,
        sample_mode: str = "full",
        grad_clip_value: float | None = 1.0,
        baselines: dict[str, nn.Module] | None = None,
        num_plot_scenes: int = 4,
        eval_seed: int | None = 0,
    ):
        super().__init__()
        # modules and the optimiser / scheduler partials stay out of the checkpoint's hparams: they
        # live in the hydra config, and pickled callables would make `last.ckpt` unloadable with
        # torch.load(weights_only=True), the default that Lightning uses when resuming
        self.save_hyperparameters(ignore=["net", "baselines", "optimizer", "scheduler"])
        self.net = net
        self.baselines = nn.ModuleDict(dict(baselines or {}))
        self.baselines.requires_grad_(False)  # evaluated, never trained here (and DDP needs no unused grads)
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.val_metrics = _metric_dict()
        self.val_baseline_metrics = nn.ModuleDict({k: _metric_dict() for k in self.baselines})
        self.test_metrics = _metric_dict()
        self.test_baseline_metrics = nn.ModuleDict({k: _metric_dict() for k in self.baselines})
        self._plot_cache: tuple[AgentBatch, Prediction] | None = None
        self.last_figures: dict = {}  # tag -> matplotlib Figure of the last evaluation epoch
        self.validated_at_step: int | None = None

    @property
    def trainable(self) -> bool:
        return hasattr(self.net, "loss") and any(p.requires_grad for p in self.net.parameters())

    def forward(self, batch: AgentBatch, generator: torch.Generator | None = None) -> Prediction:
        kwargs = {} if self.hparams.sample_mode is None else {"mode": self.hparams.sample_mode}
        return self.net.sample(batch, self.hparams.num_samples, generator=generator, **kwargs)

    def _generator(self, batch_idx: int, k: int) -> torch.Generator | None:
        if self.hparams.eval_seed is None:
            return None
        seed = (int(self.hparams.eval_seed) * 1_000_003 + batch_idx) * 101 + k
        return torch.Generator(device=self.device).manual_seed(seed)

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        if isinstance(batch, (AgentBatch, EpisodeBatch)):
            return batch.to(device)
        return super().transfer_batch_to_device(batch, device, dataloader_idx)

    # ------------------------------------------------------------------ training
    def training_step(self, batch: AgentBatch, batch_idx: int):
        if not self.trainable:
            return None
        out = self.net.loss(batch, self.global_step)
        B = len(batch)
        for key in ("loss", "nll", "kl", "mi"):
            if key in out:
                self.log(f"train/{key}", out[key], batch_size=B, prog_bar=key == "loss")
        return out["loss"]

    def configure_optimizers(self):
        if not self.trainable or self.optimizer_factory is None:
            return None
        optimizer = self.optimizer_factory(params=[p for p in self.net.parameters() if p.requires_grad])
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer=optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        if gradient_clip_val is None and self.hparams.grad_clip_value:
            gradient_clip_val, gradient_clip_algorithm = self.hparams.grad_clip_value, "value"
        self.clip_gradients(optimizer, gradient_clip_val=gradient_clip_val, gradient_clip_algorithm=gradient_clip_algorithm)

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, batch: AgentBatch, batch_idx: int, stage: str, metrics: nn.ModuleDict, baseline_metrics: nn.ModuleDict) -> Prediction:
        B = len(batch)
        prediction = self(batch, self._generator(batch_idx, 0))
        for name, metric in metrics.items():
            metric.update(prediction, batch)
            self.log(f"{stage}/{name}", metric, batch_size=B, prog_bar=name == "minADE")
        for k, (key, predictor) in enumerate(self.baselines.items(), start=1):
            base = predictor.sample(batch, self.hparams.num_samples, generator=self._generator(batch_idx, k))
            for name, metric in baseline_metrics[key].items():
                metric.update(base, batch)
                self.log(f"{stage}_{key}/{name}", metric, batch_size=B)
        return prediction

    def _cache_plot(self, batch: AgentBatch, prediction: Prediction, batch_idx: int) -> None:
        if batch_idx == 0 and self.hparams.num_plot_scenes > 0:
            n = min(self.hparams.num_plot_scenes, len(batch))
            self._plot_cache = (batch.index(slice(0, n)).to("cpu"), prediction_slice(prediction, n).to("cpu"))

    def validation_step(self, batch: AgentBatch, batch_idx: int) -> None:
        prediction = self._evaluate(batch, batch_idx, "val", self.val_metrics, self.val_baseline_metrics)
        self._cache_plot(batch, prediction, batch_idx)

    def test_step(self, batch: AgentBatch, batch_idx: int) -> None:
        prediction = self._evaluate(batch, batch_idx, "test", self.test_metrics, self.test_baseline_metrics)
        self._cache_plot(batch, prediction, batch_idx)

    def predict_step(self, batch: AgentBatch, batch_idx: int, dataloader_idx: int = 0) -> Prediction:
        return self(batch)

    def epoch_figures(self, stage: str) -> dict:
        """Figures of the first evaluation scenes of the last epoch: sampled futures, and the
        tree of every planner (a predictor with ``branch_distribution``: the paper's Fig. 3)."""
        cache, self._plot_cache = self._plot_cache, None
        if cache is None:
            return {}
        figures = {f"{stage}/samples": plot_predictions(*cache)}
        planners = {"": self.net, **{f"_{k}": p for k, p in self.baselines.items()}}
        for suffix, predictor in planners.items():
            if hasattr(predictor, "branch_distribution"):
                from mpf_train.rh_plot import plot_rh_tree

                with torch.no_grad():
                    dist = predictor.branch_distribution(cache[0].to(self.device))
                figures[f"{stage}{suffix}/tree"] = plot_rh_tree(cache[0], dist, 0)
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
        self._log_figures("val")

    def on_test_epoch_end(self) -> None:
        self._log_figures("test")


def prediction_slice(prediction: Prediction, n: int) -> Prediction:
    """The first ``n`` agents of a flat prediction."""
    lw = None if prediction.log_weights is None else prediction.log_weights[:n]
    return Prediction(prediction.positions[:n], prediction.headings[:n], lw)


def plot_predictions(batch: AgentBatch, prediction: Prediction):
    """A matplotlib Figure, one panel per scene (agent frame, m): lanes (grey), history (blue),
    neighbours at t (black), ground truth (green), the N samples (red)."""
    from matplotlib.figure import Figure

    n = len(batch)
    fig = Figure(figsize=(4 * n, 4))
    pos = prediction.positions.detach().float()
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1)
        for lane, used in zip(batch.lanes[i], batch.lane_mask[i]):
            if used:
                ax.plot(lane[:, 0], lane[:, 1], color="0.75", lw=1)
        h = batch.hist[i, batch.hist_mask[i], :2]
        ax.plot(h[:, 0], h[:, 1], color="tab:blue", lw=2, label="history")
        nb = batch.neigh_hist[i, batch.neigh_mask[i], -1, :2]
        ax.scatter(nb[:, 0], nb[:, 1], color="black", s=12, label="neighbours")
        for j in range(pos.shape[1]):
            ax.plot(pos[i, j, :, 0], pos[i, j, :, 1], color="tab:red", alpha=0.3, lw=1, label="samples" if j == 0 else None)
        f = batch.fut[i, batch.fut_mask[i], :2]
        ax.plot(f[:, 0], f[:, 1], color="tab:green", lw=2, label="ground truth")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"rec {int(batch.recording[i])} agent {int(batch.agent[i])} t {int(batch.t[i])}")
        if i == 0:
            ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


__all__ = ["LearnedPredictorModule", "plot_predictions"]
