"""Collect a hydra multirun of ``experiment=evaluate`` into one table (the paper's Table 3).

    python -m mpf_train.sweep logs/evaluate/multiruns/<time> [--sort mdb_paper]

Reads every job's ``results.json`` and ``.hydra/overrides.yaml``, prints one row per job (the
swept values, MPF's MDB over the paper's three rows and over all rows, the static mixture's MDB
over all rows, MPF's minus the static mixture's with the upper end of its paired 95 % interval,
MPF's mean minADE and ADE, the belief's 5-95 % range) and writes ``sweep.md`` and
``sweep.csv`` into the multirun folder. Jobs without ``results.json`` (failed or unfinished)
are listed as missing, never silently dropped. Rows without a value in the sorted column (NaN:
``mdb_paper`` needs a learned predictor) come last; when no row has one the table is sorted by
``mdb_all`` (else minADE, ADE, the job) and says so.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import yaml
from rich.console import Console
from rich.table import Table

from mpf_train.atomic import write_text_atomic


def collect(folder: str | Path) -> tuple[list[dict], list[str]]:
    """``(rows, missing)``: one dict per finished job (``overrides`` and the figures), and the
    job folders without ``results.json``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"no multirun folder {folder}")
    rows, missing = [], []
    for job in sorted((p for p in folder.iterdir() if (p / ".hydra").is_dir()), key=lambda p: int(p.name) if p.name.isdigit() else p.name):
        overrides = yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text()) or []
        swept = dict(o.split("=", 1) for o in overrides if "=" in o and not o.startswith(("ckpt_path", "experiment", "hparams_search")))
        res_path = job / "results.json"
        if not res_path.is_file():
            missing.append(job.name)
            continue
        res = json.loads(res_path.read_text())
        mdb = res["mdb"]
        mpf = res["table"].get("mpf", {})
        belief = next(iter(res.get("belief", {}).values()), {})
        rows.append({
            "job": job.name, **swept,
            "mdb_paper": mdb.get("paper", {}).get("mpf", float("nan")),
            "mdb_all": mdb["all"].get("mpf", float("nan")),
            "mdb_all_static": mdb["all"].get("static", float("nan")),
            "mpf_minus_static": res.get("paired", {}).get("mpf_minus_static_mdb_all", {}).get("difference", float("nan")),
            "diff_ci_high": res.get("paired", {}).get("mpf_minus_static_mdb_all", {}).get("ci_high", float("nan")),
            "mpf_min_ade": mpf.get("min_ade", {}).get("mean", float("nan")),
            "mpf_ade": mpf.get("ade", {}).get("mean", float("nan")),
            "belief_q05": belief.get("q05", float("nan")),
            "belief_q95": belief.get("q95", float("nan")),
            "split": res.get("split", ""),
        })
    return rows, missing


FIGURES = ("mdb_paper", "mdb_all", "mdb_all_static", "mpf_minus_static", "diff_ci_high", "mpf_min_ade", "mpf_ade", "belief_q05", "belief_q95", "split")


def _swept(rows: list[dict]) -> list[str]:
    """The override keys whose value differs between jobs (constant ones are left out)."""
    keys = [k for k in rows[0] if k not in FIGURES and k != "job"]
    return [k for k in keys if len({str(r.get(k)) for r in rows}) > 1]


def _short(row: dict, swept: list[str]) -> dict:
    """``model.fuser.performance_metric.scale`` -> ``scale``, a group choice
    ``performance_metric@model.fuser.performance_metric`` -> ``performance_metric``."""
    out = {"job": row["job"]}
    for k in swept:
        out[k.split("@")[0].rsplit(".", 1)[-1]] = row.get(k, "")
    out.update({k: row[k] for k in FIGURES})
    return out


SORT_FALLBACKS = ("mdb_all", "mpf_min_ade", "mpf_ade", "job")  # in this order when the chosen column has no value


def _missing(value) -> bool:
    return value is None or value == "" or (isinstance(value, float) and math.isnan(value))


def _sort_key(value):
    """Missing / NaN last; numbers (also numeric strings, e.g. swept values) before other
    strings, never compared with them."""
    if _missing(value):
        return (1, 0, 0.0)
    try:
        number = float(value)
    except (TypeError, ValueError):
        return (0, 1, str(value))
    return (1, 0, 0.0) if math.isnan(number) else (0, 0, number)


def sort_rows(rows: list[dict], column: str) -> tuple[list[dict], str, str | None]:
    """``rows`` sorted ascending by ``column``, rows without a value (missing or NaN) last in
    their job order. When no row has a value there (e.g. ``mdb_paper`` without a learned
    predictor) the first of :data:`SORT_FALLBACKS` that some row has is used instead. Returns
    ``(rows, the column used, a note saying so or None)``."""
    used, note = column, None
    if all(_missing(r.get(column)) for r in rows):
        used = next(c for c in SORT_FALLBACKS if any(not _missing(r.get(c)) for r in rows))
        note = (f"sorted by {used}: {column} has no value in any job"
                + (" (it needs the learned, RH and MPF rows)" if column == "mdb_paper" else ""))
    return sorted(rows, key=lambda r: _sort_key(r.get(used))), used, note


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="a hydra multirun folder of experiment=evaluate")
    ap.add_argument("--sort", default="mdb_paper", help="column to sort by (ascending; jobs without a value last; "
                                                        "a column no job has falls back to mdb_all)")
    args = ap.parse_args(argv)
    rows, missing = collect(args.folder)
    if not rows:
        raise SystemExit(f"no finished job (results.json) in {args.folder}; missing: {missing}")
    rows, _, note = sort_rows(rows, args.sort)
    rows = [_short(r, _swept(rows)) for r in rows]
    keys = list(rows[0].keys())
    table = Table(title=f"Sweep {args.folder} ({rows[0]['split']} split)")
    for k in keys:
        table.add_column(k, justify="left" if k == "job" else "right")
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    for r in rows:
        table.add_row(*[fmt(r.get(k, "")) for k in keys])
    console = Console(width=160)
    console.print(table)
    if note:
        console.print(note)
    if missing:
        console.print(f"[red]jobs without results.json: {', '.join(missing)}[/red]")
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)] + ["| " + " | ".join(fmt(r.get(k, "")) for k in keys) + " |" for r in rows]
    if note:
        md.append(f"\n{note[0].upper()}{note[1:]}.")
    if missing:
        md.append(f"\nMissing (no results.json): {', '.join(missing)}")
    write_text_atomic("\n".join(md) + "\n", Path(args.folder) / "sweep.md")
    write_text_atomic("\n".join([",".join(keys)] + [",".join(fmt(r.get(k, "")) for k in keys) for r in rows]) + "\n",
                      Path(args.folder) / "sweep.csv")
    return rows


if __name__ == "__main__":
    main()
