"""The paper's traffic rules as STL formulas over candidate trajectories, batched.

Every rule is ``Always(predicate)`` over the horizon (optionally a step interval) with its
robustness squashed into (-1, 1) by ``tanh(scale * rho)``; ``scale`` (1 / unit of the rule's
margin) is a learnable parameter (stored as its log). Rules, most important first in the
paper's hierarchy:

- ``collision``: clearance to every other agent > ``margin`` (m). Other agents move at constant
  velocity from their current state with a fixed heading. Both agents are oriented boxes
  (length x width); the clearance is a separating-axis distance: negative exactly when the
  boxes overlap (the largest projection gap on the four box axes), otherwise the larger of
  ``sqrt(gap_1^2 + gap_2^2)`` over each box's pair of axes, a lower bound of the Euclidean
  box distance that is exact for parallel and perpendicular boxes (car ahead, car alongside)
  and slightly low for diagonal offsets. For speed it is evaluated, per sample, for the
  ``candidates`` nearest other agents by a bounding-circle lower bound; the others enter
  through that bound (exact whenever the nearest clearance is below the next bound,
  conservative otherwise).
- ``lane_keeping``: ``|lateral offset|`` to the centre polyline of the lane the trajectory is
  scored against < ``threshold`` (m): for a spline tree's branches the lane it follows (a lane
  change: the lane it leaves and the lane it enters), otherwise at each step the nearest of the
  context's lanes (:attr:`TrajectorySignals.lane`).
- ``lane_heading``: ``|heading - lane heading|`` < ``threshold`` (rad).
- ``speed_limit``: ``speed - lane speed limit`` < ``tolerance`` (m/s).

Rules are registered by name in :data:`RULES` (``register_rule``) so that a hierarchy can be
written in YAML (see :mod:`rules.hierarchy`).
"""
from __future__ import annotations

import functools

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import torch
from torch import Tensor, nn

from geometry.frames import wrap_angle
from geometry.polyline import project_to_valid_polylines
from geometry.select import where
from rules.stl import Always, Formula, GreaterThan, LessThan

FAR = 1e3  # clearance (m) when there is no other agent
_FALLBACK = 1e4  # m added to the followed lanes' cost where none of a segment's own lanes exists


@dataclass
class RuleContext:
    """Scene context of ``B`` agents (agent frame, metres, radians, seconds).

    - ``ego_extent [B, 2]`` length, width.
    - ``neigh_xy [B, M, T, 2]`` other agents' centres at the horizon steps, ``neigh_heading
      [B, M]``, ``neigh_extent [B, M, 2]``, ``neigh_valid [B, M]``.
    - ``route_points [B, H, R, 3]`` followed-lane hypotheses (x, y, heading), ``route_speed_limit
      [B, H, R]`` (m/s), ``route_valid [B, H]``; ``None`` when there is no lane at all.
    - ``neigh_follower [B, M]`` (optional) the others that follow the ego (see :meth:`followers`),
      left out of the collision rule when it ``ignore_followers``.
    - ``route_side_offset [B, H, 2, R]`` (optional) signed lateral offsets (m, positive left) of
      the centre lines of the neighbouring lanes on the right and the left of each hypothesis at
      its route points, ``route_side_valid [B, H, 2, R]`` where they exist
      (:func:`models.lane_route.side_lanes`): the lane rules then know ``3 H`` lanes.
    """

    ego_extent: Tensor
    neigh_xy: Tensor
    neigh_heading: Tensor
    neigh_extent: Tensor
    neigh_valid: Tensor
    route_points: Tensor | None = None
    route_speed_limit: Tensor | None = None
    route_valid: Tensor | None = None
    neigh_follower: Tensor | None = None
    route_side_offset: Tensor | None = None
    route_side_valid: Tensor | None = None

    @staticmethod
    def followers(neigh_state: Tensor, neigh_extent: Tensor, ego_extent: Tensor, max_heading: float = math.pi / 4,
                  lateral_margin: float = 0.5) -> Tensor:
        """``[B, M]`` followers: other agents entirely behind the ego's rear bumper at the current
        step (agent frame: ego at the origin, heading 0), driving the same way (heading within
        ``max_heading``) and in the ego's track: lateral centre distance at most half the two
        widths plus ``lateral_margin`` (m). A car beside and slightly behind, in the next lane,
        is no follower (it may cut in or be cut off). ``neigh_state [B, M, 8]`` (x, y, vx, vy,
        ax, ay, sin, cos of the heading), extents ``[B, M, 2]`` / ``[B, 2]`` (length, width, m)."""
        front = neigh_state[..., 0] + 0.5 * neigh_extent[..., 0]
        same_way = neigh_state[..., 7] > math.cos(max_heading) * torch.sqrt(neigh_state[..., 6] ** 2 + neigh_state[..., 7] ** 2)
        in_track = neigh_state[..., 1].abs() <= 0.5 * (neigh_extent[..., 1] + ego_extent[:, None, 1]) + lateral_margin
        return (front < -0.5 * ego_extent[:, None, 0]) & same_way & in_track

    @staticmethod
    def constant_velocity(neigh_state: Tensor, neigh_valid: Tensor, horizon: int, dt: float) -> tuple[Tensor, Tensor]:
        """Constant-velocity futures from current states ``neigh_state [B, M, 8]``:
        centres ``[B, M, T, 2]`` and headings ``[B, M]``."""
        t = torch.arange(1, horizon + 1, device=neigh_state.device, dtype=neigh_state.dtype) * dt
        xy = neigh_state[..., None, 0:2] + neigh_state[..., None, 2:4] * t[:, None]
        heading = torch.atan2(neigh_state[..., 6], neigh_state[..., 7])
        return xy, heading


