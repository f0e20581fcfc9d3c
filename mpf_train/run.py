"""``run(cfg)``: the modes behind ``python train.py experiment=...``."""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict
from rich.console import Console
from rich.table import Table

from mpf_train.callbacks import LastCheckpoint
from mpf_train.module import explicit_model_keys, load_weights
from mpf_train.atomic import publish_set, write_json_atomic, write_text_atomic
from mpf_train.report import plot_scene, print_stats, save_figure

log = logging.getLogger(__name__)


def _console() -> Console:
    return Console(width=150) if not Console().is_terminal else Console()


def _is_global_zero() -> bool:
    """Whether this process is rank 0 of its job (``True`` outside multi-process runs): only it
    prints tables and writes the run's files."""
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    return getattr(rank_zero_only, "rank", 0) == 0


def _trainer(cfg: DictConfig, **kwargs) -> L.Trainer:
    """The config's Trainer, keeping the DataModule's samplers (``use_distributed_sampler=False``):
    across processes they shard the evaluation splits without padding
    (:class:`mpf_train.data.datamodule.ShardedBatchSampler`) and give each process its share of
    the training order (:class:`mpf_train.data.datamodule.EpochSampler`); checkpoints written atomically and durably
    (:class:`mpf_train.callbacks.AtomicCheckpointIO`); the model summary of
    :class:`mpf_train.callbacks.ParameterSummary` unless ``callbacks`` hold one."""
    from mpf_train.callbacks import AtomicCheckpointIO, ParameterSummary

    callbacks = list(kwargs.pop("callbacks", None) or [])
    if cfg.trainer.get("enable_model_summary", True) is not False and not any(
            isinstance(c, L.pytorch.callbacks.ModelSummary) for c in callbacks):
        callbacks.append(ParameterSummary())  # Lightning's default summary shows FLOPs of 0
        kwargs["enable_model_summary"] = False  # Lightning adds no default summary of its own (and says nothing about it)
    trainer = instantiate(cfg.trainer, use_distributed_sampler=False, plugins=[AtomicCheckpointIO()], callbacks=callbacks,
                          **kwargs)
    limit = trainer.limit_val_batches
    if isinstance(limit, int) and trainer.world_size > 1:  # a global count: Lightning's counts per process
        trainer.limit_val_batches = global_batch_limit(limit, trainer.world_size)
    return trainer


