"""Robustness under distribution shift (``experiment=shift_suite``).

One checkpoint and one fuser setting (the main job's choice on the in-distribution val split,
``configs/fuser_setting/chosen.yaml``; or, with ``shift.select_fuser=true``, chosen here on the
reference shift's val split by the main job's criterion and grid) are evaluated unchanged on a list of test sets
(``shift.shifts``, ``configs/shift/default.yaml``): each is a data config plus overrides, e.g. the
training network's test window simulated with other drivers, other RESCO networks, or a user's
own ``data=files`` / trajdata config. Per shift this is ``experiment=evaluate`` (the same Table 1,
agent-clustered intervals and paired differences) on that data, into ``shifts/<name>/`` of the
run folder; the suite then writes

- ``robustness.md`` and the terminal tables: per shift and row the mean ADE, minADE, minFDE and
  MDB over all rows; MPF minus the best single predictor's MDB and MPF minus the static mixture,
  each with its paired interval (resampled agent tracks, :func:`mpf_train.report.evaluation_results`);
- ``shift_results.json``: all of it per shift, with the shift's definition, its checks and the
  statistics of its data;
- ``robustness.png``: per shift, each row's MDB, and the distribution of MPF's belief.

**Checks.** A shift says what it changes (``checks``): each check is a statistic of the shifted
test split's store (``dataset_stats.json``; the SUMO source counts what its vehicles drove with:
:data:`mpf_train.data.sumo.RECORDED_FACTS`), optionally divided by another (``per``) and by the
same ratio on the reference shift (``relative: true``), that must lie in ``[min, max]``. A failed
check is printed, flagged in the table and recorded; ``shift.strict: true`` makes it an error.

The learned predictor's weights and the fuser are loaded once; stores of simulated shifts are
cached like any store (the source's settings are their key), the predictors' samples in
``evaluation.prediction_cache`` (a rerun with another fuser setting runs only the fuser).
"""
from __future__ import annotations

import copy
import logging
import math
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from mpf_train.run import (_console, _fuser_of, _output_dir, _selection_table, evaluate, evaluation_model, fuser_setting,
                            select_fuser)

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
SINGLE_EXCLUDED = ("static", "mpf")  # rows that are not a single predictor