class TrajectorySignals:
    """Per-step quantities of ``K`` candidate trajectories per agent, computed once on first
    use and shared by the rules.

    ``xy [B, K, T, 2]`` (m), ``heading [B, K, T]`` (rad), ``speed [B, K, T]`` (m/s, signed).
    ``pieces`` (optional, e.g. a spline tree's stages): a list of ``(xy [B, N, n, 2], heading,
    speed [B, N, n], first_step)`` whose parent-major expansion to ``K`` rows and concatenation
    in time gives the trajectories; per-step signals are then computed once per unique sample
    (a tree's shared stage-1 segment once for all its children). ``piece_lanes`` (optional, with
    ``pieces``): per piece ``[B, N, 3 H]`` bool, the lanes each of its rows is scored against
    (:attr:`lane`).
    """

    def __init__(self, xy: Tensor, heading: Tensor, speed: Tensor, context: RuleContext,
                 pieces: list[tuple[Tensor, Tensor, Tensor, int]] | None = None,
                 piece_lanes: list[Tensor] | None = None):
        self.xy, self.heading, self.speed, self.context = xy, heading, speed, context
        self.pieces = pieces if pieces is not None else [(xy, heading, speed, 0)]
        self.piece_lanes = piece_lanes if pieces is not None else None
        self._clearance: dict[tuple[int, bool], Tensor] = {}
        self._truncated: dict[int, TrajectorySignals] = {}

    @property
    def num_branches(self) -> int:
        return self.xy.shape[1]

    @property
    def num_steps(self) -> int:
        return self.xy.shape[2]

    def truncated(self, steps: int) -> "TrajectorySignals":
        """The signals of the first ``steps`` steps (``xy [B, K, steps, 2]`` ..., the pieces cut
        there, the same context; cached): a rule whose window ends before the horizon computes its
        per-step signal only where it is read (e.g. the collision rule's first 2 s skip the
        tree's later stages). ``self`` when ``steps`` covers the horizon."""
        if steps >= self.num_steps:
            return self
        if steps < 1:
            raise ValueError(f"TrajectorySignals.truncated: steps must be >= 1, got {steps}")
        if steps not in self._truncated:
            kept = [i for i, (_, _, _, t0) in enumerate(self.pieces) if t0 < steps]
            pieces = [(xy[:, :, :steps - t0], h[:, :, :steps - t0], v[:, :, :steps - t0], t0)
                      for xy, h, v, t0 in (self.pieces[i] for i in kept)]
            lanes = None if self.piece_lanes is None else [self.piece_lanes[i] for i in kept]
            self._truncated[steps] = TrajectorySignals(self.xy[:, :, :steps], self.heading[:, :, :steps],
                                                       self.speed[:, :, :steps], self.context, pieces, lanes)
        return self._truncated[steps]

    def _assemble(self, parts: list[Tensor]) -> Tensor:
        """Per-piece ``[B, *, N, n]`` -> ``[B, *, K, T]`` (parent-major expansion, time concat)."""
        K = self.num_branches
        out = []
        for x in parts:
            N = x.shape[-2]
            out.append(x.unsqueeze(-2).expand(*x.shape[:-1], K // N, x.shape[-1]).reshape(*x.shape[:-2], K, x.shape[-1]))
        return out[0] if len(out) == 1 else torch.cat(out, -1)

    def clearance(self, candidates: int = 4, ignore_followers: bool = False) -> Tensor:
        """``[B, K, T]`` separating-axis distance (m) between the agent's box and the nearest
        other agent's box (``FAR`` if none; negative iff the boxes overlap), evaluated for the
        ``candidates`` nearest others per sample (see the module doc); ``ignore_followers``: without
        the context's ``neigh_follower``."""
        key = (candidates, bool(ignore_followers) and self.context.neigh_follower is not None)
        if key not in self._clearance:
            self._clearance[key] = self._compute_clearance(*key)
        return self._clearance[key]

    def _compute_clearance(self, candidates: int, ignore_followers: bool = False) -> Tensor:
        ctx = self.context
        B, K, T, _ = self.xy.shape
        M = ctx.neigh_xy.shape[1]
        if M == 0:
            return self.xy.new_full((B, K, T), FAR)
        ego_half = 0.5 * ctx.ego_extent  # [B, 2]
        nb_half = 0.5 * ctx.neigh_extent  # [B, M, 2]
        ego_bound = torch.linalg.vector_norm(ego_half, dim=-1)  # bounding-circle radii
        nb_bound = torch.linalg.vector_norm(nb_half, dim=-1)  # [B, M]
        nb_valid = ctx.neigh_valid & ~ctx.neigh_follower if ignore_followers else ctx.neigh_valid
        nb_xy = torch.where(nb_valid[:, :, None, None], ctx.neigh_xy, torch.zeros_like(ctx.neigh_xy))  # [B, M, T, 2]
        # augmented neighbour vectors (-2 n, 1, |n|^2): (e, |e|^2, 1) . (-2 n, 1, |n|^2) = |e - n|^2
        nb_aug = torch.cat((-2.0 * nb_xy, torch.ones_like(nb_xy[..., :1]), (nb_xy * nb_xy).sum(-1, keepdim=True)), -1)
        nb_aug = nb_aug.transpose(1, 2)  # [B, T, M, 4]
        # lower bound of the clearance = centre distance - both bounding radii; invalid slots FAR away
        reach = ego_bound[:, None] + torch.where(nb_valid, nb_bound, torch.full_like(nb_bound, -2 * FAR))  # [B, M]
        k = min(candidates, M)
        cos_n, sin_n = ctx.neigh_heading.cos(), ctx.neigh_heading.sin()  # [B, M]
        a1, a2 = ego_half[:, 0, None, None, None], ego_half[:, 1, None, None, None]  # [B, 1, 1, 1]

        def piece_clearance(xy: Tensor, heading: Tensor, t0: int) -> Tensor:  # [B, N, n_s, 2] -> [B, N, n_s]
            N, ns = xy.shape[1], xy.shape[2]
            e = xy.transpose(1, 2)  # [B, n_s, N, 2]
            nt = nb_xy[:, :, t0:t0 + ns].transpose(1, 2)  # [B, n_s, M, 2]
            # squared centre distances by one batched matmul of augmented vectors
            ea = torch.cat((e, (e * e).sum(-1, keepdim=True), torch.ones_like(e[..., :1])), -1)  # [B, n_s, N, 4]
            d2 = torch.bmm(ea.reshape(B * ns, N, 4), nb_aug[:, t0:t0 + ns].reshape(B * ns, M, 4).transpose(1, 2))
            lower = d2.reshape(B, ns, N, M).clamp_min_(0).sqrt_() - reach[:, None, None]  # [B, n_s, N, M]
            ranked = lower.topk(min(k + 1, M), dim=-1, largest=False)
            idx = ranked.indices[..., :k]  # [B, n_s, N, k]
            shape = (B, ns, N, M)
            idx2 = idx[..., None].expand(B, ns, N, k, 2)
            d = nt[:, :, None].expand(*shape, 2).gather(3, idx2) - e[..., None, :]  # [B, n_s, N, k, 2]
            cn = cos_n[:, None, None].expand(shape).gather(3, idx)
            sn = sin_n[:, None, None].expand(shape).gather(3, idx)
            half = nb_half[:, None, None].expand(*shape, 2).gather(3, idx2)
            b1, b2 = half[..., 0], half[..., 1]
            h = heading.transpose(1, 2)[..., None]  # [B, n_s, N, 1]
            ce, se = h.cos(), h.sin()
            c = (ce * cn + se * sn).abs()  # |cos|, |sin| of the relative heading
            s_ = (ce * sn - se * cn).abs()
            dx, dy = d[..., 0], d[..., 1]
            # gaps between the projections on the 4 box axes (separating-axis theorem)
            g_u1 = (dx * ce + dy * se).abs() - (a1 + b1 * c + b2 * s_)
            g_u2 = (dy * ce - dx * se).abs() - (a2 + b1 * s_ + b2 * c)
            g_v1 = (dx * cn + dy * sn).abs() - (b1 + a1 * c + a2 * s_)
            g_v2 = (dy * cn - dx * sn).abs() - (b2 + a1 * s_ + a2 * c)
            # separated: the gaps along one box's two axes bound the distance from below
            lb_u = torch.sqrt(g_u1.clamp_min(0).square() + g_u2.clamp_min(0).square())
            lb_v = torch.sqrt(g_v1.clamp_min(0).square() + g_v2.clamp_min(0).square())
            gap = torch.maximum(torch.maximum(g_u1, g_u2), torch.maximum(g_v1, g_v2))  # <= 0 iff overlapping
            dist = torch.where(gap > 0, torch.maximum(lb_u, lb_v), gap)
            far = ranked.values[..., :k] > FAR / 2  # invalid slots (fewer valid neighbours than k)
            dist = torch.where(far, torch.full_like(dist, FAR), dist).amin(-1)
            if M > k:
                dist = torch.minimum(dist, ranked.values[..., k].clamp_max(FAR))
            return dist.transpose(1, 2)  # [B, N, n_s]

        return self._assemble([piece_clearance(xy, h, t0) for xy, h, _, t0 in self.pieces])

    @cached_property
    def lane(self) -> tuple[Tensor, Tensor, Tensor]:
        """Lateral offset (m), heading error (rad) and speed limit (m/s) ``[B, K, T]`` w.r.t.
        the lane each branch is scored against at each step.

        The context's lanes are ``3 H`` per agent: each route hypothesis' followed lane and its
        neighbours on the right and the left (``route_side_offset``: the lateral offset to a
        neighbour whose centre lies ``d`` left of the route at the step's projection is
        ``lateral - d``; it shares its hypothesis' heading and speed limit). With
        ``piece_lanes`` (a spline tree's, :meth:`models.spline_tree.SplineTree._piece_lanes`)
        each segment is scored against the nearest of *its own* lanes, the lane it starts in and
        the lane it ends in (a lane-keeping branch: the followed lane only, so drifting onto the
        neighbouring lane costs lane keeping; a lane change: the lane it leaves, then the one it
        enters); where none of its lanes exists at a step, the nearest followed lane. Without
        ``piece_lanes`` (e.g. observed trajectories) every step is scored against the nearest
        valid lane of all ``3 H``."""
        ctx = self.context
        B, K, T, _ = self.xy.shape
        if ctx.route_points is None:
            z = self.xy.new_zeros(B, K, T)
            return z, z, self.xy.new_full((B, K, T), math.inf)
        H = ctx.route_points.shape[1]
        valid = ctx.route_valid if ctx.route_valid is not None else torch.ones(B, H, dtype=torch.bool, device=self.xy.device)
        # all pieces' unique samples in one projection; the lane choice per unique sample, before
        # the expansion to the K branches (it is pointwise)
        sizes = [xy.shape[1] * xy.shape[2] for xy, _, _, _ in self.pieces]
        points = torch.cat([xy.reshape(B, -1, 2) for xy, _, _, _ in self.pieces], 1)  # [B, Q, 2]
        heading = torch.cat([h.reshape(B, -1) for _, h, _, _ in self.pieces], 1)  # [B, Q]
        lateral, index, lane_heading, seg = project_to_valid_polylines(points, ctx.route_points, valid)  # [B, H, Q]
        limit = ctx.route_speed_limit.gather(2, seg)
        error = wrap_angle(heading[:, None] - lane_heading)
        lateral, hyp = self._nearest_own_lane(lateral, index, valid, sizes)  # [B, Q], [B, 1, Q] or None
        if hyp is None:
            error, limit = error[:, 0], limit[:, 0]
        else:
            error, limit = error.gather(1, hyp)[:, 0], limit.gather(1, hyp)[:, 0]
        parts = []
        for x in (lateral, error, limit):
            chunks = x.split(sizes, 1)
            parts.append(self._assemble([c.reshape(B, xy.shape[1], xy.shape[2])
                                         for c, (xy, _, _, _) in zip(chunks, self.pieces)]))
        return parts[0], parts[1], parts[2]

    def _nearest_own_lane(self, lateral: Tensor, index: Tensor, valid: Tensor, sizes: list[int]) -> tuple[Tensor, Tensor | None]:
        """The lateral offset ``[B, Q]`` to the lane each unique sample is scored against (see
        :attr:`lane`) and that lane's hypothesis ``[B, 1, Q]`` (``None``: the only one), from the
        offsets to the hypotheses ``lateral [B, H, Q]`` at route point index ``index [B, H, Q]``.

        With ``piece_lanes`` the neighbouring lanes can only be picked by the samples of pieces
        that list one (a lane change): the others choose among the followed lanes (the
        neighbours' costs are infinite for them), so the ``3 H`` lanes are compared only for the
        agents with such a piece (14 % of the real benchmark batch of bench_rules.py; the same choice)."""
        ctx = self.context
        B, H, Q = lateral.shape
        lanes = H if ctx.route_side_offset is None else 3 * H
        if lanes == 1:
            return lateral[:, 0], None
        if self.piece_lanes is None:  # every step against the nearest valid lane of all
            lat, ok = self._lane_laterals(lateral, index, valid)
            pick = torch.where(ok, lat.abs(), torch.full_like(lat, math.inf)).min(1, keepdim=True).indices
            return lat.gather(1, pick)[:, 0], pick % H
        pick = self._own_lane_choice(lateral, valid[..., None].expand(B, H, Q), self._allowed_lanes(sizes, H), H)
        out, hyp = lateral.gather(1, pick)[:, 0], pick
        if lanes > H:  # the agents with a piece that lists a neighbouring lane: all 3 H lanes
            rows = torch.cat([a[..., H:].any(-1) for a in self.piece_lanes], 1).any(1).nonzero()[:, 0]
            if rows.numel():
                lat, ok = self._lane_laterals(lateral[rows], index[rows], valid[rows], rows)
                pick = self._own_lane_choice(lat, ok, self._allowed_lanes(sizes, lanes, rows), H)
                out[rows], hyp[rows] = lat.gather(1, pick)[:, 0], pick % H
        return out, hyp

    @staticmethod
    def _own_lane_choice(lat: Tensor, ok: Tensor, allowed: Tensor, H: int) -> Tensor:
        """``[B, 1, Q]`` the lane (of ``lat [B, lanes, Q]``, the ``H`` followed ones first) each
        sample is scored against: the nearest of its own lanes (``allowed``) that exist there
        (``ok``); where none does, the nearest followed lane (first minimum on ties: min's indices,
        argmin's, several times faster over a middle dim on CPU)."""
        cost = lat.abs()
        followed = ok if lat.shape[1] == H else ok & (torch.arange(lat.shape[1], device=ok.device) < H)[:, None]
        cost = where(ok & allowed, cost, where(followed, cost + _FALLBACK, torch.full_like(cost, math.inf)))
        return cost.min(1, keepdim=True).indices

    def _lane_laterals(self, lateral: Tensor, index: Tensor, valid: Tensor, rows: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Lateral offsets ``[B, G H, Q]`` to the context's lanes (``G = 3`` with neighbours: the
        followed lanes, then the right, then the left neighbours; ``G = 1`` without) from the
        offsets to the hypotheses ``lateral [B, H, Q]`` at route point index ``index [B, H, Q]``
        (float), and where each lane exists ``[B, G H, Q]``; ``rows``: the inputs are those agents'."""
        ctx = self.context
        B, H, Q = lateral.shape
        ok = valid[..., None].expand(B, H, Q)
        if ctx.route_side_offset is None:
            return lateral, ok
        side, side_ok = ctx.route_side_offset.to(lateral.dtype), ctx.route_side_valid  # [B, H, 2, R]
        if rows is not None:
            side, side_ok = side[rows], side_ok[rows]
        R = side.shape[-1]
        i0 = index.floor().clamp(0, R - 2).long()  # [B, H, Q]
        w = (index - i0).clamp(0, 1)[:, :, None]
        at = lambda t, i: t.gather(3, i[:, :, None].expand(B, H, 2, Q))  # noqa: E731
        d = at(side, i0) + w * (at(side, i0 + 1) - at(side, i0))  # [B, H, 2, Q]
        d_ok = at(side_ok, i0) & at(side_ok, i0 + 1) & ok[:, :, None]
        lat = torch.cat((lateral, (lateral[:, :, None] - d).transpose(1, 2).reshape(B, 2 * H, Q)), 1)
        return lat, torch.cat((ok, d_ok.transpose(1, 2).reshape(B, 2 * H, Q)), 1)

    def _allowed_lanes(self, sizes: list[int], lanes: int, rows: Tensor | None = None) -> Tensor | None:
        """``[B, lanes, Q]`` the first ``lanes`` lanes each unique sample may be scored against (its
        piece's ``piece_lanes`` row repeated over the piece's steps; ``rows``: those agents'), or ``None``."""
        if self.piece_lanes is None:
            return None
        out = []
        for allowed, (xy, _, _, _) in zip(self.piece_lanes, self.pieces):
            allowed = (allowed[..., :lanes] if rows is None else allowed[rows, :, :lanes]).transpose(1, 2)  # [B, lanes, N]
            B, N, n = allowed.shape[0], xy.shape[1], xy.shape[2]
            out.append(allowed[..., None].expand(B, lanes, N, n).reshape(B, lanes, N * n))
        return torch.cat(out, 2)  # [B, lanes, Q], contiguous like the masks it is combined with


class Rule(nn.Module):
    """An ``Always`` traffic rule: ``forward(signals) -> [B, K]`` robustness in (-1, 1).

    Subclasses set ``needs_lane`` and build ``self.formula`` over :class:`TrajectorySignals`.
    ``interval`` is the step interval of the ``Always`` (default: the whole horizon);
    ``saturation`` (rule unit, ``None`` = unbounded as in the paper) caps the robustness before the
    squashing, see :meth:`forward`."""

    name = "rule"
    needs_lane = False

    def __init__(self, scale: float = 1.0, interval: Sequence[int | None] | None = None,
                 saturation: float | None = None):
        super().__init__()
        if scale <= 0:
            raise ValueError(f"{type(self).__name__}: scale must be > 0, got {scale}")
        if saturation is not None and saturation <= 0:
            raise ValueError(f"{type(self).__name__}: saturation must be > 0 or None, got {saturation}")
        self.log_scale = nn.Parameter(torch.tensor(math.log(scale)))
        self.interval, self.saturation = interval, saturation
        self.formula: Formula = Always(self.predicate(), interval)

    @property
    def scale(self) -> Tensor:
        return self.log_scale.exp()

    def predicate(self) -> Formula:
        raise NotImplementedError

    def raw_robustness(self, signals: TrajectorySignals, approx: str = "true", temperature: float = 0.1) -> Tensor:
        """``[B, K]`` STL robustness in the rule's own unit."""
        return self.formula.robustness(signals, approx, temperature)

    def squash(self, rho: Tensor) -> Tensor:
        """``tanh(scale * min(rho, saturation))`` of a raw robustness: with a ``saturation`` (in
        the rule's unit) a rule satisfied by at least that margin counts as comfortably
        satisfied, and more margin earns no more reward (the sign, hence the rank, is unchanged)."""
        if self.saturation is not None:
            rho = rho.clamp(max=self.saturation)
        return torch.tanh(self.scale.to(rho.dtype) * rho)

    def forward(self, signals: TrajectorySignals, approx: str = "true", temperature: float = 0.1) -> Tensor:
        """The squashed robustness ``[B, K]`` (:meth:`squash` of :meth:`raw_robustness`)."""
        return self.squash(self.raw_robustness(signals, approx, temperature))

    def extra_repr(self) -> str:
        return f"formula={self.formula!r}"


RULES: dict[str, type[Rule]] = {}


def register_rule(name: str):
    """Class decorator: make a :class:`Rule` available to YAML hierarchies under ``name``."""

    def deco(cls: type[Rule]) -> type[Rule]:
        if name in RULES:
            raise ValueError(f"rule {name!r} is already registered")
        cls.name = name
        RULES[name] = cls
        return cls

    return deco


@register_rule("collision")
class CollisionAvoidance(Rule):
    """Clearance to other agents > ``margin`` (m); ``scale`` in 1/m.

    ``ignore_followers``: leave out the agents that follow the ego (behind it, driving the same
    way; :meth:`RuleContext.followers`). Moved at constant velocity they run into an ego that
    slows down at all, although keeping the gap is the follower's duty (they brake); counting them
    ranks about half of the real trajectories that "collide" under the constant-velocity model
    as collisions (SUMO Cologne validation: 10 % of ground-truth futures, 5 % without followers).
    With ``interval`` (steps) the check covers only the part of the horizon where the
    constant-velocity model of the others is credible."""

    def __init__(self, margin: float = 0.0, scale: float = 1.0, candidates: int = 4, interval=None,
                 saturation: float | None = None, ignore_followers: bool = False):
        self.margin, self.candidates, self.ignore_followers = margin, candidates, ignore_followers
        super().__init__(scale, interval, saturation)

    def predicate(self) -> Formula:
        return GreaterThan(functools.partial(_clearance, self), self.margin, name="clearance")

    def raw_robustness(self, signals: TrajectorySignals, approx: str = "true", temperature: float = 0.1) -> Tensor:
        """``[B, K]``: the clearance is computed only over the steps the ``interval`` reads
        (:meth:`rules.stl.Always.steps_read`), the most expensive signal of the hierarchy."""
        return self.formula.robustness(signals.truncated(self.formula.steps_read(signals.num_steps)), approx,
                                       temperature)


@register_rule("lane_keeping")
class LaneKeeping(Rule):
    """``|lateral offset|`` from the lane centre < ``threshold`` (m); ``scale`` in 1/m."""

    needs_lane = True

    def __init__(self, threshold: float = 1.0, scale: float = 1.0, interval=None, saturation: float | None = None):
        self.threshold = threshold
        super().__init__(scale, interval, saturation)

    def predicate(self) -> Formula:
        return LessThan(functools.partial(_abs_lane_signal, 0), self.threshold, name="|lateral|")


@register_rule("lane_heading")
class LaneHeading(Rule):
    """``|heading - lane heading|`` < ``threshold`` (rad); ``scale`` in 1/rad."""

    needs_lane = True

    def __init__(self, threshold: float = 0.3, scale: float = 4.0, interval=None, saturation: float | None = None):
        self.threshold = threshold
        super().__init__(scale, interval, saturation)

    def predicate(self) -> Formula:
        return LessThan(functools.partial(_abs_lane_signal, 1), self.threshold, name="|heading error|")


@register_rule("speed_limit")
class SpeedLimit(Rule):
    """``|speed| - (1 + relative_tolerance) * speed limit`` < ``tolerance`` (m/s); ``scale`` in s/m.

    ``relative_tolerance``: drivers keep a personal speed factor around the posted limit (SUMO
    draws it per vehicle, mean 1, deviation 0.1; enforcement tolerates ~10-20 %); with 0 a
    quarter of the real Cologne trajectories violate the rule, which pushes the reward to slower
    branches."""

    needs_lane = True

    def __init__(self, tolerance: float = 0.0, scale: float = 0.5, interval=None,
                 saturation: float | None = None, relative_tolerance: float = 0.0):
        self.tolerance, self.relative_tolerance = tolerance, relative_tolerance
        super().__init__(scale, interval, saturation)

    def predicate(self) -> Formula:
        return LessThan(functools.partial(_speed_over_limit, 1.0 + self.relative_tolerance), self.tolerance, name="speed - limit")


# Signal functions of the rules' predicates: module-level (picklable, e.g. for ddp_spawn).
def _clearance(rule: "CollisionAvoidance", s: "TrajectorySignals") -> Tensor:
    return s.clearance(rule.candidates, rule.ignore_followers)


def _abs_lane_signal(index: int, s: "TrajectorySignals") -> Tensor:
    return s.lane[index].abs()


def _speed_over_limit(factor: float, s: "TrajectorySignals") -> Tensor:
    return s.speed.abs() - factor * s.lane[2]


__all__ = [
    "RuleContext", "TrajectorySignals", "Rule", "RULES", "register_rule", "CollisionAvoidance",
    "LaneKeeping", "LaneHeading", "SpeedLimit", "FAR",
]
