"""The settings of :class:`models.spline_tree.SplineTree`, in three groups.

===============  =====================================================  ========================
group            fields                                                 used by
===============  =====================================================  ========================
``tree``         stages, children per node, the candidate terminals     ``grow`` (the stages),
                 (lane accelerations and lane changes, the body-frame   ``_candidates``,
                 grid, the hard brake), the sibling deduplication       ``_terminals``,
                                                                        ``_duplicates``
``feasibility``  the bounds every segment sample must satisfy (speed,   ``_feasible_segments``,
                 heading, accelerations, yaw rate, curvature)           ``feasible``
``importance``   the fixed prior of each candidate terminal: the        ``_stage`` (which
                 penalties of the lane and grid terminals, the brake's  candidates become
                 prior                                                  children), the leaves'
                                                                        ``importance``
===============  =====================================================  ========================

The defaults are the tree's own (its module doc describes every candidate and check); the RH
predictor's tree differs in its lane accelerations (:class:`models.rh_config.RHTreeConfig`). In
the Hydra config the groups are nodes of the RH predictor (``model.rh.tree.max_children``,
``model.rh.feasibility.v_max``, ``model.rh.importance.brake_prior``: :mod:`models.rh_config`).
:func:`groups_from_flat` turns the former flat keyword arguments into the groups
(:meth:`models.spline_tree.SplineTree.from_flat`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence, Union

from models import config_groups
from models.config_groups import moved_keys


@dataclass(frozen=True)
class TreeConfig:
    """The tree's shape and each node's candidate terminals.

    Attributes:
        num_stages: levels of the tree; the horizon's steps are split as evenly as possible
            between them (earlier stages take the remainder).
        max_children: children per node, one int for every stage or one per stage; the tree
            has their product of leaves per agent.
        lane_accels: accelerations of the lane terminals (m/s^2): each ends at the arc length
            that acceleration reaches from the node's projection onto the route.
        lane_changes: the lanes of the lane terminals: -1 the neighbouring lane on the right, 0
            the followed one, 1 the one on the left (each combined with every lane acceleration).
        grid_offsets: lateral offsets of the body-frame grid terminals (m).
        grid_accels: accelerations of the grid terminals (m/s^2).
        grid_heading_changes: heading changes of the grid terminals (rad); the all-zero grid
            combination is left out (it is the constant-speed terminal).
        brake_decel: deceleration of the hard-brake terminal (m/s^2, negative; reduced so that
            the speed stops at 0 within the stage).
        dedup_tolerance: siblings whose segments coincide within this distance (m) at their
            middle and end samples are kept once (the more important one); 0 keeps every one.
    """

    num_stages: int = 2
    max_children: Union[int, Sequence[int]] = 10
    lane_accels: Sequence[float] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    lane_changes: Sequence[int] = (-1, 0, 1)
    grid_offsets: Sequence[float] = (-1.5, 0.0, 1.5)
    grid_accels: Sequence[float] = (-1.0, 0.0, 1.0)
    grid_heading_changes: Sequence[float] = (-0.3, 0.0, 0.3)
    brake_decel: float = -6.0
    dedup_tolerance: float = 0.2


@dataclass(frozen=True)
class FeasibilityConfig:
    """The feasibility filter: a segment is feasible when every sample (and its start, for the
    derivatives) lies within these bounds.

    Attributes:
        v_min, v_max: speed range (m/s).
        max_heading: largest ``|heading|`` in the agent frame (rad; default 0.75 pi).
        a_min, a_max: longitudinal acceleration range (m/s^2).
        max_yaw_rate: largest ``|yaw rate|`` (rad/s).
        max_lateral_accel: largest lateral acceleration ``v^2 |curvature|`` (m/s^2).
        max_curvature: largest ``|curvature|`` (1/m).
    """

    v_min: float = -2.0
    v_max: float = 30.0
    max_heading: float = 0.75 * math.pi
    a_min: float = -6.0
    a_max: float = 4.0
    max_yaw_rate: float = 8.0
    max_lateral_accel: float = 10.0
    max_curvature: float = 0.25


@dataclass(frozen=True)
class ImportanceConfig:
    """The fixed prior (importance score) of each candidate terminal: the constant-speed
    terminal has 3, lane terminals ``2 - accel_penalty |a| - lane_change_penalty |lane
    change|``, grid terminals ``1 - accel_penalty |a| - offset_penalty |offset| -
    heading_penalty |heading change|``, the hard brake ``brake_prior``; a leaf's importance is
    the sum over its terminals.

    A node's children are its ``max_children`` candidates of the highest scores, the feasible
    ones first (infeasible candidates fill the children of a node with too few feasible ones).

    Attributes:
        accel_penalty: cost per m/s^2 of acceleration (lane and grid terminals).
        offset_penalty: cost per m of lateral offset (grid terminals).
        heading_penalty: cost per rad of heading change (grid terminals).
        lane_change_penalty: cost of ending off the followed lane (lane terminals).
        brake_prior: importance of the hard-brake terminal; 0 makes it an emergency option that
            becomes a child only where fewer than ``max_children`` nominal candidates are feasible.
    """

    accel_penalty: float = 0.3
    offset_penalty: float = 0.4
    heading_penalty: float = 2.0
    lane_change_penalty: float = 0.8
    brake_prior: float = 0.0


#: the groups, by the name of the :class:`models.spline_tree.SplineTree` argument taking them
GROUPS: dict[str, type] = {
    "tree": TreeConfig,
    "feasibility": FeasibilityConfig,
    "importance": ImportanceConfig,
}

#: the former flat keyword arguments -> their place in the groups
MOVED_KEYS: dict[str, str] = moved_keys(GROUPS)


def as_group(value: Any, name: str) -> Any:
    """The group ``name`` (a key of :data:`GROUPS`) from ``value``: ``None`` (the defaults),
    an instance of its class, or a mapping of its fields (an unknown key is a ``TypeError``
    naming it, and where it is a former flat name, its new place)."""
    return config_groups.as_group(value, name, GROUPS, "SplineTree", MOVED_KEYS)


def groups_from_flat(**flat: Any) -> dict[str, Any]:
    """The keyword arguments of :class:`models.spline_tree.SplineTree` (its groups) from the
    former flat ones (``max_children=6`` -> ``tree=TreeConfig(max_children=6)``); an unknown
    name is a ``TypeError`` naming it."""
    if unknown := [k for k in flat if k not in MOVED_KEYS]:
        key = unknown[0]
        raise TypeError(f"SplineTree: unknown setting {key!r}: " + config_groups.hint(key, set(MOVED_KEYS), {}))
    return config_groups.groups_from_flat(flat, GROUPS, MOVED_KEYS)


__all__ = ["TreeConfig", "FeasibilityConfig", "ImportanceConfig", "GROUPS", "MOVED_KEYS", "as_group", "groups_from_flat"]
