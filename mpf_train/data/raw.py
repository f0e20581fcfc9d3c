"""What a data source hands to the store: raw world-frame tracks and lane maps.

Every source (SUMO, trajdata, user files) produces, per split, a list of recordings
(:class:`RawRecording`: dense time-major tracks, or :class:`SparseRecording`: one row per
agent-step, for long recordings with many short-lived agents) and the :class:`RawLanes` maps
they refer to by name. The store (:mod:`mpf_train.data.store`) turns these into memory-mapped
arrays.

Units: metres, radians (counter-clockwise from world +x), seconds, m/s. Positions are the
agent's geometric centre (not its front bumper).

Precision: world coordinates may be large (UTM northings of 4-5 x 10^6 m), where float32 has a
spacing of 0.25-0.5 m. Give such positions as float64: the store subtracts a float64 offset per
map before it stores float32 positions (see :mod:`mpf_train.data.store`). float32 inputs are
fine for coordinates within ~10^4 m of the origin (about 1 mm spacing).

Unknown speeds: ``speed`` may be NaN where a position is present (speed not measured). It is
only used at a track's first frame (elsewhere velocities are backward differences of
positions); there, an unknown speed leaves the frame's velocity unknown, and the sample
inputs mask that frame (see :func:`mpf_train.data.samples.states_from_track`). A source must
never fill a first-frame speed from later frames (that would leak the future into inputs).

Prediction targets: ``target [A]`` (bool, optional) marks the agents the store makes samples
(and so episodes) for; the others are neighbours only (they still appear in every sample's
neighbour set). ``None``, the default, makes every agent a target (SUMO, trajdata, your files);
Argoverse 2 predicts its focal track by default (:mod:`mpf_train.data.av2_source`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from models.batch import AGENT_TYPES


class DataError(ValueError):
    """Bad input data: the message names the file, field or value that is wrong."""


@dataclass
class RawLanes:
    """A lane map: ``Lr`` lanes (centre polylines in driving direction).

    - ``ids``: ``Lr`` lane names (as in the source map).
    - ``polylines``: ``Lr`` arrays ``[n_i, 2]`` (world metres, ``n_i >= 2``).
    - ``speed_limit [Lr]`` m/s; ``width [Lr]`` m.
    - ``successors``: per lane, indices of the lanes that continue it (through junctions).
    - ``fallbacks``: counts of documented fallbacks applied while building (e.g. a default
      speed limit where the map has none), reported in the statistics table.
    - ``neighbors``: optional ``[Lr, 2]`` int64 indices of each lane's left and right
      neighbour lane (same direction, for lane changes; -1: none), where the map has them
      (Argoverse 2); ``None`` otherwise. Not packed into the store: kept for the sources'
      consumers and checked here.
    """

    ids: list[str]
    polylines: list[np.ndarray]
    speed_limit: np.ndarray
    width: np.ndarray
    successors: list[list[int]]
    fallbacks: dict[str, int] = field(default_factory=dict)
    neighbors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def validate(self, where: str) -> None:
        n = len(self.ids)
        if n == 0:
            raise DataError(f"{where}: the lane map has no drivable lanes")
        for name, arr in (("speed_limit", self.speed_limit), ("width", self.width)):
            if np.shape(arr) != (n,):
                raise DataError(f"{where}: lanes.{name} has shape {np.shape(arr)}, expected ({n},)")
            if not np.all(np.isfinite(arr)) or np.any(np.asarray(arr) <= 0):
                raise DataError(f"{where}: lanes.{name} must be finite and > 0")
        if len(self.polylines) != n or len(self.successors) != n:
            raise DataError(f"{where}: lanes.polylines / successors must have {n} entries")
        for i, p in enumerate(self.polylines):
            p = np.asarray(p)
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
                raise DataError(f"{where}: lane {self.ids[i]!r} polyline must be [n >= 2, 2] finite, got {p.shape}")
        for i, succ in enumerate(self.successors):
            for j in succ:
                if not 0 <= j < n:
                    raise DataError(f"{where}: lane {self.ids[i]!r} has successor index {j} outside [0, {n})")
        if self.neighbors is not None:
            nb = np.asarray(self.neighbors)
            if nb.shape != (n, 2) or np.any((nb < -1) | (nb >= n)):
                raise DataError(f"{where}: lanes.neighbors must be [{n}, 2] lane indices in [-1, {n}), got shape {nb.shape}")


def _check_target(target, A: int, where: str) -> None:
    if target is not None and (np.shape(target) != (A,) or np.asarray(target).dtype != np.bool_):
        raise DataError(f"{where}: target must be a bool array of the {A} agents (or None: every agent), "
                        f"got {np.asarray(target).dtype} {np.shape(target)}")


@dataclass
class RawRecording:
    """One recording: ``A`` agents over ``T`` frames spaced ``dt`` seconds (time-major, dense).

    - ``xy [T, A, 2]`` (float64 for large world coordinates, or float32), ``heading [T, A]``,
      ``speed [T, A]`` (NaN where absent; ``speed`` may also be NaN where unknown).
    - ``agent_ids``: ``A`` names; ``agent_type [A]`` (int8 index into ``AGENT_TYPES``);
      ``extent [A, 2]`` length, width (m).
    - ``map_name``: key of this recording's lane map in the split's maps.
    - ``t0``: time (s) of frame 0 in the source's clock.
    - ``counts``: source-side counters (tracks split at jumps, noise applied, ...).
    - ``target [A]``: optional bool, the agents to predict (see the module doc); ``None``: all.
    """

    name: str
    dt: float
    t0: float
    agent_ids: list[str]
    agent_type: np.ndarray
    extent: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    map_name: str
    counts: dict[str, float] = field(default_factory=dict)
    target: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return self.xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.xy.shape[1]

    def validate(self) -> None:
        where = f"recording {self.name!r}"
        T, A = self.xy.shape[:2] if self.xy.ndim == 3 else (None, None)
        if self.xy.ndim != 3 or self.xy.shape[2] != 2:
            raise DataError(f"{where}: xy must be [T, A, 2], got {self.xy.shape}")
        for name in ("heading", "speed"):
            if getattr(self, name).shape != (T, A):
                raise DataError(f"{where}: {name} must be [{T}, {A}], got {getattr(self, name).shape}")
        if len(self.agent_ids) != A or self.agent_type.shape != (A,) or self.extent.shape != (A, 2):
            raise DataError(f"{where}: agent_ids / agent_type / extent must describe {A} agents")
        if np.any((self.agent_type < 0) | (self.agent_type >= len(AGENT_TYPES))):
            raise DataError(f"{where}: agent_type outside 0..{len(AGENT_TYPES) - 1}")
        if not np.all(np.isfinite(self.extent)) or np.any(self.extent <= 0):
            raise DataError(f"{where}: agent extents must be finite and > 0 (fill a documented default in the source)")
        if not (self.dt > 0):
            raise DataError(f"{where}: dt must be > 0, got {self.dt}")
        _check_target(self.target, A, where)
        for name in ("xy", "heading", "speed"):
            inf = np.isinf(np.asarray(getattr(self, name), dtype=np.float64))
            if inf.any():
                t, a = np.argwhere(inf)[0][:2]
                raise DataError(f"{where}: {name} holds {int(inf.sum())} infinite values (the first at frame {t}, agent "
                                f"{self.agent_ids[a]!r}); NaN marks an absent agent, inf is not a value")
        present = np.isfinite(self.xy).all(-1)
        if np.any(present != np.isfinite(self.heading)):
            raise DataError(f"{where}: heading is missing where a position is present (or vice versa)")

    def steps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The present agent-steps, sorted by agent, then frame: ``frame [n]``, ``agent [n]``
        (int64), ``xy [n, 2]`` (float64), ``heading [n]``, ``speed [n]`` (float32, NaN = unknown)."""
        present = np.isfinite(self.xy).all(-1) & np.isfinite(self.heading)
        a, t = np.nonzero(present.T)
        return (t.astype(np.int64), a.astype(np.int64), np.asarray(self.xy[t, a], dtype=np.float64),
                np.asarray(self.heading[t, a], dtype=np.float32), np.asarray(self.speed[t, a], dtype=np.float32))


