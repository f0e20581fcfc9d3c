"""What a data source hands to the store: raw world-frame tracks and lane maps.

Every source (SUMO, trajdata, user files) produces, per split, a list of
:class:`RawRecording` (dense time-major tracks) and the :class:`RawLanes` maps they refer to
by name. The store (:mod:`mpf_train.data.store`) turns these into memory-mapped arrays.

Units: metres, radians (counter-clockwise from world +x), seconds, m/s. Positions are the
agent's geometric centre (not its front bumper).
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
    """

    ids: list[str]
    polylines: list[np.ndarray]
    speed_limit: np.ndarray
    width: np.ndarray
    successors: list[list[int]]
    fallbacks: dict[str, int] = field(default_factory=dict)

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


@dataclass
class RawRecording:
    """One recording: ``A`` agents over ``T`` frames spaced ``dt`` seconds (time-major, dense).

    - ``xy [T, A, 2]``, ``heading [T, A]``, ``speed [T, A]`` (float32, NaN where absent).
    - ``agent_ids``: ``A`` names; ``agent_type [A]`` (int8 index into ``AGENT_TYPES``);
      ``extent [A, 2]`` length, width (m).
    - ``map_name``: key of this recording's lane map in the split's maps.
    - ``t0``: time (s) of frame 0 in the source's clock.
    - ``counts``: source-side counters (tracks split at jumps, noise applied, ...).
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
    counts: dict[str, int] = field(default_factory=dict)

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
        for name in ("xy", "heading", "speed"):
            inf = np.isinf(np.asarray(getattr(self, name), dtype=np.float64))
            if inf.any():
                t, a = np.argwhere(inf)[0][:2]
                raise DataError(f"{where}: {name} holds {int(inf.sum())} infinite values (the first at frame {t}, agent "
                                f"{self.agent_ids[a]!r}); NaN marks an absent agent, inf is not a value")
        present = np.isfinite(self.xy).all(-1)
        if np.any(present != np.isfinite(self.heading)):
            raise DataError(f"{where}: heading is missing where a position is present (or vice versa)")


@dataclass
class SplitData:
    recordings: list[RawRecording]
    maps: dict[str, RawLanes]


class Source(Protocol):
    """A data source. ``describe()`` returns the plain-data config that identifies its output
    (the store's cache key is derived from it); ``build()`` returns ``{split: SplitData}``."""

    def describe(self) -> dict: ...

    def build(self) -> dict[str, SplitData]: ...
