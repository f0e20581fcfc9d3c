"""``run(cfg)``: the modes behind ``python train.py experiment=...``."""
from __future__ import annotations

import logging
import warnings
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.table import Table

from mpf_train.report import plot_scene, print_stats, save_figure, write_json_atomic

log = logging.getLogger(__name__)


def _console() -> Console:
    return Console(width=150) if not Console().is_terminal else Console()


def _output_dir(cfg: DictConfig) -> Path:
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _prepare(cfg: DictConfig):
    """Instantiate the DataModule, build (or reuse) its store, print and save its statistics."""
    dm = instantiate(cfg.data)
    dm.prepare_data()
    stats = dm.stats()
    name = getattr(dm.source, "name", "dataset")
    print_stats(stats, title=f"Dataset statistics: {name} (dt = {dm.split(dm.store.split_names[0]).dt:g} s)", console=_console())
    write_json_atomic(stats, _output_dir(cfg) / "dataset_stats.json")
    return dm, stats


def prepare_data(cfg: DictConfig) -> dict:
    """Build (or reuse) the store, print the statistics table, save JSON and scene plots."""
    dm, stats = _prepare(cfg)
    out = _output_dir(cfg)
    plots = []
    split = "val" if "val" in dm.store.split_names else dm.store.split_names[0]
    ds = dm.sample_dataset(split)
    if len(ds) and cfg.get("num_scene_plots", 0):
        import matplotlib.pyplot as plt  # after mpf_train.report chose the Agg backend

        ids = np.linspace(0, len(ds) - 1, num=min(len(ds), 256)).astype(np.int64)
        batch = ds.__getitems__(ids)
        moving = torch.linalg.vector_norm(batch.fut[:, -1, :2], dim=-1) > 15.0
        busy = (batch.neigh_mask.sum(-1) + batch.lane_mask.sum(-1)).float() * moving
        for k, i in enumerate(torch.argsort(busy, descending=True)[: cfg.num_scene_plots].tolist()):
            path = out / f"scene_{k}.png"
            plt.close(plot_scene(batch, i, path))
            plots.append(str(path))
        log.info("scene plots: %s", plots)
    _console().print(f"statistics: {out / 'dataset_stats.json'}  plots: {', '.join(plots)}")
    return {"stats": stats, "plots": plots}


def _instantiate_list(cfg_group) -> list:
    if not cfg_group:
        return []
    return [instantiate(c) for _, c in cfg_group.items() if c is not None and "_target_" in c]


def results_table(metrics: dict[str, float], title: str) -> Table:
    """Rows per predictor prefix (``val``, ``val_cv``), columns ADE/FDE/minADE/minFDE."""
    cols = ("ADE", "FDE", "minADE", "minFDE")
    rows: dict[str, dict[str, float]] = {}
    for key, value in metrics.items():
        if "/" in key:
            prefix, name = key.split("/", 1)
            if name in cols:
                rows.setdefault(prefix, {})[name] = float(value)
    table = Table(title=title)
    table.add_column("predictor")
    for c in cols:
        table.add_column(f"{c} (m)", justify="right")
    for prefix, vals in rows.items():
        table.add_row(prefix, *[f"{vals[c]:.3f}" if c in vals else "-" for c in cols])
    return table


