"""Polylines: projection of points onto batched polylines and segment lengths.

Shared by the data layer, the traffic rules and the RH predictor (agent or world frame, metres,
radians; torch tensors on any device).
"""
from __future__ import annotations

import torch
from torch import Tensor

from geometry.frames import wrap_angle

_EPS = 1e-6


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
