"""Batch types: the contract between the data layer and every predictor.

Plain dataclasses of tensors, importable without Lightning or Hydra. One type per level:

- :class:`AgentBatch`: agent-centric samples ``(recording, agent, t)``; every tensor has the
  same leading ``batch_shape`` (``[B]`` for sample batches, ``[B, W]`` inside an episode batch).
- :class:`EpisodeBatch`: ``B`` episodes of up to ``W`` consecutive samples of one agent each.
- :class:`Prediction`: what every predictor's ``sample(batch, num_samples)`` returns.

Everything is in the agent frame at the sample's current time ``t`` (see
:mod:`geometry.frames`): metres, radians, seconds. Time index conventions: history index
``H`` (the last) is the current step ``t``; future index ``k`` is ``t + k + 1``.

State channels (``STATE_DIM = 8``), the Trajectron++ layout:
``x, y, vx, vy, ax, ay, sin(heading), cos(heading)``. Velocities and accelerations are
backward differences of past positions only (no information from ``t + 1`` onwards).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Iterator

import torch
from torch import Tensor

from models.density import TrajectoryMixture

STATE_DIM = 8
STATE_CHANNELS = ("x", "y", "vx", "vy", "ax", "ay", "sin_heading", "cos_heading")
LANE_POINT_DIM = 3  # x, y, heading of a lane centre point (driving direction)

# agent types (the `agent_type` field)
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle", "motorcycle", "other")
VEHICLE, PEDESTRIAN, BICYCLE, MOTORCYCLE, OTHER = range(5)


@dataclass
class AgentBatch:
    """Agent-centric samples in the agent frame.

    Shapes (``*b`` is ``batch_shape``; H+1 history steps, T future steps, M neighbour slots,
    L lane slots of P points each, S successor slots per lane):

    - ``hist [*b, H+1, 8]`` agent state history, ``hist_mask [*b, H+1]`` (bool, step observed).
    - ``fut [*b, T, 3]`` ground-truth future ``x, y, heading``, ``fut_mask [*b, T]``.
    - ``agent_extent [*b, 2]`` length, width (m); ``agent_type [*b]`` (long, ``AGENT_TYPES``).
    - ``neigh_hist [*b, M, H+1, 8]``, ``neigh_hist_mask [*b, M, H+1]``, ``neigh_mask [*b, M]``
      (slot holds a neighbour present at t; slots are nearest first), ``neigh_extent
      [*b, M, 2]``, ``neigh_type [*b, M]``.
    - ``lanes [*b, L, P, 3]`` lane-segment centre polylines (x, y, heading) in driving order,
      ``lane_mask [*b, L]`` (slot used; nearest first), ``lane_speed_limit [*b, L]`` (m/s),
      ``lane_width [*b, L]`` (m), ``lane_succ [*b, L, S]`` successor slots (index into the
      sample's own L lanes, -1 for none or for a successor outside the sample's lane set).
    - ``lane_side [*b, L, 2]`` (optional, long) the neighbouring lane segments of each slot, on
      the right (column 0) and the left (column 1): the lanes beside it that drive the same way
      (slots of the sample's own L lanes, -1 for none or outside the lane set; the store finds
      them from the map's lane topology, or geometrically where the map has none, see
      :func:`mpf_train.data.lanes.lane_neighbours`). ``None``: no lane topology (no lane changes).
    - ``lane_change [*b]`` (optional, bool) ground truth, for evaluation slices only (no
      predictor reads it): the agent moves onto a neighbouring lane within the horizon
      (:mod:`mpf_train.data.lane_changes`).
    - ``origin [*b, 3]`` pose (x, y, heading) of the agent frame, positions relative to the
      float64 offset of the sample's map in the store (world = origin + the map's ``OX, OY``;
      for plots and map-frame metrics).
    - ``recording, agent, t [*b]`` (long) identify the sample in the store.
    - ``dt`` seconds between steps (a float, the same for the whole batch).
    """

    hist: Tensor
    hist_mask: Tensor
    fut: Tensor
    fut_mask: Tensor
    agent_extent: Tensor
    agent_type: Tensor
    neigh_hist: Tensor
    neigh_hist_mask: Tensor
    neigh_mask: Tensor
    neigh_extent: Tensor
    neigh_type: Tensor
    lanes: Tensor
    lane_mask: Tensor
    lane_speed_limit: Tensor
    lane_width: Tensor
    lane_succ: Tensor
    origin: Tensor
    recording: Tensor
    agent: Tensor
    t: Tensor
    dt: float = 0.5
    lane_side: Tensor | None = None
    lane_change: Tensor | None = None

    # ------------------------------------------------------------------ structure
    def tensors(self) -> Iterator[tuple[str, Tensor]]:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                yield f.name, value

    def _apply(self, fn) -> "AgentBatch":
        return dataclasses.replace(self, **{name: fn(name, v) for name, v in self.tensors()})

    @property
    def batch_shape(self) -> torch.Size:
        return self.agent_type.shape

    @property
    def device(self) -> torch.device:
        return self.hist.device

    @property
    def num_hist(self) -> int:
        return self.hist.shape[-2]

    @property
    def horizon(self) -> int:
        return self.fut.shape[-2]

    def __len__(self) -> int:
        return self.batch_shape[0]

    def to(self, device, non_blocking: bool = False) -> "AgentBatch":
        return self._apply(lambda _, v: v.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "AgentBatch":
        return self._apply(lambda _, v: v.pin_memory())

    def reshape(self, *shape: int) -> "AgentBatch":
        """Reshape the leading ``batch_shape`` (e.g. ``[B, W]`` -> ``[B * W]``)."""
        nb = len(self.batch_shape)
        return self._apply(lambda _, v: v.reshape(*shape, *v.shape[nb:]))

    def flatten(self) -> "AgentBatch":
        return self.reshape(-1)

    def index(self, idx) -> "AgentBatch":
        """Index the leading dims (an int, slice, bool mask or long tensor)."""
        return self._apply(lambda _, v: v[idx])

    @staticmethod
    def cat(batches: list["AgentBatch"]) -> "AgentBatch":
        """Concatenate along the first batch dim (all other dims must agree)."""
        first = batches[0]
        return dataclasses.replace(
            first,
            **{name: torch.cat([getattr(b, name) for b in batches], 0) for name, _ in first.tensors()},
        )

    # ------------------------------------------------------------------ convenience
    @property
    def current_state(self) -> Tensor:
        """``[*b, 8]`` the state at t (in its own frame: x = y = 0, heading 0 up to noise)."""
        return self.hist[..., -1, :]

    @property
    def current_speed(self) -> Tensor:
        """``[*b]`` speed (m/s) at t from the backward-difference velocity."""
        return torch.linalg.vector_norm(self.hist[..., -1, 2:4], dim=-1)

    def validate(self) -> None:
        """Check shapes and finiteness of observed values; raise ``ValueError`` naming the field."""
        b = tuple(self.batch_shape)
        nb = len(b)
        expect = {
            "hist": (self.num_hist, STATE_DIM),
            "hist_mask": (self.num_hist,),
            "fut": (self.horizon, 3),
            "fut_mask": (self.horizon,),
            "agent_extent": (2,),
            "agent_type": (),
            "origin": (3,),
        }
        for name, tail in expect.items():
            v = getattr(self, name)
            if tuple(v.shape) != b + tail:
                raise ValueError(f"AgentBatch.{name}: shape {tuple(v.shape)}, expected {b + tail}")
        m = self.neigh_mask.shape[-1]
        if tuple(self.neigh_hist.shape) != b + (m, self.num_hist, STATE_DIM):
            raise ValueError(f"AgentBatch.neigh_hist: shape {tuple(self.neigh_hist.shape)}")
        if self.lanes.dim() != nb + 3 or self.lanes.shape[-1] != LANE_POINT_DIM:
            raise ValueError(f"AgentBatch.lanes: shape {tuple(self.lanes.shape)}, expected {b} + (L, P, 3)")
        for name, mask in (("hist", self.hist_mask), ("fut", self.fut_mask)):
            v = getattr(self, name)
            if not torch.isfinite(v[mask]).all():
                raise ValueError(f"AgentBatch.{name}: non-finite values at observed steps")


@dataclass
class EpisodeBatch:
    """``B`` episodes, each up to ``W`` consecutive samples of one agent (padded).

    - ``samples``: an :class:`AgentBatch` with ``batch_shape [B, W]``; padded slots repeat the
      episode's last sample and are excluded by ``mask``.
    - ``mask [B, W]`` (bool): step holds a real sample; each row is a prefix of True.
    - ``episode [B]`` (long): episode id in the split's index.
    """

    samples: AgentBatch
    mask: Tensor
    episode: Tensor

    @property
    def num_episodes(self) -> int:
        return self.mask.shape[0]

    @property
    def max_len(self) -> int:
        return self.mask.shape[1]

    @property
    def lengths(self) -> Tensor:
        return self.mask.sum(-1)

    def step(self, w: int) -> tuple[AgentBatch, Tensor]:
        """The ``B`` samples at episode step ``w`` and their validity ``[B]``."""
        return self.samples.index((slice(None), w)), self.mask[:, w]

    def to(self, device, non_blocking: bool = False) -> "EpisodeBatch":
        return EpisodeBatch(
            self.samples.to(device, non_blocking), self.mask.to(device), self.episode.to(device)
        )

    def pin_memory(self) -> "EpisodeBatch":
        return EpisodeBatch(self.samples.pin_memory(), self.mask.pin_memory(), self.episode.pin_memory())


@dataclass
class Prediction:
    """What every predictor's ``sample(batch, num_samples)`` returns.

    - ``positions [*b, N, T, 2]`` sampled future centre positions in the agent frame (m).
    - ``headings [*b, N, T]`` sampled future headings in the agent frame (rad).
    - ``log_weights [*b, N]`` optional: log importance of each sample (``None`` means the N
      samples are i.i.d. draws with equal weight, the default for every predictor).
    - ``density`` optional: the predictor's own density over the first steps
      (:class:`models.density.TrajectoryMixture`, batch dims ``*b``), returned by ``sample``
      when asked for with ``density_steps > 0`` (the fuser's exact-likelihood metric uses it).
    """

    positions: Tensor
    headings: Tensor
    log_weights: Tensor | None = None
    density: TrajectoryMixture | None = None

    @property
    def num_samples(self) -> int:
        return self.positions.shape[-3]

    @property
    def iid(self) -> bool:
        """The N samples are i.i.d. draws of equal weight (``log_weights is None``)."""
        return self.log_weights is None

    def to(self, device) -> "Prediction":
        lw = None if self.log_weights is None else self.log_weights.to(device)
        density = None if self.density is None else self.density.to(device)
        return Prediction(self.positions.to(device), self.headings.to(device), lw, density)

    @staticmethod
    def cat(parts: list["Prediction"]) -> "Prediction":
        """Concatenate flat predictions (batch dims ``[B_i]``) along the batch dim."""
        lw = None if parts[0].log_weights is None else torch.cat([p.log_weights for p in parts], 0)
        density = None if parts[0].density is None else TrajectoryMixture.cat([p.density for p in parts])
        return Prediction(torch.cat([p.positions for p in parts], 0), torch.cat([p.headings for p in parts], 0), lw, density)

    def index(self, idx: Tensor) -> "Prediction":
        """Index a flat prediction (batch dims ``[B]``) with a long tensor ``idx`` of any shape."""
        lw = None if self.log_weights is None else self.log_weights[idx]
        density = None if self.density is None else self.density.index(idx)
        return Prediction(self.positions[idx], self.headings[idx], lw, density)

    def reshape(self, *shape: int) -> "Prediction":
        """Reshape the leading batch dims (e.g. ``[B * W]`` -> ``[B, W]``)."""
        nb = self.headings.dim() - 2
        lw = None if self.log_weights is None else self.log_weights.reshape(*shape, self.log_weights.shape[-1])
        density = None if self.density is None else self.density.reshape(*shape)
        return Prediction(
            self.positions.reshape(*shape, *self.positions.shape[nb:]),
            self.headings.reshape(*shape, *self.headings.shape[nb:]),
            lw,
            density,
        )
