"""A spline trajectory tree, batched over agents (the rule-hierarchy predictor's candidates).

The tree has ``num_stages`` levels over the horizon of ``T`` steps of ``dt`` seconds (the steps
are split as evenly as possible, earlier stages taking the remainder). Every node spawns
candidate terminal states at the end of its stage; each edge is a cubic Hermite segment per
axis between (position, velocity) states, velocity = ``v (cos psi, sin psi)``. Candidates:

- two fixed terminals: constant speed straight ahead, and a hard brake at ``brake_decel``
  (-6 m/s^2; the deceleration is reduced so that the speed stops at 0 within the stage). The
  brake's importance is ``brake_prior`` (default 0: an emergency option that becomes a child only
  where fewer than ``max_children`` nominal candidates are feasible; with a high prior every node
  had a brake child and a Boltzmann distribution over the leaves put a fixed share on stopping);
- lane terminals, per route hypothesis: at the arc length reached with each acceleration of
  ``lane_accels`` (m/s^2) from the node's projection onto the route, in each lane of
  ``lane_changes`` (-1 the neighbouring lane on the right, 0 the followed one, 1 the one on the
  left: on that lane's centre line at the terminal's arc length, ``Route.side_offset`` from the
  lane topology along the hypothesis; where that lane does not exist there, there is no such
  terminal), with the route heading; the lanes are absolute (the route's and its neighbours),
  and each terminal off the followed lane costs ``lane_change_penalty`` of prior. Each
  segment remembers its lanes (``TrajectoryTree.piece_lanes``): the lane rules score it against
  the lane it starts in and the lane it ends in, not against the nearest of all;
- a body-frame grid: ``grid_offsets`` (m, lateral) x ``grid_accels`` x ``grid_heading_changes``
  (rad), the all-zero combination left out (it equals the constant-speed terminal).

Each candidate segment is checked at every sample and at its start ``u = 0`` by the
feasibility filter (speed in ``[v_min, v_max]`` m/s, ``|heading| <= max_heading`` rad in the
agent frame, longitudinal acceleration in ``[a_min, a_max]`` m/s^2, lateral acceleration
``v^2 |curvature| <= max_lateral_accel`` m/s^2, ``|curvature| <= max_curvature`` 1/m, ``|yaw
rate| <= max_yaw_rate`` rad/s). A cubic Hermite's acceleration is linear in ``u``, so its
extremes lie at ``u = 0`` and at the stage boundary ``u = 1``: both are among the checked
samples (at ``u = 0`` only the derivatives: the start state is the parent's end state). The top
``max_children`` candidates per node by an importance score (a fixed prior per candidate: fixed
terminals first, then lane terminals, then the grid, each penalised by ``|accel|``,
``|offset|`` and ``|heading change|``; infeasible candidates last; equal scores in candidate
order, by unique keys, so the tree does not depend on how a ``topk`` breaks ties) become its
children. So ``K = prod(max_children)`` leaves per agent
with a validity mask (a leaf is valid when every segment on its branch is feasible).

Siblings whose segments coincide within ``dedup_tolerance`` m (middle and end samples) are
kept once: the more important one stays, the other is treated like an infeasible candidate, so
no trajectory is weighted by its multiplicity in the tree. ``TrajectoryTree.importance`` is the
summed prior of each leaf's terminals.

The root is the agent's current state: position (0, 0), heading 0 (the agent frame) and the
current speed; every branch starts there.

How the tree is computed (speed only; every variant grows the same valid leaves at the same
indices, tested against evaluating every candidate of every node at once):

- a node's candidates are taken in rank order (the importance order above), and only those the
  agent has (:meth:`SplineTree._candidate_selection`: a lane terminal needs its route
  hypothesis and its lane; on the SUMO validation split about 40 of the 70 candidates exist per
  agent), with the terminal states computed for those only (:meth:`SplineTree._terminals`);
- every node first evaluates its ``_first_columns`` (20) best candidates and only the nodes with
  fewer than ``max_children`` kept among them evaluate the rest (:meth:`SplineTree._stage`);
- the sibling deduplication skips the row blocks of nodes that already keep their children
  (:meth:`SplineTree._duplicates` with ``needed``).

Invalid leaves (children that fill a node with too few valid candidates) may differ between the
variants; they carry no probability. Set ``SplineTree.compact_candidates = False`` and
``SplineTree._first_columns`` above the candidate count for the plain computation
(``benchmarks/bench_rules.py`` times both).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Mapping

import torch
from torch import Tensor

from geometry.frames import wrap_angle
from geometry.polyline import project_to_valid_polylines
from models.lane_route import Route
from models.spline_tree_config import (
    MOVED_KEYS, FeasibilityConfig, ImportanceConfig, TreeConfig, as_group, groups_from_flat,
)

FIXED_CONSTANT, FIXED_BRAKE, LANE, GRID = range(4)  # terminal kinds
CANDIDATE_FEATURES = ("constant", "brake", "lane", "grid", "accel", "accel_sq", "lane_change", "other_route",
                      "grid_offset", "grid_heading")  # columns of SplineTree.candidate_features


@dataclass
class TrajectoryTree:
    """Leaves of the tree, ``K`` per agent.

    - ``positions [B, K, T, 2]`` (m), ``headings [B, K, T]`` (rad), ``speeds [B, K, T]``
      (signed, m/s), ``accelerations [B, K, T]`` (longitudinal, m/s^2), ``yaw_rates [B, K, T]``.
    - ``valid [B, K]`` every segment of the branch is feasible (and no segment duplicates a
      sibling of higher importance).
    - ``importance [B, K]`` sum over the stages of the importance prior of the branch's terminals.
    - ``kinds [B, K, num_stages]`` terminal kind per stage (``FIXED_CONSTANT`` ...),
      ``hypothesis [B, K, num_stages]`` route hypothesis of lane terminals (-1 otherwise).
    - ``candidate [B, K, num_stages]`` the index of each stage's terminal among its node's
      candidates (fixed terminals, then lane terminals per hypothesis, then the grid).
    - ``num_children`` children per node, per stage.
    - ``pieces``: per stage, the unique segment samples before expansion to the leaves:
      ``(positions [B, N_s, n_s, 2], headings, speeds [B, N_s, n_s], first step)`` with
      ``N_s`` nodes at the end of stage ``s`` (leaves in parent-major order share them).
    - ``piece_lanes``: per stage ``[B, N_s, 3 H]`` bool, the lanes of the route each segment is
      scored against by the lane rules (:meth:`SplineTree._piece_lanes`; lane ``g H + h``: ``g``
      0 the followed lane of hypothesis h, 1 its right, 2 its left neighbour); ``None`` without a route.
    """

    positions: Tensor
    headings: Tensor
    speeds: Tensor
    accelerations: Tensor
    yaw_rates: Tensor
    valid: Tensor
    importance: Tensor
    kinds: Tensor
    hypothesis: Tensor
    candidate: Tensor
    num_children: tuple[int, ...]
    pieces: list[tuple[Tensor, Tensor, Tensor, int]]
    piece_lanes: list[Tensor] | None = None
    _states: Tensor | None = dataclasses.field(default=None, repr=False)  # [B, K, T, 3] where grown so

    @property
    def num_leaves(self) -> int:
        return self.valid.shape[-1]

    @property
    def states(self) -> Tensor:
        """``[B, K, T, 3]`` x, y, heading (:meth:`SplineTree.grow` builds it once, ``positions`` and
        ``headings`` being its views)."""
        st = self._states
        if (st is not None and self.positions.data_ptr() == st.data_ptr()  # still its views (not replaced since)
                and self.headings.data_ptr() == st.data_ptr() + 2 * st.element_size()):
            return st
        return torch.cat((self.positions, self.headings[..., None]), -1)


def hermite_basis(num_steps: int, duration: float, device=None, include_start: bool = False) -> Tensor:
    """``[3, num_steps, 4]`` cubic Hermite basis (position, d/dt, d2/dt2) at ``t = j * duration /
    num_steps``, ``j = 1..num_steps`` (``j = 0..num_steps``, ``[3, num_steps + 1, 4]``, with
    ``include_start``), for the coefficients ``(p0, duration * v0, p1, duration * v1)``."""
    u = torch.arange(0 if include_start else 1, num_steps + 1, dtype=torch.float32, device=device) / num_steps
    pos = torch.stack((2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2), -1)
    vel = torch.stack((6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u), -1) / duration
    acc = torch.stack((12 * u - 6, 6 * u - 4, -12 * u + 6, 6 * u - 2), -1) / duration**2
    return torch.stack((pos, vel, acc))


class SplineTree:
    """Grows :class:`TrajectoryTree` s (see the module doc for every parameter's meaning).

    Its settings come in groups (:mod:`models.spline_tree_config`, each a frozen dataclass with
    every field documented; ``None`` takes a group's defaults, a mapping of its fields works
    too): ``tree`` (:class:`TreeConfig`: stages, children per node, the candidate terminals, the
    sibling deduplication), ``feasibility`` (:class:`FeasibilityConfig`: the bounds of the
    feasibility filter), ``importance`` (:class:`ImportanceConfig`: the candidates' fixed prior).
    The former flat keyword arguments: :meth:`from_flat`. The settings are also plain
    attributes (``num_stages``, ``max_children``, ``brake_decel``, ``brake_prior``,
    ``dedup_tolerance``, the bounds in ``limits``)."""

    _dedup_blocks = 4  # row blocks of the pairwise distances in :meth:`_duplicates` (speed only)
    compact_candidates = True  # evaluate only the agents' available candidates (speed only, :meth:`_candidate_selection`)
    #: the former flat arguments -> their group
    MOVED_KEYS = MOVED_KEYS

    def __init__(
        self,
        tree: TreeConfig | Mapping | None = None,
        feasibility: FeasibilityConfig | Mapping | None = None,
        importance: ImportanceConfig | Mapping | None = None,
    ):
        self.tree_config, self.feasibility_config = as_group(tree, "tree"), as_group(feasibility, "feasibility")
        self.importance_config = as_group(importance, "importance")
        self._set_shape(self.tree_config)
        self._feature_cache: dict[tuple[int, str], Tensor] = {}  # candidate_features per (hypotheses, device)
        self.brake_decel = float(self.tree_config.brake_decel)
        self.brake_prior = float(self.importance_config.brake_prior)
        self.dedup_tolerance = float(self.tree_config.dedup_tolerance)
        self.limits = dataclasses.asdict(self.feasibility_config)
        self._set_candidates(self.tree_config, self.importance_config)

    @classmethod
    def from_flat(cls, **flat) -> "SplineTree":
        """The tree of the former flat keyword arguments (``SplineTree.from_flat(max_children=6,
        v_max=20.0)``; :data:`MOVED_KEYS` says where each went)."""
        return cls(**groups_from_flat(**flat))

    def _set_shape(self, tree: TreeConfig) -> None:
        """``num_stages`` and ``max_children`` (one per stage), checked."""
        num_stages, max_children = tree.num_stages, tree.max_children
        if num_stages < 1:
            raise ValueError("num_stages must be >= 1")
        mc = [int(max_children)] * num_stages if isinstance(max_children, int) else [int(c) for c in max_children]
        if len(mc) != num_stages or min(mc) < 1:
            raise ValueError(f"max_children must be a positive int or {num_stages} positive ints, got {max_children}")
        self.num_stages, self.max_children = num_stages, tuple(mc)

    def _set_candidates(self, tree: TreeConfig, importance: ImportanceConfig) -> None:
        """The lane and grid candidates of every node (their accelerations, lane changes,
        offsets, heading changes) and their fixed prior, in candidate order."""
        lane_changes = tree.lane_changes
        if any(int(c) != c or abs(c) > 1 for c in lane_changes):
            raise ValueError(f"lane_changes: lanes to the right (-1), the followed one (0), to the left (1); got {lane_changes}")
        lane = list(itertools.product(tree.lane_accels, [int(c) for c in lane_changes]))
        grid = [c for c in itertools.product(tree.grid_offsets, tree.grid_accels, tree.grid_heading_changes)
                if any(x != 0 for x in c)]
        self.lane_accel = torch.tensor([a for a, _ in lane], dtype=torch.float32)
        self.lane_change = torch.tensor([o for _, o in lane], dtype=torch.long)
        self.grid_offset = torch.tensor([g[0] for g in grid], dtype=torch.float32)
        self.grid_accel = torch.tensor([g[1] for g in grid], dtype=torch.float32)
        self.grid_heading = torch.tensor([g[2] for g in grid], dtype=torch.float32)
        self.lane_prior = (2.0 - importance.accel_penalty * self.lane_accel.abs()
                           - importance.lane_change_penalty * self.lane_change.abs().float())
        self.grid_prior = (1.0 - importance.accel_penalty * self.grid_accel.abs()
                           - importance.offset_penalty * self.grid_offset.abs()
                           - importance.heading_penalty * self.grid_heading.abs())
        priors = torch.cat((torch.tensor([3.0, self.brake_prior]), self.lane_prior, self.grid_prior))
        self.prior_bounds = (float(priors.min()), float(priors.max()))  # of one terminal

    def normalised_importance(self, importance: Tensor) -> Tensor:
        """A leaf's summed prior ``importance [B, K]`` mapped to ``[0, 1]``: 0 at ``num_stages``
        times the lowest terminal prior, 1 at ``num_stages`` times the highest."""
        lo, hi = (self.num_stages * b for b in self.prior_bounds)
        return ((importance - lo) / max(hi - lo, 1e-6)).clamp(0.0, 1.0)

    # ------------------------------------------------------------------ helpers
    def stage_steps(self, horizon: int) -> list[int]:
        """Steps per stage (sums to ``horizon``)."""
        if horizon < self.num_stages:
            raise ValueError(f"horizon {horizon} shorter than num_stages {self.num_stages}")
        base, rem = divmod(horizon, self.num_stages)
        return [base + (1 if i < rem else 0) for i in range(self.num_stages)]

    def num_candidates(self, num_hypotheses: int) -> int:
        return 2 + num_hypotheses * self.lane_accel.numel() + self.grid_offset.numel()

    def candidate_features(self, num_hypotheses: int, device=None) -> Tensor:
        """``[C, len(CANDIDATE_FEATURES)]`` what each candidate terminal of a node is, in the
        candidate order of :meth:`_candidates` (the index ``TrajectoryTree.candidate`` holds):
        one-hot kind (constant, brake, lane, grid), its acceleration (m/s^2: 0, ``brake_decel``,
        the lane or grid acceleration) and its square, ``|lane change|`` (lanes), whether the lane
        terminal follows another route hypothesis than the first, ``|lateral offset|`` (m) and
        ``|heading change|`` (rad) of grid terminals. ``num_hypotheses = 0``: no lane terminals.
        Built once per (hypotheses, device) and cached (the candidates are fixed at construction)."""
        key = (int(num_hypotheses), str(torch.device(device) if device is not None else "cpu"))
        if key not in self._feature_cache:
            self._feature_cache[key] = self._candidate_features(int(num_hypotheses)).to(device)
        return self._feature_cache[key]

    def _candidate_features(self, num_hypotheses: int) -> Tensor:
        Cl, G = self.lane_accel.numel(), self.grid_offset.numel()
        H = int(num_hypotheses)
        out = torch.zeros(2 + H * Cl + G, len(CANDIDATE_FEATURES))
        out[0, 0] = 1.0
        out[1, 1], out[1, 4] = 1.0, self.brake_decel
        lane = slice(2, 2 + H * Cl)
        out[lane, 2] = 1.0
        out[lane, 4] = self.lane_accel.repeat(H)
        out[lane, 6] = self.lane_change.abs().float().repeat(H)
        out[lane, 7] = (torch.arange(H) > 0).float().repeat_interleave(Cl)
        grid = slice(2 + H * Cl, None)
        out[grid, 3] = 1.0
        out[grid, 4] = self.grid_accel
        out[grid, 8] = self.grid_offset.abs()
        out[grid, 9] = self.grid_heading.abs()
        out[:, 5] = out[:, 4] ** 2
        return out

    def _candidates(self, p: Tensor, h: Tensor, v: Tensor, route: Route | None, tau: float):
        """Terminal states of every node: ``p [B, N, 2]``, ``h, v [B, N]`` -> end position
        ``[B, N, C, 2]``, heading, speed ``[B, N, C]``, availability ``[B, N, C]`` (bool),
        prior ``[C]`` (the same for every node), kind ``[C]``, hypothesis ``[C]``. Every candidate
        of every node: the reference that :meth:`_terminals` (what :meth:`grow` computes, the
        evaluated candidates only) is tested against."""
        dev = p.device
        B, N = h.shape
        vp = v.clamp_min(0.0)
        c, s = h.cos(), h.sin()

        def travel(a: Tensor) -> tuple[Tensor, Tensor]:  # a [...]: distance, end speed [B, N, ...]
            a_eff = torch.maximum(a, -vp[..., None] / tau)
            return vp[..., None] * tau + 0.5 * a_eff * tau**2, vp[..., None] + a_eff * tau

        ends, heads, speeds, avail, prior, kind, hyp = [], [], [], [], [], [], []
        # fixed terminals
        brake_d, brake_v = travel(torch.tensor([self.brake_decel], device=dev))
        const_d = v[..., None] * tau
        d = torch.cat((const_d, brake_d), -1)  # [B, N, 2]
        ends.append(p[..., None, :] + d[..., None] * torch.stack((c, s), -1)[..., None, :])
        heads.append(h[..., None].expand(B, N, 2))
        speeds.append(torch.cat((v[..., None], brake_v), -1))
        avail.append(torch.ones(B, N, 2, dtype=torch.bool, device=dev))
        prior.append(torch.tensor([3.0, self.brake_prior], device=dev))
        kind.append(torch.tensor([FIXED_CONSTANT, FIXED_BRAKE], device=dev))
        hyp.append(torch.full((2,), -1, device=dev))
        # lane terminals
        if route is not None:
            H = route.num_hypotheses
            la, change = self.lane_accel.to(dev), self.lane_change.to(dev)
            pick = torch.where(change < 0, 0, torch.where(change > 0, 1, 2))  # right, left, the followed lane
            Cl = la.numel()
            dist, v1 = travel(la)  # [B, N, Cl]
            s_node = self._route_position(p, route)  # [B, H, N]
            s_end = s_node[..., None] + dist[:, None]  # [B, H, N, Cl]
            pose = route.interpolate(s_end.reshape(B, H, N * Cl)).reshape(B, H, N, Cl, 3)
            normal = torch.stack((-pose[..., 2].sin(), pose[..., 2].cos()), -1)
            lo, lo_ok = self._lane_offset(route, s_end, torch.arange(H, device=dev).view(1, H, 1, 1), pick.view(1, 1, 1, Cl))
            xy = pose[..., :2] + lo[..., None] * normal
            ends.append(xy.permute(0, 2, 1, 3, 4).reshape(B, N, H * Cl, 2))
            heads.append(pose[..., 2].permute(0, 2, 1, 3).reshape(B, N, H * Cl))
            speeds.append(v1[:, :, None].expand(B, N, H, Cl).reshape(B, N, H * Cl))
            exists = self._side_lanes_exist(route)[:, :, pick]  # [B, H, Cl]
            avail.append((exists[:, None] & lo_ok.permute(0, 2, 1, 3)).reshape(B, N, H * Cl))
            # ties between hypotheses broken so that they interleave
            tie = 1e-4 * torch.arange(H, device=dev, dtype=torch.float32)[:, None]
            prior.append((self.lane_prior.to(dev)[None] - tie).reshape(-1))
            kind.append(torch.full((H * Cl,), LANE, device=dev))
            hyp.append(torch.arange(H, device=dev).repeat_interleave(Cl))
        # body-frame grid
        go, ga, gh = self.grid_offset.to(dev), self.grid_accel.to(dev), self.grid_heading.to(dev)
        dist, v1 = travel(ga)
        local = torch.stack((dist, go.expand_as(dist)), -1)  # [B, N, Cg, 2]
        rot = torch.stack((c[..., None] * local[..., 0] - s[..., None] * local[..., 1],
                           s[..., None] * local[..., 0] + c[..., None] * local[..., 1]), -1)
        ends.append(p[..., None, :] + rot)
        heads.append(wrap_angle(h[..., None] + gh))
        speeds.append(v1)
        avail.append(torch.ones_like(v1, dtype=torch.bool))
        prior.append(self.grid_prior.to(dev))
        kind.append(torch.full((go.numel(),), GRID, device=dev))
        hyp.append(torch.full((go.numel(),), -1, device=dev))
        return (torch.cat(ends, 2), torch.cat(heads, 2), torch.cat(speeds, 2), torch.cat(avail, 2),
                torch.cat(prior), torch.cat(kind), torch.cat(hyp))

    def _candidate_table(self, num_hypotheses: int, device) -> dict[str, Tensor]:
        """Per candidate ``[C]``, in :meth:`_candidates`' order: ``prior``, ``kind``,
        ``hyp`` (route hypothesis of lane terminals, -1 otherwise), ``accel`` (m/s^2; 0 for the
        constant-speed terminal), ``side`` (lane terminals: 0 the lane on the right, 1 on the
        left, 2 the followed one), ``offset`` (m) and ``turn`` (rad) of grid terminals (0
        otherwise). Built once per (hypotheses, device)."""
        key = ("table", int(num_hypotheses), str(torch.device(device)))
        if key not in self._feature_cache:
            H, Cl, G = int(num_hypotheses), self.lane_accel.numel(), self.grid_offset.numel()
            tie = 1e-4 * torch.arange(H, dtype=torch.float32)[:, None]
            change = self.lane_change.repeat(H)
            zl = torch.zeros(H * Cl)
            table = dict(
                prior=torch.cat((torch.tensor([3.0, self.brake_prior]), (self.lane_prior[None] - tie).reshape(-1),
                                 self.grid_prior)),
                kind=torch.cat((torch.tensor([FIXED_CONSTANT, FIXED_BRAKE]), torch.full((H * Cl,), LANE),
                                torch.full((G,), GRID))),
                hyp=torch.cat((torch.full((2,), -1), torch.arange(H).repeat_interleave(Cl), torch.full((G,), -1))),
                accel=torch.cat((torch.tensor([0.0, self.brake_decel]), self.lane_accel.repeat(H), self.grid_accel)),
                side=torch.cat((torch.full((2,), 2), torch.where(change < 0, 0, torch.where(change > 0, 1, 2)),
                                torch.full((G,), 2))),
                offset=torch.cat((torch.zeros(2), zl, self.grid_offset)),
                turn=torch.cat((torch.zeros(2), zl, self.grid_heading)),
            )
            self._feature_cache[key] = {k: t.to(device) for k, t in table.items()}
        return self._feature_cache[key]

    def _availability(self, route: Route | None, batch_size: int, device) -> Tensor:
        """``[B, C]`` which candidates exist for each agent (the same at every node): the fixed
        and grid terminals always, a lane terminal where its route hypothesis and its lane (the
        followed one or a neighbour somewhere along the hypothesis) exist; whether the lane exists
        at a terminal's arc length is checked per terminal (:meth:`_terminals`)."""
        H = route.num_hypotheses if route is not None else 0
        table = self._candidate_table(H, device)
        out = torch.ones(batch_size, table["kind"].numel(), dtype=torch.bool, device=device)
        if route is not None:
            Cl = self.lane_accel.numel()
            exists = self._side_lanes_exist(route)  # [B, H, 3]
            lane_ok = exists.gather(2, table["side"][2:2 + Cl].view(1, 1, Cl).expand(batch_size, H, Cl))
            out[:, 2:2 + H * Cl] = lane_ok.reshape(batch_size, H * Cl)
        return out

    @staticmethod
    def _side_lanes_exist(route: Route) -> Tensor:
        """``[B, H, 3]`` whether hypothesis h has a lane on the right, on the left (somewhere
        along it: ``Route.side_valid``) and itself (``Route.valid``); without lane topology
        (``side_offset`` None) nominal lanes on both sides of every valid hypothesis."""
        valid = route.valid[..., None]
        if route.side_offset is None:
            return valid.expand(*route.valid.shape, 3)
        return torch.cat((route.side_valid.any(-1) & valid, valid), -1)

    @staticmethod
    def _lane_offset(route: Route, s: Tensor, hypothesis: Tensor, side: Tensor) -> tuple[Tensor, Tensor]:
        """Lateral offset (m) of lane ``side`` (0 right, 1 left, 2 the followed one) of route
        ``hypothesis`` at arc lengths ``s`` and whether it exists there (:meth:`Route.side_at`; the
        same shape as ``s``); without lane topology nominal lanes 3.5 m to either side."""
        if route.side_offset is not None:
            return route.side_at(s, hypothesis, side)
        nominal = torch.tensor([-3.5, 3.5, 0.0], device=s.device)[side]
        return (nominal + torch.zeros_like(s)), torch.ones_like(s, dtype=torch.bool)

    def _terminals(self, p: Tensor, h: Tensor, v: Tensor, route: Route | None, tau: float, sel: Tensor,
                   s_node: Tensor | None = None, available: Tensor | None = None):
        """The terminal states of the candidates ``sel [B, C']`` (indices into :meth:`_candidates`'
        order) of every node ``p [B, N, 2]``, ``h, v [B, N]``: end ``x, y``, heading, speed and
        availability, each ``[B, N, C']``. The same values as :meth:`_candidates` gathered at
        ``sel`` (tested), computed for those candidates only. ``s_node [B, H, N]`` the nodes' arc
        lengths along the hypotheses and ``available [B, C]`` (:meth:`_availability`) when known."""
        dev = p.device
        B, N = h.shape
        H = route.num_hypotheses if route is not None else 0
        cols = sel.reshape(-1)
        table = {k: t.index_select(0, cols).view(B, 1, -1)  # [B, 1, C'], the columns this uses
                 for k, t in self._candidate_table(H, dev).items() if k in ("kind", "accel", "offset", "turn", "hyp", "side")}
        vp = v.clamp_min(0.0)[..., None]
        v3 = v[..., None]
        c, s = h.cos()[..., None], h.sin()[..., None]
        const = table["kind"] == FIXED_CONSTANT
        a_eff = torch.maximum(table["accel"], -vp / tau)
        dist = torch.where(const, v3 * tau, vp * tau + 0.5 * a_eff * tau**2)  # [B, N, C']
        speed = torch.where(const, v3, vp + a_eff * tau)
        # fixed and grid terminals: in the node's body frame
        go = table["offset"]
        x = p[..., 0, None] + (c * dist - s * go)
        y = p[..., 1, None] + (s * dist + c * go)
        heading = wrap_angle(h[..., None] + table["turn"])
        heading = torch.where(table["kind"] == GRID, heading, h[..., None].expand_as(heading))
        available = self._availability(route, B, dev) if available is None else available
        avail = available.gather(1, sel)[:, None].expand(B, N, sel.shape[1])
        if route is not None:  # lane terminals: along their hypothesis, at the centre of their lane
            lane = table["kind"] == LANE
            hyp = table["hyp"].clamp_min(0)  # [B, 1, C']
            R = route.s.shape[-1]
            s_node = self._route_position(p, route) if s_node is None else s_node  # [B, H, N]
            s_end = s_node.gather(1, hyp.expand(B, N, -1).transpose(1, 2)).transpose(1, 2) + dist  # [B, N, C']
            s0 = route.s[..., 0].gather(1, hyp[:, 0])[:, None]  # [B, 1, C']
            ds = (route.s[..., -1].gather(1, hyp[:, 0])[:, None] - s0).clamp_min(1e-6) / (R - 1)
            u = (s_end - s0) / ds
            i0 = u.floor().clamp(0, R - 2).long()
            w = u - i0
            flat = (hyp * R + i0).reshape(B, -1)  # [B, N C'] into the [B, H R] route points
            pts = route.points.reshape(B, H * R, 3)
            px, py, ph = pts[..., 0], pts[..., 1], pts[..., 2]

            def at(t: Tensor, i: Tensor) -> Tensor:
                return t.gather(1, i).reshape(B, N, -1)

            x0, y0, h0 = at(px, flat), at(py, flat), at(ph, flat)
            x1, y1, h1 = at(px, flat + 1), at(py, flat + 1), at(ph, flat + 1)
            lane_h = wrap_angle(h0 + w.clamp(0, 1) * wrap_angle(h1 - h0))
            # the target lane's centre at the terminal's arc length: the followed lane or its neighbour there
            lo, lo_ok = self._lane_offset(route, s_end, hyp, table["side"])  # [B, N, C']
            lane_x = (x0 + w * (x1 - x0)) + lo * -lane_h.sin()
            lane_y = (y0 + w * (y1 - y0)) + lo * lane_h.cos()
            x, y = torch.where(lane, lane_x, x), torch.where(lane, lane_y, y)
            heading = torch.where(lane, lane_h, heading)
            avail = avail & (lo_ok | ~lane)
        return x, y, heading, speed, avail

    @staticmethod
    def _route_position(p: Tensor, route: Route) -> Tensor:
        """Arc length ``[B, H, N]`` of node positions ``p [B, N, 2]`` along each hypothesis (0 m
        along hypotheses that do not exist: their lane terminals are unavailable)."""
        _, index, _, _ = project_to_valid_polylines(p, route.points, route.valid)
        R = route.s.shape[-1]
        s0, s1 = route.s[..., :1], route.s[..., -1:]
        return s0 + index * (s1 - s0) / (R - 1)

    def _segments(self, p0, h0, v0, p1, h1, v1, n: int, tau: float) -> dict[str, Tensor]:
        """Sample the Hermite segments from the nodes ``(p0 [B, N, 2], h0, v0 [B, N])`` to their
        candidates ``(p1 [B, N, C, 2], h1, v1 [B, N, C])`` at ``n`` steps. Time-first tensors
        ``[n, B, N, C]``: ``x, y`` (m), unit heading vector ``cos, sin``, signed ``speed`` (m/s),
        longitudinal ``accel`` (m/s^2), ``yaw_rate`` (rad/s), ``curvature`` (1/m)."""
        key = ("basis", n, float(tau), str(p0.device))
        if key not in self._feature_cache:
            self._feature_cache[key] = hermite_basis(n, tau, p0.device, include_start=True).reshape(3 * (n + 1), 4)
        basis = self._feature_cache[key]
        shape = p1.shape
        c0, s0, c1, s1 = h0.cos(), h0.sin(), h1.cos(), h1.sin()
        # [4, 2, B N C] coefficients (p0, tau m0, p1, tau m1), coordinate-major, m = v (cos, sin),
        # each written once into its slot
        coeffs = p1.new_empty(4, 2, *shape[:-1])
        for i, ci, cj in ((0, c0, c1), (1, s0, s1)):
            coeffs[0, i] = p0[..., i, None]
            coeffs[1, i] = tau * (v0 * ci)[..., None]
            coeffs[2, i] = p1[..., i]
            coeffs[3, i] = tau * (v1 * cj)
        out = (basis @ coeffs.reshape(4, -1)).reshape(3, n + 1, 2, *shape[:-1])  # [quantity, n + 1, xy, B, N, C]
        x, y = out[0, :, 0], out[0, :, 1]
        vx, vy = out[1, :, 0], out[1, :, 1]
        ax, ay = out[2, :, 0], out[2, :, 1]
        u = (torch.arange(0, n + 1, device=p0.device, dtype=torch.float32) / n).reshape(n + 1, 1, 1, 1)
        # the same arithmetic as the plain expressions in the comments, with fewer temporaries (in
        # place only on products and sums autograd does not keep)
        h_lin = (u * wrap_angle(h1 - h0[..., None])[None]).add_(h0[None, ..., None])  # h0 + u dh, [n + 1, B, N, C]
        cl, sl = h_lin.cos(), h_lin.sin()
        speed_abs = (vx * vx).add_(vy * vy).sqrt_()  # sqrt(vx^2 + vy^2)
        sign = torch.where((vx * cl).add_(vy * sl) < 0, -1.0, 1.0)  # moving against the interpolated heading
        speed = sign * speed_abs
        slow = speed_abs < 0.1
        inv = sign / speed_abs.clamp_min(1e-6)
        c = torch.where(slow, cl, vx * inv)
        s = torch.where(slow, sl, vy * inv)
        v_safe = speed_abs.clamp_min(0.5)
        lateral = (ay * c).sub_(ax * s)  # acceleration normal to the direction of motion (m/s^2)
        yaw = lateral / v_safe
        return dict(x=x, y=y, cos=c, sin=s, speed=speed, accel=(ax * c).add_(ay * s), lateral_accel=lateral,
                    yaw_rate=yaw, curvature=yaw / v_safe)

    def _check(self, heading_ok: Tensor, speed: Tensor, accel: Tensor, lateral_accel: Tensor, yaw_rate: Tensor,
               curvature: Tensor) -> Tensor:
        lim, eps = self.limits, 1e-3
        return ((speed >= lim["v_min"] - eps) & (speed <= lim["v_max"] + eps) & heading_ok
                & (accel >= lim["a_min"] - eps) & (accel <= lim["a_max"] + eps)
                & (lateral_accel.abs() <= lim["max_lateral_accel"] + eps)
                & (yaw_rate.abs() <= lim["max_yaw_rate"] + eps)
                & (curvature.abs() <= lim["max_curvature"] + eps))

    def feasible(self, heading: Tensor, speed: Tensor, accel: Tensor, lateral_accel: Tensor, yaw_rate: Tensor,
                 curvature: Tensor) -> Tensor:
        """Feasibility filter per sample (same shapes in, bool out; rad, m/s, m/s^2, m/s^2,
        rad/s, 1/m); 1e-3 tolerance on every bound. ``lateral_accel = v^2 kappa``, the
        acceleration normal to the motion; ``curvature`` is ``lateral_accel / max(|v|, 0.5)^2``
        (and ``yaw_rate`` ``lateral_accel / max(|v|, 0.5)``). Below 0.5 m/s this is looser than
        the kinematic ``kappa = lateral_accel / v^2``, on purpose: a branch that brakes to a stop
        (every hard-brake terminal) passes through ``v ~ 0``, where the spline's direction of
        motion and so its curvature are undefined and ``lateral / v^2`` diverges from rounding
        alone, so the exact check would reject stopping, which real traffic does all the time;
        and a turn tighter than ``1 / max_curvature`` below 0.5 m/s moves a vehicle by at most
        0.25 m per 0.5 s step, less than the density's spread. The lateral-acceleration bound
        holds exactly at every speed."""
        return self._check(heading.abs() <= self.limits["max_heading"] + 1e-3, speed, accel, lateral_accel, yaw_rate,
                           curvature)

    def _duplicates(self, seg: dict[str, Tensor], ok: Tensor, prior: Tensor | None,
                    needed: int | None = None, row_start: int = 0, dup_before: Tensor | None = None) -> Tensor:
        """``[B, N, C]``: the candidate's segment coincides (every sample within
        ``dedup_tolerance`` m at its middle and end samples) with a feasible sibling of higher importance (ties: lower index).
        Without this, near-identical branches (e.g. every non-accelerating child of a node that has
        braked to a stop, or the constant-speed and zero-acceleration lane terminals on a
        straight lane) each carry their own Boltzmann weight, so a single trajectory gets the mass
        of its multiplicity in the tree.

        ``prior [C]`` (the same for every node, as :meth:`_candidates` gives it), ``[B, N, C]``,
        or ``None``: the columns are in rank order (a candidate outranks every later one).
        Computed as: the distance to the nearest (by the larger of the two sample distances)
        feasible sibling that outranks the candidate is within the tolerance. The distances are
        :func:`torch.cdist`'s (squared distances from one matmul of augmented vectors, then the
        square root), with the root taken after the minimum (it is monotone), and, for a shared
        prior, only over the pairs where one outranks the other: in rank order the needed pairs
        form a strict lower triangle: the rows are taken in ``_dedup_blocks`` blocks, each against the
        columns up to its last row (``(nb + 1) / (2 nb)`` of the pairs).

        ``needed`` (rank order only): a node that already keeps ``needed`` feasible, unduplicated
        candidates before a row block skips it (those rows come back as not duplicated: they can
        no longer be among the node's first ``needed`` children, which is all :meth:`grow` uses).
        ``row_start`` (with ``needed``): the rows before it are known, ``dup_before [B, N,
        row_start]``, and only the later rows are computed (against every column before them)."""
        _, B, N, C = seg["x"].shape
        order, rank_ok = self._rank_order(ok, prior)
        aug = self._augmented_samples(seg, order, rank_ok)
        if prior is None or prior.dim() == 1:  # rank order: a candidate outranks every later one
            if needed is not None:
                return self._ranked_duplicates_needed(aug, rank_ok, needed, row_start, dup_before).reshape(B, N, C)
            d2 = self._ranked_gaps(aug, C)
        else:
            idx = torch.arange(C, device=seg["x"].device)
            pj, pi = prior[..., :, None], prior[..., None, :]
            outranks = (pi > pj) | ((pi == pj) & (idx[None, :] < idx[:, None]))  # [.., j, i]: i outranks j
            d2 = self._nearest_gap(aug, slice(0, C), slice(0, C), ~outranks.reshape(-1, C, C))
        dup = d2.clamp_min_(0).sqrt_() <= self.dedup_tolerance  # [B N, C]
        if order is not None:
            dup = dup[:, torch.argsort(order)]
        return dup.reshape(B, N, C)

    @staticmethod
    def _rank_order(ok: Tensor, prior: Tensor | None) -> tuple[Tensor | None, Tensor]:
        """For :meth:`_duplicates`: the column order that puts a shared ``prior [C]`` in rank
        order (descending, ties: the lower index; ``None`` where the columns stay as they are: no
        prior, or a per-node one) and ``ok [B, N, C]`` in that order, ``[B N, C]``."""
        B, N, C = ok.shape
        if prior is not None and prior.dim() == 1:
            order = torch.sort(prior, descending=True, stable=True).indices
            return order, ok[..., order].reshape(B * N, C)
        return None, ok.reshape(B * N, C)

    @staticmethod
    def _augmented_samples(seg: dict[str, Tensor], order: Tensor | None, rank_ok: Tensor) -> list[tuple[Tensor, Tensor]]:
        """cdist's augmented vectors of the segments' middle and end samples (sample 0 is the
        start ``u = 0``), one pair per sample: ``(-2 x, |x|^2, 1)`` ``[B N, C, 4]`` (a transposed
        view) and ``(x, 1, |x|^2)`` ``[B N, 4, C]``, the columns in ``order``. At the end sample
        the second is ``(0, 0, 0, inf)`` for infeasible siblings (not ``rank_ok``), so their
        squared distance to every candidate is ``inf`` (they never count)."""
        n, B, N, C = seg["x"].shape
        n -= 1  # sample 0 is the start u = 0
        samples = sorted({(n - 1) // 2 + 1, n})  # the segment's middle and end samples
        out = []
        for i, j in enumerate(samples):
            x, y = seg["x"][j].reshape(B * N, C), seg["y"][j].reshape(B * N, C)
            if order is not None:
                x, y = x[:, order], y[:, order]
            norm = x.pow(2) + y.pow(2)
            pad = torch.ones_like(norm)
            b = torch.stack((x, y, pad, norm), 1)
            if i == len(samples) - 1:
                never = torch.tensor([0.0, 0.0, 0.0, math.inf], dtype=b.dtype, device=x.device)
                b = torch.where(rank_ok[:, None, :], b, never[:, None])
            out.append((torch.stack((x.mul(-2), y.mul(-2), norm, pad), 1).transpose(1, 2), b))
        return out

    @staticmethod
    def _nearest_gap(aug: list[tuple[Tensor, Tensor]], rows: slice, cols: slice, drop: Tensor | None,
                     r0: int = 0) -> Tensor:
        """Squared gap ``[B N, rows]`` of each row's nearest counted sibling among ``cols`` (the
        larger of the samples' squared distances, :meth:`_augmented_samples`); ``drop [.., rows,
        rows]`` masks the columns ``r0..`` (the diagonal block of the rank order)."""
        gap = None
        for a, b in aug:
            d2 = torch.bmm(a[:, rows], b[:, :, cols])
            gap = d2 if gap is None else torch.maximum(gap, d2, out=gap)
        if drop is not None:
            gap[:, :, r0:].masked_fill_(drop, math.inf)
        return gap.amin(-1)

    def _row_blocks(self, C: int, device) -> tuple[list[int], Tensor]:
        """The bounds of the ``_dedup_blocks`` row blocks of ``C`` columns, and ``[j, i]``:
        column ``i`` is not earlier than row ``j`` in rank order (what a block's diagonal masks)."""
        idx = torch.arange(C, device=device)
        return [C * r // self._dedup_blocks for r in range(self._dedup_blocks + 1)], idx[None, :] >= idx[:, None]

    def _ranked_gaps(self, aug: list[tuple[Tensor, Tensor]], C: int) -> Tensor:
        """Rank order: the squared gap ``[B N, C]`` of each candidate's nearest outranking
        sibling, the rows in blocks, each against the columns up to its last row."""
        bounds, not_below = self._row_blocks(C, aug[0][0].device)
        return torch.cat([self._nearest_gap(aug, slice(r0, r1), slice(0, r1), not_below[None, r0:r1, r0:r1], r0)
                          for r0, r1 in zip(bounds[:-1], bounds[1:]) if r1 > r0], -1)

    def _ranked_duplicates_needed(self, aug: list[tuple[Tensor, Tensor]], rank_ok: Tensor, needed: int,
                                  row_start: int, dup_before: Tensor | None) -> Tensor:
        """Rank order with ``needed`` (see :meth:`_duplicates`): the duplicates ``[B N, C]``,
        a row block computed only for the nodes with fewer than ``needed`` kept candidates before
        it, the rows before ``row_start`` taken from ``dup_before``."""
        BN, C = rank_ok.shape
        bounds, not_below = self._row_blocks(C, rank_ok.device)
        known = torch.zeros(BN, C, dtype=torch.bool, device=rank_ok.device)  # duplicates found so far
        if row_start:
            known[:, :row_start] = dup_before.reshape(BN, row_start)
        rows_aug = aug
        for r0, r1 in zip(bounds[:-1], bounds[1:]):
            r0 = max(r0, row_start)
            if r1 <= r0:
                continue
            active = None
            if r0 > 0:
                kept = (rank_ok[:, :r0] & ~known[:, :r0]).sum(-1)
                active = (kept < needed).nonzero()[:, 0]
                if active.numel() == 0:
                    break
                # a is a transposed view: rows taken from its contiguous [B N, 4, C] base (4-10x faster
                # than index_select on the view), transposed back
                rows_aug = [(a.transpose(1, 2).index_select(0, active).transpose(1, 2), b.index_select(0, active)) for a, b in aug]
            block = self._nearest_gap(rows_aug, slice(r0, r1), slice(0, r1), not_below[None, r0:r1, r0:r1], r0)
            block = block.clamp_min_(0).sqrt_() <= self.dedup_tolerance
            if active is None:
                known[:, r0:r1] = block
            else:
                known[active, r0:r1] = block
        return known

    def _feasible_segments(self, seg: dict[str, Tensor]) -> Tensor:
        """``[B, N, C]``: every sample of the segment, its start ``u = 0`` included, passes the
        filter (heading via its cosine). The acceleration of a cubic Hermite is linear in ``u``,
        so its extremes are at ``u = 0`` and ``u = 1`` (the stage boundary): both are checked.
        The start state (speed, heading) is the parent's end state (the root's is given): at
        ``u = 0`` only the segment's own derivatives (accelerations, yaw rate, curvature) are checked.

        Every bound holds at all samples iff it holds for the samples' minimum / maximum, so each
        quantity is reduced over the samples first (one pass) and compared once per segment (the
        same result as :meth:`feasible` per sample, NaN included: it fails either way). The
        minimum and maximum are ``amin`` and ``amax`` (the same values as ``aminmax``, whose CPU
        kernel over the leading dim is about ten times slower than the two)."""
        lim, eps = self.limits, 1e-3
        v_lo, v_hi = _amin_amax(seg["speed"][1:])  # u = 0: the parent's speed
        a_lo, a_hi = _amin_amax(seg["accel"])
        ok = ((v_lo >= lim["v_min"] - eps) & (v_hi <= lim["v_max"] + eps)
              & (seg["cos"][1:].amin(0) >= math.cos(lim["max_heading"]) - 1e-6)
              & (a_lo >= lim["a_min"] - eps) & (a_hi <= lim["a_max"] + eps))
        for key, bound in (("lateral_accel", "max_lateral_accel"), ("yaw_rate", "max_yaw_rate"),
                           ("curvature", "max_curvature")):
            lo, hi = _amin_amax(seg[key])
            ok &= torch.maximum(-lo, hi) <= lim[bound] + eps  # max |x|
        if not (lim["v_min"] - eps <= 0.0 <= lim["v_max"] + eps):  # the start sample's speed counts as 0
            ok = torch.zeros_like(ok)
        return ok

    # ------------------------------------------------------------------ growing
    _first_columns = 20  # candidates every node evaluates before the rest are evaluated where needed (:meth:`_stage`)
    _phase_min_nodes = 512  # stages with fewer nodes evaluate every candidate at once (the second pass costs more)

    def _stage(self, p: Tensor, h: Tensor, v: Tensor, route: Route | None, tau: float, n: int, sel: Tensor, k: int,
               available: Tensor):
        """One stage of the tree: the nodes ``p [B, N, 2]``, ``h, v [B, N]``, their candidates
        ``sel [B, C']`` (rank order; ``available [B, C]``, :meth:`_availability`) and ``k`` children
        each. Returns ``keep [B, N, C']`` (the
        candidate is available, feasible and no duplicate; ``False`` where not evaluated),
        ``loc [B, N, k]`` the children's columns of ``sel`` (the kept ones in rank order, then the
        others in rank order: unique keys, so the tree does not depend on how ``topk`` breaks
        ties), the children's end states ``(x, y, heading, speed)`` each ``[B, N k]`` and their
        segments' samples ``(x, y, sin, cos, speed, accel, yaw_rate)`` each ``[B, N k, n]``.

        Every node first evaluates its ``_first_columns`` best candidates; only the nodes with
        fewer than ``k`` kept among them evaluate the rest (most nodes find their children among
        the first few, so this does the same work as all candidates for a fraction of the time:
        the children, hence the tree, are the same, tested)."""
        B, N = h.shape
        Cs = sel.shape[1]
        dev = p.device
        C1 = min(Cs, max(k, self._first_columns)) if B * N >= self._phase_min_nodes else Cs
        s_node = self._route_position(p, route) if route is not None else None  # [B, H, N]
        x1, y1, eh1, ev1, av1 = self._terminals(p, h, v, route, tau, sel[:, :C1], s_node, available)
        seg1 = self._segments(p, h, v, torch.stack((x1, y1), -1), eh1, ev1, n, tau)
        ok1 = av1 & self._feasible_segments(seg1)
        dup1 = self._duplicates(seg1, ok1, None, needed=k) if self.dedup_tolerance > 0 else torch.zeros_like(ok1)
        keep1 = ok1 & ~dup1
        rest = (keep1.sum(-1) < k).reshape(-1).nonzero()[:, 0] if C1 < Cs else None  # flat node indices
        if rest is not None and rest.numel() == 0:
            rest = None
        keep = torch.zeros(B * N, Cs, dtype=torch.bool, device=dev)
        keep[:, :C1] = keep1.reshape(B * N, C1)
        if rest is not None:  # the remaining candidates of the nodes that need them, as [R, 1] nodes
            agent = rest // N
            p2, h2, v2 = p.reshape(B * N, 2)[rest, None], h.reshape(-1)[rest, None], v.reshape(-1)[rest, None]
            s2 = s_node.permute(0, 2, 1).reshape(B * N, -1)[rest][..., None] if s_node is not None else None
            x2, y2, eh2, ev2, av2 = self._terminals(p2, h2, v2, _route_rows(route, agent), tau, sel[agent, C1:], s2,
                                                    available.index_select(0, agent))
            seg2 = self._segments(p2, h2, v2, torch.stack((x2, y2), -1), eh2, ev2, n, tau)
            ok2 = av2 & self._feasible_segments(seg2)
            if self.dedup_tolerance > 0:  # against the node's first candidates too
                both = {c: torch.cat((seg1[c].reshape(n + 1, B * N, 1, C1)[:, rest], seg2[c]), -1) for c in ("x", "y")}
                ok_both = torch.cat((ok1.reshape(B * N, 1, C1)[rest], ok2), -1)
                dup2 = self._duplicates(both, ok_both, None, needed=k, row_start=C1,
                                        dup_before=dup1.reshape(B * N, 1, C1)[rest])[..., C1:]
                ok2 = ok2 & ~dup2
            keep[rest, C1:] = ok2[:, 0]
        keep = keep.reshape(B, N, Cs)
        key = (~keep).to(torch.int32) * Cs + torch.arange(Cs, device=dev, dtype=torch.int32)
        loc = key.topk(k, -1, largest=False, sorted=True).indices  # [B, N, k]
        # every node's children among its first C1 columns (C1 >= k), except the rest's
        loc1 = loc.clamp(max=C1 - 1)
        if rest is not None:
            loc_rest = loc.reshape(B * N, k)[rest]  # [R, k]
            second = loc_rest >= C1
            loc2 = (loc_rest - C1).clamp(0, Cs - C1 - 1)[:, None]  # [R, 1, k]

        def pick(a: Tensor, b: Tensor | None) -> Tensor:  # [B, N, C1], [R, 1, C2] -> [B, N k]
            out = a.gather(2, loc1).reshape(B * N, k)
            if rest is not None:
                out[rest] = torch.where(second, b.gather(2, loc2)[:, 0], out[rest])
            return out.reshape(B, N * k)

        def pick_t(a: Tensor, b: Tensor | None) -> Tensor:  # [n + 1, B, N, C1], [n + 1, R, 1, C2] -> [B, N k, n]
            out = a[1:].gather(3, loc1[None].expand(n, B, N, k)).reshape(n, B * N, k)
            if rest is not None:
                picked = b[1:].gather(3, loc2[None].expand(n, -1, 1, k))[:, :, 0]  # [n, R, k]
                out[:, rest] = torch.where(second, picked, out[:, rest])
            return out.reshape(n, B, N * k).movedim(0, -1)

        second_terms = (x2, y2, eh2, ev2) if rest is not None else (None,) * 4
        ends = tuple(pick(a, b) for a, b in zip((x1, y1, eh1, ev1), second_terms))
        names = ("x", "y", "sin", "cos", "speed", "accel", "yaw_rate")
        samples = tuple(pick_t(seg1[c], seg2[c] if rest is not None else None) for c in names)
        return keep, loc, ends, samples

    def _candidate_selection(self, avail: Tensor, prior: Tensor, min_count: int) -> Tensor:
        """``[B, C']`` the candidate indices each agent's nodes evaluate, in rank order (prior
        descending, ties: the lower index): with ``compact_candidates`` the agent's available
        ones first (``avail [B, C]``), padded with unavailable ones to ``C' = max(the most
        available candidates of any agent, min_count)``; otherwise all ``C``. An unavailable
        candidate is never a valid child, so the valid leaves are the same either way (tested);
        only which invalid candidates fill the children of a node with too few valid ones
        differs."""
        B, C = avail.shape
        order = torch.sort(prior, descending=True, stable=True).indices  # [C]
        if not self.compact_candidates:
            return order[None].expand(B, C)
        av = avail[:, order]
        count = min(C, max(int(av.sum(1).max()), min_count))  # one host sync per tree
        key = (~av).to(torch.int32) * C + torch.arange(C, device=avail.device, dtype=torch.int32)
        return order[key.topk(count, -1, largest=False, sorted=True).indices]

    def grow(self, speed: Tensor, route: Route | None, horizon: int, dt: float) -> TrajectoryTree:
        """Tree from the root state (origin, heading 0, ``speed [B]`` m/s) over ``horizon`` steps."""
        B = speed.shape[0]
        dev = speed.device
        p = torch.zeros(B, 1, 2, device=dev)
        h = torch.zeros(B, 1, device=dev)
        v = speed[:, None].float()
        node_valid = torch.ones(B, 1, dtype=torch.bool, device=dev)
        importance = torch.zeros(B, 1, device=dev)
        stages, kinds, hyps, cands, children, lanes = [], [], [], [], [], []
        parent_lane = torch.full((B, 1), -1, dtype=torch.long, device=dev)  # the root: on the followed lane
        sel = None  # [B, C'] the candidates evaluated per agent (rank order), chosen at the first stage
        table = self._candidate_table(route.num_hypotheses if route is not None else 0, dev)
        prior, kind, hyp = table["prior"], table["kind"], table["hyp"]
        for stage, n in enumerate(self.stage_steps(horizon)):
            tau = n * dt
            N, C = h.shape[1], prior.numel()
            k = min(self.max_children[stage], C)
            if sel is None:  # availability is per agent (its routes and lanes), the same at every node
                available = self._availability(route, B, dev)
                sel = self._candidate_selection(available, prior, max(min(c, C) for c in self.max_children))
            keep, loc, ends, samples = self._stage(p, h, v, route, tau, n, sel, k, available)
            idx = sel.gather(1, loc.reshape(B, N * k)).reshape(B, N, k)  # candidate indices
            node_valid = (node_valid[..., None] & keep.gather(2, loc)).reshape(B, N * k)
            x, y, sin, cos, speed_s, accel, yaw = samples  # [B, N k, n] each
            heading = torch.atan2(sin, cos)
            stages.append((torch.stack((x, y), -1), heading, speed_s, accel, yaw, torch.stack((x, y, heading), -1)))
            importance = (importance[..., None] + prior[idx]).reshape(B, N * k)
            kinds.append(kind[idx].reshape(B, N * k))
            hyps.append(hyp[idx].reshape(B, N * k))
            cands.append(idx.reshape(B, N * k))
            children.append(k)
            if route is not None:
                code = self._lane_code(table, idx.reshape(B, N * k), route.num_hypotheses)
                lanes.append(self._piece_lanes(parent_lane.repeat_interleave(k, 1), code, route.num_hypotheses))
                parent_lane = code
            p, h, v = torch.stack(ends[:2], -1), ends[2], ends[3]

        K = node_valid.shape[1]

        def expand(x: Tensor, stage: int) -> Tensor:  # stage nodes -> leaves (parent-major order)
            later = K // x.shape[1]
            return x[:, :, None].expand(B, x.shape[1], later, *x.shape[2:]).reshape(B, K, *x.shape[2:])

        states = torch.cat([expand(st[5], s) for s, st in enumerate(stages)], 2)  # [B, K, T, 3] x, y, heading
        fields = [states[..., :2], states[..., 2]] + [torch.cat([expand(st[i], s) for s, st in enumerate(stages)], 2)
                                                      for i in range(2, 5)]
        first = [0]
        for st in stages[:-1]:
            first.append(first[-1] + st[0].shape[2])
        pieces = [(st[0], st[1], st[2], t0) for st, t0 in zip(stages, first)]
        return TrajectoryTree(
            positions=fields[0], headings=fields[1], speeds=fields[2], accelerations=fields[3],
            yaw_rates=fields[4], valid=node_valid, importance=importance,
            kinds=torch.stack([expand(x, s) for s, x in enumerate(kinds)], -1),
            hypothesis=torch.stack([expand(x, s) for s, x in enumerate(hyps)], -1),
            candidate=torch.stack([expand(x, s) for s, x in enumerate(cands)], -1),
            num_children=tuple(children), pieces=pieces, piece_lanes=lanes if route is not None else None,
            _states=states,
        )

    @staticmethod
    def _lane_code(table: dict[str, Tensor], idx: Tensor, H: int) -> Tensor:
        """The lane each terminal ``idx`` (candidate indices, any shape) ends in, as an index into
        the ``3 H`` lanes of a route (``g H + h``: ``g`` 0 the followed lane of hypothesis h, 1 its
        neighbour on the right, 2 on the left); -1 for fixed and grid terminals (no lane of their own)."""
        side = table["side"][idx]  # 0 right, 1 left, 2 the followed one
        code = ((side + 1) % 3) * H + table["hyp"][idx].clamp_min(0)
        return torch.where(table["kind"][idx] == LANE, code, torch.full_like(code, -1))

    @staticmethod
    def _piece_lanes(parent: Tensor, code: Tensor, H: int) -> Tensor:
        """``[B, N, 3 H]`` bool: the lanes a segment is scored against, the lane its parent node
        ended in and the lane its own terminal ends in (:meth:`_lane_code` of each, ``[B, N]``); a
        terminal without a lane of its own (and the root) stands for the followed lanes, every
        hypothesis'. So a lane-keeping branch is scored against the followed lane only and a lane
        change against the lane it leaves and the lane it enters, never against another lane."""
        lanes = torch.arange(3 * H, device=code.device)
        out = torch.zeros(*code.shape, 3 * H, dtype=torch.bool, device=code.device)
        for c in (parent, code):
            out |= (lanes == c[..., None]) | ((c[..., None] < 0) & (lanes < H))
        return out


def _amin_amax(x: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.aminmax(x, dim=0)`` (NaN propagated the same way), as ``amin`` and ``amax``."""
    return x.amin(0), x.amax(0)


def _route_rows(route: Route | None, rows: Tensor) -> Route | None:
    """The routes of the agents ``rows`` (every ``[B, ...]`` field indexed)."""
    if route is None:
        return None
    return dataclasses.replace(route, **{f.name: getattr(route, f.name).index_select(0, rows)
                                         for f in dataclasses.fields(route)
                                         if isinstance(getattr(route, f.name), Tensor)})


__all__ = ["SplineTree", "TrajectoryTree", "hermite_basis", "CANDIDATE_FEATURES", "FIXED_CONSTANT", "FIXED_BRAKE", "LANE", "GRID"]
