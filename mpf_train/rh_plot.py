"""Plot of the rule-hierarchy planner like the paper's Fig. 3: the trajectory tree coloured by
reward (warm = high), the followed lane dashed, the other agents as boxes at the current time,
the agent itself, and the ground-truth future.

``plot_rh_tree(batch, dist, index)`` returns a matplotlib ``Figure`` built without pyplot (no
global backend state; save it with ``save_png`` or log it with ``SummaryWriter.add_figure``).
"""
from __future__ import annotations


import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from models.batch import AgentBatch
from models.rh_predictor import BranchDistribution
from mpf_train.report import save_figure


def _box(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * [length, width]
    return corners @ np.array([[c, s], [-s, c]]) + [x, y]


def plot_rh_tree(batch: AgentBatch, dist: BranchDistribution, index: int = 0, ax=None,
                 show_invalid: bool = False, cmap: str = "coolwarm"):
    """Fig.-3-style plot of sample ``index`` of ``batch`` (agent frame, metres).

    ``dist`` is ``RHPredictor.branch_distribution(batch)``. Returns the ``Figure``."""
    fig = ax.figure if ax is not None else Figure(figsize=(7, 5))
    ax = ax if ax is not None else fig.add_subplot(1, 1, 1)
    traj = dist.trajectories[index, ..., :2].detach().cpu().numpy()  # [K, T, 2]
    valid = dist.valid[index].cpu().numpy()
    rewards = dist.rewards[index].detach().cpu().numpy()
    keep = np.ones_like(valid) if show_invalid else valid
    if keep.any():
        start = np.zeros((keep.sum(), 1, 2))
        lines = np.concatenate((start, traj[keep]), 1)
        r = rewards[keep]
        order = np.argsort(r)  # best branches drawn last
        norm = Normalize(r.min(), r.max() if r.max() > r.min() else r.min() + 1)
        lc = LineCollection(lines[order], cmap=cmap, norm=norm, linewidths=1.2, alpha=0.9)
        lc.set_array(r[order])
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="reward")
    # followed lane(s)
    route = dist.route
    for h in range(route.num_hypotheses):
        if bool(route.valid[index, h]):
            pts = route.points[index, h, :, :2].cpu().numpy()
            ax.plot(pts[:, 0], pts[:, 1], "k--", lw=1.5, label="followed lane" if h == 0 else None)
    # other lanes (thin)
    lanes = batch.lanes[index].cpu().numpy()
    for lane, used in zip(lanes, batch.lane_mask[index].cpu().numpy()):
        if used:
            ax.plot(lane[:, 0], lane[:, 1], color="0.8", lw=0.8, zorder=0)
    # other agents at the current time, and the agent itself
    neigh = batch.neigh_hist[index, :, -1].cpu().numpy()
    extent = batch.neigh_extent[index].cpu().numpy()
    for state, ext, used in zip(neigh, extent, batch.neigh_mask[index].cpu().numpy()):
        if used:
            heading = np.arctan2(state[6], state[7])
            ax.add_patch(Polygon(_box(state[0], state[1], heading, ext[0], ext[1]), closed=True,
                                 fc="0.6", ec="0.2", alpha=0.8))
    ego = batch.agent_extent[index].cpu().numpy()
    ax.add_patch(Polygon(_box(0.0, 0.0, 0.0, ego[0], ego[1]), closed=True, fc="hotpink", ec="k", label="agent"))
    # ground truth
    fut = batch.fut[index].cpu().numpy()
    fmask = batch.fut_mask[index].cpu().numpy()
    if fmask.any():
        gt = np.concatenate((np.zeros((1, 2)), fut[fmask, :2]))
        ax.plot(gt[:, 0], gt[:, 1], color="limegreen", lw=2.5, marker="o", ms=3, label="ground truth")
    title = "lane-free" if bool(dist.lane_free[index]) else f"{int(valid.sum())} valid branches"
    ax.set_title(f"RH predictor tree ({title})")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8)
    return fig


__all__ = ["plot_rh_tree", "save_png"]

save_png = save_figure  # the project's one atomic PNG writer
