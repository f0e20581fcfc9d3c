"""Calibrating the RH predictor's Boltzmann distribution on training data.

The tree, route and per-step rule signals are computed once; only the robustness, the reward,
the branch prior and the softmax are re-evaluated per iteration (with the reward the predictor
evaluates with: the exact step unless ``smooth_reward``; fine-tuning trains with the smooth one),
through the predictor's own logits (:func:`models.rh_predictor.branch_logits` and
:func:`models.branch_prior.prior_logit`, one function each for both). :func:`calibrate` fits
``log zeta`` (always), the prior share ``lambda`` in ``[0, 1]`` (``importance_weight``,
optional, through its logit), the rules' ``log_scale`` (optional) and the fitted branch prior's
weights (optional), for one of two objectives:

- ``nll``: maximum likelihood of the valid branch closest to each agent's ground truth (ADE
  over the observed future steps; a classification over the ``K`` branches);
- ``metrics``: the expected mean ADE plus ``beta`` times the expected minADE of ``N`` i.i.d.
  samples (:func:`expected_min_error`), the displacement figures the evaluation reports.

Calibrate on the TRAINING split only (the command line lives in ``mpf_train.rh_calibrate``,
since it reads the store; it writes a record of the fit)::

    python -m mpf_train.rh_calibrate --store data/store/cologne8-XXXX --split train --samples 4096 \
        [--importance] [--scales] [--prior --objective metrics --beta 3 --num-samples 20]

prints one JSON line with the fitted values (put them into ``configs/predictor/rh.yaml``,
``configs/rules/*.yaml`` and :data:`models.branch_prior.FITTED`).

:func:`fit_density_sigma` fits the spread of the Gaussian around each branch in the predictor's
density (``density_sigma``) by maximum likelihood of the observed positions over the first
``steps`` future steps, the tree and its Boltzmann weights held fixed (``--density-sigma``;
``steps = 1`` is what the fuser's exact-likelihood metric evaluates).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from models.batch import AgentBatch
from models.branch_prior import prior_logit
from models.rh_predictor import RHPredictor, branch_logits


#: The valid range of every bounded value a fit moves (in the parameter's own space): the
#: temperature ``zeta`` and the rule scales in ``[1e-3, 1e3]`` (outside it the softmax or the
#: squashing saturates in float32: a sharper or flatter distribution is not representable), the
#: prior share ``lambda`` in ``[1e-4, 1 - 1e-4]``, the density spread in ``[1 mm, 100 m]`` and its
#: growth in ``[0.1 mm/s, 100 m/s]``. A fit may end on a bound (the objective wants a sharper or
#: flatter distribution than float32 represents): every fitted value stays finite.
BOUNDS: dict[str, tuple[float, float]] = {
    "log_zeta": (math.log(1e-3), math.log(1e3)),
    "log_scale": (math.log(1e-3), math.log(1e3)),
    "importance_weight": (1e-4, 1.0 - 1e-4),
    "log_density_sigma": (math.log(1e-3), math.log(1e2)),
    "log_density_sigma_rate": (math.log(1e-4), math.log(1e2)),
}


class NonFiniteFitError(RuntimeError):
    """A calibration whose loss is not finite at its starting point: no finite fit exists there."""


class _Bounded:
    """A value constrained to ``[lo, hi]``, optimised through an unbounded leaf ``u``: the value
    is ``u`` clamped to the bounds (for ``importance_weight``, which lies in ``(0, 1)``: the
    sigmoid of its clamped logit). Beyond a bound the value and the loss stop changing (a zero
    gradient in that coordinate), so L-BFGS can approach a bound at full speed and never leaves
    the valid range."""

    def __init__(self, value: Tensor, bounds: tuple[float, float], requires_grad: bool, logit: bool = False):
        self.logit = logit
        lo, hi = bounds
        self.lo, self.hi = (math.log(lo / (1 - lo)), math.log(hi / (1 - hi))) if logit else (lo, hi)
        v = value.detach().clone()
        v = torch.logit(v.clamp(lo, hi)) if logit else v.clamp(lo, hi)
        self.u = v.requires_grad_(requires_grad)

    def __call__(self) -> Tensor:
        v = self.u.clamp(self.lo, self.hi)
        return torch.sigmoid(v) if self.logit else v


class _NonFinite(Exception):
    pass


def _minimise(params: list[Tensor], loss_fn, max_iter: int, max_restarts: int = 5) -> dict[str, int]:
    """Minimise ``loss_fn()`` over the leaf tensors ``params`` by L-BFGS (strong Wolfe line
    search), in place, guarded against non-finite steps.

    Every evaluation whose loss or gradient is not finite is rejected: the parameters go back to
    the best finite point evaluated so far and L-BFGS restarts there (its history cleared, its
    first step halved), at most ``max_restarts`` times within the ``max_iter`` iterations. The
    result is the best finite point evaluated (never worse than the start). Raises
    :class:`NonFiniteFitError` if the loss at the start is not finite. Returns the counts
    ``{"iterations", "evaluations", "restarts"}`` (a fit's record reports them)."""
    with torch.no_grad():
        start = loss_fn()
    if not bool(torch.isfinite(start)):
        raise NonFiniteFitError(f"calibration: the loss at the starting point is {float(start)}; no finite fit "
                                "starts here (check the batch for NaN states and the starting values)")
    best = {"loss": float(start), "params": [p.detach().clone() for p in params]}
    counts = {"iterations": 0, "evaluations": 1, "restarts": 0}
    lr = 1.0
    while counts["iterations"] < max_iter:
        opt = torch.optim.LBFGS(params, lr=lr, max_iter=max_iter - counts["iterations"], line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = loss_fn()
            counts["evaluations"] += 1
            if not bool(torch.isfinite(loss)):
                raise _NonFinite
            loss.backward()
            if not all(bool(torch.isfinite(p.grad).all()) for p in params if p.grad is not None):
                raise _NonFinite
            value = float(loss.detach())
            if value < best["loss"]:
                best["loss"], best["params"] = value, [p.detach().clone() for p in params]
            return loss

        try:
            opt.step(closure)
            counts["iterations"] += max(1, int(opt.state[params[0]].get("n_iter", 1)))
            break  # converged (or the iterations are spent)
        except _NonFinite:
            counts["iterations"] += max(1, int(opt.state[params[0]].get("n_iter", 1)))
            counts["restarts"] += 1
            with torch.no_grad():
                for p, b in zip(params, best["params"]):
                    p.copy_(b)
            if counts["restarts"] > max_restarts:
                break
            lr *= 0.5
    with torch.no_grad():
        for p, b in zip(params, best["params"]):
            p.copy_(b)
            p.grad = None
    return counts


def branch_ade(positions: Tensor, batch: AgentBatch) -> Tensor:
    """``[B, K]`` ADE (m) of each branch ``positions [B, K, T, 2]`` over the observed future steps."""
    mask = batch.fut_mask.to(positions.dtype)
    err = torch.linalg.vector_norm(positions - torch.nan_to_num(batch.fut[:, None, :, :2]), dim=-1)
    return (err * mask[:, None]).sum(-1) / mask.sum(-1).clamp_min(1)[:, None]


def closest_branch(positions: Tensor, valid: Tensor, batch: AgentBatch) -> tuple[Tensor, Tensor]:
    """Index ``[B]`` of the valid branch (``positions [B, K, T, 2]``) with the smallest ADE to
    the ground truth, and whether the agent has an observed future step ``[B]``."""
    ade = torch.where(valid, branch_ade(positions, batch), torch.full(valid.shape, math.inf, device=valid.device))
    return ade.argmin(-1), batch.fut_mask.any(-1)


def expected_min_error(probs: Tensor, errors: Tensor, num_samples: int) -> Tensor:
    """``E[min_j e_(k_j)] [B]`` over ``num_samples`` i.i.d. draws ``k_j ~ probs [B, K]`` of the
    per-branch errors ``errors [B, K]`` (the expected minADE / minFDE of ``num_samples`` samples;
    differentiable in ``probs``): with the branches sorted by error and ``F_j`` the mass of the
    ``j`` best, ``P(min = e_(j)) = (1 - F_(j-1))^N - (1 - F_j)^N``. ``probs`` must sum to 1
    per row (a softmax); branches without mass never count."""
    if int(num_samples) < 1:
        raise ValueError(f"expected_min_error: num_samples must be >= 1, got {num_samples}")
    e = torch.where(probs > 0, errors, torch.full_like(errors, torch.finfo(errors.dtype).max))
    order = e.argsort(-1)
    e_sorted, p_sorted = errors.gather(-1, order), probs.gather(-1, order)
    F = p_sorted.cumsum(-1).clamp(0.0, 1.0)
    F_before = torch.cat((torch.zeros_like(F[..., :1]), F[..., :-1]), -1)
    weight = (1.0 - F_before).clamp_min(0.0) ** num_samples - (1.0 - F).clamp_min(0.0) ** num_samples
    return (weight * torch.where(weight > 0, e_sorted, torch.zeros_like(e_sorted))).sum(-1)


def _branch_targets(model: RHPredictor, batch: AgentBatch):
    """The plan of ``batch`` and what the fit scores it against: ``(route, tree, signals,
    usable, target, has_future, ade, rule_mask)``: the usable branches, the closest usable
    branch to the ground truth (and whether the agent has a future), every branch's ADE (0 where
    unusable), the rules that apply (lane rules not on lane-free agents)."""
    with torch.no_grad():
        route, tree, signals = model.plan(batch)
    usable = model.usable_branches(tree)
    target, has_future = closest_branch(tree.positions, usable, batch)
    with torch.no_grad():
        ade = branch_ade(tree.positions, batch)
        ade = torch.where(usable, ade, torch.zeros_like(ade))
    rule_mask = ~(route.lane_free[:, None] & model.hierarchy.needs_lane[None])
    return route, tree, signals, usable, target, has_future, ade, rule_mask


def _branch_importance(model: RHPredictor, batch: AgentBatch, route, tree, prior: bool):
    """``(importance_of, prior_params)``: a function giving every branch's importance (the
    fitted branch prior's, from ``prior_params``, its stage weights, acceleration interactions
    and bias, trainable when ``prior``; else the tree's normalised importance) and those
    parameters (empty without a branch prior)."""
    bp = model.branch_prior
    if bp is None:
        importance_unit = model.tree.normalised_importance(tree.importance)
        return (lambda: importance_unit), []
    H = route.num_hypotheses if route is not None else 0
    cand_feats = model.tree.candidate_features(H, device=tree.candidate.device)
    agent = bp.agent_features(batch, route)
    prior_params = [bp.stage_weights.detach().clone().requires_grad_(prior),
                    bp.accel_interactions.detach().clone().requires_grad_(prior),
                    bp.bias.detach().clone().requires_grad_(prior)]
    return (lambda: torch.sigmoid(prior_logit(cand_feats, tree.candidate, agent, *prior_params))), prior_params


def _raw_robustness(model: RHPredictor, signals) -> Tensor:
    """Every rule's raw robustness ``[B, K, n]`` of the branches, capped at its saturation."""
    with torch.no_grad():
        raw = torch.stack([r.raw_robustness(signals, model.stl_approx, model.stl_temperature)
                           for r in model.hierarchy.rules], -1)  # [B, K, n]
        sat = torch.tensor([math.inf if r.saturation is None else r.saturation for r in model.hierarchy.rules])
        return torch.minimum(raw, sat.to(raw))


def _write_back(model: RHPredictor, log_zeta: Tensor, weight: Tensor, log_scales: Tensor, prior_params: list[Tensor]) -> None:
    """The fitted values into ``model`` (the branch prior's only where ``prior_params`` were fitted)."""
    with torch.no_grad():
        model.log_zeta.copy_(log_zeta)
        model.importance_weight.copy_(weight)
        for r, ls in zip(model.hierarchy.rules, log_scales):
            r.log_scale.copy_(ls)
        if prior_params:
            bp = model.branch_prior
            bp.stage_weights.copy_(prior_params[0])
            bp.accel_interactions.copy_(prior_params[1])
            bp.bias.copy_(prior_params[2])


def calibrate(model: RHPredictor, batch: AgentBatch, importance: bool = False, scales: bool = False,
              prior: bool = False, objective: str = "nll", beta: float = 3.0, num_samples: int = 20,
              max_iter: int = 100) -> dict[str, float]:
    """Fit ``model``'s temperature (and optionally the importance weight, the rule scales and
    the fitted branch prior's weights) in place on ``batch`` (``batch_shape [B]``); returns the
    fitted values and the loss before / after.

    ``objective``: ``"nll"`` the mean NLL of the closest valid branch (maximum likelihood of a
    classification over the branches); ``"metrics"`` the expected mean ADE plus ``beta`` times
    the expected minADE of ``num_samples`` samples (:func:`expected_min_error`), i.e. the two
    displacement figures the evaluation reports for the distribution, traded off by ``beta``.
    ``prior=True`` fits the :class:`models.branch_prior.BranchPrior` weights (the model must
    use ``branch_prior="fitted"`` or a mapping)."""
    if objective not in ("nll", "metrics"):
        raise ValueError(f"calibrate: objective must be 'nll' or 'metrics', got {objective!r}")
    if prior and model.branch_prior is None:
        raise ValueError("calibrate(prior=True) needs a model with a fitted branch prior (branch_prior='fitted')")
    route, tree, signals, usable, target, has_future, ade, rule_mask = _branch_targets(model, batch)
    importance_of, prior_params = _branch_importance(model, batch, route, tree, prior)

    # the bounded values (BOUNDS) are fitted through unbounded leaves; the others stay as they are
    zeta_fit = _Bounded(model.log_zeta, BOUNDS["log_zeta"], True)
    weight_fit = _Bounded(model.importance_weight, BOUNDS["importance_weight"], True, logit=True)
    scale_fits = [_Bounded(r.log_scale, BOUNDS["log_scale"], True) for r in model.hierarchy.rules]
    params = ([zeta_fit.u] + ([weight_fit.u] if importance else []) + ([f.u for f in scale_fits] if scales else [])
              + (prior_params if prior else []))

    def weight() -> Tensor:
        return weight_fit() if importance else model.importance_weight.detach()

    def log_scales() -> Tensor:
        if scales:
            return torch.stack([f() for f in scale_fits])
        return torch.stack([r.log_scale.detach() for r in model.hierarchy.rules])

    raw = _raw_robustness(model, signals)

    def loss() -> Tensor:
        rho = torch.tanh(log_scales().exp() * raw)
        reward = model.hierarchy.reward(rho, rule_mask[:, None], smooth=model.smooth_reward)
        logits = branch_logits(model.hierarchy, rho, reward, rule_mask[:, None], importance_of(), usable,
                               zeta_fit().exp(), weight())
        logp = torch.log_softmax(logits, -1)
        if objective == "nll":
            return -logp.gather(1, target[:, None])[:, 0][has_future].mean()
        p = logp.exp()
        mean_ade = (p * ade).sum(-1)
        return (mean_ade + beta * expected_min_error(p, ade, num_samples))[has_future].mean()

    with torch.no_grad():
        before = float(loss())
    counts = _minimise(params, loss, max_iter)
    with torch.no_grad():
        _write_back(model, zeta_fit(), weight(), log_scales(), prior_params if prior else [])
        after = float(loss())
    out = {"temperature": float(model.zeta.detach()), "importance_weight": float(weight().detach()),
           "objective": objective, "loss_before": before, "loss_after": after, **counts}
    if objective == "metrics":
        out.update(beta=float(beta), num_samples=int(num_samples))
    out.update({f"scale_{r.name}": float(r.scale.detach()) for r in model.hierarchy.rules})
    if prior:
        out["branch_prior"] = model.branch_prior.weights(ndigits=5)
    return out


def fit_density_sigma(model: RHPredictor, batch: AgentBatch, steps: int = 1, max_iter: int = 50) -> dict[str, float]:
    """Fit the spread of ``model``'s branch density in place by maximum likelihood of
    ``batch.fut`` over the first ``steps`` steps (observed ones only): ``density_sigma`` and,
    for ``steps > 1``, ``density_sigma_rate``; returns the fitted values and the mean
    log-likelihood per agent before and after. The branches and their probabilities are the
    evaluated predictor's (``model`` in eval mode for them, whatever its mode: in training mode
    ``train_smooth_reward`` smooths the reward, which is not what evaluation and the fuser see);
    the mode is restored after."""
    dt = float(batch.dt)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            dist = model.branch_distribution(batch)
    finally:
        model.train(was_training)
    with torch.no_grad():
        y = torch.nan_to_num(batch.fut[:, :steps, :2])
        mask = batch.fut_mask[:, :steps].to(y.dtype)
        d2 = ((dist.trajectories[:, :, :steps, :2] - y[:, None]) ** 2).sum(-1) * mask[:, None]  # [B, K, steps]
        keep = mask.sum(-1) > 0
    sigma_fit = _Bounded(model.log_density_sigma, BOUNDS["log_density_sigma"], True)
    rate_fit = _Bounded(model.log_density_sigma_rate, BOUNDS["log_density_sigma_rate"], steps > 1)
    k = torch.arange(steps, dtype=y.dtype)

    def log_rate() -> Tensor:
        return rate_fit() if steps > 1 else model.log_density_sigma_rate.detach()

    def mean_log_lik() -> Tensor:
        sigma = sigma_fit().exp() + log_rate().exp() * k * dt  # [steps]
        var = sigma * sigma
        ll = torch.logsumexp(dist.log_probs - (d2 / (2 * var)).sum(-1), -1) - (mask * torch.log(2 * math.pi * var)).sum(-1)
        return ll[keep].mean()

    with torch.no_grad():
        before = float(mean_log_lik())
    counts = _minimise([sigma_fit.u] + ([rate_fit.u] if steps > 1 else []), lambda: -mean_log_lik(), max_iter)
    with torch.no_grad():
        model.log_density_sigma.copy_(sigma_fit())
        model.log_density_sigma_rate.copy_(log_rate())
        after = float(mean_log_lik())
    return {"density_sigma": float(model.density_sigma.detach()), "density_sigma_rate": float(model.density_sigma_rate.detach()),
            "steps": steps, "log_lik_before": before, "log_lik_after": after, "agents": int(keep.sum()), **counts}


def fit_constant_velocity_density(model, batch: AgentBatch, steps: int = 8, max_iter: int = 50) -> dict[str, float]:
    """Fit the spread of a :class:`models.constant_velocity.ConstantVelocity`'s density
    (``std_k = density_std + density_std_rate (k + 1) dt``, m) in place by maximum likelihood
    of ``batch.fut`` over the first ``steps`` steps (observed ones only), as
    :func:`fit_density_sigma` does for the RH predictor: the exact-likelihood performance
    metric then scores each predictor with a spread fitted the same way. Both values are fitted
    in log space (positive); returns them and the mean log-likelihood per agent before and
    after."""
    dt = float(batch.dt)
    with torch.no_grad():
        positions, _ = model.extrapolate(batch, steps)
        y = torch.nan_to_num(batch.fut[:, :steps, :2])
        mask = batch.fut_mask[:, :steps].to(y.dtype)
        d2 = ((positions - y) ** 2).sum(-1) * mask  # [B, steps]
        keep = mask.sum(-1) > 0
    lead = torch.arange(1, steps + 1, dtype=y.dtype) * dt
    log_std = _Bounded(torch.tensor(math.log(model.density_std)), (math.log(1e-3), math.log(20.0)), True)
    log_rate = _Bounded(torch.tensor(math.log(max(model.density_std_rate, 1e-3))), (math.log(1e-3), math.log(20.0)), steps > 1)

    def mean_log_lik() -> Tensor:
        std = log_std().exp() + (log_rate().exp() if steps > 1 else model.density_std_rate) * lead  # [steps]
        var = std * std
        ll = -(d2 / (2 * var)).sum(-1) - (mask * torch.log(2 * math.pi * var)).sum(-1)
        return ll[keep].mean()

    with torch.no_grad():
        before = float(mean_log_lik())
    counts = _minimise([log_std.u] + ([log_rate.u] if steps > 1 else []), lambda: -mean_log_lik(), max_iter)
    with torch.no_grad():
        after = float(mean_log_lik())
        model.density_std = float(log_std().exp())
        if steps > 1:
            model.density_std_rate = float(log_rate().exp())
    return {"density_std": model.density_std, "density_std_rate": model.density_std_rate, "steps": steps,
            "log_lik_before": before, "log_lik_after": after, "agents": int(keep.sum()), **counts}

