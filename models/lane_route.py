"""Lane choice and the followed route of the rule-hierarchy predictor (all batched).

1. :func:`choose_lane`: the lane segment nearest to the agent by a score
   ``distance + heading_weight * |heading difference|`` (metres, radians at the agent's
   projection onto the segment); segments farther than ``max_distance`` or misoriented by more
   than ``max_heading`` are out of reach. No segment in reach: the agent is *lane-free*.
2. :func:`enumerate_paths`: the chosen segment extended forward through ``lane_succ`` up to
   ``depth`` segments. Hypothesis 0 always takes successor slot 0 (the paper's single lane);
   with ``num_hypotheses > 1`` the distinct paths through the forks ahead are enumerated
   (successor slots in lexicographic order, so hypothesis 0 stays the paper's) and the first
   ``num_hypotheses`` valid ones kept.
3. :func:`build_route`: each path's centre polylines concatenated and resampled uniformly in
   arc length from ``back`` metres behind the agent's projection to ``length`` metres ahead;
   beyond the path's ends the route continues straight along the end heading.

Everything is in the agent frame (metres, radians) and uses gathers over fixed-size tensors:
no Python loop over agents, any device.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from models.batch import AgentBatch
from models.geometry import wrap_angle

_EPS = 1e-6


@dataclass
class Route:
    """Followed route hypotheses per agent (``H`` hypotheses of ``R`` points each).

    - ``points [B, H, R, 3]`` x, y, heading, uniformly spaced in arc length.
    - ``s [B, H, R]`` arc length (m) of each point; 0 at the agent's projection.
    - ``speed_limit [B, H, R]`` (m/s) and ``width [B, H, R]`` (m) of the lane at each point.
    - ``valid [B, H]`` hypothesis exists (false for every hypothesis of a lane-free agent).
    - ``lanes [B, H, D]`` lane slots along each hypothesis (-1 past its end).
    """

    points: Tensor
    s: Tensor
    speed_limit: Tensor
    width: Tensor
    valid: Tensor
    lanes: Tensor

    @property
    def lane_free(self) -> Tensor:
        """``[B]`` bool: no hypothesis (no lane in reach)."""
        return ~self.valid.any(-1)

    @property
    def num_hypotheses(self) -> int:
        return self.points.shape[1]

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


def project_to_polyline(points: Tensor, poly: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``points [B, Q, 2]`` onto polylines ``poly [B, H, R, 3]``.

    Nearest vertex by one batched matmul, refined on its two adjacent segments (the first and
    last segments extend to infinity). Returns, each ``[B, H, Q]``: signed lateral offset (m,
    positive to the left of the driving direction), arc-length index position ``i + t`` (a
    float vertex index), the polyline heading there (rad), and the index of the segment start
    vertex (long).
    """
    B, H, R, _ = poly.shape
    Q = points.shape[1]
    xy = poly[..., :2]
    q = points[:, None]  # [B, 1, Q, 2]
    # nearest vertex: |q - r|^2 up to the per-query constant |q|^2 is |r|^2 - 2 q.r, one bmm
    # of the augmented vectors (-2 q, 1) . (r, |r|^2)
    qa = torch.cat((-2.0 * points, torch.ones_like(points[..., :1])), -1)  # [B, Q, 3]
    qa = qa if H == 1 else qa[:, None].expand(B, H, Q, 3).reshape(B * H, Q, 3)
    ra = torch.cat((xy, (xy * xy).sum(-1, keepdim=True)), -1).reshape(B * H, R, 3)
    j = torch.bmm(qa, ra.transpose(1, 2)).min(-1).indices.reshape(B, H, Q)
    best = None
    for start in (j - 1, j):  # the two segments adjacent to the nearest vertex
        a = start.clamp(0, R - 2)
        pa = xy.gather(2, a[..., None].expand(*a.shape, 2))
        pb = xy.gather(2, (a + 1)[..., None].expand(*a.shape, 2))
        seg = pb - pa
        seg_len2 = (seg * seg).sum(-1).clamp_min(_EPS)
        rel = q - pa
        t = (rel * seg).sum(-1) / seg_len2
        t = torch.where(a == 0, t.clamp(max=1.0), torch.where(a == R - 2, t.clamp(min=0.0), t.clamp(0.0, 1.0)))
        foot = pa + t[..., None] * seg
        diff = q - foot
        dist2 = (diff * diff).sum(-1)
        lateral = (seg[..., 0] * rel[..., 1] - seg[..., 1] * rel[..., 0]) / seg_len2.sqrt()
        cand = (dist2, lateral, a.float() + t, a)
        if best is None:
            best = cand
        else:
            take = cand[0] < best[0]
            best = tuple(torch.where(take, c, b) for c, b in zip(cand, best))
    _, lateral, index, a = best
    ha = poly[..., 2].gather(2, a)
    hb = poly[..., 2].gather(2, a + 1)
    heading = wrap_angle(ha + (index - a).clamp(0, 1) * wrap_angle(hb - ha))
    return lateral, index, heading, a