def global_batch_limit(limit: int, world_size: int) -> int:
    """Per-process batch limit for a global ``trainer.limit_val_batches`` of ``limit`` batches:
    the evaluation samplers give process ``r`` the global batches ``r, r + W, ...``, so each
    taking ``ceil(limit / W)`` validates the global batches ``0 .. W ceil(limit / W) - 1``: the
    ``limit`` batches one process validates (and fewer than ``W`` more where ``W`` does not
    divide it)."""
    return -(-int(limit) // int(world_size))


def _refuse_processes(cfg: DictConfig, task: str) -> None:
    """pipeline and compare_finetune chain several Trainers and files in one process: refused
    across processes (run their stages, train_learned / finetune_fuser / evaluate, with trainer=ddp)."""
    t = cfg.get("trainer") or {}
    devices, nodes, strategy = t.get("devices", 1), int(t.get("num_nodes", 1) or 1), str(t.get("strategy", "auto"))
    several = (isinstance(devices, int) and devices > 1) or (isinstance(devices, (list, tuple)) and len(devices) > 1)
    if several or nodes > 1 or "ddp" in strategy:
        raise ValueError(f"experiment={task} runs in one process (it chains several Trainers and their files); "
                         f"trainer.devices={devices}, num_nodes={nodes}, strategy={strategy}: run its stages "
                         "(experiment=train_learned / finetune_fuser / evaluate) across processes instead")


def _output_dir(cfg: DictConfig) -> Path:
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _prepare(cfg: DictConfig):
    """Instantiate the DataModule, build (or reuse) its store, print and save its statistics."""
    dm = instantiate(cfg.data)
    if int(os.environ.get("LOCAL_RANK", "0")) > 0:
        # a second process of a multi-process job on this node: its local rank 0 builds the store
        # or checks its checksums under the store's lock, so this one only opens it (shapes checked)
        dm.verify_cache = False
    dm.prepare_data()
    stats = dm.stats()
    if _is_global_zero():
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


def train_learned(cfg: DictConfig, return_model: bool = False) -> dict:
    """Fit the module: the learned predictor alone (``experiment=train_learned``, validated
    next to the RH and constant-velocity predictors on the same sample batches) or end to end
    through the fuser (``experiment=finetune_fuser``, validated by rolling MPF over episodes)."""
    model = instantiate(cfg.model)  # first: the predictors' and the fuser's own checks run before the data is built
    dm, _ = _prepare(cfg)
    if cfg.get("task") == "pipeline":  # the split evaluated after training must exist before training starts
        _check_eval_split(dm, cfg.get("eval_split", "test"))
    callbacks = _instantiate_list(cfg.get("callbacks"))
    loggers = _instantiate_list(cfg.get("logger"))
    if not loggers:  # `logger=none`: a learning-rate monitor has nothing to write to
        callbacks = [c for c in callbacks if not isinstance(c, L.pytorch.callbacks.LearningRateMonitor)]
    trainer = _trainer(cfg, callbacks=callbacks, logger=loggers or False)
    for lg in loggers:
        lg.log_hyperparams(OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]), resolve=True))
    ckpt_cb = next((c for c in callbacks if isinstance(c, L.pytorch.callbacks.ModelCheckpoint)), None)
    last_cb = next((c for c in callbacks if isinstance(c, LastCheckpoint)), None)
    if cfg.get("train", True):
        trainer.fit(model, datamodule=dm, ckpt_path=cfg.get("ckpt_path"))
    elif cfg.get("ckpt_path"):  # train=false: the checkpoint's trained weights, e.g. the main job's stages after training
        _print_sources(load_weights(model, cfg.ckpt_path, scope=cfg.get("load_scope", "auto"),
                                    keep=explicit_model_keys(_task_overrides(cfg))))
    last = str(last_cb.path) if last_cb is not None and last_cb.path.is_file() else ""
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    if getattr(model, "validated_at_step", None) != trainer.global_step:  # final weights not yet validated
        val = trainer.validate(model, datamodule=dm, verbose=False)
        metrics.update({k: float(v) for k, v in (val[0] if val else {}).items()})
    if cfg.get("test"):
        res = trainer.test(model, datamodule=dm, verbose=False)
        metrics.update({k: float(v) for k, v in (res[0] if res else {}).items()})
    out = _output_dir(cfg)
    best = ckpt_cb.best_model_path if ckpt_cb else ""
    result = {"metrics": metrics, "best_checkpoint": best, "last_checkpoint": last}
    if return_model:
        result.update(model=model, datamodule=dm)
    if not trainer.is_global_zero:
        return result
    write_json_atomic({"metrics": metrics, "best_checkpoint": best, "last_checkpoint": last,
                       "global_step": trainer.global_step}, out / "metrics.json")
    console = _console()
    console.print(results_table({k: v for k, v in metrics.items() if k.startswith("val")}, "Validation (agent frame, N samples)"))
    if cfg.get("test"):
        console.print(results_table({k: v for k, v in metrics.items() if k.startswith("test")}, "Test"))
    console.print(f"metrics: {out / 'metrics.json'}  best checkpoint: {best or '-'}  last checkpoint: {last or '-'}")
    return result