# ------------------------------------------------------------------ one shift's data config
def apply_overrides(cfg: DictConfig, overrides: list[str]) -> None:
    """Apply Hydra command-line style ``overrides`` (``key=value``, ``~key``, ``+key=value``;
    keys from the root, e.g. ``data.source.sigma=0.9``) to ``cfg`` in place. A key that does
    not exist needs ``+`` (as on the command line); a group override (``data=files``) belongs in
    the shift's ``data`` entry instead."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    for o in OverridesParser.create().parse_overrides(list(overrides)):
        key = o.key_or_group
        parent_key, _, leaf = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        present = parent is not None and leaf in list(parent.keys())  # `in` says False for a ??? value
        if o.is_delete():
            if not present:
                raise ValueError(f"shift override ~{key}: no such key")
            with open_dict(parent):
                del parent[leaf]
            continue
        if not (o.is_add() or o.is_force_add()) and not present:
            raise ValueError(f"shift override {o.input_line!r}: {key!r} is not a key of the data config "
                             "(add a new key with +key=value)")
        with open_dict(cfg):
            OmegaConf.update(cfg, key, o.value(), merge=False, force_add=True)


def _group_config(group: str, name: str) -> DictConfig:
    """The ``group`` node of ``train.yaml`` composed with ``group=name`` (the running app's
    config search path where Hydra is initialised, else this repository's ``configs/``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    overrides = [f"{group}={name}"]
    if GlobalHydra.instance().is_initialized():
        composed = compose(config_name="train", overrides=overrides)
    else:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            composed = compose(config_name="train", overrides=overrides)
    return composed[group]


def shift_config(cfg: DictConfig, name: str, spec: DictConfig, out: Path) -> DictConfig:
    """The run config of one shift: ``cfg`` with ``data`` replaced by the shift's data config
    (``spec.data``: a ``configs/data`` name, or null for the run's own ``data``) and its
    ``overrides`` applied, its own output folder ``out/shifts/<name>``, its split, and the
    suite's ``limit_eval_episodes`` (unless the shift's overrides set one)."""
    sub = copy.deepcopy(cfg)
    with open_dict(sub):
        if spec.get("data"):
            sub.data = _group_config("data", str(spec.data))
        sub.data.limits.limit_eval_episodes = cfg.shift.get("limit_eval_episodes")
        apply_overrides(sub, list(spec.get("overrides") or []))
        sub.eval_split = str(spec.get("split") or cfg.shift.split)
        sub.paths.output_dir = str(out / "shifts" / name)
        sub.evaluation.figures = bool(cfg.shift.get("figures_per_shift", False))
    return sub


# ------------------------------------------------------------------ checks
def _rate(stats: dict, stat: str, per: str | None) -> float:
    if stat not in stats:
        return 0.0 if stat.startswith("sumo_vehicles_") and "sumo_vehicles" in stats else math.nan
    value = float(stats[stat])
    if per:
        denominator = float(stats.get(per, math.nan))
        value = value / denominator if denominator else math.nan
    return value


def run_checks(checks, stats: dict, reference: dict | None) -> list[dict]:
    """Each check of a shift (module doc) on its split's ``stats``, relative ones against the
    reference shift's ``reference`` stats: ``{stat, per, relative, value, min, max, passed}``
    (a count ``sumo_vehicles_<x>`` absent from a SUMO store is 0: no vehicle had it)."""
    results = []
    for check in checks or []:
        check = dict(check)
        stat, per = str(check["stat"]), check.get("per")
        value = _rate(stats, stat, per)
        relative = bool(check.get("relative", False))
        ref = _rate(reference, stat, per) if relative and reference is not None else None
        if relative:
            value = value / ref if ref else math.nan
        lo = -math.inf if check.get("min") is None else float(check["min"])
        hi = math.inf if check.get("max") is None else float(check["max"])
        results.append({"stat": stat, "per": per, "relative": relative, "value": value, "reference": ref,
                        "min": lo, "max": hi, "passed": bool(np.isfinite(value) and lo <= value <= hi)})
    return results


def _check_text(c: dict) -> str:
    what = c["stat"] + (f" / {c['per']}" if c["per"] else "") + (" vs the reference" if c["relative"] else "")
    bounds = " and ".join(b for b in ((f">= {c['min']:g}" if np.isfinite(c["min"]) else ""),
                                      (f"<= {c['max']:g}" if np.isfinite(c["max"]) else "")) if b)
    return f"{what} = {c['value']:.4g} ({'ok' if c['passed'] else 'FAILED'}: {bounds})"


# ------------------------------------------------------------------ one shift's summary
def shift_summary(name: str, spec: DictConfig, sub: DictConfig, results: dict, stats: dict, checks: list[dict]) -> dict:
    """What ``shift_results.json`` keeps of one shift: its definition, the rows' means with
    intervals, MDB over all rows, MPF minus the best single predictor's MDB and MPF minus the
    static mixture (paired intervals), the belief distribution, the checks and the data's
    statistics."""
    rows = list(results["rows"])
    mdb_all = results["mdb"]["all"]
    singles = [r for r in rows if r not in SINGLE_EXCLUDED]
    best_single = min(singles, key=lambda r: mdb_all[r]) if singles else None
    paired = results.get("paired", {})
    table = {r: {m: {"mean": results["table"][r][m]["mean"], "ci": results["table"][r][m].get("mean_ci")}
                 for m in ("ade", "min_ade", "min_fde", "fde")} for r in rows}
    return {"description": str(spec.get("description") or ""), "data": spec.get("data"),
            "overrides": list(spec.get("overrides") or []), "split": sub.eval_split,
            "num_scenes": results["num_scenes"], "num_tracks": results.get("num_clusters"),
            "table": table, "mdb_all": dict(mdb_all), "best_single": best_single,
            "mpf_minus_best_single_mdb_all": paired.get("mpf_minus_best_single_mdb_all"),
            "mpf_minus_static_mdb_all": paired.get("mpf_minus_static_mdb_all"),
            "belief": results.get("belief", {}), "checks": checks,
            "checks_passed": all(c["passed"] for c in checks), "stats": stats,
            "results": str(Path(sub.paths.output_dir) / "results.json")}


# ------------------------------------------------------------------ tables and figure
def _interval(p: dict | None) -> str:
    if not p or not np.isfinite(p.get("difference", math.nan)):
        return "-"
    return f"{p['difference']:+.2f} [{p['ci_low']:+.2f}, {p['ci_high']:+.2f}]"


def _verdict(p: dict | None) -> str:
    from mpf_train.report import verdict

    if not p:
        return "-"
    return {"holds": "MPF lower", "does not hold": "MPF higher", "not resolved": "not resolved"}[verdict(p, "lower")]


#: short row names of the robustness tables' headers
SHORT = {"learned": "L", "rh": "RH", "cv": "CV", "static": "S", "mpf": "MPF"}
LEGEND = "L: learned, RH: rule hierarchy, CV: constant velocity, S: static mixture (belief held at b0), MPF: fused"


def robustness_rows(suite: dict, rows: list[str]) -> tuple[list[str], list[list[str]], list[str], list[list[str]]]:
    """The two robustness tables' headers and cells: MDB over all rows per row with the paired
    differences (MPF minus the best single predictor, MPF minus the static mixture: 95 %
    intervals), and the mean ADE / minADE / minFDE per row."""
    labels = [SHORT.get(r, r) for r in rows]
    mdb_head = ["Shift", "tracks", *(f"MDB {l}" for l in labels), "best single", "MPF - best single", "MPF - S", "checks"]
    err_head = ["Shift", *(f"{m} {l}" for m in ("ADE", "minADE", "minFDE") for l in labels)]
    mdb_cells, err_cells = [], []
    for name, s in suite.items():
        mdb_cells.append([name, f"{s['num_tracks'] or 0:,}", *(f"{s['mdb_all'][r]:.2f}" for r in rows),
                          SHORT.get(s["best_single"], str(s["best_single"])), _interval(s["mpf_minus_best_single_mdb_all"]),
                          _interval(s["mpf_minus_static_mdb_all"]),
                          "ok" if s["checks_passed"] else "FAILED" if s["checks"] else "-"])
        err_cells.append([name, *(f"{s['table'][r][m]['mean']:.3f}" for m in ("ade", "min_ade", "min_fde") for r in rows)])
    return mdb_head, mdb_cells, err_head, err_cells


def robustness_markdown(suite: dict, rows: list[str], header: str) -> str:
    """``robustness.md``: the two tables, then each shift's description and checks."""
    mdb_head, mdb_cells, err_head, err_cells = robustness_rows(suite, rows)

    def table(head, cells):
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                          *("| " + " | ".join(c) + " |" for c in cells)])

    lines = [header, "", "MDB over all rows (%; lower is better); MPF minus the best single predictor and MPF minus the "
             "static mixture: points of MDB with 95 % paired intervals (agent tracks resampled). " + LEGEND + ".", "",
             table(mdb_head, mdb_cells), "", "Mean errors (m):", "", table(err_head, err_cells), "", "Shifts:", ""]
    for name, s in suite.items():
        lines.append(f"- **{name}**: {s['description']} (data: {s['data'] or 'the run'}; overrides: "
                     f"{' '.join(s['overrides']) or 'none'}; {s['num_scenes']:,} scenes)")
        lines.append(f"  - MPF minus the best single predictor ({s['best_single']}): "
                     f"{_verdict(s['mpf_minus_best_single_mdb_all'])}; MPF minus the static mixture: "
                     f"{_verdict(s['mpf_minus_static_mdb_all'])}")
        lines.extend(f"  - check: {_check_text(c)}" for c in s["checks"])
    return "\n".join(lines) + "\n"


