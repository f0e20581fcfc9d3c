"""Tables and figures: the dataset statistics (like the paper's Table 2) and a scene plot."""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from models.batch import AgentBatch  # noqa: E402
from mpf_train.atomic import atomic_path  # noqa: E402

STAT_COLUMNS = (
    ("scenes", "Scenes"),
    ("episodes", "Episodes"),
    ("agents_with_samples", "Agents"),
    ("agent_steps", "Agent-steps"),
    ("lanes", "Lanes"),
    ("lane_segments", "Lane segs"),
    ("mean_speed", "Mean speed (m/s)"),
    ("duration_s", "Sim. time (s)"),
)
FALLBACK_KEYS = (
    "samples_without_lanes",
    "episodes_cut_at_max_len",
    "one_sample_tracks",
    "track_splits_gap",
    "track_splits_jump",
    "frames_dropped_at_jumps",
    "teleports",
    "lanes_default_speed_limit",
    "successor_links_truncated",
    "grid_cells_saturated",
)




def stats_table(stats: dict[str, dict], title: str = "Dataset") -> Table:
    table = Table(title=title)
    table.add_column("Split")
    for _, label in STAT_COLUMNS:
        table.add_column(label, justify="right")
    for split, s in stats.items():
        cells = []
        for key, _ in STAT_COLUMNS:
            v = s.get(key, float("nan"))
            cells.append(f"{v:.2f}" if isinstance(v, float) else f"{v:,}")
        table.add_row(split, *cells)
    return table


def fallback_table(stats: dict[str, dict]) -> Table:
    table = Table(title="Documented fallbacks and repairs (counts)")
    table.add_column("Split")
    keys = [k for k in FALLBACK_KEYS if any(k in s for s in stats.values())]
    keys += sorted({k for s in stats.values() for k in s if k.startswith(("lanes_", "agents_default", "fallback_"))} - set(keys))
    for k in keys:
        table.add_column(k.replace("_", " "), justify="right")
    for split, s in stats.items():
        table.add_row(split, *[f"{s.get(k, 0):,}" for k in keys])
    return table


def print_stats(stats: dict[str, dict], title: str, console: Console | None = None) -> None:
    console = console or Console()
    console.print(stats_table(stats, title))
    console.print(fallback_table(stats))


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically (:func:`mpf_train.atomic.atomic_path`)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    return Path(path)


def plot_scene(batch: AgentBatch, i: int = 0, path: str | Path | None = None, ax=None, title: str | None = None):
    """Lanes coloured by speed limit, the agent and its neighbours as boxes, the agent's
    history (blue) and ground-truth future (green), in the agent frame. Returns the figure."""
    b = batch.index(i).to("cpu")
    own = ax is None
    fig, ax = plt.subplots(figsize=(7, 7)) if own else (ax.figure, ax)
    cmap = plt.get_cmap("viridis")
    lanes = b.lanes[b.lane_mask].numpy()
    limits = b.lane_speed_limit[b.lane_mask].numpy()
    vmax = max(float(limits.max()) if len(limits) else 1.0, 1.0)
    for pts, lim in zip(lanes, limits):
        ax.plot(pts[:, 0], pts[:, 1], color=cmap(lim / vmax), lw=1.2, alpha=0.8)
        ax.annotate("", xy=pts[-1, :2], xytext=pts[-2, :2], arrowprops=dict(arrowstyle="->", color=cmap(lim / vmax), lw=0.8))
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, fraction=0.04, label="lane speed limit (m/s)")

    def box(x, y, h, length, width, **kw):
        c, s = np.cos(h), np.sin(h)
        corner = (x - c * length / 2 + s * width / 2, y - s * length / 2 - c * width / 2)
        ax.add_patch(Rectangle(corner, length, width, angle=np.degrees(h), **kw))

    for m in np.nonzero(b.neigh_mask.numpy())[0]:
        st = b.neigh_hist[m, -1].numpy()
        box(st[0], st[1], np.arctan2(st[6], st[7]), *b.neigh_extent[m].numpy(), fc="0.6", ec="k", lw=0.5)
        hm = b.neigh_hist_mask[m].numpy()
        ax.plot(b.neigh_hist[m, hm, 0].numpy(), b.neigh_hist[m, hm, 1].numpy(), color="0.4", lw=0.8)
    box(0.0, 0.0, 0.0, *b.agent_extent.numpy(), fc="tab:red", ec="k", lw=0.8)
    hm = b.hist_mask.numpy()
    ax.plot(b.hist[hm, 0].numpy(), b.hist[hm, 1].numpy(), "o-", color="tab:blue", ms=3, label="history")
    fm = b.fut_mask.numpy()
    ax.plot(b.fut[fm, 0].numpy(), b.fut[fm, 1].numpy(), "o-", color="tab:green", ms=3, label="future")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, agent frame)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left")
    ax.set_title(title or f"recording {int(b.recording)} agent {int(b.agent)} t={int(b.t)}")
    r = 40.0
    ax.set_xlim(-r, r + 20)
    ax.set_ylim(-r, r)
    if path is not None:
        save_figure(fig, path)
    return fig


