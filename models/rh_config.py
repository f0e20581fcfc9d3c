"""The settings of :class:`models.rh_predictor.RHPredictor` beyond its rule hierarchy, in seven
groups, by the step of the predictor's pipeline (its module doc) that reads them.

===============  ======================================================  ========================
group            fields                                                  used by
===============  ======================================================  ========================
``route``        route hypotheses, how far the route is followed and     ``plan``: the
                 resampled, the lane choice's reach and score            :class:`LaneRouter`
``tree``         stages, children per node, the candidate terminals,     ``plan``: the
                 the sibling deduplication (:class:`RHTreeConfig`)       :class:`SplineTree`
``feasibility``  the bounds of the tree's feasibility filter             the tree
``importance``   the fixed prior of the tree's candidate terminals       the tree (children), the
                                                                         ``"tree"`` branch prior
``reward``       the step of the reward (exact or smooth), the STL       ``branch_distribution``,
                 min / max of the rules                                  ``distribution_from_raw``
``boltzmann``    the temperature, the branch prior and its share, the    ``distribution_from_raw``
                 Gumbel-softmax temperature                              (``branch_logits``),
                                                                         ``sample_branches``
``density``      the spread of the Gaussian around each branch           ``branch_density``,
                                                                         ``log_prob``
===============  ======================================================  ========================

``tree``, ``feasibility`` and ``importance`` are the groups of :class:`SplineTree`
(:mod:`models.spline_tree_config`), passed on to it; the RH predictor's ``tree`` differs from
the tree's own defaults in its lane accelerations (:class:`RHTreeConfig`). The rule hierarchy
stays the plain argument ``hierarchy`` (the config group ``rules@model.rh.hierarchy``).

In the Hydra config each group is a node with its own ``_target_`` (``configs/predictor/rh.yaml``:
``model.rh.boltzmann.temperature``); an unknown key in a group is an error naming it, and a
former flat name (``model.rh.temperature``) is named with its new place (:data:`MOVED_KEYS`).
:func:`groups_from_flat` turns the former flat keyword arguments into the groups
(:meth:`models.rh_predictor.RHPredictor.from_flat`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence, Union

from models import config_groups
from models.config_groups import moved_keys
from models.spline_tree_config import FeasibilityConfig, ImportanceConfig, TreeConfig


@dataclass(frozen=True)
class RouteConfig:
    """The lane choice and the route hypotheses (:class:`models.lane_route.LaneRouter`).

    Attributes:
        num_lane_hypotheses: route hypotheses planned along: 1 the paper's single route, more
            also follow the other branches at forks ahead (successors by heading continuity).
        depth: lane segments followed from the chosen one.
        num_points: points each route is resampled to.
        back: length of route kept behind the agent (m).
        lane_max_distance: lanes farther than this from the agent are out of reach (m); an
            agent with no lane in reach gets the lane-free tree.
        lane_max_heading: lanes misoriented by more than this are out of reach (rad).
        lane_heading_weight: ``w`` of the lane choice's score ``distance + w |heading
            difference|`` (m/rad).
    """

    num_lane_hypotheses: int = 2
    depth: int = 6
    num_points: int = 32
    back: float = 5.0
    lane_max_distance: float = 4.0
    lane_max_heading: float = 0.8
    lane_heading_weight: float = 2.0


@dataclass(frozen=True)
class RHTreeConfig(TreeConfig):
    """The RH predictor's tree: :class:`models.spline_tree_config.TreeConfig` (its fields are
    documented there: ``num_stages``, ``max_children``, ``lane_changes``, ``grid_offsets``,
    ``grid_accels``, ``grid_heading_changes``, ``brake_decel``, ``dedup_tolerance``) with other
    lane accelerations.

    Attributes:
        lane_accels: accelerations of the lane terminals (m/s^2), from -3 to 2: chosen on the
            training split by the objective the branch prior is fitted for (the figures in
            ``configs/predictor/rh.yaml``; real traffic brakes harder than 1 m/s^2 at
            junctions); the tree's own default runs from -1 to 1.
    """

    lane_accels: Sequence[float] = (-3.0, -1.5, -0.5, 0.0, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class RewardConfig:
    """How the rules' robustness becomes the reward of eq. (1).

    Attributes:
        smooth: always use the smooth step ``(tanh(k rho) + 1) / 2`` in the reward (for
            gradients through the step).
        train_smooth: use the smooth step whenever the module is in training mode (the hard
            step gives the rule scales a gradient only through the tie-break term), the exact
            one in evaluation.
        stl_approx: the min / max of the STL ``Always``: ``"true"`` (exact), ``"logsumexp"`` or
            ``"softmax"``.
        stl_temperature: temperature of those approximations.
    """

    smooth: bool = False
    train_smooth: bool = True
    stl_approx: str = "true"
    stl_temperature: float = 0.1


@dataclass(frozen=True)
class BoltzmannConfig:
    """The Boltzmann distribution over the branches, ``p = softmax(R' / zeta)`` with ``R' = R +
    lambda (2 I - 1 - mean rho)`` (:func:`models.rh_predictor.branch_logits`), and its samples.

    Attributes:
        temperature: ``zeta > 0``. The default 0.326 is the fit with the fitted branch prior
            (record ``docs/calibration/rh_branch_prior.json``).
        learn_temperature: ``zeta`` is a parameter (``log_zeta``), else a buffer.
        importance_weight: the prior share ``lambda`` in ``[0, 1]`` (clamped; a parameter): the
            branch prior ``I`` in ``[0, 1]`` takes that share of the reward's bounded tail (the
            mean robustness keeps ``1 - lambda``), worth up to ``2 lambda / zeta`` nats among
            branches of equal rank and never enough to reorder two ranks (0: the paper's
            ``softmax(R / zeta)``). The default 1.0 is the bound, where the maximum-likelihood
            fit with the tree's prior ended (record ``docs/calibration/rh_boltzmann.json``).
        branch_prior: what ``I`` is: ``"fitted"`` (:class:`models.branch_prior.BranchPrior`
            with the shipped weights :data:`models.branch_prior.FITTED`, for 2 stages), a
            mapping of weights (see :class:`BranchPrior`), or ``"tree"`` (the tree's
            importance, normalised).
        gumbel_temperature: temperature of the differentiable (straight-through Gumbel-softmax)
            sample.
    """

    temperature: float = 0.326
    learn_temperature: bool = True
    importance_weight: float = 1.0
    branch_prior: Optional[Union[str, Mapping]] = "fitted"
    gumbel_temperature: float = 1.0


@dataclass(frozen=True)
class DensityConfig:
    """The density over future positions: an isotropic Gaussian around each branch, ``sigma_k
    = sigma + sigma_rate * k * dt`` at step ``k`` (0-based).

    Attributes:
        sigma: the spread at the first step (m, > 0).
        sigma_rate: its growth with the lead time (m/s, > 0). The defaults 0.175 m and 0.798
            m/s are the maximum-likelihood fit over the 4 s horizon on 4,096 SUMO Cologne
            training samples (record ``docs/calibration/rh_density_sigma.json``).
        learn_sigma: both are parameters (``log_density_sigma``, ``log_density_sigma_rate``),
            else buffers.
    """

    sigma: float = 0.175
    sigma_rate: float = 0.798
    learn_sigma: bool = True


#: the groups, by the name of the :class:`models.rh_predictor.RHPredictor` argument taking them
GROUPS: dict[str, type] = {
    "route": RouteConfig,
    "tree": RHTreeConfig,
    "feasibility": FeasibilityConfig,
    "importance": ImportanceConfig,
    "reward": RewardConfig,
    "boltzmann": BoltzmannConfig,
    "density": DensityConfig,
}

#: the former flat keyword arguments (and config keys) -> their place in the groups
MOVED_KEYS: dict[str, str] = moved_keys(GROUPS, renamed={
    "route_depth": "route.depth", "route_points": "route.num_points", "route_back": "route.back",
    "smooth_reward": "reward.smooth", "train_smooth_reward": "reward.train_smooth",
    "density_sigma": "density.sigma", "density_sigma_rate": "density.sigma_rate",
    "learn_density_sigma": "density.learn_sigma",
})


def as_group(value: Any, name: str) -> Any:
    """The group ``name`` (a key of :data:`GROUPS`) from ``value``: ``None`` (the defaults),
    an instance of its class, or a mapping of its fields (an unknown key is a ``TypeError``
    naming it, and where it is a former flat name, its new place)."""
    return config_groups.as_group(value, name, GROUPS, "RHPredictor", MOVED_KEYS)


def groups_from_flat(**flat: Any) -> dict[str, Any]:
    """The keyword arguments of :class:`models.rh_predictor.RHPredictor` (its groups, and
    ``hierarchy``) from the former flat ones (``temperature=0.5`` ->
    ``boltzmann=BoltzmannConfig(temperature=0.5)``); an unknown name is a ``TypeError`` naming it."""
    if unknown := [k for k in flat if k not in MOVED_KEYS and k != "hierarchy"]:
        key = unknown[0]
        raise TypeError(f"RHPredictor: unknown setting {key!r}: " + config_groups.hint(key, set(MOVED_KEYS) | {"hierarchy"}, {}))
    return config_groups.groups_from_flat(flat, GROUPS, MOVED_KEYS)


__all__ = ["RouteConfig", "RHTreeConfig", "TreeConfig", "FeasibilityConfig", "ImportanceConfig", "RewardConfig",
           "BoltzmannConfig", "DensityConfig", "GROUPS", "MOVED_KEYS", "as_group", "groups_from_flat"]
