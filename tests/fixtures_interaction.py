"""A small dataset in trajdata's INTERACTION raw layout, from hand-made tracks on a hand-made
lanelet2 map, for tests of the real trajdata loading path.

Layout written under ``root`` (what trajdata 1.4.0's INTERACTION loader reads):

- ``<split>/<NAME>_<split>.csv`` with columns ``case_id, track_id, frame_id, timestamp_ms,
  agent_type, x, y, vx, vy, psi_rad, length, width``; ``NAME`` must be one of the loader's
  hard-coded locations (``DR_`` + e.g. ``USA_Intersection_EP0``); every case has exactly 40
  frames (``frame_id`` 1..40, 0.1 s); case ids run 1..N and the file ends with case N;
- ``maps/<NAME>.osm``: lanelet2 XML whose nodes are lat/lon such that lanelet2's
  ``UtmProjector(Origin(0, 0))`` (the loader's projection) maps them back to the local x/y.

The map: a straight road of two lanelets ``A`` (x 0..60 m) and ``B`` (x 60..120 m) along
y = 0, continued by ``C``, a left quarter circle of radius 40 m around (120, 40) ending at
(160, 40) heading +y. Lane width 3.5 m. Successors: A -> B -> C.

Tracks (per case, case k shifts starts by 3 (k - 1) m): car 1 drives A/B at 8 m/s, car 2 drives
the curve C at 6 m/s, car 3 enters at frame 13 on A at 10 m/s, and one pedestrian walks beside
the road at 1.2 m/s. :func:`write_interaction_fixture` returns the ground truth.

Needs ``lanelet2`` (installed with the trajdata extra) for the lat/lon projection.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

NAME = "DR_USA_Intersection_EP0"
FRAMES = 40
DT = 0.1
LANE_WIDTH = 3.5
CURVE_CENTRE = (120.0, 40.0)
CURVE_RADIUS = 40.0
LANELET_IDS = {"A": 3001, "B": 3002, "C": 3003}


@dataclass
class FixtureTruth:
    """What was written. ``tracks[scene][agent] [FRAMES, 4]`` x, y, heading, speed per 0.1 s
    frame (NaN where absent), with trajdata's scene / agent names
    (``<NAME>_<split>_<case - 1>``, ``<case - 1>_<track_id>``); ``types`` and ``extents`` per
    agent; ``centrelines[lanelet id]`` dense true centre curves ``[n, 2]``; ``successors``."""

    root: Path
    tracks: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    extents: dict[str, tuple[float, float]] = field(default_factory=dict)
    centrelines: dict[str, np.ndarray] = field(default_factory=dict)
    successors: dict[str, list[str]] = field(default_factory=dict)


def _straight(x0: float, x1: float, offset: float, n: int) -> np.ndarray:
    x = np.linspace(x0, x1, n)
    return np.stack([x, np.full(n, offset)], -1)


def _arc(radius: float, n: int) -> np.ndarray:
    """Quarter circle from angle -pi/2 (point (120, 0)) to 0 (point (160, 40)), CCW."""
    a = np.linspace(-math.pi / 2, 0.0, n)
    return np.stack([CURVE_CENTRE[0] + radius * np.cos(a), CURVE_CENTRE[1] + radius * np.sin(a)], -1)


def lane_bounds() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{lanelet: (left bound, right bound, dense true centreline)}`` in local metres."""
    w = LANE_WIDTH / 2
    return {
        "A": (_straight(0, 60, w, 7), _straight(0, 60, -w, 7), _straight(0, 60, 0, 601)),
        "B": (_straight(60, 120, w, 7), _straight(60, 120, -w, 7), _straight(60, 120, 0, 601)),
        # left of the driving direction on a left turn is the inner circle
        "C": (_arc(CURVE_RADIUS - w, 25), _arc(CURVE_RADIUS + w, 25), _arc(CURVE_RADIUS, 2001)),
    }


def _pose_on_path(s: np.ndarray, lane: str) -> tuple[np.ndarray, np.ndarray]:
    """Position ``[n, 2]`` and heading ``[n]`` at arc length ``s`` along the road centre: the
    straight (lanelets A, B, starting at x = 0) or the curve (lanelet C, starting at its start)."""
    if lane == "straight":
        return np.stack([s, np.zeros_like(s)], -1), np.zeros_like(s)
    a = -math.pi / 2 + s / CURVE_RADIUS
    xy = np.stack([CURVE_CENTRE[0] + CURVE_RADIUS * np.cos(a), CURVE_CENTRE[1] + CURVE_RADIUS * np.sin(a)], -1)
    return xy, a + math.pi / 2