def _task_overrides(cfg: DictConfig) -> list[str]:
    """The command line's overrides of this job (a sweep's values included)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except (ValueError, AttributeError):  # no hydra run: the composed config's record, if any
        return list(OmegaConf.select(cfg, "hydra.overrides.task", default=None) or [])


def _print_sources(info: dict) -> None:
    """Which fine-tuned settings came from the checkpoint and which from the command line."""
    if not info["sources"] and not info["notes"]:
        return
    parts = [f"{key} {v['value'] if not isinstance(v['value'], float) else format(v['value'], '.4g')} ({v['from']})"
             for key, v in info["sources"].items() if v["value"] is not None]
    parts += [f"{key} ({v['from']})" for key, v in info["sources"].items() if v["value"] is None]
    console = _console()
    console.print("settings of the fine-tuned checkpoint: " + ", ".join(parts))
    for note in info["notes"]:
        console.print(f"note: {note}")


def _check_eval_split(dm, split: str) -> None:
    dm.open_store()  # the manifest only: the Trainer's prepare_data checks the files
    name = dm.split_names.get(split, split)
    if name not in dm.store.split_names:
        raise ValueError(f"eval_split={split!r}: the store {dm.store.path.name} has no {name!r} split (it has "
                         f"{dm.store.split_names}); choose another eval_split or add the split to the data config")


def _test_episodes(trainer, model, dm, split: str) -> None:
    dm.episode_test = split  # the DataModule serves this split's episodes, sharded across processes
    try:
        trainer.test(model, datamodule=dm, verbose=False)
    finally:
        dm.episode_test = None


def _source_hash(*packages: str) -> str:
    """sha256 of the source files of ``packages`` (what the predictors' samples depend on)."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in packages:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _weights_hash(model) -> str:
    import hashlib

    h = hashlib.sha256()
    for name in model.predictor_names:
        for key, value in sorted(model.predictor(name).state_dict().items()):
            h.update(f"{name}.{key}".encode())
            h.update(value.detach().cpu().reshape(-1).contiguous().view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return h.hexdigest()[:16]


def prediction_cache_parts(cfg: DictConfig, dm, model, split: str) -> dict:
    """What a prediction cache's samples depend on (its key): the store, the split and how it is
    cut into episodes and batches, the predictors' weights and configuration (everything of
    ``model`` but the fuser and which predictors are fused: the order they draw their samples in
    instead), the evaluation seed, N, and the predictors' source code."""
    model_cfg = OmegaConf.to_container(cfg.model, resolve=True) if "model" in cfg else {}
    model_cfg.pop("fuser", None)
    (model_cfg.get("evaluation") or {}).pop("static_mixture", None)  # the rows, not the samples
    model_cfg.pop("fused", None)  # not the samples: the order the predictors draw them in is (module doc of prediction_cache)
    model_cfg["draw_order"] = list(model.fused_names) + [n for n in model.predictor_names if n not in model.fused_names]
    return {"store": dm.store.path.name, "split": split, "eval_episodes": getattr(dm, "eval_episodes", "piece"),
            "limit_eval_episodes": dm.limit_eval_episodes, "episodes_per_batch": dm.episodes_per_batch,
            "sample": vars(dm.sample_params) if hasattr(dm.sample_params, "__dict__") else str(dm.sample_params),
            "weights": _weights_hash(model), "model": model_cfg, "eval_seed": model.hparams.eval_seed,
            "num_samples": int(model.hparams.num_samples), "code": _source_hash("models", "rules", "geometry")}


def _evaluate_with_cache(cfg: DictConfig, dm, model, trainer, split: str, root: Path) -> tuple[dict, dict]:
    """The per-scene table from the prediction cache of these predictors on ``split``
    (:mod:`mpf_train.prediction_cache`), made by one evaluation pass if it does not exist yet
    (under a lock: concurrent jobs wait for it, then read it)."""
    import fcntl

    from mpf_train import prediction_cache as pc

    if model.mpf is None:
        raise ValueError("evaluation.prediction_cache needs MPF (at least two predictors in model.fused)")
    dm.setup()
    key = pc.cache_key(prediction_cache_parts(cfg, dm, model, split))
    path = root / f"{split}-{key}"
    root.mkdir(parents=True, exist_ok=True)
    console = _console()
    with open(root / f".{split}-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        cache = None
        if path.exists():
            try:
                cache = pc.open_cached(path)
            except pc.CorruptCacheError as err:
                log.warning("%s: rebuilding it", err)
                import shutil

                pc.forget_open()
                shutil.rmtree(path)
        if cache is None:
            console.print(f"prediction cache {path}: not there, the predictors run once over the {split} split "
                          "(every fuser setting of these predictors reads it afterwards)")
            model.cache_chunks = []
            try:
                _test_episodes(trainer, model, dm, split)
                arrays = pc.concat([c for _, c in sorted(model.cache_chunks, key=lambda c: c[0])])
            finally:
                model.cache_chunks = None
            meta = {"predictors": list(model.predictor_names), "fused": list(model.fused_names),
                    "num_samples": int(model.hparams.num_samples), "split": split, "store": dm.store.path.name,
                    "ckpt_path": cfg.get("ckpt_path"), "runtime": model.runtime, "fallbacks": model.fallbacks}
            pc.save(pc.PredictionCache(arrays, meta), path)
            return model.scene_table, {"path": str(path), "hit": False}
    console.print(f"prediction cache {path}: the predictors' samples of an earlier pass (only the fuser runs; a change "
                  "of the predictors, their weights or the data makes a new cache)")
    model.runtime = dict(cache.meta.get("runtime", {}))
    model.fallbacks = dict(cache.meta.get("fallbacks", {}))
    return pc.evaluate_from_cache(cache, model.mpf, bool(model.hparams.static_mixture)), {"path": str(path), "hit": True}


def evaluation_model(cfg: DictConfig, model=None):
    """The model ``experiment=evaluate`` evaluates: ``model`` as given (already trained, in the
    pipeline), else ``cfg.model`` with ``ckpt_path``'s weights (``load_scope``; a setting given on
    the command line keeps its value). Returns ``(model, load_info)`` (``None`` without a
    checkpoint); without one a learned predictor is an error."""
    if model is not None:
        return model, None
    model = instantiate(cfg.model)
    if cfg.get("ckpt_path"):
        load_info = load_weights(model, cfg.ckpt_path, scope=cfg.get("load_scope", "auto"),
                                 keep=explicit_model_keys(_task_overrides(cfg)))
        log.info("evaluating %s (weights: %s, step %d)", cfg.ckpt_path, load_info["scope"], load_info["global_step"])
        _print_sources(load_info)
        return model, load_info
    if "learned" in model.predictor_names:
        raise ValueError(
            f"experiment={cfg.get('task')} needs ckpt_path=<checkpoint of experiment=train_learned> for the learned "
            "predictor (or model.learned=null model.fused=[rh,cv] to evaluate without one)"
        )
    return model, None


def _evaluation_trainer(cfg: DictConfig):
    """The Trainer of an evaluation (its loggers, the progress bar only) and its loggers; the
    spawning strategies are refused (the per-scene values would stay in the spawned processes)."""
    loggers = _instantiate_list(cfg.get("logger"))
    callbacks = [c for c in _instantiate_list(cfg.get("callbacks")) if isinstance(c, L.pytorch.callbacks.ProgressBar)]
    trainer = _trainer(cfg, logger=loggers or False, callbacks=callbacks, enable_checkpointing=False)
    from lightning.pytorch.strategies.launchers.multiprocessing import _MultiProcessingLauncher

    if isinstance(getattr(trainer.strategy, "launcher", None), _MultiProcessingLauncher):
        raise ValueError(f"experiment=evaluate cannot run under the spawning strategy {type(trainer.strategy).__name__} "
                         f"(start method {getattr(trainer.strategy, '_start_method', '?')}): the per-scene values would stay "
                         "in the spawned processes. Use strategy=ddp (trainer=ddp or trainer=ddp_cpu)")
    return trainer, loggers


def _evaluation_scenes(cfg: DictConfig, dm, model, trainer, split: str):
    """The per-scene table of ``split``: from the prediction cache when
    ``evaluation.prediction_cache`` is set (one process), else by rolling MPF over the split's
    episodes. Returns ``(scenes, cache_info)``; ``scenes`` is ``None`` on ranks other than 0."""
    cache_root = (cfg.get("evaluation") or {}).get("prediction_cache")
    if cache_root:
        if trainer.world_size > 1:
            raise ValueError("evaluation.prediction_cache needs one process (the cache is one pass of one process): "
                             "drop trainer=ddp* for sweeps")
        return _evaluate_with_cache(cfg, dm, model, trainer, split, Path(str(cache_root)))
    _test_episodes(trainer, model, dm, split)
    if not trainer.is_global_zero:  # rank 0 holds every scene (gathered) and writes the run's files
        return None, None
    return model.scene_table, None


def _evaluation_record(cfg: DictConfig, results: dict, dm, model, split: str, load_info, cache_info) -> None:
    """What ``results.json`` records beside Table 1: the split, the cache, how episodes were
    cut, the checkpoint and where its settings came from, N, the fallbacks and the fuser."""
    results["split"] = split
    if results.get("fuser_nan_gamma_steps"):
        log.warning("%d evaluated scenes had a NaN performance metric Gamma at their belief update: the belief was kept "
                    "and the other predictors' evidence of that step discarded (results.json: fuser_nan_gamma_steps)",
                    results["fuser_nan_gamma_steps"])
    if cache_info is not None:
        results["prediction_cache"] = cache_info
    results["eval_episodes"] = getattr(dm, "eval_episodes", "piece")
    results["max_episode_len"] = int(dm.store_params.max_episode_len) if hasattr(dm, "store_params") else None
    results["ckpt_path"] = cfg.get("ckpt_path")
    if load_info is not None and load_info["sources"]:
        results["settings_source"] = load_info["sources"]  # where each fine-tuned setting came from
    results["num_samples"] = int(model.hparams.num_samples)
    results["fallbacks"] = model.fallbacks  # per planner: agents seen, lane-free, no feasible branch, off the map
    if model.fuser is not None:
        f = model.fuser
        results["fuser"] = {"eta": float(f.eta.detach()), "gamma": float(f.gamma.detach()), "update": f.update_form, "sampler": f.sampler,
                            "performance_metric": type(f.performance_metric).__name__,
                            "metric_scale": float(f.performance_metric.scale.detach()),
                            "prior": [float(v) for v in f.log_prior.detach().exp()]}


def _evaluation_figures(cfg: DictConfig, model, scenes: dict) -> dict:
    """The figures of an evaluation (none when ``evaluation.figures`` is false, as in sweeps)."""
    from mpf_train.plots import plot_ade_scatter, plot_beliefs, plot_violins
    from mpf_train.report import ROW_LABELS

    if not bool((cfg.get("evaluation") or {}).get("figures", True)):
        return {}
    figures = dict(model.last_figures)  # MPF's samples of a few scenes; RH trees (the paper's Fig. 3)
    figures["test/violins"] = plot_violins(scenes, model.rows, ROW_LABELS)
    if {"learned", "rh"} <= set(model.predictor_names):
        figures["test/ade_learned_vs_rh"] = plot_ade_scatter(
            scenes, "learned", "rh", "belief/learned" if "learned" in model.fused_names else None, ROW_LABELS)
    if model.fused_names:
        figures["test/beliefs"] = plot_beliefs(scenes, model.fused_names[0], seed=int(cfg.seed))
    return figures


def _publish_evaluation(out: Path, scenes: dict, results: dict, title: str, figures: dict, model, loggers) -> None:
    """Write the evaluation's files as one set (``results.json`` last: never beside the tables
    of another run, even in a reused run folder) and its figures to TensorBoard."""
    from mpf_train.report import results_csv, results_markdown, write_parquet_atomic

    with publish_set(out, last="results.json") as stage:
        write_parquet_atomic(scenes, stage / "scenes.parquet")
        write_text_atomic(results_markdown(results, title), stage / "table1.md")
        write_text_atomic(results_csv(results), stage / "table1.csv")
        for tag, fig in figures.items():
            save_figure(fig, stage / f"{tag.replace('/', '_')}.png")
        write_json_atomic({"runtime": model.runtime, "device": str(model.device), "torch_threads": torch.get_num_threads()},
                          stage / "runtime.json")  # timings vary run to run: kept out of results.json
        write_json_atomic(results, stage / "results.json")
    for lg in loggers:
        if isinstance(lg, L.pytorch.loggers.TensorBoardLogger):
            for tag, fig in figures.items():
                lg.experiment.add_figure(tag, fig, global_step=0, close=False)
            lg.experiment.flush()


def _print_evaluation(results: dict, title: str, model, out: Path) -> None:
    from mpf_train.report import claim_lines, paired_sentence, results_table_rich, runtime_table

    console = _console()
    console.print(results_table_rich(results, title))
    if "mpf_minus_static_mdb_all" in results.get("paired", {}):
        console.print(paired_sentence(results["paired"]["mpf_minus_static_mdb_all"]))
    for line in claim_lines(results):
        console.print(line)
    for name, b in results["belief"].items():
        console.print(f"MPF belief in {name}: mean {b['mean']:.3f}, 5-95 % {b['q05']:.3f}-{b['q95']:.3f}, "
                      f"mean range within an evaluation episode {b['mean_episode_range']:.3f}")
    if model.runtime:
        console.print(runtime_table(model.runtime, model.fused_names))
    console.print(f"results: {out / 'results.json'}  table: {out / 'table1.md'}  scenes: {out / 'scenes.parquet'}")


def evaluate(cfg: DictConfig, model=None, dm=None, verbose: bool = True) -> dict:
    """Roll MPF over every episode of ``eval_split`` and evaluate the learned, RH and
    constant-velocity predictors, the static mixture and MPF on the same samples; write Table 1
    (terminal, Markdown, CSV, ``results.json``), the per-scene values (Parquet), the figures
    and the runtime breakdown to the run folder. The learned predictor's weights come from
    ``ckpt_path`` (or ``model``, already trained, in the pipeline). ``verbose=False`` (the
    shift suite) prints one line instead of the table, the claims and the runtime."""
    from mpf_train.report import evaluation_results

    dm = dm if dm is not None else instantiate(cfg.data)
    model, load_info = evaluation_model(cfg, model)
    split = cfg.get("eval_split", "test")
    if split not in ("val", "test"):
        raise ValueError(f"eval_split={split!r}: choose one of ['test', 'val']")
    trainer, loggers = _evaluation_trainer(cfg)
    _check_eval_split(dm, split)
    scenes, cache_info = _evaluation_scenes(cfg, dm, model, trainer, split)
    if scenes is None:
        return {"results": None, "metrics": {k: float(v) for k, v in trainer.callback_metrics.items()}}
    if not scenes:
        raise ValueError(f"evaluation on the {split!r} split saw no scene with an observed future")
    ev = cfg.get("evaluation") or {}
    results = evaluation_results(scenes, model.rows, model.fused_names, alpha=float(ev.get("cvar_alpha", 0.1)),
                                 num_bootstrap=int(ev.get("num_bootstrap", 1000)), seed=int(cfg.seed))
    _evaluation_record(cfg, results, dm, model, split, load_info, cache_info)
    out = _output_dir(cfg)
    title = f"Table 1: {split} split, N = {results['num_samples']}, {results['num_scenes']:,} scenes"
    _publish_evaluation(out, scenes, results, title, _evaluation_figures(cfg, model, scenes), model, loggers)
    if verbose:
        _print_evaluation(results, title, model, out)
    else:
        _console().print(f"{title}: {out / 'results.json'}")
    return {"results": results, "metrics": {k: float(v) for k, v in trainer.callback_metrics.items()}}


def _fuser_settings(cfg: DictConfig) -> list[dict]:
    """Every combination of ``fuser_selection.grid`` (update, eta, gamma, scale)."""
    import itertools

    grid = cfg.fuser_selection.grid
    keys = ("update", "eta", "gamma", "scale")
    return [dict(zip(keys, values)) for values in itertools.product(*(list(grid[k]) for k in keys))]


def _fuser_of(cfg: DictConfig, model, setting: dict):
    """A fuser of ``cfg.model.fuser`` with ``setting``'s update form, eta, gamma and scale of
    Gamma, sized for ``model``'s fused predictors."""
    factory = instantiate(cfg.model.fuser, update=setting["update"], eta=float(setting["eta"]),
                          gamma=float(setting["gamma"]))
    fuser = factory(num_predictors=len(model.fused_names))
    with torch.no_grad():
        fuser.performance_metric.log_scale.fill_(math.log(float(setting["scale"])))
    return fuser


def select_fuser(cfg: DictConfig, model, dm, cache_root: Path) -> dict:
    """The fuser setting of ``fuser_selection.grid`` with the lowest MPF MDB over all rows on
    ``fuser_selection.split`` (validation), evaluated from one prediction cache of that split:
    returns the chosen ``setting`` and every setting's MDB (``table``)."""
    from mpf_train import prediction_cache as pc
    from mpf_train.metrics import SCENE_METRICS, cvar, mean_difference_from_best
    from mpf_train.report import PAPER_ROWS

    split = str(cfg.fuser_selection.split)
    _check_eval_split(dm, split)
    trainer = _trainer(cfg, logger=False, callbacks=[c for c in _instantiate_list(cfg.get("callbacks"))
                                                     if isinstance(c, L.pytorch.callbacks.ProgressBar)],
                       enable_checkpointing=False)
    _evaluate_with_cache(cfg, dm, model, trainer, split, cache_root)  # makes the cache if needed
    key = pc.cache_key(prediction_cache_parts(cfg, dm, model, split))
    cache = pc.open_cached(cache_root / f"{split}-{key}")
    original = model.mpf.fuser
    table = []
    try:
        for setting in _fuser_settings(cfg):
            model.mpf.fuser = _fuser_of(cfg, model, setting)
            scenes = pc.evaluate_from_cache(cache, model.mpf, bool(model.hparams.static_mixture))
            point = {r: {m: {"mean": float(np.nanmean(scenes[f"{r}/{m}"])),
                             "cvar": float(cvar(np.asarray(scenes[f"{r}/{m}"])[np.isfinite(scenes[f"{r}/{m}"])],
                                                float(cfg.evaluation.cvar_alpha)))}
                         for m in SCENE_METRICS} for r in model.rows}
            mdb_all = mean_difference_from_best(point, model.rows)
            paper = [r for r in PAPER_ROWS if r in model.rows]
            mdb_paper = mean_difference_from_best(point, paper) if len(paper) == len(PAPER_ROWS) else {}
            table.append({**setting, "mdb_all": mdb_all["mpf"], "mdb_paper": mdb_paper.get("mpf"),
                          "static_mdb_all": mdb_all.get("static")})
    finally:
        model.mpf.fuser = original
    best = min(table, key=lambda row: row["mdb_all"])
    return {"split": split, "criterion": "MPF's MDB over all rows (the static mixture and constant velocity included)",
            "setting": {k: best[k] for k in ("update", "eta", "gamma", "scale")}, "table": table, "cache": str(cache.meta.get("split"))}


def fuser_setting(fuser) -> dict:
    """A fuser's setting as :func:`_fuser_settings` lists them: update form, eta, gamma and the
    scale of Gamma (rounded to 6 digits, as the grid writes them)."""
    return {"update": fuser.update_form, "eta": round(float(fuser.eta.detach()), 6),
            "gamma": round(float(fuser.gamma.detach()), 6),
            "scale": round(float(fuser.performance_metric.scale.detach()), 6)}


def _selection_table(selection: dict, paper_setting: dict, top: int = 6) -> Table:
    table = Table(title=f"Fuser chosen on the {selection['split']} split by {selection['criterion']} "
                        f"({len(selection['table'])} settings; the best {top} and the paper's)")
    for col in ("update", "eta", "gamma", "scale", "MDB all (%)", "MDB paper 3 (%)"):
        table.add_column(col, justify="right")
    rows = sorted(selection["table"], key=lambda r: r["mdb_all"])
    shown = rows[:top] + [r for r in rows[top:] if all(r[k] == paper_setting[k] for k in paper_setting)]
    for r in shown:
        table.add_row(str(r["update"]), f"{r['eta']:g}", f"{r['gamma']:g}", f"{r['scale']:g}", f"{r['mdb_all']:.2f}",
                      "-" if r["mdb_paper"] is None else f"{r['mdb_paper']:.2f}")
    return table


def pipeline(cfg: DictConfig) -> dict:
    """The README's main job: build the data, train the learned predictor, choose the fuser's
    settings on the validation split from one pass of the predictors (``fuser_selection``),
    then evaluate the test split once, from one pass too: Table 1 with the paper's fuser
    settings (the run folder) and with the chosen ones (``chosen/``). ``train=false
    ckpt_path=<last.ckpt>`` runs the stages after training on a trained checkpoint's weights
    (e.g. after a change of the RH predictor, which training does not touch)."""
    import time

    clock = {"start": time.perf_counter()}
    trained = train_learned(cfg, return_model=True)
    clock["trained"] = time.perf_counter()
    model, dm = trained.pop("model"), trained.pop("datamodule")
    with open_dict(cfg):
        # for the record: the weights evaluated are in memory (train=false: the checkpoint they came from)
        cfg.ckpt_path = trained["last_checkpoint"] or cfg.get("ckpt_path") or None
    selection = None
    if cfg.get("fuser_selection") and model.mpf is not None:
        out = _output_dir(cfg)
        cache_root = Path(str(cfg.evaluation.get("prediction_cache") or out / "prediction_cache"))
        with open_dict(cfg):
            cfg.evaluation.prediction_cache = str(cache_root)
        selection = select_fuser(cfg, model, dm, cache_root)
        write_json_atomic(selection, out / "fuser_selection.json")
        _console().print(_selection_table(selection, fuser_setting(model.mpf.fuser)))
    clock["selected"] = time.perf_counter()
    ev = evaluate(cfg, model=model, dm=dm)
    clock["evaluated"] = time.perf_counter()
    result = {**trained, "results": ev["results"], "metrics": {**trained["metrics"], **ev["metrics"]}}
    if selection is not None:
        chosen_cfg = cfg.copy()
        with open_dict(chosen_cfg):
            chosen_cfg.paths.output_dir = str(Path(cfg.paths.output_dir) / "chosen")
        original = model.mpf.fuser
        model.mpf.fuser = _fuser_of(cfg, model, selection["setting"])
        try:
            _console().print(f"the fuser chosen on {selection['split']}: {selection['setting']}")
            chosen = evaluate(chosen_cfg, model=model, dm=dm)
        finally:
            model.mpf.fuser = original
        result.update(results_chosen=chosen["results"], selection=selection)
    clock["done"] = time.perf_counter()
    stages = [("data and training", "start", "trained"), ("fuser selection (val pass + grid)", "trained", "selected"),
              ("test split, paper settings (test pass)", "selected", "evaluated"), ("test split, chosen settings", "evaluated", "done")]
    timing = {name: round(clock[b] - clock[a], 1) for name, a, b in stages if a in clock and b in clock}
    timing["total"] = round(clock["done"] - clock["start"], 1)
    if _is_global_zero():
        write_json_atomic(timing, _output_dir(cfg) / "pipeline_timing.json")
        _console().print("main job, seconds per stage (set-up not included): " + ", ".join(f"{k} {v:.0f}" for k, v in timing.items()))
    result["timing"] = timing
    return result


def compare_finetune(cfg: DictConfig) -> dict:
    """Evaluate MPF built from ``before_ckpt`` (a train_learned checkpoint: the learned weights,
    the RH predictor and the fuser of the config) and from ``after_ckpt`` (a finetune_fuser
    checkpoint: every predictor and the fuser) on the same scenes of ``eval_split``, each as
    ``experiment=evaluate`` into ``before/`` and ``after/``, then print the Table-1 set of both
    side by side (``comparison.md``, ``comparison.json``)."""
    import copy

    from mpf_train.report import compare_results, comparison_markdown, read_scenes, results_table_rich

    out = _output_dir(cfg)
    runs = {}
    for tag in ("before", "after"):
        ckpt = cfg.get(f"{tag}_ckpt")
        if not ckpt:
            raise ValueError(f"experiment=compare_finetune needs {tag}_ckpt=<checkpoint>")
        sub = copy.deepcopy(cfg)
        with open_dict(sub):
            sub.ckpt_path = ckpt
            sub.paths.output_dir = str(out / tag)
        runs[tag] = evaluate(sub)["results"]
    if not _is_global_zero():
        return {"comparison": None, "runs": runs}
    ev = cfg.get("evaluation") or {}
    res = compare_results(read_scenes(out / "before" / "scenes.parquet"), read_scenes(out / "after" / "scenes.parquet"),
                          runs["before"]["rows"], float(ev.get("cvar_alpha", 0.1)), int(ev.get("num_bootstrap", 1000)),
                          int(cfg.seed))
    res.update({"before_ckpt": cfg.before_ckpt, "after_ckpt": cfg.after_ckpt, "split": cfg.get("eval_split", "test"),
                "fuser_before": runs["before"].get("fuser"), "fuser_after": runs["after"].get("fuser")})
    title = f"Before / after fine-tuning through the fuser: {res['split']} split"
    write_text_atomic(comparison_markdown(res, title), out / "comparison.md")
    write_json_atomic(res, out / "comparison.json")
    console = _console()
    console.print(results_table_rich(res, title))
    for line in comparison_markdown(res, title).splitlines():
        if line and not line.startswith(("|", "#")):
            console.print(line)
    console.print(f"comparison: {out / 'comparison.md'}")
    return {"comparison": res, "runs": runs}
