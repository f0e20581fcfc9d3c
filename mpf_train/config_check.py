"""Start-up checks of a run's config: an out-of-range value is an error naming its key before
any data is simulated, read or cached. Unknown keys are checked first, by
:mod:`mpf_train.config_schema` (the schema of the run's own keys when Hydra composes, and
every ``_target_`` node against its target's signature)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

_MISSING = object()


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# key, the test, what it must be; a key that is absent (e.g. no RH predictor) is not checked
CHECKS: list[tuple[str, Callable[[Any], bool], str]] = [
    ("model.fuser.eta", lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    ("model.fuser.gamma", lambda v: _number(v) and 0 <= v < 1, "a number in [0, 1)"),
    ("model.fuser.performance_metric.scale", lambda v: _number(v) and v > 0, "a number > 0"),
    ("model.num_samples", lambda v: _int(v) and v >= 1, "an integer >= 1 (N)"),
    ("model.sampling.max_batch", lambda v: v is None or (_int(v) and v >= 1), "an integer >= 1 or null"),
    ("model.rh.boltzmann.temperature", lambda v: _number(v) and v > 0, "a number > 0 (zeta)"),
    ("model.rh.hierarchy.base", lambda v: _number(v) and v > 2, "a number > 2 (a, so the reward keeps the rank order)"),
    ("model.rh.density.sigma", lambda v: _number(v) and v > 0, "a number > 0 (m)"),
    ("model.finetune.elbo_weight", lambda v: _number(v) and v >= 0, "a number >= 0"),
    ("data.loader.batch_size", lambda v: _int(v) and v >= 1, "an integer >= 1"),
    ("data.loader.eval_batch_size", lambda v: _int(v) and v >= 1, "an integer >= 1"),
    ("data.loader.episodes_per_batch", lambda v: _int(v) and v >= 1, "an integer >= 1"),
    ("data.loader.num_workers", lambda v: _int(v) and v >= 0, "an integer >= 0"),
    ("data.episodes.train_windows", lambda v: v is None or (_int(v) and v >= 0), "an integer >= 0 or null (0 / null: sample batches)"),
    ("data.source.dt", lambda v: _number(v) and v > 0, "a number > 0 (s)"),
    ("evaluation.cvar_alpha", lambda v: _number(v) and 0 < v <= 1, "a number in (0, 1]"),
    ("evaluation.num_bootstrap", lambda v: _int(v) and v >= 1, "an integer >= 1"),
    ("seed", _int, "an integer"),
]


TRAINING_TASKS = ("train_learned", "finetune_fuser", "pipeline")  # the tasks that fit the module (when train is true)


def check_config(cfg: DictConfig) -> None:
    """Raise ``ValueError`` naming the first key whose value is out of range (see ``CHECKS``),
    when the data's time step ``data.source.dt`` is not a whole multiple of the simulation
    step ``data.source.step_length``, and when a task that trains with
    ``model.finetune.train_mode=fused`` has no episode windows (``data.episodes.train_windows`` < 1 or null)."""
    for key, ok, what in CHECKS:
        value = OmegaConf.select(cfg, key, default=_MISSING)
        if value is _MISSING:
            continue
        if not ok(value):
            raise ValueError(f"config: {key} = {value!r} must be {what}")
    dt, step = OmegaConf.select(cfg, "data.source.dt"), OmegaConf.select(cfg, "data.source.step_length")
    if _number(dt) and _number(step) and step > 0:
        ratio = dt / step
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"config: data.source.dt = {dt!r} must be a whole multiple of data.source.step_length = {step!r} "
                             "(samples are taken every dt from a simulation advancing step_length at a time)")
    for key in ("ckpt_path", "model.finetune.learned_init", "before_ckpt", "after_ckpt"):
        value = OmegaConf.select(cfg, key, default=None)
        if value not in (None, "", "???") and not Path(str(value)).is_file():
            raise ValueError(f"config: {key} = {value!r} is not a file")
    trains = cfg.get("task") in TRAINING_TASKS and cfg.get("train", True)
    windows = OmegaConf.select(cfg, "data.episodes.train_windows", default=None)
    if trains and OmegaConf.select(cfg, "model.finetune.train_mode", default=None) == "fused" and not (_int(windows) and windows >= 1):
        raise ValueError(f"config: data.episodes.train_windows = {windows!r} must be an integer >= 1 with model.finetune.train_mode=fused: "
                         "the fused loss trains on episode windows of that many steps (0 / null trains on sample batches, "
                         "which it cannot use); experiment=finetune_fuser sets 8")
    split = OmegaConf.select(cfg, "eval_split")
    if cfg.get("task") in ("evaluate", "pipeline", "compare_finetune") and split not in ("val", "test"):
        raise ValueError(f"config: eval_split = {split!r} must be 'val' or 'test'")


__all__ = ["CHECKS", "check_config"]