# ---------------------------------------------------------------------- evaluation (Table 1)
ROW_LABELS = {
    "learned": "Learned (Traj++-style)",
    "rh": "RH predictor",
    "cv": "Constant velocity",
    "static": "Static mixture (b0)",
    "mpf": "MPF",
}
SHORT_LABELS = {"learned": "Learned", "rh": "RH", "cv": "CV", "static": "Static (b0)", "mpf": "MPF"}
PAPER_ROWS = ("learned", "rh", "mpf")


def write_parquet_atomic(columns: dict[str, np.ndarray], path: str | Path) -> Path:
    """The per-scene table as Parquet (one column per array), written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(pa.table({k: np.asarray(v) for k, v in columns.items()}), tmp)
    return Path(path)


def read_scenes(path: str | Path) -> dict[str, np.ndarray]:
    """A per-scene table written by :func:`write_parquet_atomic` (recompute any table from it)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def scene_clusters(scenes: dict[str, np.ndarray]) -> np.ndarray | None:
    """The independent unit of every interval: one code per scene for its agent's track
    (recording, agent), or ``None`` for a table without those columns."""
    from mpf_train.metrics import cluster_codes

    if "recording" not in scenes or "agent" not in scenes:
        return None
    return cluster_codes(scenes["recording"], scenes["agent"])


def evaluation_results(scenes: dict[str, np.ndarray], rows: list[str], fused: list[str], alpha: float = 0.1,
                       num_bootstrap: int = 1000, seed: int = 0) -> dict:
    """Table 1 from the per-scene values: per row and metric the mean and ``CVaR_alpha`` with
    their 95 % half-widths (:func:`mpf_train.metrics.summarise`, resampling whole agent tracks:
    :func:`scene_clusters`), MDB over the paper's three rows and over all rows, the paired
    differences behind the paper's claims (:func:`paper_claims`) and the distribution of MPF's
    belief.

    With agent tracks and every value finite, the CVaR intervals, MPF minus the static mixture
    and the claims come from one clustered bootstrap (:func:`table_and_claims`): the same
    resamples, so the same numbers, as one :func:`~mpf_train.metrics.summarise` per cell plus
    :func:`~mpf_train.metrics.paired_mdb_difference` plus :func:`paper_claims`, at a third of
    the cost (tests/test_intervals.py); otherwise those run one by one, each dropping its own
    non-finite scenes."""
    from mpf_train.metrics import SCENE_METRICS, mean_difference_from_best, summarise

    clusters = scene_clusters(scenes)
    values = {r: {m: np.asarray(scenes[f"{r}/{m}"], dtype=np.float64) for m in SCENE_METRICS} for r in rows}
    all_finite = all(bool(np.isfinite(x).all()) for ms in values.values() for x in ms.values())
    paired, claims = {}, []
    if clusters is not None and all_finite:
        table, paired, claims = table_and_claims(values, clusters, rows, alpha, num_bootstrap, seed)
    else:
        table = {row: {m: summarise(values[row][m], alpha, num_bootstrap, seed, clusters=clusters) for m in SCENE_METRICS}
                 for row in rows}
        if "mpf" in rows and "static" in rows:
            from mpf_train.metrics import paired_mdb_difference

            paired["mpf_minus_static_mdb_all"] = paired_mdb_difference(values, "mpf", "static", alpha,
                                                                      num_bootstrap, seed, clusters=clusters)
        if clusters is not None and "mpf" in rows:
            claim_results = paper_claims(values, clusters, rows, alpha, num_bootstrap, seed)
            paired.update(claim_results["paired"])
            claims = claim_results["claims"]
    paper = [r for r in PAPER_ROWS if r in rows]
    mdb = {"all": mean_difference_from_best(table, rows)}
    if len(paper) == len(PAPER_ROWS):  # the paper's comparison: learned, RH and MPF
        mdb["paper"] = mean_difference_from_best(table, paper)
    belief = {}
    for name in fused:
        b = np.asarray(scenes.get(f"belief/{name}", []), dtype=np.float64)
        if len(b):
            q = np.quantile(b, [0.05, 0.5, 0.95])
            per_episode = _per_episode_range(np.asarray(scenes["episode"]), b)
            belief[name] = {"mean": float(b.mean()), "q05": float(q[0]), "median": float(q[1]), "q95": float(q[2]),
                            "min": float(b.min()), "max": float(b.max()),
                            "mean_episode_range": per_episode}
    episodes = int(len(np.unique(scenes["episode"]))) if len(scenes.get("episode", [])) else 0
    unit = (f"{len(np.unique(clusters)):,} agent tracks" if clusters is not None else "scenes")
    return {"table": table, "mdb": mdb, "belief": belief, "rows": rows, "fused": fused, "paired": paired, "claims": claims,
            "num_scenes": int(len(scenes.get("episode", []))), "num_episodes": episodes,
            "num_clusters": int(len(np.unique(clusters))) if clusters is not None else None,
            "cvar_alpha": alpha,
            "slices": {"lane_change": lane_change_slice(scenes, rows)},
            # scenes whose belief update met a NaN Gamma (kept the belief: the other predictors' evidence discarded)
            "fuser_nan_gamma_steps": int(np.count_nonzero(scenes["nan_gamma"])) if "nan_gamma" in scenes else None,
            "interval": (f"95 %: mean +- 1.96 cluster-robust SE; CVaR +- 1.96 bootstrap SE; paired differences: percentile "
                         f"intervals; {num_bootstrap} resamples of the {unit}" if clusters is not None else
                         f"95 %: mean +- 1.96 SE; CVaR +- 1.96 bootstrap SE ({num_bootstrap} resamples of the scenes)")}


