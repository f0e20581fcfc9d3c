"""Polylines: projection of points onto batched polylines and segment lengths.

Shared by the data layer, the traffic rules and the RH predictor (agent or world frame, metres,
radians; torch tensors on any device).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from geometry.frames import wrap_angle
from geometry.select import where

_EPS = 1e-6


def project_to_polyline(points: Tensor, poly: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Project ``points [B, Q, 2]`` onto polylines ``poly [B, H, R, 3]``.

    Nearest vertex by one batched matmul, refined on its two adjacent segments (the first and
    last segments extend to infinity; a single segment extends backwards only). Returns, each
    ``[B, H, Q]``: signed lateral offset (m, positive to the left of the driving direction),
    arc-length index position ``i + t`` (a float vertex index), the polyline heading there
    (rad), and the index of the segment start vertex (long).

    The coordinates are kept as separate ``x`` and ``y`` tensors: reductions and gathers over a
    trailing dimension of 2 are several times slower on CPU than the same arithmetic written out.
    """
    B, H, R, _ = poly.shape
    Q = points.shape[1]
    px, py = poly[..., 0].contiguous(), poly[..., 1].contiguous()  # [B, H, R]
    qx, qy = points[..., 0], points[..., 1]  # [B, Q]
    # nearest vertex: |q - r|^2 up to the per-query constant |q|^2 is |r|^2 - 2 q.r, one bmm
    # of the augmented vectors (r, |r|^2) . (-2 q, 1) over every polyline's vertices at once, laid
    # out [B, H R, Q] (the same products as [B, Q, H R]; the queries' stack and the min over R, a
    # middle dim, are cheaper so, and the indices come out [B, H, Q] contiguous)
    qa = torch.stack((-2.0 * qx, -2.0 * qy, torch.ones_like(qx)), 1)  # [B, 3, Q]
    ra = torch.stack((px, py, px * px + py * py), -1).reshape(B, H * R, 3)  # [B, H R, 3]
    j = torch.bmm(ra, qa).reshape(B, H, R, Q).min(2).indices  # [B, H, Q]
    # per-segment tables [B, H, R - 1], gathered per query (cheaper than per-query arithmetic)
    ex, ey = px[..., 1:] - px[..., :-1], py[..., 1:] - py[..., :-1]
    len2 = (ex * ex + ey * ey).clamp_min(_EPS)
    length = len2.sqrt()
    head = poly[..., 2]
    turn = wrap_angle(head[..., 1:] - head[..., :-1])
    seg_index = torch.arange(R - 1, device=poly.device)
    # t's bounds per segment: the first extends backwards, the last forwards, the others [0, 1]
    # (a polyline of one segment, first and last at once, extends backwards only)
    t_lo = torch.where(seg_index == 0, -math.inf, 0.0).to(poly.dtype).expand(B, H, R - 1)
    t_hi = torch.where((seg_index != 0) & (seg_index == R - 2), math.inf, 1.0).to(poly.dtype).expand(B, H, R - 1)
    # the two segments adjacent to the nearest vertex, side by side: [B, H, 2, Q]
    a = torch.cat((j - 1, j), -1).clamp(0, R - 2)  # [B, H, 2 Q]

    def at(table: Tensor) -> Tensor:
        return table.gather(2, a).reshape(B, H, 2, Q)

    qx, qy = qx[:, None, None], qy[:, None, None]  # [B, 1, 1, Q]
    ax, ay, sx, sy = at(px), at(py), at(ex), at(ey)
    rx, ry = qx - ax, qy - ay
    t = torch.clamp((rx * sx + ry * sy) / at(len2), min=at(t_lo), max=at(t_hi))
    dx, dy = qx - (ax + t * sx), qy - (ay + t * sy)  # to the foot point (rounded as pa + t seg)
    dist2 = dx * dx + dy * dy
    lateral = (sx * ry - sy * rx) / at(length)
    a = a.reshape(B, H, 2, Q)
    index = a.float() + t
    take = dist2[:, :, 1] < dist2[:, :, 0]  # the later segment only when strictly nearer
    lateral, index, a = (where(take, x[:, :, 1], x[:, :, 0]) for x in (lateral, index, a))  # an unpredictable choice
    heading = wrap_angle(head.gather(2, a) + (index - a).clamp(0, 1) * turn.gather(2, a))
    return lateral, index, heading, a


_ALL_AT_ONCE = 1 << 18  # points x polylines x vertices below which project_to_valid_polylines projects all at once


def project_to_valid_polylines(points: Tensor, poly: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`project_to_polyline` of ``points [B, Q, 2]`` onto ``poly [B, H, R, 3]``, the first
    polyline for every agent and the others only where ``valid [B, H]`` (elsewhere zeros: for
    callers that mask the invalid ones out, e.g. route hypotheses that do not exist)."""
    B, H = valid.shape
    if H == 1 or bool(valid[:, 1:].all()):
        return project_to_polyline(points, poly)
    if B * points.shape[1] * H * poly.shape[2] <= _ALL_AT_ONCE:  # few points: every polyline at once, then zeros
        keep = valid.clone()
        keep[:, 0] = True
        keep = keep[..., None]  # [B, H, 1]
        return tuple(torch.where(keep, x, torch.zeros((), dtype=x.dtype, device=x.device))
                     for x in project_to_polyline(points, poly))
    out = [project_to_polyline(points, poly[:, :1])]
    for h in range(1, H):
        rows = valid[:, h].nonzero()[:, 0]
        part = [points.new_zeros(B, 1, points.shape[1]) for _ in range(3)]
        part.append(torch.zeros_like(part[0], dtype=torch.long))
        if rows.numel():
            got = project_to_polyline(points.index_select(0, rows), poly.index_select(0, rows)[:, h:h + 1])
            for x, g in zip(part, got):
                x[rows] = g
        out.append(tuple(part))
    return tuple(torch.cat([o[i] for o in out], 1) for i in range(4))


def lane_lengths(lanes: Tensor) -> Tensor:
    """Segment lengths ``[..., P - 1]`` (m) of polylines ``lanes [..., P, 3]``."""
    return torch.linalg.vector_norm(lanes[..., 1:, :2] - lanes[..., :-1, :2], dim=-1)