def robustness_tables_rich(suite: dict, rows: list[str], title: str):
    from rich.table import Table

    mdb_head, mdb_cells, err_head, err_cells = robustness_rows(suite, rows)
    out = []
    for head, cells, sub in ((mdb_head, mdb_cells, "MDB over all rows"), (err_head, err_cells, "mean errors (m)")):
        t = Table(title=f"{title}: {sub}")
        for i, h in enumerate(head):
            t.add_column(h, justify="left" if i == 0 else "right")
        for c in cells:
            t.add_row(*c)
        t.caption = LEGEND
        out.append(t)
    return out


def plot_robustness(suite: dict, rows: list[str], fused: list[str], beliefs: dict[str, np.ndarray]):
    """Per shift, each row's MDB over all rows (bars), and the distribution of MPF's belief in
    the first fused predictor (violins)."""
    import matplotlib.pyplot as plt

    from mpf_train.report import SHORT_LABELS

    names = list(suite)
    fig, (ax_mdb, ax_b) = plt.subplots(2, 1, figsize=(max(8.0, 0.9 * len(names) + 3), 7.5), constrained_layout=True)
    width = 0.8 / max(len(rows), 1)
    x = np.arange(len(names))
    for k, r in enumerate(rows):
        ax_mdb.bar(x + (k - (len(rows) - 1) / 2) * width, [suite[n]["mdb_all"][r] for n in names], width,
                   label=SHORT_LABELS.get(r, r))
    ax_mdb.set_xticks(x, names, rotation=30, ha="right")
    ax_mdb.set_ylabel("MDB over all rows (%)")
    ax_mdb.set_yscale("symlog", linthresh=10.0)
    ax_mdb.legend(ncol=len(rows), fontsize=8)
    ax_mdb.set_title("Robustness under shift: each row's mean difference from the best (lower is better)")
    data = [beliefs.get(n, np.zeros(0)) for n in names]
    keep = [i for i, d in enumerate(data) if len(d)]
    if keep:
        ax_b.violinplot([data[i] for i in keep], positions=[x[i] for i in keep], showmedians=True)
    ax_b.set_xticks(x, names, rotation=30, ha="right")
    ax_b.set_ylim(0, 1)
    ax_b.set_ylabel(f"MPF belief in {SHORT_LABELS.get(fused[0], fused[0]) if fused else '-'}")
    ax_b.axhline(0.5, color="grey", lw=0.5)
    return fig


