"""Callbacks of the project's runs."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelSummary, TQDMProgressBar
from lightning.pytorch.plugins.io import TorchCheckpointIO

from mpf_train.atomic import atomic_path


class StepsProgressBar(TQDMProgressBar):
    """Lightning's TQDM bar with an epoch total of the batches that will run in that epoch:
    with ``max_steps`` set, ``min(batches per epoch, (max_steps - steps done) x
    accumulate_grad_batches)``. Lightning's own bar only counts the steps when ``max_epochs ==
    -1``, so a 400-step run in an epoch of 1,078 batches showed ``400/1078`` when it ended."""

    @property
    def total_train_batches(self) -> int | float:
        total = super().total_train_batches
        max_steps = self.trainer.max_steps
        if max_steps is not None and max_steps > 0 and total != float("inf"):
            left = (max_steps - self.trainer.global_step) * self.trainer.accumulate_grad_batches
            total = min(total, max(left, 0))
        return total


class ParameterSummary(ModelSummary):
    """The model summary printed when training starts: every module down to ``max_depth``
    levels that holds parameters (at the default 3: MPF, each predictor and the fuser) with its
    type, its parameter count and how many of them train (0 for a group frozen in fine-tuning),
    then the totals.

    It replaces Lightning's default summary (the Trainers of :mod:`mpf_train.run` add it unless
    the callbacks hold a model summary or ``trainer.enable_model_summary`` is false), whose
    FLOPs column and "Total FLOPs" are measured only by running the module's
    ``example_input_array``; this module has none, so they read 0."""

    def __init__(self, max_depth: int = 3):
        super().__init__(max_depth=max_depth)

    def rows(self, pl_module: L.LightningModule) -> list[tuple[str, str, int, int]]:
        """``(name, type, parameters, trained parameters)`` of each module listed."""
        rows = []
        for name, module in pl_module.named_modules():
            if not name or name.count(".") >= self._max_depth:
                continue
            params = list(module.parameters())
            if params:
                rows.append((name, type(module).__name__, sum(p.numel() for p in params),
                             sum(p.numel() for p in params if p.requires_grad)))
        return rows

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._max_depth or not trainer.is_global_zero:
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{type(pl_module).__name__}: parameters")
        table.add_column("module")
        table.add_column("type")
        table.add_column("parameters", justify="right")
        table.add_column("trained", justify="right")
        for name, kind, total, trained in self.rows(pl_module):
            table.add_row("  " * name.count(".") + name.rsplit(".", 1)[-1], kind, f"{total:,}", f"{trained:,}")
        params = list(pl_module.parameters())
        total = sum(p.numel() for p in params)
        trained = sum(p.numel() for p in params if p.requires_grad)
        table.add_section()
        table.add_row("total", "", f"{total:,}", f"{trained:,}")
        console = Console() if Console().is_terminal else Console(width=150)
        console.print(table)


class LastCheckpoint(L.Callback):
    """Keeps ``<dirpath>/last.ckpt`` at the latest weights: after every validation and at the
    final training step (``max_steps`` or the last batch of the last epoch).

    Lightning's ``ModelCheckpoint(save_last=True)`` only refreshes ``last.ckpt`` when it saves a
    top-k checkpoint, so a run whose last validation did not improve the monitored metric (or
    that stops between two validations) left ``last.ckpt`` at older weights. Saved inside the
    training loop, so resuming from it continues the epoch (``ckpt_path=.../last.ckpt``).
    Writes are atomic (Lightning's checkpoint IO)."""

    def __init__(self, dirpath: str, filename: str = "last"):
        self.dirpath = Path(dirpath)
        self.filename = filename
        self._saved_step = -1

    @property
    def path(self) -> Path:
        return self.dirpath / f"{self.filename}.ckpt"

    def _save(self, trainer: L.Trainer) -> None:
        if trainer.sanity_checking or trainer.fast_dev_run or self._saved_step == trainer.global_step:
            return
        trainer.save_checkpoint(self.path, weights_only=False)  # the full trainer state, to resume from
        self._saved_step = trainer.global_step

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.state.fn == "fit":
            self._save(trainer)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        max_steps = trainer.max_steps
        last_step = max_steps is not None and max_steps > 0 and trainer.global_step >= max_steps
        last_batch = (trainer.max_epochs is not None and trainer.current_epoch >= trainer.max_epochs - 1
                      and batch_idx + 1 >= trainer.num_training_batches)
        if last_step or last_batch:
            self._save(trainer)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO, durable and with clear errors: a checkpoint is written to a
    temporary file, fsynced and renamed over the target (:func:`mpf_train.atomic.atomic_path`),
    so a full disk or a killed process leaves the previous ``last.ckpt`` intact; resuming from
    a truncated or corrupt file is an error naming it. Loads with ``weights_only=True`` (this
    project's checkpoints hold tensors and plain containers only)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO takes no storage_options, got {storage_options!r}")
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)

    def load_checkpoint(self, path, map_location: Any = None, weights_only: bool | None = None) -> dict[str, Any]:
        """Always ``weights_only=True`` (a request to unpickle is refused: nothing this project
        writes needs it, and unpickling a file runs whatever code it holds)."""
        if weights_only is False:
            raise ValueError(f"refusing to unpickle {path}: checkpoints load with weights_only=True")
        # not every file written through here is a full checkpoint (ddp_spawn hands the weights back
        # as a bare state dict), so no "state_dict" key is required
        return read_checkpoint(path, map_location or "cpu", require_state_dict=False)


def read_checkpoint(path, map_location: Any = "cpu", require_state_dict: bool = True) -> dict[str, Any]:
    """A checkpoint read with ``weights_only=True``; a missing file is a ``FileNotFoundError``, an
    unreadable one (or, with ``require_state_dict``, one without a ``state_dict``) a
    ``ValueError``, both naming the file."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
        if require_state_dict:
            ckpt["state_dict"]
    except Exception as exc:
        raise ValueError(f"checkpoint {path} is unreadable or corrupt ({type(exc).__name__}: {exc})") from exc
    return ckpt


__all__ = ["AtomicCheckpointIO", "LastCheckpoint", "ParameterSummary", "read_checkpoint"]
