"""No new function over MAX_LINES lines in the project's code (everything but the tests).

A function's length runs from its ``def`` line to its last line (decorators left out, nested
functions counted in their parent and on their own); methods are named ``Class.method``.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("models", "rules", "geometry", "mpf_train", "benchmarks", "train.py")
MAX_LINES = 80

# Functions that are still longer than MAX_LINES, with their length when this test was
# written. This list may only shrink: split a function, then remove it here; never add one.
ALLOWED_LONG: dict[str, int] = {}

# Split into one function per check or stage (issue 23): they must stay short.
SPLIT = (
    "mpf_train/data/validate_files.py::validate_tracks",
    "mpf_train/data/store.py::_pack_split",
    "benchmarks/bench_mpf.py::main",
    "mpf_train/data/samples.py::SampleAssembler.assemble",
    "mpf_train/data/sumo.py::SumoSource.simulate",
    "models/rh_predictor.py::RHPredictor.__init__",
    "models/spline_tree.py::SplineTree._duplicates",
)


def source_files() -> list[Path]:
    files = []
    for name in SOURCES:
        path = ROOT / name
        files.extend([path] if path.is_file() else sorted(path.rglob("*.py")))
    return files


def function_lengths(path: Path) -> dict[str, int]:
    """``{"file::Qualified.name": lines}`` of every function and method in ``path``."""
    rel = path.relative_to(ROOT).as_posix()
    out: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                out[f"{rel}::{name}"] = child.end_lineno - child.lineno + 1
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), filename=str(path)), "")
    return out


def long_functions() -> dict[str, int]:
    lengths: dict[str, int] = {}
    for path in source_files():
        lengths.update(function_lengths(path))
    return {name: n for name, n in lengths.items() if n > MAX_LINES}


def test_the_sources_are_found():
    files = source_files()
    assert ROOT / "train.py" in files and len(files) > 20
    assert not any("tests" in f.relative_to(ROOT).parts or ".venv" in f.relative_to(ROOT).parts for f in files)


def test_no_new_function_over_the_limit():
    found = long_functions()
    new = {name: n for name, n in found.items() if name not in ALLOWED_LONG}
    assert not new, f"functions over {MAX_LINES} lines (split them; do not add them to ALLOWED_LONG): {new}"


def test_the_split_functions_stay_short():
    found = long_functions()
    assert not set(SPLIT) & set(ALLOWED_LONG)
    assert not set(SPLIT) & set(found)
    lengths: dict[str, int] = {}
    for path in {ROOT / name.split("::")[0] for name in SPLIT}:
        lengths.update(function_lengths(path))
    assert all(name in lengths for name in SPLIT), "a split function was renamed: update SPLIT"
    # every function of these files is within the limit, not only the split ones
    assert not {name: n for name, n in lengths.items() if n > MAX_LINES}