# ------------------------------------------------------------------ the suite
def _load_model(cfg: DictConfig):
    """The suite's model: instantiated once, the checkpoint's weights loaded once
    (:func:`mpf_train.run.evaluation_model`)."""
    model, load_info = evaluation_model(cfg)
    if model.mpf is None:
        raise ValueError("experiment=shift_suite needs MPF (at least two predictors in model.fused)")
    return model, load_info


def _evaluate_shift(cfg: DictConfig, name: str, spec: DictConfig, out: Path, model, reference: dict | None):
    """Build (or reuse) one shift's store, run its checks, evaluate it: ``(summary, beliefs)``."""
    from hydra.utils import instantiate

    from mpf_train.report import read_scenes

    sub = shift_config(cfg, name, spec, out)
    dm = instantiate(sub.data)
    dm.prepare_data()
    stats = dm.stats()
    split_name = dm.split_names.get(sub.eval_split, sub.eval_split) if hasattr(dm, "split_names") else sub.eval_split
    split_stats = stats.get(split_name, {})
    checks = run_checks(spec.get("checks"), split_stats, reference)
    for c in checks:
        (_console().print if c["passed"] else log.warning)(f"shift {name}: check {_check_text(c)}")
    if not all(c["passed"] for c in checks) and cfg.shift.get("strict", False):
        raise ValueError(f"shift {name!r} does not change what it claims: "
                         + "; ".join(_check_text(c) for c in checks if not c["passed"]))
    ev = evaluate(sub, model=model, dm=dm, verbose=False)
    summary = shift_summary(name, spec, sub, ev["results"], split_stats, checks)
    scenes = read_scenes(Path(sub.paths.output_dir) / "scenes.parquet")
    fused = ev["results"]["fused"]
    belief = np.asarray(scenes.get(f"belief/{fused[0]}", []), dtype=np.float64) if fused else np.zeros(0)
    return summary, split_stats, belief


def _select_fuser_on_val(cfg: DictConfig, shifts, reference_name: str | None, out: Path, model) -> dict:
    """``shift.select_fuser``: the fuser setting of ``fuser_selection.grid`` with the lowest MPF
    MDB over all rows on the reference shift's validation split (the main job's criterion,
    :func:`mpf_train.run.select_fuser`; its whole val split unless the run's data limits it),
    installed in ``model`` for every shift. Returns the selection (``fuser_selection.json``)."""
    from hydra.utils import instantiate

    from mpf_train.atomic import write_json_atomic

    if reference_name is None or not cfg.get("fuser_selection"):
        raise ValueError("shift.select_fuser=true needs shift.reference (its val split is where the fuser is chosen) "
                         "and fuser_selection (configs/fuser_selection/val_grid.yaml)")
    sub = shift_config(cfg, reference_name, shifts[reference_name], out)
    with open_dict(sub):
        sub.data.limits.limit_eval_episodes = OmegaConf.select(cfg, "data.limits.limit_eval_episodes")
        sub.paths.output_dir = str(out / "fuser_selection")
    dm = instantiate(sub.data)
    dm.prepare_data()
    cache_root = Path(str(cfg.evaluation.get("prediction_cache") or out / "prediction_cache"))
    before = fuser_setting(model.mpf.fuser)
    selection = select_fuser(sub, model, dm, cache_root)
    _console().print(_selection_table(selection, before))
    model.mpf.fuser = _fuser_of(cfg, model, selection["setting"])
    _console().print(f"the fuser chosen on {reference_name}'s {selection['split']} split, used on every shift: "
                     f"{selection['setting']}")
    write_json_atomic(selection, out / "fuser_selection.json")
    return selection


