"""The one place that moves poses between the world frame and an agent frame.

Conventions used everywhere in the project:
- positions in metres, headings in radians, counter-clockwise from the world +x axis (east),
  wrapped to (-pi, pi];
- the agent frame at time t has its origin at the agent's centre at t and its +x axis along
  the agent's heading at t. A pose ``origin`` is ``[..., 3] = (x, y, heading)`` in the world.

All functions broadcast over leading dimensions, work on any device, and accept either
torch tensors or NumPy arrays (the data layer assembles batches in NumPy, single-threaded).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def _xp(x):
    return torch if isinstance(x, Tensor) else np


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap radians to (-pi, pi]."""
    if isinstance(angle, Tensor):  # the same arithmetic, on one temporary (in place: less memory traffic)
        turns = angle - math.pi
        return angle - turns.div_(2.0 * math.pi).ceil_().mul_(2.0 * math.pi)
    return angle - 2.0 * math.pi * _xp(angle).ceil((angle - math.pi) / (2.0 * math.pi))


def world_to_agent(xy: Tensor, origin: Tensor) -> Tensor:
    """World points ``xy [..., 2]`` into the frame of ``origin [..., 3]`` (broadcast over the
    leading dims of ``xy``: pass ``origin[:, None]`` to map ``[B, K, 2]`` points)."""
    xp = _xp(xy)
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    dx = xy[..., 0] - origin[..., 0]
    dy = xy[..., 1] - origin[..., 1]
    return xp.stack((c * dx + s * dy, -s * dx + c * dy), -1)


def agent_to_world(xy: Tensor, origin: Tensor) -> Tensor:
    """Inverse of :func:`world_to_agent`."""
    xp = _xp(xy)
    c, s = xp.cos(origin[..., 2]), xp.sin(origin[..., 2])
    x, y = xy[..., 0], xy[..., 1]
    return xp.stack((c * x - s * y + origin[..., 0], s * x + c * y + origin[..., 1]), -1)


def heading_to_agent(heading: Tensor, origin: Tensor) -> Tensor:
    """World heading [...] into the agent frame of ``origin [..., 3]``."""
    return wrap_angle(heading - origin[..., 2])


def heading_to_world(heading: Tensor, origin: Tensor) -> Tensor:
    """Agent-frame heading [...] back into the world frame."""
    return wrap_angle(heading + origin[..., 2])


def rotate(vec: Tensor, angle: Tensor) -> Tensor:
    """Rotate vectors ``[..., 2]`` by ``angle [...]`` (radians, counter-clockwise)."""
    xp = _xp(vec)
    c, s = xp.cos(angle), xp.sin(angle)
    return xp.stack((c * vec[..., 0] - s * vec[..., 1], s * vec[..., 0] + c * vec[..., 1]), -1)


def change_frame(xy: Tensor, from_origin: Tensor, to_origin: Tensor) -> Tensor:
    """Points ``xy [..., 2]`` given in the agent frame ``from_origin [..., 3]`` expressed in
    the agent frame ``to_origin [..., 3]`` (both world poses): exact, through the world frame.
    The fuser uses it to bring the state observed at ``t + 1`` (frame of ``t + 1``) into the
    frame of the predictions made at ``t``. Torch inputs are transformed in float64 (world
    coordinates of real maps are large) and returned in the dtype of ``xy``."""
    if isinstance(xy, Tensor):
        out = world_to_agent(agent_to_world(xy.double(), from_origin.double()), to_origin.double())
        return out.to(xy.dtype)
    return world_to_agent(agent_to_world(xy, from_origin), to_origin)