def lane_change_slice(scenes: dict[str, np.ndarray], rows: list[str]) -> dict | None:
    """Per row, the mean ADE and minADE (m) on the scenes whose agent changes lanes within the
    horizon (the scene table's ``lane_change`` column, :mod:`mpf_train.data.lane_changes`) and on
    the others, with the scene counts; ``None`` for a table without that column."""
    if "lane_change" not in scenes:
        return None
    flag = np.asarray(scenes["lane_change"], dtype=bool)
    out: dict = {"scenes": {"lane_change": int(flag.sum()), "other": int((~flag).sum())}}
    for row in rows:
        out[row] = {}
        for part, sel in (("lane_change", flag), ("other", ~flag)):
            cell = {}
            for metric, key in (("ADE", "ade"), ("minADE", "min_ade")):
                x = np.asarray(scenes[f"{row}/{key}"], dtype=np.float64)[sel]
                x = x[np.isfinite(x)]
                cell[metric] = float(x.mean()) if len(x) else None
            out[row][part] = cell
    return out


def table_and_claims(values: dict[str, dict[str, np.ndarray]], clusters: np.ndarray, rows: list[str],
                     alpha: float = 0.1, num_bootstrap: int = 1000, seed: int = 0) -> tuple[dict, dict, list]:
    """``(table, paired, claims)`` of :func:`evaluation_results` from one clustered bootstrap
    (:func:`mpf_train.metrics.clustered_bootstrap_draws`) for per-scene ``values`` that are all
    finite: each cell is :func:`~mpf_train.metrics.summarise` without resamples (mean, its
    cluster-robust interval, CVaR) with ``cvar_ci`` = 1.96 x the standard deviation of the
    cell's CVaR over the shared resamples; ``paired`` and ``claims`` as :func:`paper_claims`,
    ``paired["mpf_minus_static_mdb_all"]`` as :func:`~mpf_train.metrics.paired_mdb_difference`.
    With every value finite, ``summarise`` and the paired bootstraps draw these same resamples
    (one ``default_rng(seed)``, the same clusters), so the numbers are theirs."""
    from mpf_train.metrics import SCENE_METRICS, clustered_bootstrap_draws, paired_interval, summarise

    table = {r: {m: summarise(values[r][m], alpha, 0, seed, clusters=clusters) for m in SCENE_METRICS} for r in rows}
    stats, specs = claim_statistics(table, rows) if "mpf" in rows else ({}, [])
    if "mpf" in rows and "static" in rows:
        stats.setdefault("mpf_minus_static_mdb_all", _mdb_diff(rows, "mpf", "static"))
    cells = {f"cvar/{r}/{m}": (lambda s, r=r, m=m: s[r][m]["cvar"]) for r in rows for m in SCENE_METRICS}
    draws = clustered_bootstrap_draws(values, clusters, {**stats, **cells}, alpha, num_bootstrap, seed)
    for r in rows:
        for m in SCENE_METRICS:
            b = draws["draws"][f"cvar/{r}/{m}"]
            table[r][m]["cvar_ci"] = 1.96 * float(b.std(ddof=1)) if len(b) > 1 else math.nan
    paired = {name: paired_interval(draws, name, num_bootstrap) for name in stats}
    return table, paired, _claims(paired, specs)