def shift_suite(cfg: DictConfig) -> dict:
    """``experiment=shift_suite``: evaluate the checkpoint and fuser setting on every shift of
    ``shift.shifts`` (the reference shift first), then write and print the robustness tables,
    ``shift_results.json`` and ``robustness.png`` (module doc)."""
    import time

    from mpf_train.atomic import publish_set, write_json_atomic, write_text_atomic
    from mpf_train.report import save_figure

    shifts = cfg.shift.get("shifts") or {}
    if not shifts:
        raise ValueError("shift.shifts is empty: list at least one test set (configs/shift/default.yaml)")
    reference_name = cfg.shift.get("reference")
    if reference_name is not None and reference_name not in shifts:
        raise ValueError(f"shift.reference={reference_name!r} is not one of the shifts {list(shifts)}")
    order = ([reference_name] if reference_name else []) + [n for n in shifts if n != reference_name]
    model, load_info = _load_model(cfg)
    out = _output_dir(cfg)
    console = _console()
    selection = _select_fuser_on_val(cfg, shifts, reference_name, out, model) if cfg.shift.get("select_fuser") else None
    suite, beliefs, reference, clock = {}, {}, None, time.perf_counter()
    for k, name in enumerate(order, 1):
        spec = shifts[name]
        console.rule(f"shift {k}/{len(order)}: {name}: {spec.get('description') or ''}")
        summary, stats, belief = _evaluate_shift(cfg, name, spec, out, model, reference)
        if name == reference_name:
            reference = stats
        suite[name], beliefs[name] = summary, belief
        console.print(f"shift {name}: MDB all rows: " + ", ".join(f"{r} {v:.2f}" for r, v in summary["mdb_all"].items())
                      + f"  ({time.perf_counter() - clock:.0f} s so far)")
    rows, fused = list(model.rows), list(model.fused_names)
    f = model.mpf.fuser
    fuser = {"update": f.update_form, "eta": float(f.eta.detach()), "gamma": float(f.gamma.detach()),
             "performance_metric": type(f.performance_metric).__name__,
             "metric_scale": float(f.performance_metric.scale.detach())}
    result = {"ckpt_path": cfg.get("ckpt_path"), "fuser": fuser, "rows": rows, "fused": fused, "reference": reference_name,
              "limit_eval_episodes": cfg.shift.get("limit_eval_episodes"), "shifts": suite,
              "settings_source": load_info["sources"] if load_info else None,
              "fuser_selection": None if selection is None else {k: selection[k] for k in ("split", "criterion", "setting")},
              "seconds": round(time.perf_counter() - clock, 1)}
    header = (f"Robustness under shift: {len(suite)} test sets, one checkpoint ({cfg.get('ckpt_path') or 'none'}) and one "
              f"fuser ({fuser['update']} update, eta {fuser['eta']:g}, gamma {fuser['gamma']:g}, "
              f"{fuser['performance_metric']} scale {fuser['metric_scale']:g})")
    with publish_set(out, last="shift_results.json") as stage:
        write_text_atomic(robustness_markdown(suite, rows, header), stage / "robustness.md")
        save_figure(plot_robustness(suite, rows, fused, beliefs), stage / "robustness.png")
        write_json_atomic(result, stage / "shift_results.json")
    for table in robustness_tables_rich(suite, rows, "Robustness under shift"):
        console.print(table)
    failed = [n for n, s in suite.items() if not s["checks_passed"]]
    if failed:
        console.print(f"shifts whose checks FAILED (they may not change what they claim): {', '.join(failed)}")
    console.print(f"robustness: {out / 'robustness.md'}  results: {out / 'shift_results.json'}  "
                  f"figure: {out / 'robustness.png'}  ({result['seconds']:.0f} s)")
    return {"results": result}
