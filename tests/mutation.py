"""Mutation testing of the modules whose bugs silently change results (``make mutation``).

    python tests/mutation.py                 # every module below
    python tests/mutation.py fusion metrics  # some of them (by the keys of MODULES)

Each module is mutated by mutmut (one small change at a time: an operator, a constant, a
comparison, an argument dropped) in its own copy of the working tree under ``.mutation/<key>``,
and each mutant runs the tests of that module's selection that reach the mutated function
(mutmut records which tests call what in a first run). A mutant the tests do not notice
*survives*: either the tests miss a bug of that shape, or the mutant is *equivalent* (it
cannot change any result; listed in ``tests/mutation_equivalent/<key>.txt`` with one line of
why).
The score per module is ``killed / (mutants - equivalent)`` (a mutant that hangs the tests
or crashes the interpreter counts as killed); the target is >= 90 %.

Prints one table (module, mutants, killed, equivalent, surviving, no test, timeout, score) and
the surviving mutants that are not listed as equivalent (``mutmut show <name>`` in the
module's folder shows the change). Not part of ``make test``: a full run takes about an hour
on 2 cores.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / ".mutation"
EQUIVALENT = ROOT / "tests" / "mutation_equivalent"  # <key>.txt per module

#: key -> (the file mutated, the tests that may kill its mutants, the functions mutated: mutmut
#: name globs, None = the whole file). The learned model's loss is its loss and what only the
#: loss uses (the latent posterior, the annealing, the logit clip).
MODULES: dict[str, tuple[str, list[str], list[str] | None]] = {
    "fusion": ("models/fusion.py", ["tests/test_fusion.py", "tests/test_fusion_reference.py", "tests/test_properties.py",
                                    "tests/test_module.py", "tests/test_log_prob.py", "tests/test_fusion_mutants.py"], None),
    "metrics": ("mpf_train/metrics.py", ["tests/test_metrics.py", "tests/test_metrics_mutants.py", "tests/test_module.py",
                                         "tests/test_intervals.py"], None),
    "density": ("models/density.py", ["tests/test_log_prob.py", "tests/test_fusion.py", "tests/test_fusion_reference.py",
                                      "tests/test_trajectron.py", "tests/test_constant_velocity.py",
                                      "tests/test_density_mutants.py"], None),
    "hierarchy": ("rules/hierarchy.py", ["tests/test_hierarchy.py", "tests/test_hierarchy_mutants.py",
                                         "tests/test_rh_reward_reference.py", "tests/test_rh_hierarchy_order.py",
                                         "tests/test_rules.py", "tests/test_rh_predictor.py"], None),
    "trajectron_loss": ("models/trajectron.py", ["tests/test_trajectron_loss.py", "tests/test_trajectron.py",
                                                 "tests/test_trajectron_modes.py"],
                        ["models.trajectron.xǁTrajectronǁloss__mutmut_*", "models.trajectron.xǁTrajectronǁannealed__mutmut_*",
                         "models.trajectron.x_sigmoid_anneal__mutmut_*", "models.trajectron.xǁTrajectronǁ_clip_logits__mutmut_*",
                         "models.trajectron.xǁTrajectronǁq_z_log_probs__mutmut_*",
                         "models.trajectron.xǁTrajectronǁp_z_log_probs__mutmut_*"]),
}

CONFIG = """
[tool.mutmut]
source_paths = ["models", "rules", "geometry", "mpf_train"]
only_mutate = [{module!r}]
also_copy = ["configs", "docs", "train.py"]
pytest_add_cli_args_test_selection = {tests!r}
pytest_add_cli_args = ["-p", "no:cacheprovider", "-m", "not slow", "-q"]
process_isolation = "forkserver"
"""


def equivalent(key: str) -> dict[str, str]:
    """``tests/mutation_equivalent/<key>.txt``: lines ``<mutant name>: <why it cannot change a
    result>`` (``#`` starts a comment line)."""
    path = EQUIVALENT / f"{key}.txt"
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines() if path.exists() else []:
        line = line.strip()
        if line and not line.startswith("#"):
            name, sep, why = line.partition(": ")
            if not sep or not why.strip():
                raise SystemExit(f"{path}: every entry is '<mutant>: <why>', got {line!r}")
            out[name.strip()] = why.strip()
    return out


def prepare(key: str) -> Path:
    """A fresh copy of the working tree (tracked and new, non-ignored files) with the module's
    mutmut configuration appended to its ``pyproject.toml``."""
    module, tests, _ = MODULES[key]
    work = WORK / key
    if work.exists():
        shutil.rmtree(work)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, check=True,
                           capture_output=True, text=True).stdout.splitlines()
    for rel in files:
        src = ROOT / rel
        if src.is_file():
            dst = work / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    pyproject = work / "pyproject.toml"
    text = pyproject.read_text(encoding="utf-8")
    if "[tool.mutmut]" in text:
        text = text[: text.index("[tool.mutmut]")]
    pyproject.write_text(text + CONFIG.format(module=module, tests=tests), encoding="utf-8")
    return work