def verdict(difference: dict, better: str) -> str:
    """``holds`` / ``does not hold`` / ``not resolved`` for a claim that the paired difference
    is below zero (``better="lower"``) or above zero (``"higher"``), by its 95 % interval."""
    lo, hi = difference["ci_low"], difference["ci_high"]
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "not resolved"
    if better == "lower":
        return "holds" if hi < 0 else "does not hold" if lo > 0 else "not resolved"
    return "holds" if lo > 0 else "does not hold" if hi < 0 else "not resolved"


def _mdb_diff(group: list[str], a: str, b: str):
    """MDB over ``group`` of row ``a`` minus row ``b``, as a statistic of resampled stats."""
    from mpf_train.metrics import mdb_of

    def diff(s):
        mdb = mdb_of(s, group)
        return mdb[a] - mdb[b]

    return diff


def claim_statistics(table: dict, rows: list[str]) -> tuple[dict, list]:
    """The statistics behind the paper's claims (name -> function of resampled stats, for
    :func:`mpf_train.metrics.clustered_bootstrap_draws`) and the claims
    ``(text, name, better, unit)``, given the point ``table[row][metric]["mean" | "cvar"]`` (which
    picks the best other row of each MDB comparison)."""
    from mpf_train.metrics import mean_difference_from_best

    stats, specs = {}, []
    paper = [r for r in PAPER_ROWS if r in rows]

    def metric_diff(metric: str, other: str):
        return lambda s: s["mpf"][metric]["mean"] - s[other][metric]["mean"]

    if len(paper) == len(PAPER_ROWS):
        mdb_paper = mean_difference_from_best(table, paper)
        best_paper = min((r for r in paper if r != "mpf"), key=lambda r: mdb_paper[r])
        stats[f"mpf_minus_{best_paper}_mdb_paper"] = _mdb_diff(paper, "mpf", best_paper)
        specs.append((f"MPF has the lowest MDB of the paper's three rows (MPF minus {ROW_LABELS[best_paper]}, the best "
                      "other)", f"mpf_minus_{best_paper}_mdb_paper", "lower", "points"))
    others = [r for r in rows if r != "mpf"]
    if others:
        mdb_all = mean_difference_from_best(table, rows)
        best_all = min(others, key=lambda r: mdb_all[r])
        stats[f"mpf_minus_{best_all}_mdb_all"] = _mdb_diff(rows, "mpf", best_all)
        specs.append((f"MPF has the lowest MDB of all rows (MPF minus {ROW_LABELS.get(best_all, best_all)}, the best other)",
                      f"mpf_minus_{best_all}_mdb_all", "lower", "points"))
        singles = [r for r in others if r != "static"]  # the predictors themselves (not the static mixture)
        if singles:
            best_single = min(singles, key=lambda r: mdb_all[r])
            stats["mpf_minus_best_single_mdb_all"] = _mdb_diff(rows, "mpf", best_single)
            if best_single != best_all:
                specs.append((f"MPF has a lower MDB (all rows) than the best single predictor "
                              f"({ROW_LABELS.get(best_single, best_single)})", "mpf_minus_best_single_mdb_all", "lower", "points"))
    if "rh" in rows:
        for m in ("ade", "fde"):
            stats[f"mpf_minus_rh_{m}"] = metric_diff(m, "rh")
            specs.append((f"the RH predictor has a lower mean {m.upper()} than MPF", f"mpf_minus_rh_{m}", "higher", "m"))
    if "learned" in rows:
        for m in ("min_ade", "min_fde"):
            stats[f"mpf_minus_learned_{m}"] = metric_diff(m, "learned")
            label = {"min_ade": "minADE", "min_fde": "minFDE"}[m]
            specs.append((f"the learned predictor has a lower mean {label} than MPF", f"mpf_minus_learned_{m}", "higher", "m"))
    if "static" in rows:  # the best other row of all when that is the static mixture: the same statistic
        stats["mpf_minus_static_mdb_all"] = _mdb_diff(rows, "mpf", "static")
        specs.append(("MPF has a lower MDB (all rows) than the static mixture: the belief update helps",
                      "mpf_minus_static_mdb_all", "lower", "points"))
    return stats, specs


