"""What a ``python train.py`` run may print on the terminal (issue 23): checks of its captured
output (stdout and stderr merged, in order), used by the tests that run train.py."""
from __future__ import annotations

import re

# Hydra's job logging "[time][logger][INFO] - message", Lightning's own handler "INFO: message"
_HYDRA = re.compile(r"\[[^\]]*\]\[[^\]]*\]\[INFO\] - (.*)$")
_LIGHTNING = re.compile(r"^INFO: (.*)$")


def info_messages(output: str) -> list[str]:
    """The message of every INFO log line, in order (whichever handler printed it)."""
    messages = []
    for line in output.splitlines():
        line = line.rsplit("\r", 1)[-1]  # after a progress bar's carriage returns
        m = _HYDRA.search(line) or _LIGHTNING.match(line)
        if m:
            messages.append(m.group(1).strip())
    return messages


def terminal_problems(output: str, trained: bool = True) -> list[str]:
    """What is wrong with a run's terminal output: a log message printed by two handlers (the
    same message on consecutive INFO lines, or in Lightning's own ``INFO:`` format beside
    Hydra's), the seed announced other than once, Lightning's advertising of its cloud services,
    a FLOPs count (Lightning's summary measures none here: it read 0), and, for a run that
    trains (``trained``), a model summary without the predictors' and the fuser's parameters."""
    problems = []
    messages = info_messages(output)
    problems += [f"printed twice: {a!r}" for a, b in zip(messages, messages[1:]) if a == b]
    problems += [f"printed by Lightning's own handler: {line!r}" for line in output.splitlines() if _LIGHTNING.match(line)]
    seeds = sum("Seed set to" in m for m in messages)
    if seeds != 1:
        problems.append(f"'Seed set to' in {seeds} INFO lines, not 1")
    problems += [f"advertising: {line.strip()!r}" for line in output.splitlines() if "litlogger" in line or "litmodels" in line
                 or "Tip:" in line]
    problems += [f"FLOPs: {line.strip()!r}" for line in output.splitlines() if "FLOPs" in line]
    if trained:
        for name, kind in (("learned", "Trajectron"), ("rh", "RHPredictor"), ("fuser", "Fuser")):
            if not re.search(rf"\b{name}\s+│\s+{kind}\s+│\s+[\d,]+\s+│\s+[\d,]+\s+│", output):
                problems.append(f"the model summary has no row of {name} ({kind}) with its parameter counts")
    return problems
