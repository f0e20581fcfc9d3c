"""The rule-hierarchy (RH) predictor (paper Section 3.2).

Pipeline per batch of agents (everything batched, in the agent frame, on the batch's device):

1. lane choice and route (:class:`models.lane_route.LaneRouter`): the nearest lane segment by
   distance and orientation, extended through its successors to cover the horizon;
   ``num_lane_hypotheses > 1`` also plans along the other branches at forks ahead;
2. a spline trajectory tree (:class:`models.spline_tree.SplineTree`) from the agent's current
   state, ``K`` leaves with a validity mask; agents with no lane in reach get a lane-free tree
   (grid and fixed terminals only) and their lane rules are dropped;
3. the rule hierarchy's robustness ``[B, K, n]`` and rank-preserving reward ``R [B, K]`` of each
   branch, with the other agents at constant velocity;
4. the Boltzmann distribution over the valid branches, ``p = softmax(R' / zeta)`` with a prior
   ``I`` in ``[0, 1]`` (by default the fitted :class:`models.branch_prior.BranchPrior`) in the
   reward's bounded tail (:func:`branch_logits`: ``R' = R + lambda (2 I - 1 - mean rho)``,
   ``lambda = importance_weight`` in ``[0, 1]``), so the prior orders branches of equal rank and
   never reorders two of different rank (``importance_weight = 0``: the paper's
   ``softmax(R / zeta)``), and ``N`` i.i.d. samples (plain, or straight-through Gumbel-softmax
   when ``differentiable=True``).
5. a density over future positions for ``log_prob``: the Boltzmann distribution is an explicit
   mixture over the branches, smoothed by an isotropic Gaussian around each branch whose
   spread grows with the lead time (``density_sigma`` + ``density_sigma_rate`` x time, m,
   learnable), ``log p(y) = logsumexp_k(log p_k + sum_t log N(y_t; branch_kt, sigma_t^2 I))``.
   The samples stay exact branches (the planner's output).

Why the paper's design predicted hard brakes on real traffic (SUMO Cologne, and fixed here by
defaults of the tree and of ``configs/rules/default.yaml``): (a) the mean-robustness term of eq. (1)
rewarded margin without bound, and the speed-limit margin ``limit - speed`` is largest standing
still; (b) the hard-brake terminal had the second-highest importance, so every node had a
brake child, and every non-accelerating child of a stopped node repeated the same standstill
(about 7 copies of the top branch per tree, each with its own Boltzmann weight); (c) followers
at constant velocity and a zero speed-limit tolerance ranked many real trajectories below
braking ones.

``zeta`` and the rule scales are parameters (``log_zeta``, each rule's ``log_scale``): the path
from them to ``log_probs`` is differentiable.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from models.batch import AgentBatch, Prediction
from models.branch_prior import FITTED, BranchPrior
from models.density import TrajectoryMixture, isotropic_cov
from models.lane_route import LaneRouter, Route
from models.rh_config import (
    MOVED_KEYS, BoltzmannConfig, DensityConfig, FeasibilityConfig, ImportanceConfig, RewardConfig, RHTreeConfig,
    RouteConfig, as_group, groups_from_flat,
)
from models.spline_tree import FIXED_CONSTANT, SplineTree, TrajectoryTree
from rules.hierarchy import RuleHierarchy
from rules.traffic import RuleContext, TrajectorySignals


@dataclass
class BranchDistribution:
    """The RH predictor's distribution over the ``K`` tree branches of each agent.

    - ``trajectories [B, K, T, 3]`` x, y (m), heading (rad); ``speeds [B, K, T]`` (m/s).
    - ``log_probs [B, K]`` (``-inf`` on invalid branches), ``valid [B, K]``.
    - ``rewards [B, K]``, ``robustness [B, K, n]`` (squashed, rule order of ``rule_names``),
      ``rule_mask [B, n]`` rules in force (lane rules are dropped for lane-free agents).
    - ``lane_free [B]`` no lane in reach; ``no_feasible [B]`` no feasible branch (the
      constant-speed branch is then used alone); ``off_map [B]`` the followed route (hypothesis
      0) runs off the end of the map within the horizon's reach (continued straight there).
    - ``route`` the followed lane hypotheses; ``tree`` the raw tree; ``dt`` the step (s).
    """

    trajectories: Tensor
    speeds: Tensor
    log_probs: Tensor
    valid: Tensor
    rewards: Tensor
    robustness: Tensor
    rule_mask: Tensor
    lane_free: Tensor
    no_feasible: Tensor
    off_map: Tensor
    rule_names: list[str]
    route: Route
    tree: TrajectoryTree
    dt: float = 0.5

    @property
    def probs(self) -> Tensor:
        return self.log_probs.exp()


def _as_hierarchy(hierarchy) -> RuleHierarchy:
    if hierarchy is None:
        return RuleHierarchy.default()
    if isinstance(hierarchy, RuleHierarchy):
        return hierarchy
    if isinstance(hierarchy, (str, Path)):
        return RuleHierarchy.from_yaml(hierarchy)
    if isinstance(hierarchy, (Mapping, Sequence)):
        return RuleHierarchy.from_config(hierarchy)
    raise TypeError(f"hierarchy: expected a RuleHierarchy, YAML path, mapping or list, got {type(hierarchy)}")


def branch_logits(hierarchy: RuleHierarchy, robustness: Tensor, rewards: Tensor, rule_mask: Tensor | None,
                  importance: Tensor, usable: Tensor, zeta: Tensor, prior_share: Tensor | float) -> Tensor:
    """The Boltzmann logits of the branches (shared by :class:`RHPredictor` and
    :func:`models.rh_calibration.calibrate`): ``(R + lambda (2 I - 1 - mean rho)) / zeta`` on the
    ``usable [B, K]`` branches, ``-inf`` elsewhere.

    ``robustness [B, K, n]`` squashed, ``rewards [B, K]`` eq. (1) on it (``rule_mask`` the
    rules in force, ``[B, 1, n]`` or ``None``), ``importance [B, K]`` the branch prior ``I`` in
    ``[0, 1]`` (:meth:`RHPredictor.prior`: the fitted :class:`models.branch_prior.BranchPrior` or
    :meth:`SplineTree.normalised_importance`), ``zeta`` the temperature and
    ``prior_share`` ``lambda``, clamped to ``[0, 1]``.

    The prior takes the share ``lambda`` of the reward's bounded tail: ``R' = sum_i a^(n-i+1)
    step(rho_i) + (1 - lambda) mean(rho) + lambda (2 I - 1)``. The tail still spans less than 2,
    and eq. (1)'s argument (a rank step is worth at least ``a > 2``) holds unchanged, so the prior
    can never reorder two branches of different rank: it only orders branches of equal rank
    (a plain ``R / zeta + w I`` with the tree prior's range of 0..6 nats let a collision outweigh
    a lane departure). Its strength among equal-rank branches is ``2 lambda / zeta`` nats."""
    lam = torch.as_tensor(prior_share, dtype=rewards.dtype, device=rewards.device).clamp(0.0, 1.0)
    mean_rho = hierarchy.mean_robustness(robustness, rule_mask)
    energy = rewards + lam * (2.0 * importance.to(rewards.dtype) - 1.0 - mean_rho)
    energy = energy / zeta.to(rewards.dtype)
    return torch.where(usable, energy, torch.full_like(energy, -math.inf))


class RHPredictor(nn.Module):
    """Rule-hierarchy predictor with the shared ``sample(batch, num_samples)`` API.

    ``hierarchy``: a :class:`RuleHierarchy`, a YAML path, a config mapping / rule list (see
    :mod:`rules.hierarchy`), or ``None`` for the paper's four rules.

    The other settings come in groups (:mod:`models.rh_config`, each a frozen dataclass with
    every field documented, units m, s, rad; ``None`` takes a group's defaults, a mapping of its
    fields works too), one per step of the pipeline (the module doc): ``route``
    (:class:`RouteConfig`: the route hypotheses and the lane choice of :class:`LaneRouter`),
    ``tree`` (:class:`RHTreeConfig`: stages, children per node, the candidate terminals, the
    sibling deduplication), ``feasibility`` (:class:`FeasibilityConfig`: the tree's feasibility
    filter), ``importance`` (:class:`ImportanceConfig`: the candidates' fixed prior; the brake's
    ``brake_prior`` 0 makes the hard brake an emergency option), the last three passed on to
    :class:`SplineTree`; ``reward`` (:class:`RewardConfig`: the exact or smooth step, the STL
    min / max), ``boltzmann`` (:class:`BoltzmannConfig`: the temperature ``zeta``, the branch
    prior ``I`` and its share ``lambda`` of :func:`branch_logits`, the Gumbel-softmax
    temperature), ``density`` (:class:`DensityConfig`: the spread of the Gaussian around each
    branch in :meth:`density` / :meth:`log_prob`). The defaults are fitted on SUMO Cologne
    training samples where the groups' docs cite a record (``docs/calibration/``). The former
    flat keyword arguments: :meth:`from_flat`.

    The settings the methods read are also plain attributes (``smooth_reward``,
    ``train_smooth_reward``, ``stl_approx``, ``stl_temperature``, ``gumbel_temperature``,
    ``num_lane_hypotheses``); the learnable ones are parameters (``log_zeta``,
    ``importance_weight``, ``log_density_sigma``, ``log_density_sigma_rate``, each rule's
    ``log_scale``, the branch prior's weights), buffers where their ``learn_*`` is false.
    """

    #: the former flat arguments (and config keys) -> their group (the config check names it)
    MOVED_KEYS = MOVED_KEYS

    def __init__(
        self,
        hierarchy: RuleHierarchy | str | Mapping | Sequence | None = None,
        route: RouteConfig | Mapping | None = None,
        tree: RHTreeConfig | Mapping | None = None,
        feasibility: FeasibilityConfig | Mapping | None = None,
        importance: ImportanceConfig | Mapping | None = None,
        reward: RewardConfig | Mapping | None = None,
        boltzmann: BoltzmannConfig | Mapping | None = None,
        density: DensityConfig | Mapping | None = None,
    ):
        super().__init__()
        self.route_config, self.tree_config = as_group(route, "route"), as_group(tree, "tree")
        self.feasibility_config, self.importance_config = as_group(feasibility, "feasibility"), as_group(importance, "importance")
        self.reward_config, self.boltzmann_config = as_group(reward, "reward"), as_group(boltzmann, "boltzmann")
        self.density_config = as_group(density, "density")
        self._check_settings()
        # the parameters and buffers in the order of the former constructor (the same state_dict)
        self._build_density(self.density_config)
        self.hierarchy = _as_hierarchy(hierarchy)
        self._build_temperature(self.boltzmann_config)
        self.router = self._build_router(self.route_config)
        self.tree = SplineTree(tree=self.tree_config, feasibility=self.feasibility_config, importance=self.importance_config)
        self._build_branch_prior(self.boltzmann_config, self.tree_config.num_stages)
        self._set_settings()
        self._register_counters()

    @classmethod
    def from_flat(cls, **flat) -> "RHPredictor":
        """The predictor of the former flat keyword arguments (``RHPredictor.from_flat(temperature=0.5,
        max_children=(6, 5))``; :data:`MOVED_KEYS` says where each went)."""
        return cls(**groups_from_flat(**flat))

    def _check_settings(self) -> None:
        """The temperature and the density's spread are positive."""
        temperature = self.boltzmann_config.temperature
        if temperature <= 0:
            raise ValueError(f"RHPredictor: temperature (zeta, boltzmann.temperature) must be > 0, got {temperature}")
        sigma, rate = self.density_config.sigma, self.density_config.sigma_rate
        if sigma <= 0 or rate <= 0:
            raise ValueError(f"RHPredictor: density_sigma (m, density.sigma) and density_sigma_rate (m/s, "
                             f"density.sigma_rate) must be > 0, got {sigma}, {rate}")

    def _build_density(self, density: DensityConfig) -> None:
        """``log_density_sigma`` and ``log_density_sigma_rate``: parameters, or buffers unless
        ``learn_sigma``."""
        log_sigma = torch.tensor(math.log(density.sigma))
        log_rate = torch.tensor(math.log(density.sigma_rate))
        if density.learn_sigma:
            self.log_density_sigma = nn.Parameter(log_sigma)
            self.log_density_sigma_rate = nn.Parameter(log_rate)
        else:
            self.register_buffer("log_density_sigma", log_sigma)
            self.register_buffer("log_density_sigma_rate", log_rate)

    def _build_temperature(self, boltzmann: BoltzmannConfig) -> None:
        """``log_zeta``: a parameter, or a buffer unless ``learn_temperature``."""
        log_zeta = torch.tensor(math.log(boltzmann.temperature))
        if boltzmann.learn_temperature:
            self.log_zeta = nn.Parameter(log_zeta)
        else:
            self.register_buffer("log_zeta", log_zeta)

    @staticmethod
    def _build_router(route: RouteConfig) -> LaneRouter:
        """The lane choice and route hypotheses."""
        return LaneRouter(route.lane_max_distance, route.lane_max_heading, route.lane_heading_weight, route.depth,
                          route.num_lane_hypotheses, route.num_points, route.back)

    def _build_branch_prior(self, boltzmann: BoltzmannConfig, num_stages: int) -> None:
        """``importance_weight`` (the prior share, a parameter) and ``branch_prior`` (the
        fitted :class:`BranchPrior`, one of the given weights, or ``None`` for the tree's)."""
        self.importance_weight = nn.Parameter(torch.tensor(float(boltzmann.importance_weight)))
        branch_prior = boltzmann.branch_prior
        if isinstance(branch_prior, str) and branch_prior not in ("fitted", "tree"):
            raise ValueError(f"RHPredictor: branch_prior must be 'fitted', 'tree' or a mapping of weights, got {branch_prior!r}")
        if branch_prior is None or branch_prior == "tree":
            self.branch_prior = None
        elif branch_prior == "fitted" and num_stages != len(FITTED["stage_weights"]):
            raise ValueError(f"RHPredictor: the shipped fitted branch prior is for {len(FITTED['stage_weights'])} stages, "
                             f"got num_stages={num_stages}: use branch_prior='tree', a mapping of weights, or refit "
                             "(python -m mpf_train.rh_calibrate --prior)")
        else:
            self.branch_prior = BranchPrior(num_stages, FITTED if branch_prior == "fitted" else branch_prior)

    def _set_settings(self) -> None:
        """The plain attributes the methods read, from the groups."""
        tree, reward = self.tree_config, self.reward_config
        self.max_terminal_accel = max(0.0, *tree.lane_accels, *tree.grid_accels)
        self.smooth_reward, self.gumbel_temperature = reward.smooth, self.boltzmann_config.gumbel_temperature
        self.train_smooth_reward = reward.train_smooth
        self.stl_approx, self.stl_temperature = reward.stl_approx, reward.stl_temperature

    def _register_counters(self) -> None:
        """The running fallback counters (on the module's device, no host sync; not saved)."""
        self.register_buffer("agents_seen", torch.zeros((), dtype=torch.long), persistent=False)
        self.register_buffer("lane_free_count", torch.zeros((), dtype=torch.long), persistent=False)
        self.register_buffer("no_feasible_count", torch.zeros((), dtype=torch.long), persistent=False)
        self.register_buffer("off_map_count", torch.zeros((), dtype=torch.long), persistent=False)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        # checkpoints written before the fitted branch prior existed have no branch_prior.* entries:
        # they keep this module's (shipped) prior weights, with a warning, instead of failing to load
        names = ("stage_weights", "accel_interactions", "bias")
        if self.branch_prior is not None and not any(k.startswith(prefix + "branch_prior.") for k in state_dict):
            if any(k.startswith(prefix) for k in state_dict):
                import warnings

                warnings.warn("RHPredictor: the checkpoint has no branch prior weights (written before "
                              "models/branch_prior.py): keeping the shipped ones", stacklevel=2)
                for n in names:
                    state_dict[prefix + "branch_prior." + n] = getattr(self.branch_prior, n).detach().clone()
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)

    @property
    def zeta(self) -> Tensor:
        return self.log_zeta.exp()

    @property
    def density_sigma(self) -> Tensor:
        return self.log_density_sigma.exp()

    @property
    def density_sigma_rate(self) -> Tensor:
        return self.log_density_sigma_rate.exp()

    def density_spread(self, steps: int, dt: float) -> Tensor:
        """``sigma_k [steps]`` (m) of the branch density (see ``density_sigma_rate``)."""
        k = torch.arange(steps, dtype=self.log_density_sigma.dtype, device=self.log_density_sigma.device)
        return self.density_sigma + self.density_sigma_rate * k * dt

    @property
    def num_lane_hypotheses(self) -> int:
        return self.router.num_hypotheses

    def reset_counters(self) -> None:
        for b in (self.agents_seen, self.lane_free_count, self.no_feasible_count, self.off_map_count):
            b.zero_()

    def fallback_counts(self) -> dict[str, int]:
        """The fallbacks since the last :meth:`reset_counters` (one host sync): agents seen,
        lane-free agents (lane-free tree, lane rules dropped), agents with no feasible branch
        (the constant-speed branch alone) and agents whose route runs off the end of the map
        (continued straight)."""
        values = torch.stack((self.agents_seen, self.lane_free_count, self.no_feasible_count, self.off_map_count))
        return dict(zip(("agents", "lane_free", "no_feasible", "off_map"), (int(v) for v in values.tolist())))

    # ------------------------------------------------------------------ the distribution
    def plan(self, batch: AgentBatch) -> tuple[Route, TrajectoryTree, TrajectorySignals]:
        """Route hypotheses, the trajectory tree and the rules' per-step signals (no rewards)."""
        T, dt = batch.horizon, float(batch.dt)
        speed = batch.current_speed.float()
        horizon_s = T * dt
        reach = speed * horizon_s + 0.5 * self.max_terminal_accel * horizon_s**2 + 10.0
        route = self.router(batch, reach)
        tree = self.tree.grow(speed, route, T, dt)
        neigh_valid = batch.neigh_mask & batch.neigh_hist_mask[:, :, -1]
        neigh_xy, neigh_heading = RuleContext.constant_velocity(batch.neigh_hist[:, :, -1], neigh_valid, T, dt)
        # the lane rules score each branch against its own lanes: the followed one, and for a lane
        # change the lane it leaves and the lane it enters (the neighbours along the route)
        context = RuleContext(
            ego_extent=batch.agent_extent, neigh_xy=neigh_xy, neigh_heading=neigh_heading,
            neigh_extent=batch.neigh_extent, neigh_valid=neigh_valid,
            route_points=route.points, route_speed_limit=route.speed_limit, route_valid=route.valid,
            route_side_offset=route.side_offset, route_side_valid=route.side_valid,
            neigh_follower=RuleContext.followers(batch.neigh_hist[:, :, -1], batch.neigh_extent, batch.agent_extent),
        )
        signals = TrajectorySignals(tree.positions, tree.headings, tree.speeds, context, tree.pieces, tree.piece_lanes)
        return route, tree, signals

    def branch_distribution(self, batch: AgentBatch) -> BranchDistribution:
        """Tree, rewards and Boltzmann distribution for ``batch`` (``batch_shape [B]``)."""
        if len(batch.batch_shape) != 1:
            raise ValueError(f"RHPredictor expects batch_shape [B], got {tuple(batch.batch_shape)}; use batch.flatten()")
        B = batch.batch_shape[0]
        route, tree, signals = self.plan(batch)
        raw = self.hierarchy.raw_robustness(signals, self.stl_approx, self.stl_temperature)  # [B, K, n]
        lane_free = route.lane_free
        rule_mask = ~(lane_free[:, None] & self.hierarchy.needs_lane[None])  # [B, n]
        valid = tree.valid
        no_feasible = ~valid.any(-1)
        usable = self.usable_branches(tree)
        robustness, rewards, log_probs = self.distribution_from_raw(
            raw, self.prior(tree, route, batch), usable, rule_mask)

        self.agents_seen += B
        self.lane_free_count += lane_free.sum()
        self.no_feasible_count += no_feasible.sum()
        off_map = route.off_map[:, 0] if route.off_map is not None else torch.zeros_like(lane_free)
        self.off_map_count += off_map.sum()
        return BranchDistribution(
            trajectories=tree.states, speeds=tree.speeds, log_probs=log_probs, valid=valid, rewards=rewards,
            robustness=robustness, rule_mask=rule_mask, lane_free=lane_free, no_feasible=no_feasible, off_map=off_map,
            rule_names=self.hierarchy.names, route=route, tree=tree, dt=float(batch.dt),
        )

    def prior(self, tree: TrajectoryTree, route: Route, batch: AgentBatch) -> Tensor:
        """``I [B, K]`` in ``[0, 1]``, the prior among branches of equal rank: the fitted
        :class:`models.branch_prior.BranchPrior` (default), or the tree's hand-set importance
        normalised (``branch_prior="tree"``)."""
        if self.branch_prior is None:
            return self.tree.normalised_importance(tree.importance)
        return self.branch_prior(self.tree, tree, route, batch)

    @staticmethod
    def usable_branches(tree: TrajectoryTree) -> Tensor:
        """``[B, K]`` the branches the distribution covers: the valid ones; where none is valid,
        the constant-speed branch alone (the first leaf if the tree has none), so that no agent
        is left without a distribution (and ``log_softmax`` never sees a row of ``-inf``)."""
        valid = tree.valid
        no_feasible = ~valid.any(-1, keepdim=True)
        fallback = (tree.kinds == FIXED_CONSTANT).all(-1)
        first = torch.zeros_like(valid)
        first[:, 0] = True
        fallback = torch.where(fallback.any(-1, keepdim=True), fallback, first)
        return valid | (no_feasible & fallback)

    def distribution_from_raw(self, raw: Tensor, importance: Tensor, usable: Tensor, rule_mask: Tensor,
                              smooth: bool | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """The differentiable tail of :meth:`branch_distribution`: raw robustness ``[B, K, n]``
        -> squashed robustness, rewards ``[B, K]`` and ``log_probs`` = log-softmax of
        :func:`branch_logits` over the ``usable [B, K]`` branches (``importance [B, K]`` normalised
        to ``[0, 1]``, ``rule_mask [B, n]``).
        ``smooth``: the smooth step in the reward (default: ``smooth_reward``, or training mode
        with ``train_smooth_reward``)."""
        if smooth is None:
            smooth = self.smooth_reward or (self.training and self.train_smooth_reward)
        robustness = self.hierarchy.squash(raw)
        rewards = self.hierarchy.reward(robustness, rule_mask[:, None], smooth=smooth)
        logits = branch_logits(self.hierarchy, robustness, rewards, rule_mask[:, None], importance, usable, self.zeta,
                               self.importance_weight)
        return robustness, rewards, torch.log_softmax(logits, -1)

    # ------------------------------------------------------------------ density
    def branch_density(self, dist: BranchDistribution, horizon: int | None = None) -> TrajectoryMixture:
        """The mixture over the branches of ``dist`` (see the module doc, item 5) over the
        first ``horizon`` steps (default all)."""
        means = dist.trajectories[..., :2]
        if horizon is not None:
            means = means[..., :horizon, :]
        T = means.shape[-2]
        sigma = self.density_spread(T, dist.dt).to(means.dtype)
        covs = isotropic_cov(sigma)  # [T, 2, 2], shared by every agent and branch
        return TrajectoryMixture(dist.log_probs, means, covs.expand(1, 1, T, 2, 2))

    def density(self, batch: AgentBatch, horizon: int | None = None) -> TrajectoryMixture:
        """:meth:`branch_density` of the batch (``batch_shape [B]`` or ``[B, W]``)."""
        shape = batch.batch_shape
        flat = batch.flatten() if len(shape) != 1 else batch
        return self.branch_density(self.branch_distribution(flat), horizon).reshape(*shape)

    def log_prob(self, batch: AgentBatch, future: Tensor, mask: Tensor | None = None) -> Tensor:
        """``log p(y) [*b]`` of future positions ``future [*b, T, 2 or 3]`` (``T`` up to the
        horizon) over the steps in ``mask [*b, T]`` (default all), see :meth:`branch_density`."""
        T = future.shape[-2]
        return self.density(batch, horizon=T).log_prob(torch.nan_to_num(future[..., :2]), mask)

    # ------------------------------------------------------------------ sampling
    def sample(self, batch: AgentBatch, num_samples: int, generator: torch.Generator | None = None,
               differentiable: bool = False, density_steps: int = 0) -> Prediction:
        """``num_samples`` i.i.d. branches per agent: positions ``[*b, N, T, 2]``, headings
        ``[*b, N, T]`` (``batch_shape [B]`` or ``[B, W]``). ``differentiable=True``:
        straight-through Gumbel-softmax (forward values are exact branches, gradients reach
        ``zeta`` and the rule scales). ``density_steps > 0`` attaches :meth:`branch_density`
        over that many first steps (from the same tree)."""
        shape = batch.batch_shape
        flat = batch.flatten() if len(shape) != 1 else batch
        dist = self.branch_distribution(flat)
        out = self.sample_branches(dist, num_samples, generator, differentiable)
        if density_steps > 0:
            out.density = self.branch_density(dist, density_steps)
        return out.reshape(*shape) if len(shape) != 1 else out

    def sample_branches(self, dist: BranchDistribution, num_samples: int, generator: torch.Generator | None = None,
                        differentiable: bool = False) -> Prediction:
        """Draw from an already computed :class:`BranchDistribution` (Gumbel-max, any device)."""
        log_probs = dist.log_probs
        B, K = log_probs.shape
        shape = (B, num_samples, K)
        gen_device = generator.device if generator is not None else log_probs.device
        u = torch.rand(shape, generator=generator, device=gen_device).to(log_probs.device)
        # -log(-log(u)) on the draws' own memory (the same values; gradients never flow through u)
        gumbel = u.clamp_(1e-10, 1.0 - 1e-7).log_().neg_().log_().neg_()
        scores = gumbel.add_(log_probs[:, None]) if not log_probs.requires_grad else log_probs[:, None] + gumbel  # -inf on unusable branches
        index = scores.argmax(-1)  # [B, N]
        traj = dist.trajectories
        if not differentiable:
            picked = traj.gather(1, index[..., None, None].expand(B, num_samples, *traj.shape[2:]))
            return Prediction(positions=picked[..., :2], headings=picked[..., 2])
        soft = torch.softmax(scores / self.gumbel_temperature, -1)
        hard = torch.nn.functional.one_hot(index, K).to(soft.dtype)
        weights = hard - soft.detach() + soft  # [B, N, K]
        picked = torch.einsum("bnk,bktc->bntc", weights, traj)
        # headings: forward value exactly the picked branch, gradient through the weights
        return Prediction(positions=picked[..., :2], headings=picked[..., 2])

    def forward(self, batch: AgentBatch, num_samples: int, generator: torch.Generator | None = None,
                differentiable: bool = False) -> Prediction:
        """Same as :meth:`sample`."""
        return self.sample(batch, num_samples, generator, differentiable)


__all__ = ["RHPredictor", "BranchDistribution"]
