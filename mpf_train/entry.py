"""The entry point's dispatcher: ``run(cfg)`` checks the config and runs its ``task``.

``train.py`` calls :func:`run`; the tasks themselves live below it: :mod:`mpf_train.run` (prepare
data, train, evaluate, the main job, compare fine-tuning) and :mod:`mpf_train.shift_suite` (which
uses the evaluation of :mod:`mpf_train.run`); no module imports the one that dispatches to it.
"""
from __future__ import annotations

import logging
import warnings

import lightning as L
from omegaconf import DictConfig

from mpf_train.run import (_is_global_zero, _refuse_processes, compare_finetune, evaluate, pipeline, prepare_data,
                           train_learned)
from mpf_train.shift_suite import shift_suite

log = logging.getLogger(__name__)


TASKS = {"prepare_data": prepare_data, "train_learned": train_learned, "finetune_fuser": train_learned,
         "evaluate": evaluate, "pipeline": pipeline, "compare_finetune": compare_finetune, "shift_suite": shift_suite}


def _quiet_known_warnings() -> None:
    """Lightning notices that say nothing about this project's runs."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    warnings.filterwarnings("ignore", message=r".*overridden `transfer_batch_to_device`.*")


class _NoAdvertising(logging.Filter):
    """Drops Lightning's "💡 Tip: ... try installing litlogger / litmodels" records, which every
    Trainer without Lightning's cloud logger or model registry logs at INFO (Lightning 2.5-2.6
    has no switch for them: Lightning-AI/pytorch-lightning#21294)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("💡 Tip:")


_NO_ADVERTISING = _NoAdvertising()


def _terminal_logging() -> None:
    """One line per log message, and no advertising.

    ``import lightning`` gives the ``lightning`` logger a console handler of its own
    (``INFO: ...``) while its ``lightning.fabric`` / ``lightning.pytorch`` children propagate to
    the root logger when it already has handlers (Hydra's job logging, configured before
    ``run`` imports Lightning): every Lightning message was printed twice, once by each. Where the
    root logger has handlers, the ``lightning`` loggers lose their own console handlers and
    propagate, so Hydra's handlers print (and write to the job's log file) each message once;
    without root handlers (Lightning used outside ``train.py``) they are left as they are."""
    if logging.getLogger().handlers:
        for name in ("lightning", "lightning.fabric", "lightning.pytorch"):
            logger = logging.getLogger(name)
            for handler in list(logger.handlers):
                if type(handler) is logging.StreamHandler:  # Lightning's own console handlers (not file handlers)
                    logger.removeHandler(handler)
            logger.propagate = True
    # the tips are logged by lightning.pytorch's rank_zero_info (addFilter keeps one copy)
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_NO_ADVERTISING)


def optimized_value(result: dict, path: str | None):
    """What ``train.py`` returns to a sweeper: ``result`` itself without ``path``, else the
    number at the dotted ``path`` (``results.mdb.paper.mpf``; a key may hold ``/``, e.g.
    ``metrics.val/minADE``). A missing key is an error naming the keys there; a process other
    than rank 0 of a multi-process job returns ``None`` (its ranks' results are not gathered)."""
    if not path:
        return result
    value = result
    for i, key in enumerate(path.split(".")):
        if value is None and not _is_global_zero():
            return None
        if not isinstance(value, dict) or key not in value:
            have = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise KeyError(f"optimized_metric={path!r}: no {key!r} in {'.'.join(path.split('.')[:i]) or 'the result'} "
                           f"(it has {have})")
        value = value[key]
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"optimized_metric={path!r} is a {type(value).__name__}, not a number")
    return float(value)


def run(cfg: DictConfig) -> dict:
    _quiet_known_warnings()
    _terminal_logging()
    task = cfg.get("task")
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {sorted(TASKS)} (experiment=<name>)")
    from mpf_train.config_check import check_config
    from mpf_train.config_schema import validate_config

    validate_config(cfg)  # unknown keys (a typo in any config file) named before any data is touched
    check_config(cfg)  # out-of-range values named before any data is touched
    if cfg.get("tune_malloc", True):
        from mpf_train.allocator import tune_malloc

        got = tune_malloc()
        if not got["applied"]:
            log.info("tune_malloc: glibc's defaults kept (%s)", got["reason"])
    if task in ("pipeline", "compare_finetune"):
        _refuse_processes(cfg, task)
    L.seed_everything(cfg.seed, workers=True)
    return TASKS[task](cfg)