@dataclass
class SparseRecording:
    """A recording as one row per present agent-step (memory linear in the agent-steps).

    Same metadata as :class:`RawRecording` (``name, dt, t0, agent_ids, agent_type [A],
    extent [A, 2], map_name, counts``) plus ``num_frames`` T and, per agent-step,
    ``frame [n]`` (0..T-1), ``agent [n]`` (0..A-1), ``xy [n, 2]`` (float64 or float32 world
    metres), ``heading [n]`` (rad), ``speed [n]`` (m/s, NaN where unknown). Each
    ``(agent, frame)`` appears at most once; rows may come in any order. ``target [A]``: as for
    :class:`RawRecording`.
    """

    name: str
    dt: float
    t0: float
    agent_ids: list[str]
    agent_type: np.ndarray
    extent: np.ndarray
    num_frames: int
    frame: np.ndarray
    agent: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    map_name: str
    counts: dict[str, float] = field(default_factory=dict)
    target: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    def validate(self) -> None:
        where = f"recording {self.name!r}"
        n, A = len(self.frame), len(self.agent_ids)
        if self.xy.shape != (n, 2) or self.heading.shape != (n,) or self.speed.shape != (n,) or self.agent.shape != (n,):
            raise DataError(f"{where}: frame / agent / xy / heading / speed must describe {n} agent-steps")
        if self.agent_type.shape != (A,) or self.extent.shape != (A, 2):
            raise DataError(f"{where}: agent_type / extent must describe {A} agents")
        if np.any((self.agent_type < 0) | (self.agent_type >= len(AGENT_TYPES))):
            raise DataError(f"{where}: agent_type outside 0..{len(AGENT_TYPES) - 1}")
        if not np.all(np.isfinite(self.extent)) or np.any(self.extent <= 0):
            raise DataError(f"{where}: agent extents must be finite and > 0 (fill a documented default in the source)")
        if not (self.dt > 0):
            raise DataError(f"{where}: dt must be > 0, got {self.dt}")
        _check_target(self.target, A, where)
        if n and (self.frame.min() < 0 or self.frame.max() >= self.num_frames or self.agent.min() < 0 or self.agent.max() >= A):
            raise DataError(f"{where}: agent-step frame / agent index outside [0, {self.num_frames}) / [0, {A})")
        if not (np.isfinite(self.xy).all() and np.isfinite(self.heading).all()):
            raise DataError(f"{where}: agent-steps must have finite positions and headings")
        if np.isinf(self.speed).any():
            raise DataError(f"{where}: speed holds infinite values (NaN marks an unknown speed)")
        key = self.agent.astype(np.int64) * max(self.num_frames, 1) + self.frame
        if len(np.unique(key)) != n:
            raise DataError(f"{where}: an (agent, frame) appears twice among the agent-steps")

    def dense(self) -> RawRecording:
        """The same recording as a dense :class:`RawRecording` (``T x A`` memory: small ones only)."""
        T, A = self.num_frames, self.num_agents
        xy = np.full((T, A, 2), np.nan, dtype=self.xy.dtype)
        heading = np.full((T, A), np.nan, dtype=np.float32)
        speed = np.full((T, A), np.nan, dtype=np.float32)
        xy[self.frame, self.agent] = self.xy
        heading[self.frame, self.agent] = self.heading
        speed[self.frame, self.agent] = self.speed
        return RawRecording(self.name, self.dt, self.t0, list(self.agent_ids), self.agent_type, self.extent, xy, heading,
                            speed, self.map_name, dict(self.counts), self.target)

    def steps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`RawRecording.steps`."""
        order = np.lexsort((self.frame, self.agent))
        return (self.frame[order].astype(np.int64), self.agent[order].astype(np.int64),
                np.asarray(self.xy[order], dtype=np.float64), np.asarray(self.heading[order], dtype=np.float32),
                np.asarray(self.speed[order], dtype=np.float32))


@dataclass
class SplitData:
    recordings: list[RawRecording | SparseRecording]
    maps: dict[str, RawLanes]


class Source(Protocol):
    """A data source. ``describe()`` returns the plain-data config that identifies its output
    (the store's cache key is derived from it); ``build()`` returns ``{split: SplitData}``."""

    def describe(self) -> dict: ...

    def build(self) -> dict[str, SplitData]: ...