def paper_claims(values: dict[str, dict[str, np.ndarray]], clusters: np.ndarray, rows: list[str], alpha: float = 0.1,
                 num_bootstrap: int = 1000, seed: int = 0) -> dict:
    """The paired differences behind the paper's claims (Section 4: MPF has the lowest MDB; the
    RH predictor the best mean ADE / FDE; the learned predictor the best minADE / minFDE) and
    ours (MPF against the static mixture and against every row), all from one clustered paired
    bootstrap (:func:`mpf_train.metrics.clustered_paired_bootstrap`: the same resampled agent
    tracks for every row). The other row of an MDB comparison is the best other row on all the
    scenes. Returns ``paired`` (name -> difference and interval) and ``claims`` (one per
    claim: text, the difference it rests on, the verdict)."""
    from mpf_train.metrics import clustered_paired_bootstrap, summarise, SCENE_METRICS

    point = {r: {m: {"mean": float(np.nanmean(values[r][m])), "cvar": float(summarise(values[r][m], alpha, 0)["cvar"])}
                 for m in SCENE_METRICS} for r in rows}
    stats, specs = claim_statistics(point, rows)
    paired = clustered_paired_bootstrap(values, clusters, stats, alpha, num_bootstrap, seed)
    return {"paired": paired, "claims": _claims(paired, specs)}


def _claims(paired: dict, specs: list) -> list[dict]:
    """One entry per claim ``(text, name, better, unit)`` of :func:`claim_statistics`: its
    paired difference and :func:`verdict`."""
    return [{"claim": text, "name": key, "unit": unit, "verdict": verdict(paired[key], better), **paired[key]}
            for text, key, better, unit in specs]


def _per_episode_range(episode: np.ndarray, value: np.ndarray) -> float:
    """Mean over episodes of (max - min) of ``value`` within the episode."""
    if len(episode) == 0:
        return float("nan")
    order = np.argsort(episode, kind="stable")
    e, v = episode[order], value[order]
    starts = np.flatnonzero(np.r_[True, e[1:] != e[:-1]])
    return float((np.maximum.reduceat(v, starts) - np.minimum.reduceat(v, starts)).mean())


def _cell(s: dict, stat: str, digits: int = 3) -> str:
    pm = "±" if digits < 3 else " ± "
    return f"{s[stat]:.{digits}f}{pm}{s[stat + '_ci']:.{digits}f}"


def _table_rows(results: dict, compact: bool = False) -> tuple[list[str], list[list[str]]]:
    from mpf_train.metrics import mdb_columns, METRIC_LABELS

    cvar_label = f"CVaR{results['cvar_alpha']:g}"
    sep, unit = ("\n", "") if compact else (" ", " (m)")
    header = ["Predictor"] + [f"{'Mean' if stat == 'mean' else cvar_label}{sep}{METRIC_LABELS[m]}{unit}" for stat, m in mdb_columns()]
    has_paper = "paper" in results["mdb"]
    header += ([f"MDB (%){sep}paper 3"] if has_paper else []) + [f"MDB (%){sep}all rows"]
    labels = SHORT_LABELS if compact else ROW_LABELS

    def label(row: str) -> str:  # "mpf@after" -> "MPF (after)"
        base, _, tag = row.partition("@")
        return labels.get(base, base) + (f" ({tag})" if tag else "")

    lines = []
    for row in results["rows"]:
        t = results["table"][row]
        cells = [label(row)] + [_cell(t[m], stat, 2 if compact else 3) for stat, m in mdb_columns()]
        if has_paper:
            v = results["mdb"]["paper"].get(row)
            cells.append("-" if v is None else f"{v:.2f}")
        cells.append(f"{results['mdb']['all'][row]:.2f}")
        lines.append(cells)
    return header, lines


