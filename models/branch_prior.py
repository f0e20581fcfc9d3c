"""The RH predictor's prior among branches of equal rank, fitted to data.

The rule hierarchy ranks the branches of the trajectory tree; many branches share the top rank
(on SUMO Cologne val about 27 of about 78 usable ones), and the Boltzmann distribution's shape
among them is set by a prior in the reward's bounded tail (:func:`models.rh_predictor.branch_logits`).
With the tree's hand-set importance as that prior, the mass spreads over the top rank (largest
branch probability 0.27 on average) and the predictor's mean ADE stays above the constant-velocity
baseline's, although the constant-speed branch is in the tree.

:class:`BranchPrior` replaces the hand-set importance by a log-linear score of what the branch
does, squashed into ``(0, 1)``, so it stays a prior in the bounded tail (it can never reorder two
branches of different rank, whatever its weights)::

    I = sigmoid(bias + sum_s [ w_s . f(c_s) + a(c_s) * (u_s . x) ])

with ``c_s`` the branch's terminal at stage ``s``, ``f(c)`` its features
(:data:`models.spline_tree.CANDIDATE_FEATURES`: kind, acceleration and its square, lane change,
other route hypothesis, grid offset and heading change), ``a(c)`` its acceleration (m/s^2) and
``x`` the agent's features (:data:`AGENT_FEATURES`):

- ``accel_now``: the current longitudinal acceleration (m/s^2, the history's last ``ax`` in the
  agent frame, clamped to +-6; 0 where unobserved),
- ``limit_gap``: ``(speed limit - speed) / 5`` of the followed lane (clamped to +-2; 0 for
  lane-free agents),
- ``stopped``: speed below 1 m/s,

so that an agent that is braking, below the limit or standing gets the accelerations that fit.
``stage_weights [S, F]``, ``accel_interactions [S, A]`` and ``bias`` are parameters (fine-tuning
moves them). The four kind columns of a stage sum to 1, so ``bias`` and a constant shift of one
stage's kind weights are the same score: the fitted numbers are one of a family of equal priors
(compare scores, not single weights). Checkpoints written before this module existed load with
the shipped weights (a warning says so). The shipped values :data:`FITTED` come from :func:`models.rh_calibration.calibrate`
(``prior=True``) on the training split, record ``docs/calibration/rh_branch_prior.json``.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from models.batch import AgentBatch
from models.lane_route import Route
from models.spline_tree import CANDIDATE_FEATURES, SplineTree, TrajectoryTree

AGENT_FEATURES = ("accel_now", "limit_gap", "stopped")

# Fitted on SUMO Cologne train (4,096 samples) with the default tree, objective expected mean ADE
# + 3 x expected minADE of 20 samples, jointly with the temperature: the record
# docs/calibration/rh_branch_prior.json (command, data, date, loss 6.18 -> 4.76 m).
FITTED: dict = {
    "stage_weights": [[1.63552, -0.00029, -0.63068, -2.77292, 0.02438, -0.42718, 1.90502, 0.22439, -0.83202, 0.98507],
                      [1.59985, 0.11629, 1.4296, -4.91412, -0.2481, -0.2334, -1.16116, 1.97063, -0.55703, -0.69956]],
    "accel_interactions": [[1.44087, 0.17543, -5.83537],
                      [0.03175, 0.31801, -4.69004]],
    "bias": -1.76838,
}


def prior_logit(candidate_features: Tensor, leaf_candidates: Tensor, agent: Tensor, stage_weights: Tensor,
                accel_interactions: Tensor, bias: Tensor) -> Tensor:
    """The prior's logit ``[B, K]`` (shared by :class:`BranchPrior` and
    :func:`models.rh_calibration.calibrate`): ``candidate_features [C, F]``
    (:meth:`SplineTree.candidate_features`), the leaves' terminals ``leaf_candidates [B, K, S]``
    (indices into ``C``), ``agent [B, A]``, ``stage_weights [S, F]``, ``accel_interactions [S, A]``,
    ``bias []``."""
    dtype = torch.promote_types(candidate_features.dtype, stage_weights.dtype)
    f = candidate_features.to(dtype)[leaf_candidates]  # [B, K, S, F]
    w, u, agent = stage_weights.to(dtype), accel_interactions.to(dtype), agent.to(dtype)
    accel = f[..., CANDIDATE_FEATURES.index("accel")]
    per_stage = (f * w).sum(-1) + accel * (agent[:, None, None, :] * u).sum(-1)  # [B, K, S]
    return per_stage.sum(-1) + bias.to(dtype)


class BranchPrior(nn.Module):
    """``I [B, K]`` in ``(0, 1)`` for the leaves of a tree (see the module doc).

    Args:
        num_stages: the tree's stages ``S``.
        weights: a mapping with ``stage_weights`` (``S`` lists of ``len(CANDIDATE_FEATURES)``
            numbers), ``accel_interactions`` (``S`` lists of ``len(AGENT_FEATURES)``) and
            ``bias``; a missing or ``None`` entry is zeros (an untrained prior: 0.5 everywhere).
    """

    def __init__(self, num_stages: int, weights: Mapping | None = None):
        super().__init__()
        weights = dict(weights or {})
        unknown = set(weights) - {"stage_weights", "accel_interactions", "bias"}
        if unknown:
            raise ValueError(f"BranchPrior: unknown keys {sorted(unknown)} (stage_weights, accel_interactions, bias)")
        S, F, A = int(num_stages), len(CANDIDATE_FEATURES), len(AGENT_FEATURES)

        def table(name: str, cols: int) -> Tensor:
            value = weights.get(name)
            if value is None:
                return torch.zeros(S, cols)
            t = torch.as_tensor(value, dtype=torch.float32)
            if tuple(t.shape) != (S, cols):
                raise ValueError(f"BranchPrior: {name} must be {S} x {cols} (stages x features), got {tuple(t.shape)}")
            return t.clone()

        self.stage_weights = nn.Parameter(table("stage_weights", F))
        self.accel_interactions = nn.Parameter(table("accel_interactions", A))
        self.bias = nn.Parameter(torch.tensor(float(weights.get("bias") or 0.0)))

    @staticmethod
    def agent_features(batch: AgentBatch, route: Route | None) -> Tensor:
        """``x [B, len(AGENT_FEATURES)]`` (see the module doc); without a route (or for lane-free
        agents, or an unknown speed limit) the limit gap is 0."""
        last = batch.hist[..., -1, :].float()
        observed = batch.hist_mask[..., -1]
        accel = torch.where(observed, torch.nan_to_num(last[..., 4]), torch.zeros_like(last[..., 4])).clamp(-6.0, 6.0)
        speed = torch.nan_to_num(batch.current_speed.float())
        if route is None:
            gap = torch.zeros_like(speed)
        else:
            limit = route.speed_limit[:, 0, 0].float().to(speed.device)
            known = torch.isfinite(limit) & ~route.lane_free.to(speed.device)
            gap = torch.where(known, ((torch.nan_to_num(limit) - speed) / 5.0).clamp(-2.0, 2.0), torch.zeros_like(speed))
        return torch.stack((accel, gap, (speed < 1.0).to(speed.dtype)), -1)

    def weights(self, ndigits: int | None = None) -> dict:
        """The weights as plain numbers (the mapping ``__init__`` takes), rounded to ``ndigits``."""
        r = (lambda x: float(x)) if ndigits is None else (lambda x: round(float(x), ndigits))
        return {"stage_weights": [[r(x) for x in row] for row in self.stage_weights.detach().tolist()],
                "accel_interactions": [[r(x) for x in row] for row in self.accel_interactions.detach().tolist()],
                "bias": r(self.bias.item())}

    def score(self, candidate_features: Tensor, leaf_candidates: Tensor, agent: Tensor) -> Tensor:
        """Logit ``[B, K]`` (:func:`prior_logit` with this module's weights)."""
        return prior_logit(candidate_features, leaf_candidates, agent, self.stage_weights, self.accel_interactions,
                           self.bias)

    def forward(self, tree_builder: SplineTree, tree: TrajectoryTree, route: Route | None, batch: AgentBatch) -> Tensor:
        """``I [B, K]`` in ``(0, 1)`` for ``tree`` (grown by ``tree_builder`` along ``route``)."""
        H = route.num_hypotheses if route is not None else 0
        feats = tree_builder.candidate_features(H, device=tree.candidate.device)
        agent = self.agent_features(batch, route).to(feats.device)
        return torch.sigmoid(self.score(feats, tree.candidate, agent))


__all__ = ["BranchPrior", "prior_logit", "AGENT_FEATURES", "FITTED"]
