"""Lane choice and the followed route of the rule-hierarchy predictor (all batched).

1. :func:`choose_lane`: the lane segment nearest to the agent by a score
   ``distance + heading_weight * |heading difference|`` (metres, radians at the agent's
   projection onto the segment); segments farther than ``max_distance`` or misoriented by more
   than ``max_heading`` are out of reach. No segment in reach: the agent is *lane-free*.
2. :func:`enumerate_paths`: the chosen segment extended forward through ``lane_succ`` up to
   ``depth`` segments. The successors of every lane are first ordered by heading continuity
   (:func:`order_successors`: the smallest turn first, never the map's order). Hypothesis 0
   always takes the first successor (the paper's single lane: straight on through forks);
   with ``num_hypotheses > 1`` the distinct paths through the forks ahead are enumerated
   (successor ranks in lexicographic order, so hypothesis 0 stays the paper's) and the first
   ``num_hypotheses`` valid ones kept.
3. :func:`build_route`: each path's centre polylines concatenated and resampled uniformly in
   arc length from ``back`` metres behind the agent's projection to ``length`` metres ahead;
   beyond the path's ends the route continues straight along the end heading.
4. :func:`side_lanes`: along each hypothesis, the neighbouring lanes on the right and the left of
   the lanes on its path (the batch's lane topology, ``lane_side``), as lateral offsets of their
   centre lines at every route point: where a lane change ends and what it is scored against.

Everything is in the agent frame (metres, radians) and uses gathers over fixed-size tensors:
no Python loop over agents, any device.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from models.batch import AgentBatch
from geometry.frames import wrap_angle
from geometry.polyline import lane_lengths, project_to_polyline

_EPS = 1e-6


@dataclass
class Route:
    """Followed route hypotheses per agent (``H`` hypotheses of ``R`` points each).

    - ``points [B, H, R, 3]`` x, y, heading, uniformly spaced in arc length.
    - ``s [B, H, R]`` arc length (m) of each point; 0 at the agent's projection.
    - ``speed_limit [B, H, R]`` (m/s) and ``width [B, H, R]`` (m) of the lane at each point.
    - ``valid [B, H]`` hypothesis exists (false for every hypothesis of a lane-free agent).
    - ``lanes [B, H, D]`` lane slots along each hypothesis (-1 past its end).
    - ``off_map [B, H]`` the hypothesis' lanes end (no successor in the batch's map) before the
      requested length: the route continues straight along the end heading beyond that point.
    - ``side_offset [B, H, 2, R]`` signed lateral offsets (m, positive left) of the centre lines
      of the neighbouring lanes on the right and the left (column 0, 1) at every route point,
      ``side_valid [B, H, 2, R]`` where they exist (:func:`side_lanes`, from the lane topology).
    """

    points: Tensor
    s: Tensor
    speed_limit: Tensor
    width: Tensor
    valid: Tensor
    lanes: Tensor
    off_map: Tensor | None = None
    side_offset: Tensor | None = None
    side_valid: Tensor | None = None

    @property
    def lane_free(self) -> Tensor:
        """``[B]`` bool: no hypothesis (no lane in reach)."""
        return ~self.valid.any(-1)

    @property
    def num_hypotheses(self) -> int:
        return self.points.shape[1]

    def side_at(self, s: Tensor, hypothesis: Tensor, side: Tensor) -> tuple[Tensor, Tensor]:
        """The lateral offset (m, positive left) of lane ``side`` (0 the neighbour on the right, 1
        on the left, 2 the followed lane: offset 0) of route ``hypothesis`` at arc lengths ``s``
        and whether that lane exists there (both route points around ``s`` have it; beyond the
        route's ends its end value holds). ``s [B, *q]`` (m), ``hypothesis``, ``side`` (long)
        broadcast against it; returns ``offset, valid [B, *q]``. Needs ``side_offset``."""
        B, H, _, R = self.side_offset.shape
        zeros = torch.zeros_like(self.side_offset[:, :, :1])
        prof = torch.cat((self.side_offset, zeros), 2).reshape(B, H * 3 * R)
        ok = torch.cat((self.side_valid, self.valid[:, :, None, None].expand(B, H, 1, R)), 2).reshape(B, H * 3 * R)
        s0 = self.s[:, 0, :1].reshape(B, *([1] * (s.dim() - 1)))
        ds = ((self.s[:, 0, -1:].reshape(s0.shape) - s0).clamp_min(_EPS)) / (R - 1)
        u = (s - s0) / ds
        i0 = u.floor().clamp(0, R - 2).long()
        w = (u - i0).clamp(0, 1)
        flat = ((hypothesis * 3 + side) * R + i0).expand_as(i0).reshape(B, -1)
        o0, o1 = prof.gather(1, flat).reshape(s.shape), prof.gather(1, flat + 1).reshape(s.shape)
        v = (ok.gather(1, flat) & ok.gather(1, flat + 1)).reshape(s.shape)
        return o0 + w * (o1 - o0), v

    def interpolate(self, s: Tensor) -> Tensor:
        """Route poses ``[B, H, Q, 3]`` at arc lengths ``s [B, H, Q]`` (linear, straight
        extrapolation beyond the ends)."""
        R = self.s.shape[-1]
        s0 = self.s[..., :1]
        ds = (self.s[..., -1:] - s0).clamp_min(_EPS) / (R - 1)
        u = (s - s0) / ds
        i0 = u.floor().clamp(0, R - 2).long()
        w = (u - i0)[..., None]
        p0 = self.points.gather(2, i0[..., None].expand(*i0.shape, 3))
        p1 = self.points.gather(2, (i0 + 1)[..., None].expand(*i0.shape, 3))
        xy = p0[..., :2] + w * (p1[..., :2] - p0[..., :2])
        heading = p0[..., 2] + w[..., 0].clamp(0, 1) * wrap_angle(p1[..., 2] - p0[..., 2])
        return torch.cat((xy, wrap_angle(heading)[..., None]), -1)


def choose_lane(
    batch: AgentBatch, max_distance: float, max_heading: float, heading_weight: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The lane slot to follow ``[B]`` (long), whether it is in reach ``[B]`` (bool), and the
    arc length (m) of the agent's projection along that lane ``[B]``."""
    lanes = batch.lanes  # [B, L, P, 3]
    B, L, P, _ = lanes.shape
    # x, y and heading as contiguous tensors: the arithmetic on strided [..., 2] views of the
    # polylines ran several times slower (the same values: every product and sum as before)
    lx, ly, lh = (c.contiguous() for c in lanes.unbind(-1))
    ax, ay, sx, sy = lx[..., :-1], ly[..., :-1], lx[..., 1:] - lx[..., :-1], ly[..., 1:] - ly[..., :-1]
    seg_len2 = (sx * sx + sy * sy).clamp_min(_EPS)
    t = ((-ax) * sx + (-ay) * sy).div(seg_len2).clamp(0, 1)  # the agent is at the origin
    dist = torch.linalg.vector_norm(torch.stack((ax + t * sx, ay + t * sy), -1), dim=-1)  # [B, L, P-1]
    ha, hb = lh[..., :-1], lh[..., 1:]
    heading_diff = wrap_angle(ha + t * wrap_angle(hb - ha)).abs()  # the agent's heading is 0
    score = dist + heading_weight * heading_diff
    in_reach = (dist <= max_distance) & (heading_diff <= max_heading) & batch.lane_mask[..., None]
    score = torch.where(in_reach, score, torch.full_like(score, math.inf))
    flat = score.reshape(B, L * (P - 1)).min(-1)
    lane, seg_idx = flat.indices // (P - 1), flat.indices % (P - 1)
    seg_len = seg_len2.sqrt()
    cum = torch.cat((torch.zeros_like(seg_len[..., :1]), seg_len.cumsum(-1)), -1)  # [B, L, P]
    flat_i = flat.indices[:, None]
    offset = cum[..., :-1].reshape(B, -1).gather(1, flat_i)[:, 0] + (
        t.reshape(B, -1).gather(1, flat_i) * seg_len.reshape(B, -1).gather(1, flat_i)
    )[:, 0]
    return lane, torch.isfinite(flat.values), offset


NEIGHBOUR_MAX_HEADING = 0.35  # rad between a route point's heading and its neighbour lane's
NEIGHBOUR_SPACING = (0.6, 1.5)  # fractions of the mean lane width between the route and a neighbour's centre
NOMINAL_LANE_OFFSET = 3.5  # m, the neighbours' offset where the batch carries no lane topology


def side_lanes(batch: AgentBatch, route: "Route") -> tuple[Tensor, Tensor]:
    """The neighbouring lanes along every hypothesis: signed lateral offsets (m, positive left)
    of the centre lines of the lane on the right and the lane on the left of the followed one,
    at every route point, ``side_offset [B, H, 2, R]`` (right, left), and where such a lane exists,
    ``side_valid [B, H, 2, R]``.

    The neighbours come from the lane topology (``batch.lane_side``: the left and right
    neighbours of every lane slot on the hypothesis' path, ``route.lanes``), not from geometry
    around the agent: each route point is projected onto the neighbour polylines of every
    segment of its path on that side, and the nearest one whose interior it projects onto, whose
    heading agrees within :data:`NEIGHBOUR_MAX_HEADING` and whose centre lies on that side at
    :data:`NEIGHBOUR_SPACING` times the two lanes' mean width gives the offset. So the offset
    follows the real neighbour lane (curves, widths that change, a lane that begins or ends),
    and it is missing where the followed lane has no neighbour on that side. Without lane
    topology (``batch.lane_side is None``): nominal lanes :data:`NOMINAL_LANE_OFFSET` m to both
    sides of every valid hypothesis."""
    B, H, R, _ = route.points.shape
    dev = route.points.device
    if batch.lane_side is None:
        offset = torch.tensor([-NOMINAL_LANE_OFFSET, NOMINAL_LANE_OFFSET], device=dev).view(1, 1, 2, 1)
        return offset.expand(B, H, 2, R).clone(), route.valid[:, :, None, None].expand(B, H, 2, R).clone()
    D = route.lanes.shape[-1]
    on_path = route.lanes >= 0  # [B, H, D]
    path = route.lanes.clamp(min=0).reshape(B, H * D)
    nb = batch.lane_side.gather(1, path[..., None].expand(B, H * D, 2)).reshape(B, H, D, 2).permute(0, 1, 3, 2)  # [B, H, 2, D]
    nb_ok = (nb >= 0) & on_path[:, :, None]
    nb_idx = nb.clamp(min=0).reshape(B, H * 2 * D)
    nb_ok = nb_ok & batch.lane_mask.gather(1, nb_idx).reshape(B, H, 2, D)
    # computed only for the hypotheses with a neighbour somewhere (most have none: no neighbour lane there)
    rows = nb_ok.reshape(B * H, -1).any(-1).nonzero()[:, 0]
    side_offset = torch.zeros(B * H, 2, R, dtype=route.points.dtype, device=dev)
    side_valid = torch.zeros(B * H, 2, R, dtype=torch.bool, device=dev)
    if rows.numel():
        # per side, only the neighbour slots that exist, in path order (at most a few of the D: the
        # others never count, and the nearest of the rest is the same first minimum)
        ok = nb_ok.reshape(B * H, 2, D).index_select(0, rows)
        keep = int(ok.sum(-1).max())  # one host sync
        order = torch.sort((~ok).to(torch.uint8), dim=-1, stable=True).indices[..., :keep]  # [n, 2, keep]
        slots = nb_idx.reshape(B * H, 2, D).index_select(0, rows).gather(2, order).reshape(-1, 2 * keep)
        side_offset[rows], side_valid[rows] = _side_lanes_of(batch, route, rows, slots, ok.gather(2, order))
    return side_offset.reshape(B, H, 2, R), side_valid.reshape(B, H, 2, R)


def _side_lanes_of(batch: AgentBatch, route: "Route", rows: Tensor, nb_idx: Tensor, nb_ok: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`side_lanes` of the hypotheses ``rows`` (flat ``b H + h``): their neighbour slots
    ``nb_idx [n, 2 D]`` (right ones, then left ones, along the path) and where they exist ``nb_ok
    [n, 2, D]`` -> ``side_offset, side_valid [n, 2, R]``."""
    B, H, R, _ = route.points.shape
    n, D, P = rows.shape[0], nb_ok.shape[-1], batch.lanes.shape[2]
    agent = (rows // H)[:, None]
    points = route.points.reshape(B * H, R, 3).index_select(0, rows)
    lat, index, heading = project_to_polyline(points[..., :2], batch.lanes[agent, nb_idx])[:3]  # [n, 2 D, R]
    lat, index, heading = (x.reshape(n, 2, D, R) for x in (lat, index, heading))
    offset = -lat  # the neighbour's centre relative to the route point (positive left)
    width = batch.lane_width[agent, nb_idx].reshape(n, 2, D, 1)
    half = 0.5 * (width + route.width.reshape(B * H, R).index_select(0, rows)[:, None, None])
    sign = torch.tensor([-1.0, 1.0], device=rows.device).view(1, 2, 1, 1)
    ok = (nb_ok[..., None] & (index >= 0) & (index <= P - 1) & (sign * offset > 0)
          & (offset.abs() >= NEIGHBOUR_SPACING[0] * half) & (offset.abs() <= NEIGHBOUR_SPACING[1] * half)
          & (wrap_angle(heading - points[:, None, None, :, 2]).abs() <= NEIGHBOUR_MAX_HEADING))
    cost = torch.where(ok, offset.abs(), torch.full_like(offset, math.inf))
    # [n, 2, 1, R] the nearest neighbour segment per route point (first on ties: min's indices are
    # argmin's, several times faster over a middle dim on CPU)
    best = cost.min(2, keepdim=True).indices
    side_valid = ok.gather(2, best)[:, :, 0] & route.valid.reshape(B * H).index_select(0, rows)[:, None, None]
    side_offset = torch.where(side_valid, offset.gather(2, best)[:, :, 0], torch.zeros_like(side_valid, dtype=offset.dtype))
    return side_offset, side_valid


def order_successors(lanes: Tensor, lane_succ: Tensor, lane_mask: Tensor | None = None) -> Tensor:
    """``lane_succ [B, L, S]`` with each lane's successor slots reordered by heading continuity:
    the successor that turns least, its heading at its last point closest to the lane's heading at
    its last point, first (ties in slot order, a stable sort; missing successors ``-1`` last). ``lanes [B, L, P,
    3]`` the centre polylines (x, y, heading), ``lane_mask [B, L]`` (successors into masked slots
    count as missing). So hypothesis 0 goes straight on through a fork, never by map order."""
    B, L, S = lane_succ.shape
    exists = lane_succ >= 0
    idx = lane_succ.clamp(min=0)
    if lane_mask is not None:
        exists = exists & lane_mask.gather(1, idx.reshape(B, L * S)).reshape(B, L, S)
    # the polylines' heading channel: the lane's at its last point, each successor's at its last
    # point (a junction-internal successor starts along the incoming lane and turns along its length)
    h_end = lanes[:, :, -1, 2]
    h_next = h_end.gather(1, idx.reshape(B, L * S)).reshape(B, L, S)
    turn = wrap_angle(h_next - h_end[..., None]).abs().nan_to_num(math.pi)
    key = torch.where(exists, turn, torch.full_like(turn, math.inf))
    order = torch.sort(key, dim=-1, stable=True).indices
    out = lane_succ.gather(2, order)
    return torch.where(exists.gather(2, order), out, torch.full_like(out, -1))


def enumerate_paths(
    lane_succ: Tensor, lane_length: Tensor, start: Tensor, start_offset: Tensor, valid: Tensor,
    reach: Tensor, depth: int, num_hypotheses: int,
) -> tuple[Tensor, Tensor]:
    """Paths of up to ``depth`` lane slots from ``start [B]`` through ``lane_succ [B, L, S]``.

    ``lane_length [B, L]`` (m), ``start_offset [B]`` the agent's arc length on its lane and
    ``reach [B]`` the distance ahead that matters: a fork whose branch point lies beyond
    ``reach`` is not enumerated (slot 0 is followed there). Hypotheses are ordered with the
    nearest forks first (hypothesis 0 always takes slot 0 everywhere: the paper's lane): a
    path's successor slots ``c_0, c_1, ...`` (earliest fork first) rank it by
    ``sum_d c_d S^d``, and the ``num_hypotheses`` lowest-ranked legal paths are kept.

    The legal paths are grown depth by depth (a slot is legal where it exists within the reach,
    slot 0 where a path ended or left the reach), so the work grows with the number of distinct
    paths, not with the ``S^(depth - 1)`` slot combinations (4^5 = 1,024 per agent on a city map).

    Returns ``paths [B, H, depth]`` (long, -1 past a path's end) and ``path_valid [B, H]``.
    """
    B, L, S = lane_succ.shape
    device = start.device
    H = num_hypotheses
    width = 1 if (H == 1 or S == 1 or depth == 1) else S  # slots tried per fork
    slot = torch.arange(width, device=device).view(1, 1, width)
    current = start[:, None]  # [B, P] the lane each legal path is on
    alive = valid[:, None].clone()  # the path has not ended
    canonical = alive.clone()  # every slot choice so far legal
    travelled = lane_length.gather(1, start[:, None]) - start_offset[:, None]
    rank = torch.zeros(B, 1, dtype=torch.long, device=device)
    paths = torch.where(alive, current, torch.full_like(current, -1))[..., None]  # [B, P, d + 1]
    for d in range(depth - 1):
        P = current.shape[1]
        succ = lane_succ.gather(1, current.clamp(min=0)[..., None].expand(B, P, S))  # [B, P, S]
        nxt = succ[..., :width]
        has_any = (succ >= 0).any(-1, keepdim=True)
        within = (travelled < reach[:, None])[..., None]
        # legal: the chosen slot exists (forks only within reach), or the path ends here with slot 0
        legal = torch.where(within, (nxt >= 0) | (~has_any & (slot == 0)), slot == 0)
        child_canonical = canonical[..., None] & torch.where(alive[..., None], legal, slot == 0)
        child_alive = alive[..., None] & (nxt >= 0)
        child = torch.where(child_alive, nxt, current[..., None])  # [B, P, width]
        child_travelled = travelled[..., None] + lane_length.gather(1, child.clamp(min=0).reshape(B, -1)).reshape(B, P, width)
        child_rank = rank[..., None] + slot * S**d
        # keep the legal children (at least one column), in (parent, slot) order
        flat = child_canonical.reshape(B, P * width)
        keep = max(int(flat.sum(1).max()), 1)
        pos = torch.arange(P * width, device=device)
        cols = torch.where(flat, pos, pos + P * width).topk(keep, dim=1, largest=False, sorted=True).indices  # [B, P']
        parent = cols // width

        def take(x: Tensor) -> Tensor:
            return x.reshape(B, P * width).gather(1, cols)

        canonical, alive, current = take(child_canonical), take(child_alive), take(child)
        travelled, rank = take(child_travelled), take(child_rank)
        step = torch.where(alive, current, torch.full_like(current, -1))
        paths = torch.cat((paths.gather(1, parent[..., None].expand(B, keep, d + 1)), step[..., None]), -1)
    ok = canonical & valid[:, None]
    P = paths.shape[1]
    k = min(H, P)
    key = torch.where(ok, rank, rank + S ** max(depth - 1, 0))
    pick = key.topk(k, dim=1, largest=False, sorted=True).indices  # the H lowest-ranked legal paths
    out = paths.gather(1, pick[..., None].expand(B, k, depth))
    out_valid = ok.gather(1, pick)
    if k < H:
        out = torch.cat((out, torch.full((B, H - k, depth), -1, dtype=torch.long, device=device)), 1)
        out_valid = torch.cat((out_valid, torch.zeros(B, H - k, dtype=torch.bool, device=device)), 1)
    out = torch.where(out_valid[..., None], out, torch.full_like(out, -1))
    return out, out_valid


def build_route(
    batch: AgentBatch, paths: Tensor, path_valid: Tensor, start_offset: Tensor, length: Tensor,
    num_points: int, back: float,
) -> Route:
    """Resample each path to ``num_points`` points from ``-back`` to ``length [B]`` metres of
    arc length around the agent's projection (``start_offset [B]``: its arc length along the
    path's first segment)."""
    B, H, D = paths.shape
    P = batch.lanes.shape[-2]
    lane_idx = paths.clamp(min=0)
    pts = batch.lanes.gather(1, lane_idx.reshape(B, H * D, 1, 1).expand(B, H * D, P, 3)).reshape(B, H, D * P, 3)
    seg_valid = (paths >= 0)[..., None].expand(B, H, D, P).reshape(B, H, D * P)
    limit = batch.lane_speed_limit.gather(1, lane_idx.reshape(B, H * D)).reshape(B, H, D, 1).expand(B, H, D, P)
    width = batch.lane_width.gather(1, lane_idx.reshape(B, H * D)).reshape(B, H, D, 1).expand(B, H, D, P)
    limit, width = limit.reshape(B, H, D * P), width.reshape(B, H, D * P)

    step = torch.linalg.vector_norm(pts[..., 1:, :2] - pts[..., :-1, :2], dim=-1)
    step = torch.where(seg_valid[..., 1:], step, torch.zeros_like(step))
    cum = torch.cat((torch.zeros_like(step[..., :1]), step.cumsum(-1)), -1)  # [B, H, DP]
    n_valid = seg_valid.sum(-1).clamp_min(1)  # valid points form a prefix
    last = (n_valid - 1)[..., None]

    s_agent = start_offset[:, None].expand(B, H)

    u = torch.linspace(0.0, 1.0, num_points, device=pts.device)
    s_rel = -back + u[None] * (length[:, None] + back)  # [B, R]
    q = s_agent[..., None] + s_rel[:, None]  # [B, H, R] arc length along the concatenated path
    total = cum.gather(2, last)  # [B, H, 1]
    j = torch.searchsorted(cum.contiguous(), q.contiguous(), right=True).clamp(1, D * P - 1)
    j = torch.minimum(j, last.clamp_min(1))
    ca, cb = cum.gather(2, j - 1), cum.gather(2, j)
    pa = pts.gather(2, (j - 1)[..., None].expand(*j.shape, 3))
    pb = pts.gather(2, j[..., None].expand(*j.shape, 3))
    t = ((q - ca) / (cb - ca).clamp_min(_EPS)).clamp(0, 1)
    xy = pa[..., :2] + t[..., None] * (pb[..., :2] - pa[..., :2])
    heading = wrap_angle(pa[..., 2] + t * wrap_angle(pb[..., 2] - pa[..., 2]))
    # straight continuation beyond the ends
    first, final = pts[..., :1, :], pts.gather(2, last[..., None].expand(B, H, 1, 3))
    before, after = q < 0, q > total
    for mask, anchor, s_anchor in ((before, first, torch.zeros_like(total)), (after, final, total)):
        h = anchor[..., 2]
        ext = anchor[..., :2] + (q - s_anchor)[..., None] * torch.stack((h.cos(), h.sin()), -1)
        xy = torch.where(mask[..., None], ext, xy)
        heading = torch.where(mask, h.expand_as(heading), heading)
    seg_idx = torch.where(before, torch.zeros_like(j), torch.where(after, last.expand_as(j), j - 1))
    points = torch.cat((xy, heading[..., None]), -1)
    points = torch.where(path_valid[..., None, None], points, torch.zeros_like(points))
    return Route(
        points=points,
        s=s_rel[:, None].expand(B, H, num_points),
        speed_limit=limit.gather(2, seg_idx),
        width=width.gather(2, seg_idx),
        valid=path_valid,
        lanes=paths,
        off_map=path_valid & (total[..., 0] < s_agent + length[:, None]),
    )


class LaneRouter:
    """Lane choice + forward extension + resampling (see the module doc). Lengths in metres,
    angles in radians."""

    def __init__(
        self,
        max_distance: float = 4.0,
        max_heading: float = 0.8,
        heading_weight: float = 2.0,
        depth: int = 6,
        num_hypotheses: int = 1,
        num_points: int = 32,
        back: float = 5.0,
        adjacent: bool = True,
    ):
        if num_hypotheses < 1 or depth < 1 or num_points < 2:
            raise ValueError("num_hypotheses, depth >= 1 and num_points >= 2 required")
        self.max_distance, self.max_heading, self.heading_weight = max_distance, max_heading, heading_weight
        self.depth, self.num_hypotheses, self.num_points, self.back = depth, num_hypotheses, num_points, back
        self.adjacent = adjacent  # find the neighbouring lanes along the route (lane-change terminals)

    def __call__(self, batch: AgentBatch, length: Tensor) -> Route:
        """Routes for ``batch`` (``batch_shape [B]``) covering ``length [B]`` metres ahead."""
        lane, in_reach, offset = choose_lane(batch, self.max_distance, self.max_heading, self.heading_weight)
        lengths = lane_lengths(batch.lanes).sum(-1)
        succ = order_successors(batch.lanes, batch.lane_succ, batch.lane_mask)
        paths, valid = enumerate_paths(
            succ, lengths, lane, offset, in_reach, length, self.depth, self.num_hypotheses
        )
        route = build_route(batch, paths, valid, offset, length, self.num_points, self.back)
        if self.adjacent:
            route.side_offset, route.side_valid = side_lanes(batch, route)
        return route


__all__ = ["Route", "LaneRouter", "choose_lane", "side_lanes", "order_successors", "enumerate_paths", "build_route"]