def train_learned(cfg: DictConfig) -> dict:
    """Train the learned predictor alone; validate it next to the constant-velocity baseline."""
    dm, _ = _prepare(cfg)
    model = instantiate(cfg.model)
    callbacks = _instantiate_list(cfg.get("callbacks"))
    loggers = _instantiate_list(cfg.get("logger"))
    if not loggers:  # `logger=none`: a learning-rate monitor has nothing to write to
        callbacks = [c for c in callbacks if not isinstance(c, L.pytorch.callbacks.LearningRateMonitor)]
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    for lg in loggers:
        lg.log_hyperparams(OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), resolve=True))
    if cfg.get("train", True):
        trainer.fit(model, datamodule=dm, ckpt_path=cfg.get("ckpt_path"))
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    if getattr(model, "validated_at_step", None) != trainer.global_step:  # final weights not yet validated
        val = trainer.validate(model, datamodule=dm, verbose=False)
        metrics.update({k: float(v) for k, v in (val[0] if val else {}).items()})
    if cfg.get("test"):
        res = trainer.test(model, datamodule=dm, verbose=False)
        metrics.update({k: float(v) for k, v in (res[0] if res else {}).items()})
    out = _output_dir(cfg)
    ckpt_cb = next((c for c in callbacks if isinstance(c, L.pytorch.callbacks.ModelCheckpoint)), None)
    best = ckpt_cb.best_model_path if ckpt_cb else ""
    write_json_atomic({"metrics": metrics, "best_checkpoint": best}, out / "metrics.json")
    console = _console()
    console.print(results_table({k: v for k, v in metrics.items() if k.startswith("val")}, "Validation (agent frame, N samples)"))
    if cfg.get("test"):
        console.print(results_table({k: v for k, v in metrics.items() if k.startswith("test")}, "Test"))
    console.print(f"metrics: {out / 'metrics.json'}  best checkpoint: {best or '-'}")
    return {"metrics": metrics, "best_checkpoint": best}


def load_weights(module: L.LightningModule, ckpt_path: str) -> None:
    """Initialise ``module.net`` from a checkpoint's weights (not its trainer state: that is
    resuming). Baselines keep the values of the current config (e.g. a recalibrated RH)."""
    path = Path(ckpt_path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        weights = {k[len("net.") :]: v for k, v in state["state_dict"].items() if k.startswith("net.")}
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is unreadable or corrupt ({type(exc).__name__}: {exc})") from exc
    try:
        module.net.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"checkpoint {path} does not fit the model: {exc}") from exc


def evaluate(cfg: DictConfig) -> dict:
    """Evaluate the model (and its baselines) on ``eval_split``; the learned predictor's weights
    come from ``ckpt_path``. Prints ADE / FDE / minADE / minFDE per predictor."""
    dm = instantiate(cfg.data)
    model = instantiate(cfg.model)
    if cfg.get("ckpt_path"):
        load_weights(model, cfg.ckpt_path)
    elif getattr(model, "trainable", False):
        raise ValueError(
            "experiment=evaluate needs ckpt_path=<checkpoint of experiment=train_learned> for the learned "
            "predictor; model=rh and model=constant_velocity need none"
        )
    loggers = _instantiate_list(cfg.get("logger"))
    trainer: L.Trainer = instantiate(cfg.trainer, logger=loggers or False, enable_checkpointing=False)
    split = cfg.get("eval_split", "test")
    loaders = {"val": dm.val_dataloader, "test": dm.test_dataloader}
    if split not in loaders:
        raise ValueError(f"eval_split={split!r}: choose one of {sorted(loaders)}")
    dm.setup("test")
    loader = loaders[split]()
    res = trainer.test(model, dataloaders=loader, verbose=False)
    metrics = {k: float(v) for k, v in (res[0] if res else {}).items()}
    out = _output_dir(cfg)
    write_json_atomic({"metrics": metrics, "split": split, "ckpt_path": cfg.get("ckpt_path")}, out / "metrics.json")
    for tag, fig in model.last_figures.items():  # sampled futures; the RH tree (the paper's Fig. 3)
        save_figure(fig, out / f"{tag.replace('/', '_')}.png")
    console = _console()
    console.print(results_table(metrics, f"Evaluation on the {split} split (N = {model.hparams.num_samples})"))
    console.print(f"metrics: {out / 'metrics.json'}")
    return {"metrics": metrics}


TASKS = {"prepare_data": prepare_data, "train_learned": train_learned, "evaluate": evaluate}


def _quiet_known_warnings() -> None:
    """Lightning notices that say nothing about this project's runs."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    warnings.filterwarnings("ignore", message=r".*overridden `transfer_batch_to_device`.*")


def run(cfg: DictConfig) -> dict:
    _quiet_known_warnings()
    task = cfg.get("task")
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {sorted(TASKS)} (experiment=<name>)")
    L.seed_everything(cfg.seed, workers=True)
    return TASKS[task](cfg)