def results_table_rich(results: dict, title: str) -> Table:
    """Table 1 for the terminal: metres with 2 decimals (as the paper), short row names."""
    header, lines = _table_rows(results, compact=True)
    table = Table(title=title + " (m; ± 95 % interval)")
    for i, h in enumerate(header):
        table.add_column(h, justify="left" if i == 0 else "right", no_wrap=True)
    for cells in lines:
        table.add_row(*cells)
    return table


def results_markdown(results: dict, title: str) -> str:
    header, lines = _table_rows(results)
    out = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(c) + " |" for c in lines]
    episodes = {"track": "evaluation episodes (each an agent's whole track: the belief restarts only where a track starts)",
                "piece": f"evaluation episodes (the store's pieces of at most {results.get('max_episode_len', '?')} steps: "
                         "the belief restarts at each)"}.get(results.get("eval_episodes"), "episodes")
    out += ["", f"{results['num_scenes']:,} prediction scenes, {results['num_episodes']:,} {episodes}; intervals: {results['interval']}."]
    p = results.get("paired", {}).get("mpf_minus_static_mdb_all")
    if p:
        out.append(paired_sentence(p) + ".")
    lines = claim_lines(results)
    if lines:
        out += ["", "Claims, each by the 95 % interval of its paired difference:", ""] + [f"- {line}" for line in lines]
        out.append("")
    for name, b in results["belief"].items():
        out.append(f"MPF belief in {ROW_LABELS.get(name, name)}: mean {b['mean']:.3f}, 5-95 % {b['q05']:.3f}-{b['q95']:.3f}, "
                   f"mean range within an evaluation episode {b['mean_episode_range']:.3f}.")
    out += lane_change_lines(results)
    return "\n".join(out) + "\n"


def lane_change_lines(results: dict) -> list[str]:
    """The lane-change slice of ``results`` (:func:`lane_change_slice`) as Markdown lines (none
    without it)."""
    sl = (results.get("slices") or {}).get("lane_change")
    if not sl:
        return []
    n = sl["scenes"]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    out = ["", f"Lane-change slice: {n['lane_change']:,} scenes whose agent changes lanes within the horizon, "
               f"{n['other']:,} others (mean ADE / minADE, m):", "",
           "| row | ADE (lane change) | minADE (lane change) | ADE (others) | minADE (others) |", "|---|---|---|---|---|"]
    for row in results["rows"]:
        c, o = sl[row]["lane_change"], sl[row]["other"]
        out.append(f"| {ROW_LABELS.get(row, row)} | {fmt(c['ADE'])} | {fmt(c['minADE'])} | {fmt(o['ADE'])} | {fmt(o['minADE'])} |")
    return out


def _resampled(p: dict) -> str:
    unit = f"the {p['clusters']:,} agent tracks" if "clusters" in p else "the scenes"
    return f"{p['num_bootstrap']} resamples of {unit}"


def paired_sentence(p: dict) -> str:
    return (f"MDB (all rows) of MPF minus the static mixture: {p['difference']:+.3f} points, 95 % paired-bootstrap interval "
            f"[{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] ({_resampled(p)})")


def claim_lines(results: dict) -> list[str]:
    """One line per claim of :func:`paper_claims`: the claim, its verdict, the paired difference."""
    out = []
    for c in results.get("claims", []):
        digits = 3 if c["unit"] == "m" else 2
        out.append(f"{c['claim']}: {c['verdict']} ({c['difference']:+.{digits}f} {c['unit']}, "
                   f"[{c['ci_low']:+.{digits}f}, {c['ci_high']:+.{digits}f}])")
    return out


def results_csv(results: dict) -> str:
    from mpf_train.metrics import SCENE_METRICS

    lines = ["predictor,metric,mean,mean_ci95,cvar,cvar_ci95,n"]
    for row in results["rows"]:
        for m in SCENE_METRICS:
            s = results["table"][row][m]
            lines.append(f"{row},{m},{s['mean']:.6f},{s['mean_ci']:.6f},{s['cvar']:.6f},{s['cvar_ci']:.6f},{s['n']}")
    for which, values in results["mdb"].items():
        for row, v in values.items():
            lines.append(f"{row},mdb_{which},{v:.6f},,,,")
    return "\n".join(lines) + "\n"