def write_osm(path: Path) -> dict[str, np.ndarray]:
    """Write the lanelet2 map; return the true centrelines by lanelet id."""
    from lanelet2.core import BasicPoint3d
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    projector = UtmProjector(Origin(0.0, 0.0))
    bounds = lane_bounds()
    node_ids: dict[tuple[float, float], int] = {}
    nodes: list[str] = []

    def node(p: np.ndarray) -> int:
        key = (round(float(p[0]), 6), round(float(p[1]), 6))
        if key not in node_ids:  # shared end points join consecutive lanelets
            node_ids[key] = 1000 + len(node_ids)
            g = projector.reverse(BasicPoint3d(key[0], key[1], 0.0))
            nodes.append(f'  <node id="{node_ids[key]}" visible="true" version="1" lat="{g.lat!r}" lon="{g.lon!r}"/>')
        return node_ids[key]

    ways: list[str] = []
    relations: list[str] = []
    for k, (name, (left, right, _)) in enumerate(bounds.items()):
        way_ids = []
        for side, pts, subtype in (("left", left, "solid"), ("right", right, "solid")):
            wid = 2000 + 2 * k + (side == "right")
            refs = "".join(f'\n    <nd ref="{node(p)}"/>' for p in pts)
            ways.append(
                f'  <way id="{wid}" visible="true" version="1">{refs}\n'
                f'    <tag k="type" v="line_thin"/>\n    <tag k="subtype" v={quoteattr(subtype)}/>\n  </way>'
            )
            way_ids.append(wid)
        relations.append(
            f'  <relation id="{LANELET_IDS[name]}" visible="true" version="1">\n'
            f'    <member type="way" role="left" ref="{way_ids[0]}"/>\n'
            f'    <member type="way" role="right" ref="{way_ids[1]}"/>\n'
            '    <tag k="type" v="lanelet"/>\n    <tag k="subtype" v="road"/>\n'
            '    <tag k="location" v="urban"/>\n    <tag k="one_way" v="yes"/>\n  </relation>'
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6" generator="mpf-tests">\n'
        + "\n".join(nodes + ways + relations)
        + "\n</osm>\n"
    )
    return {str(LANELET_IDS[n]): c for n, (_, _, c) in bounds.items()}


def case_agents(case: int) -> list[dict]:
    """The agents of one case: dicts with track_id, type, length, width, frames [first, last]
    (0-based), path ("straight" / "curve" / "sidewalk"), s0 (m), v (m/s)."""
    shift = 3.0 * (case - 1)
    return [
        dict(track_id=1, agent_type="car", length=4.5, width=1.8, frames=(0, FRAMES - 1), path="straight", s0=5.0 + shift, v=8.0),
        dict(track_id=2, agent_type="car", length=5.0, width=2.0, frames=(0, FRAMES - 1), path="curve", s0=2.0 + shift, v=6.0),
        dict(track_id=3, agent_type="car", length=4.2, width=1.7, frames=(12, FRAMES - 1), path="straight", s0=1.0 + shift, v=10.0),
        dict(track_id=4, agent_type="pedestrian/bicycle", length=math.nan, width=math.nan, frames=(0, FRAMES - 1), path="sidewalk", s0=30.0 + shift, v=1.2),
    ]


def write_interaction_fixture(root: str | Path, splits: tuple[str, ...] = ("train", "val"), num_cases: int = 2) -> FixtureTruth:
    """Write the fixture under ``root`` (see module doc) and return what was written."""
    root = Path(root)
    truth = FixtureTruth(root=root)
    truth.centrelines = write_osm(root / "maps" / f"{NAME}.osm")
    ids = {n: str(i) for n, i in LANELET_IDS.items()}
    truth.successors = {ids["A"]: [ids["B"]], ids["B"]: [ids["C"]], ids["C"]: []}
    header = "case_id,track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
    for split in splits:
        lines = [header]
        for case in range(1, num_cases + 1):
            scene = f"{NAME}_{split}_{case - 1}"
            truth.tracks[scene] = {}
            for ag in case_agents(case):
                f0, f1 = ag["frames"]
                frames = np.arange(f0, f1 + 1)
                s = ag["s0"] + ag["v"] * (frames - f0) * DT
                if ag["path"] == "sidewalk":
                    xy = np.stack([s, np.full_like(s, -6.0)], -1)
                    h = np.zeros_like(s)
                else:
                    xy, h = _pose_on_path(s, ag["path"])
                vx, vy = ag["v"] * np.cos(h), ag["v"] * np.sin(h)
                arr = np.full((FRAMES, 4), np.nan)
                arr[frames] = np.stack([xy[:, 0], xy[:, 1], h, np.full_like(s, ag["v"])], -1)
                agent = f"{case - 1}_{ag['track_id']}"
                truth.tracks[scene][agent] = arr
                truth.types[agent] = ag["agent_type"]
                truth.extents[agent] = (ag["length"], ag["width"])
                for i, fr in enumerate(frames):
                    length = "" if math.isnan(ag["length"]) else f"{ag['length']:.3f}"
                    width = "" if math.isnan(ag["width"]) else f"{ag['width']:.3f}"
                    lines.append(
                        f"{case},{ag['track_id']},{fr + 1},{(fr + 1) * 100},{ag['agent_type']},"
                        f"{xy[i, 0]:.6f},{xy[i, 1]:.6f},{vx[i]:.6f},{vy[i]:.6f},{h[i]:.6f},{length},{width}"
                    )
        # the loader reads the number of cases from the last line: keep rows ordered by case
        (root / split).mkdir(parents=True, exist_ok=True)
        (root / split / f"{NAME}_{split}.csv").write_text("\n".join(lines) + "\n")
    return truth


if __name__ == "__main__":
    import sys

    out = write_interaction_fixture(sys.argv[1] if len(sys.argv) > 1 else "interaction_fixture")
    print(f"wrote {out.root}: {sum(len(v) for v in out.tracks.values())} tracks in {len(out.tracks)} scenes")
