"""Tables and figures: the dataset statistics (like the paper's Table 2) and a scene plot."""
from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from models.batch import AgentBatch  # noqa: E402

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
    "teleports",
    "lanes_default_speed_limit",
    "successor_links_truncated",
    "grid_cells_saturated",
)


def write_json_atomic(obj, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=float)
    os.replace(tmp, path)
    return path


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
    """Save a matplotlib figure as PNG atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    os.replace(tmp, path)
    return path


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
