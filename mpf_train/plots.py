"""Figures of the evaluation (matplotlib ``Figure`` objects built without pyplot, so no global
backend state; save them with :func:`mpf_train.report.save_figure` or log them to TensorBoard).

- :func:`plot_predictions`: sampled futures of a few scenes;
- :func:`plot_violins`: per-scene ADE, FDE, minADE, minFDE per predictor (the paper's Fig. 4);
- :func:`plot_ade_scatter`: per-scene ADE of the learned vs the RH predictor (the paper's Fig. 1a),
  coloured by MPF's belief in the learned predictor;
- :func:`plot_beliefs`: belief trajectories over a few episodes and the belief's distribution.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from models.batch import AgentBatch, Prediction
from mpf_train.metrics import METRIC_LABELS, SCENE_METRICS


SOURCE_COLOURS = ("tab:red", "tab:purple", "tab:orange", "tab:brown")


def plot_predictions(batch: AgentBatch, prediction: Prediction, source=None, source_names: list[str] | None = None) -> Figure:
    """One panel per scene (agent frame, m): lanes (grey), history (blue), neighbours at t
    (black), ground truth (green), the N samples (red; with ``source [n, N]``, MPF's samples
    coloured by the predictor they came from, named by ``source_names``)."""
    n = len(batch)
    fig = Figure(figsize=(4 * n, 4))
    pos = prediction.positions.detach().float().cpu()
    batch = batch.to("cpu")
    for i in range(n):
        ax = fig.add_subplot(1, n, i + 1)
        for lane, used in zip(batch.lanes[i], batch.lane_mask[i]):
            if used:
                ax.plot(lane[:, 0], lane[:, 1], color="0.75", lw=1)
        h = batch.hist[i, batch.hist_mask[i], :2]
        ax.plot(h[:, 0], h[:, 1], color="tab:blue", lw=2, label="history")
        nb = batch.neigh_hist[i, batch.neigh_mask[i], -1, :2]
        ax.scatter(nb[:, 0], nb[:, 1], color="black", s=12, label="neighbours")
        seen = set()
        for j in range(pos.shape[1]):
            k = 0 if source is None else int(source[i, j])
            label = None
            if k not in seen:
                seen.add(k)
                label = "samples" if source is None else f"from {source_names[k] if source_names else k}"
            ax.plot(pos[i, j, :, 0], pos[i, j, :, 1], color=SOURCE_COLOURS[k % len(SOURCE_COLOURS)], alpha=0.5, lw=1, label=label)
        f = batch.fut[i, batch.fut_mask[i], :2]
        ax.plot(f[:, 0], f[:, 1], color="tab:green", lw=2, label="ground truth")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"rec {int(batch.recording[i])} agent {int(batch.agent[i])} t {int(batch.t[i])}")
        if i == 0:
            ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


def plot_violins(scenes: dict[str, np.ndarray], rows: list[str], labels: dict[str, str] | None = None,
                 max_points: int = 5000, seed: int = 0) -> Figure:
    """Violin plots of the four per-scene metrics (m) of every predictor in ``rows``
    (``scenes["<row>/<metric>"]``); at most ``max_points`` scenes (a seeded subset) per violin."""
    labels = labels or {}
    fig = Figure(figsize=(4.2 * len(SCENE_METRICS), 4.2))
    n = len(next(iter(scenes.values())))
    fig.suptitle(f"per-scene metrics ({n:,} scenes; y axis cut at the 99.5th percentile, means marked)", fontsize=9)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(n, size=max_points, replace=False)) if n > max_points else slice(None)
    for k, metric in enumerate(SCENE_METRICS):
        ax = fig.add_subplot(1, len(SCENE_METRICS), k + 1)
        data = [np.asarray(scenes[f"{r}/{metric}"])[pick] for r in rows]
        data = [d[np.isfinite(d)] for d in data]
        parts = ax.violinplot(data, showmeans=True, showextrema=False)
        ax.set_ylim(0, max(float(np.quantile(d, 0.995)) for d in data if len(d)) if any(len(d) for d in data) else 1.0)
        for body in parts["bodies"]:
            body.set_alpha(0.6)
        ax.set_xticks(range(1, len(rows) + 1), [labels.get(r, r) for r in rows], rotation=30, ha="right")
        ax.set_ylabel(f"{METRIC_LABELS[metric]} (m)")
        ax.set_title(METRIC_LABELS[metric])
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def plot_ade_scatter(scenes: dict[str, np.ndarray], x: str = "learned", y: str = "rh", belief: str | None = "belief/learned",
                     labels: dict[str, str] | None = None, max_points: int = 20000, seed: int = 0) -> Figure:
    """Per-scene ADE of predictor ``x`` against ``y`` (log axes, the diagonal dashed), coloured
    by ``scenes[belief]`` when present."""
    labels = labels or {}
    fig = Figure(figsize=(5.5, 5))
    ax = fig.add_subplot(1, 1, 1)
    a, b = np.asarray(scenes[f"{x}/ade"]), np.asarray(scenes[f"{y}/ade"])
    n = len(a)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(n, size=max_points, replace=False)) if n > max_points else np.arange(n)
    a, b = np.clip(a[pick], 1e-2, None), np.clip(b[pick], 1e-2, None)
    colour = np.asarray(scenes[belief])[pick] if belief and belief in scenes else None
    sc = ax.scatter(a, b, s=3, c=colour, cmap="viridis", alpha=0.5, vmin=0, vmax=1)
    if colour is not None:
        fig.colorbar(sc, ax=ax, label=f"MPF belief in {labels.get(x, x)}")
    lo, hi = float(min(a.min(), b.min())), float(max(a.max(), b.max()))
    ax.plot([lo, hi], [lo, hi], "k--", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"ADE {labels.get(x, x)} (m)")
    ax.set_ylabel(f"ADE {labels.get(y, y)} (m)")
    below = float(np.mean(np.asarray(scenes[f"{y}/ade"]) < np.asarray(scenes[f"{x}/ade"])))
    ax.set_title(f"per-scene ADE: {labels.get(y, y)} better in {100 * below:.0f} % of scenes")
    fig.tight_layout()
    return fig


def plot_beliefs(scenes: dict[str, np.ndarray], name: str = "learned", num_episodes: int = 8, seed: int = 0) -> Figure:
    """Left: MPF's belief in predictor ``name`` over the steps of ``num_episodes`` of the
    longest episodes (a seeded pick); right: its histogram over all scenes."""
    fig = Figure(figsize=(11, 4))
    ax, hx = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    episode, step = np.asarray(scenes["episode"]), np.asarray(scenes["step"])
    belief = np.asarray(scenes[f"belief/{name}"])
    ids, lengths = np.unique(episode, return_counts=True)
    rng = np.random.default_rng(seed)
    long = ids[lengths >= np.quantile(lengths, 0.75)] if len(ids) else ids
    chosen = rng.choice(long, size=min(num_episodes, len(long)), replace=False) if len(long) else []
    for e in chosen:
        sel = episode == e
        order = np.argsort(step[sel])
        ax.plot(step[sel][order], belief[sel][order], lw=1.2, label=f"episode {int(e)}")
    ax.axhline(0.5, color="0.6", lw=0.8, ls=":")
    ax.set_ylim(0, 1)
    ax.set_xlabel("step in episode (0.5 s)")
    ax.set_ylabel(f"belief in {name}")
    ax.set_title("belief trajectories")
    if len(chosen):
        ax.legend(fontsize=6, ncol=2)
    hx.hist(belief, bins=50, range=(0, 1), color="tab:purple", alpha=0.8)
    q5, q95 = (np.quantile(belief, [0.05, 0.95]) if len(belief) else (np.nan, np.nan))
    hx.set_title(f"belief in {name} over all scenes (5-95 %: {q5:.3f}-{q95:.3f})")
    hx.set_xlabel(f"belief in {name}")
    hx.set_ylabel("scenes")
    fig.tight_layout()
    return fig


__all__ = ["plot_predictions", "plot_violins", "plot_ade_scatter", "plot_beliefs"]