def run(key: str, max_children: int) -> dict[str, str]:
    """Mutate ``MODULES[key]``, run its mutants; returns ``{mutant name: status}``."""
    _, _, functions = MODULES[key]
    work = prepare(key)
    mutmut = [sys.executable, "-m", "mutmut"]
    env = {**os.environ, "PYTHONPATH": ""}
    subprocess.run([*mutmut, "run", "--max-children", str(max_children), *(functions or [])], cwd=work, env=env,
                   check=True)
    listing = subprocess.run([*mutmut, "results", "--all", "true"], cwd=work, env=env, check=True,
                             capture_output=True, text=True).stdout
    status = {}
    for line in listing.splitlines():
        name, sep, state = line.strip().rpartition(": ")
        if sep:
            status[name] = state
    if functions:  # only the selected functions count (the others are generated, not run)
        import fnmatch

        status = {n: s for n, s in status.items() if any(fnmatch.fnmatchcase(n, f) for f in functions)}
    return status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("modules", nargs="*", help=f"some of {list(MODULES)} (default: all)")
    ap.add_argument("--max-children", type=int, default=2)
    args = ap.parse_args(argv)
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        ap.error(f"unknown module(s) {unknown}; choose from {list(MODULES)}")
    rows, surviving = [], []
    for key in args.modules or list(MODULES):
        equiv = equivalent(key)
        status = run(key, args.max_children)
        counts: dict[str, int] = {}
        for name, state in status.items():
            state = "equivalent" if state == "survived" and name in equiv else state
            counts[state] = counts.get(state, 0) + 1
            if state == "survived":
                surviving.append(name)
        stale = [n for n in equiv if status.get(n) != "survived"]
        total = len(status)
        # a mutant that hangs the tests (timeout) or crashes the interpreter (segfault) is detected
        killed = counts.get("killed", 0) + counts.get("timeout", 0) + counts.get("segfault", 0)
        scored = total - counts.get("equivalent", 0)
        score = 100.0 * killed / scored if scored else float("nan")
        rows.append((key, MODULES[key][0], total, killed, counts.get("equivalent", 0), counts.get("survived", 0),
                     counts.get("no tests", 0), counts.get("timeout", 0), score))
        if stale:
            print(f"{key}: listed as equivalent but not surviving now (remove from {EQUIVALENT.name}/{key}.txt): {stale}")
    print()
    print("| module | file | mutants | killed | equivalent | surviving | no test | timeout | score |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for key, path, total, killed, eq, surv, none, timeout, score in rows:
        print(f"| {key} | `{path}` | {total} | {killed} | {eq} | {surv} | {none} | {timeout} | {score:.1f} % |")
    if surviving:
        print("\nsurviving (not listed as equivalent):")
        for name in surviving:
            print("  " + name)
    return 0 if all(r[-1] >= 90.0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