def lane_lengths(lanes: Tensor) -> Tensor:
    """Segment lengths ``[..., P - 1]`` (m) of polylines ``lanes [..., P, 3]``."""
    return torch.linalg.vector_norm(lanes[..., 1:, :2] - lanes[..., :-1, :2], dim=-1)


def choose_lane(
    batch: AgentBatch, max_distance: float, max_heading: float, heading_weight: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The lane slot to follow ``[B]`` (long), whether it is in reach ``[B]`` (bool), and the
    arc length (m) of the agent's projection along that lane ``[B]``."""
    lanes = batch.lanes  # [B, L, P, 3]
    B, L, P, _ = lanes.shape
    pa, pb = lanes[..., :-1, :2], lanes[..., 1:, :2]
    seg = pb - pa
    seg_len2 = (seg * seg).sum(-1).clamp_min(_EPS)
    t = ((-pa) * seg).sum(-1).div(seg_len2).clamp(0, 1)  # the agent is at the origin
    dist = torch.linalg.vector_norm(pa + t[..., None] * seg, dim=-1)  # [B, L, P-1]
    ha, hb = lanes[..., :-1, 2], lanes[..., 1:, 2]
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


def enumerate_paths(
    lane_succ: Tensor, lane_length: Tensor, start: Tensor, start_offset: Tensor, valid: Tensor,
    reach: Tensor, depth: int, num_hypotheses: int,
) -> tuple[Tensor, Tensor]:
    """Paths of up to ``depth`` lane slots from ``start [B]`` through ``lane_succ [B, L, S]``.

    ``lane_length [B, L]`` (m), ``start_offset [B]`` the agent's arc length on its lane and
    ``reach [B]`` the distance ahead that matters: a fork whose branch point lies beyond
    ``reach`` is not enumerated (slot 0 is followed there). Hypotheses are ordered with the
    nearest forks first (hypothesis 0 always takes slot 0 everywhere: the paper's lane).

    Returns ``paths [B, H, depth]`` (long, -1 past a path's end) and ``path_valid [B, H]``.
    """
    B, L, S = lane_succ.shape
    device = start.device
    H = num_hypotheses
    if H == 1 or S == 1 or depth == 1:
        choices = torch.zeros(1, max(depth - 1, 0), dtype=torch.long, device=device)
    else:  # earliest fork varies fastest
        combos = [c[::-1] for c in itertools.product(range(S), repeat=depth - 1)]
        choices = torch.tensor(combos, dtype=torch.long, device=device)
    C = choices.shape[0]
    current = start[:, None].expand(B, C)
    alive = valid[:, None].expand(B, C).clone()
    canonical = alive.clone()  # no redundant slot choice once a path ended or left the reach
    travelled = (lane_length.gather(1, start[:, None]) - start_offset[:, None]).expand(B, C)
    steps = [torch.where(alive, current, torch.full_like(current, -1))]
    for d in range(depth - 1):
        slot = choices[:, d][None].expand(B, C)
        succ = lane_succ.gather(1, current.clamp(min=0)[..., None].expand(B, C, S))  # [B, C, S]
        nxt = succ.gather(2, slot[..., None])[..., 0]
        has_any = (succ >= 0).any(-1)
        within = travelled < reach[:, None]
        # legal: the chosen slot exists (forks only within reach), or the path ends here with slot 0
        legal = torch.where(within, (nxt >= 0) | (~has_any & (slot == 0)), slot == 0)
        canonical &= torch.where(alive, legal, slot == 0)
        alive = alive & (nxt >= 0)
        current = torch.where(alive, nxt, current)
        travelled = travelled + lane_length.gather(1, current.clamp(min=0))
        steps.append(torch.where(alive, current, torch.full_like(current, -1)))
    paths = torch.stack(steps, -1)  # [B, C, depth]
    ok = canonical & valid[:, None]
    order = torch.arange(C, device=device).expand(B, C)
    key = torch.where(ok, order, order + C)
    k = min(H, C)
    pick = key.topk(k, dim=1, largest=False).indices  # the first H legal combinations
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
    ):
        if num_hypotheses < 1 or depth < 1 or num_points < 2:
            raise ValueError("num_hypotheses, depth >= 1 and num_points >= 2 required")
        self.max_distance, self.max_heading, self.heading_weight = max_distance, max_heading, heading_weight
        self.depth, self.num_hypotheses, self.num_points, self.back = depth, num_hypotheses, num_points, back

    def __call__(self, batch: AgentBatch, length: Tensor) -> Route:
        """Routes for ``batch`` (``batch_shape [B]``) covering ``length [B]`` metres ahead."""
        lane, in_reach, offset = choose_lane(batch, self.max_distance, self.max_heading, self.heading_weight)
        lengths = lane_lengths(batch.lanes).sum(-1)
        paths, valid = enumerate_paths(
            batch.lane_succ, lengths, lane, offset, in_reach, length, self.depth, self.num_hypotheses
        )
        return build_route(batch, paths, valid, offset, length, self.num_points, self.back)


__all__ = ["Route", "LaneRouter", "lane_lengths", "choose_lane", "enumerate_paths", "build_route", "project_to_polyline"]
