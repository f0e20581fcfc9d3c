"""The README's results section, written from the main job's run folders (never by hand).

    python -m mpf_train.readme_results <run> [--seeds <run> <run> ...] [--write README.md]

``<run>`` is an ``experiment=pipeline`` run folder: ``results.json`` (Table 1, the paper's
fuser settings), ``chosen/results.json`` (the settings chosen on val), ``fuser_selection.json``
and ``pipeline_timing.json``. ``--seeds`` adds the spread of the headline figures over runs
that differ only in their training seed (the first run may be one of them). ``--write`` replaces
the block between ``<!-- results:begin -->`` and ``<!-- results:end -->`` of that file
(atomically); without it the block is printed.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpf_train.atomic import write_text_atomic
from mpf_train.report import results_markdown

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"

#: (label, getter, depends on the fuser) of the figures whose spread over training seeds is
#: reported (a predictor's own row is the same under either fuser setting: shown once)
SPREAD_FIGURES = [
    ("learned mean ADE (m)", lambda r: r["table"]["learned"]["ade"]["mean"], False),
    ("learned mean minADE (m)", lambda r: r["table"]["learned"]["min_ade"]["mean"], False),
    ("RH mean minADE (m)", lambda r: r["table"]["rh"]["min_ade"]["mean"], False),
    ("MPF mean ADE (m)", lambda r: r["table"]["mpf"]["ade"]["mean"], True),
    ("MPF mean minADE (m)", lambda r: r["table"]["mpf"]["min_ade"]["mean"], True),
    ("MDB paper 3, MPF (%)", lambda r: r["mdb"]["paper"]["mpf"], True),
    ("MDB all rows, MPF (%)", lambda r: r["mdb"]["all"]["mpf"], True),
    ("MPF minus static, MDB all rows (points)", lambda r: r["paired"]["mpf_minus_static_mdb_all"]["difference"], True),
]


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{path} is missing: is {path.parent} a finished experiment=pipeline run folder?") from err


def load_run(run: Path) -> dict:
    """The files of one pipeline run folder (``chosen``, ``selection`` and ``timing`` may be absent)."""
    run = Path(run)
    out = {"path": str(run), "paper": _read(run / "results.json")}
    for key, name in (("chosen", "chosen/results.json"), ("selection", "fuser_selection.json"), ("timing", "pipeline_timing.json")):
        if (run / name).exists():
            out[key] = _read(run / name)
    return out


def spread(values: list[float]) -> dict:
    """Mean, sample standard deviation (``ddof=1``; 0 for one value), min, max."""
    v = np.asarray(values, dtype=np.float64)
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


def spread_markdown(runs: list[dict]) -> str:
    """The headline figures of each run and their spread, for the paper's and the chosen settings."""
    lines = [f"Spread over {len(runs)} training seeds (the same data and evaluation; each run trains its own learned "
             "predictor and chooses its own fuser on val):", ""]
    header = ["Figure", "Settings"] + [f"seed {r['seed']}" for r in runs] + ["mean ± sd", "range"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, get, fused in SPREAD_FIGURES:
        for which in ("paper", "chosen") if fused else ("paper",):
            got = [get(r[which]) for r in runs if which in r]
            if len(got) != len(runs):
                continue
            s = spread(got)
            lines.append("| " + " | ".join([label, which if fused else "-"] + [f"{g:.3f}" for g in got]
                                           + [f"{s['mean']:.3f} ± {s['std']:.3f}", f"{s['min']:.3f} to {s['max']:.3f}"]) + " |")
    chosen = [r.get("selection", {}).get("setting") for r in runs]
    if all(chosen):
        lines += ["", "Chosen on val: " + "; ".join(f"seed {r['seed']}: {_setting(c)}" for r, c in zip(runs, chosen)) + "."]
    return "\n".join(lines) + "\n"


def _setting(s: dict) -> str:
    return f"{s['update']} update, eta {s['eta']:g}, gamma {s['gamma']:g}, scale {s['scale']:g}"


def results_block(main: dict, seeds: list[dict], context: str = "") -> str:
    """The markdown block: context, the selection, both Table 1s with their claims, the spread."""
    out = [BEGIN, "<!-- written by `python -m mpf_train.readme_results`; edit that, not this -->", ""]
    if context:
        out += [context, ""]
    timing = main.get("timing")
    if timing:
        out += ["Seconds per stage of the main job: " + ", ".join(f"{k} {v:.0f}" for k, v in timing.items()) + ".", ""]
    sel = main.get("selection")
    if sel:
        rows = sorted(sel["table"], key=lambda r: r["mdb_all"])
        best = rows[0]
        paper = [r for r in rows if r["update"] == "paper" and abs(r["eta"] - 0.1) < 1e-9 and abs(r["gamma"] - 0.02) < 1e-9
                 and abs(r["scale"] - 1.0) < 1e-9]
        line = (f"Fuser chosen on the {sel['split']} split by {sel['criterion']}, from {len(rows)} settings: "
                f"{_setting(sel['setting'])} (val MDB all rows {best['mdb_all']:.2f} %")
        if paper:
            line += f"; the paper's settings {paper[0]['mdb_all']:.2f} %"
        out += [line + ").", ""]
    out.append(results_markdown(main["paper"], "Table 1, test split, the paper's fuser settings (eta 0.1, gamma 0.02, exp(-ADE))").rstrip())
    if "chosen" in main:
        out += ["", results_markdown(main["chosen"], "Table 1, test split, the fuser settings chosen on val").rstrip()]
    if seeds:
        out += ["", spread_markdown(seeds).rstrip()]
    out += ["", END]
    return "\n".join(out) + "\n"


def replace_block(text: str, block: str) -> str:
    """``text`` with its one results block replaced by ``block`` (which carries the markers)."""
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"expected exactly one {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + block.rstrip("\n") + tail


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--seeds", type=Path, nargs="*", default=[], help="pipeline runs differing only in their seed")
    parser.add_argument("--seed-values", type=int, nargs="*", default=None, help="their seeds (default: read from .hydra)")
    parser.add_argument("--context", default="", help="a paragraph put first (command, machine, date, commit)")
    parser.add_argument("--write", type=Path, default=None, help="the file whose results block is replaced")
    args = parser.parse_args(argv)
    main_run = load_run(args.run)
    seeds = []
    for i, path in enumerate(args.seeds):
        r = load_run(path)
        r["seed"] = args.seed_values[i] if args.seed_values else _seed_of(path)
        seeds.append(r)
    block = results_block(main_run, seeds, args.context)
    if args.write is None:
        sys.stdout.write(block)
        return
    write_text_atomic(replace_block(args.write.read_text(), block), args.write)
    print(f"wrote the results block of {args.write} from {args.run}" + (f" and {len(seeds)} seed runs" if seeds else ""))


def _seed_of(run: Path) -> int:
    from omegaconf import OmegaConf

    cfg = Path(run) / ".hydra" / "config.yaml"
    if not cfg.exists():
        raise FileNotFoundError(f"{cfg} is missing: pass --seed-values")
    return int(OmegaConf.load(cfg).seed)


__all__ = ["results_block", "replace_block", "spread", "spread_markdown", "load_run"]

if __name__ == "__main__":
    main()