def runtime_table(runtime: dict[str, float], fused: list[str]) -> Table:
    """ms per agent-step per component, like the paper's Runtime paragraph."""
    table = Table(title=f"Runtime (ms per agent-step, {int(runtime.get('agent_steps', 0)):,} agent-steps)")
    table.add_column("component")
    table.add_column("ms", justify="right")
    for key, value in runtime.items():
        if key.endswith("_ms_per_agent_step"):
            name = key[: -len("_ms_per_agent_step")]
            label = {"mpf": f"MPF total ({' + '.join([*fused, 'fuser'])})"}.get(name, ROW_LABELS.get(name, name))
            table.add_row(label, f"{value:.4f}")
    return table


# ---------------------------------------------------------------------- before / after fine-tuning
def align_scenes(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Indices into ``a`` and ``b`` of the scenes both hold, matched by (recording, agent, t)."""
    def keys(s):
        return np.stack([np.asarray(s[k], dtype=np.int64) for k in ("recording", "agent", "t")], -1)

    ka, kb = keys(a), keys(b)
    _, ia, ib = np.intersect1d(ka.view([("", np.int64)] * 3).ravel(), kb.view([("", np.int64)] * 3).ravel(),
                               assume_unique=False, return_indices=True)
    return ia, ib


def compare_results(before: dict[str, np.ndarray], after: dict[str, np.ndarray], rows: list[str], alpha: float = 0.1,
                    num_bootstrap: int = 1000, seed: int = 0) -> dict:
    """The Table-1 set of two evaluations of the same scenes side by side (rows
    ``<row>@before`` / ``<row>@after``; MDB over all of them), MPF's MDB after minus before with
    a paired-bootstrap interval, and paired differences of MPF's mean minADE / minFDE."""
    from mpf_train.metrics import SCENE_METRICS, paired_mdb_difference

    ia, ib = align_scenes(before, after)
    merged: dict[str, np.ndarray] = {k: np.asarray(before[k])[ia] for k in ("recording", "agent", "t", "episode", "step")}
    names = []
    for tag, scenes, idx in (("before", before, ia), ("after", after, ib)):
        for row in rows:
            if f"{row}/ade" in scenes:
                for m in SCENE_METRICS:
                    merged[f"{row}@{tag}/{m}"] = np.asarray(scenes[f"{row}/{m}"])[idx]
                names.append(f"{row}@{tag}")
    res = evaluation_results(merged, names, [], alpha, num_bootstrap, seed)
    values = {r: {m: merged[f"{r}/{m}"].astype(np.float64) for m in SCENE_METRICS} for r in names}
    clusters = scene_clusters(merged)
    if "mpf@before" in names and "mpf@after" in names:
        from mpf_train.metrics import _dense_codes, cluster_robust_se

        res["paired"] = {"mpf_after_minus_before_mdb": paired_mdb_difference(values, "mpf@after", "mpf@before", alpha,
                                                                             num_bootstrap, seed, clusters=clusters)}
        diffs = {}
        codes, C = _dense_codes(clusters)
        for m in ("min_ade", "min_fde", "ade", "fde"):
            d = values["mpf@after"][m] - values["mpf@before"][m]
            keep = np.isfinite(d)
            kc, kC = _dense_codes(codes[keep])
            diffs[m] = {"mean": float(d[keep].mean()), "ci": 1.96 * cluster_robust_se(d[keep], kc, kC)}
        res["paired_metric_differences"] = diffs
    res["num_aligned"] = int(len(ia))
    res["num_before"], res["num_after"] = int(len(before["t"])), int(len(after["t"]))
    return res


def comparison_markdown(res: dict, title: str) -> str:
    header, lines = _table_rows(res)
    out = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(c) + " |" for c in lines]
    out.append("")
    out.append(f"{res['num_aligned']:,} scenes in both evaluations ({res['num_before']:,} before, {res['num_after']:,} after); "
               f"intervals: {res['interval']}.")
    p = res.get("paired", {}).get("mpf_after_minus_before_mdb")
    if p:
        out.append(f"MDB of MPF after minus before (over the rows above): {p['difference']:+.3f} points, 95 % paired-bootstrap "
                   f"interval [{p['ci_low']:+.3f}, {p['ci_high']:+.3f}] ({_resampled(p)}).")
    for m, d in res.get("paired_metric_differences", {}).items():
        out.append(f"MPF mean {m} after minus before: {d['mean']:+.4f} m +- {d['ci']:.4f} (paired, 95 %, clustered by agent track).")
    return "\n".join(out) + "\n"
