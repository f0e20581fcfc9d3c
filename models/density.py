"""Predictive densities over future positions: one mixture type shared by every predictor.

Each predictor's distribution over the future positions ``y [T, 2]`` of an agent is (exactly,
or in the predictor's own approximation) a finite mixture of per-step Gaussians,

    p(y) = sum_c w_c prod_k N(y_k; mean_ck, cov_ck),

- the learned CVAE: one component per latent value z (``w = p(z|x)``), the control Gaussians
  propagated through the dynamics (:mod:`models.trajectron`);
- the RH predictor: one component per tree branch (``w`` the Boltzmann probabilities), an
  isotropic Gaussian of learnable spread around each branch (:mod:`models.rh_predictor`);
- constant velocity: one component, a Gaussian around the extrapolation whose spread grows
  with the horizon (:mod:`models.constant_velocity`).

:class:`TrajectoryMixture` holds those tensors and evaluates ``log p(y)`` in log space
(``logsumexp`` over components), so that a far-away ``y`` gives a large negative number, never
``-inf`` or NaN. Every predictor's ``log_prob(batch, future, mask)`` is
``density(batch, horizon).log_prob(future, mask)``; the fuser's exact-likelihood performance
metric uses the first step of the same object.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)


def gaussian2d_log_prob(value: Tensor, mean: Tensor, cov: Tensor) -> Tensor:
    """Log density of ``N(mean, cov)`` at ``value``: ``[..., 2]``, ``[..., 2]``, ``[..., 2, 2]``
    (all broadcast) -> ``[...]``. Closed-form 2 x 2 inverse and determinant."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * c - b * b
    d = value - mean
    maha = (c * d[..., 0] ** 2 - 2.0 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
    return -0.5 * maha - 0.5 * torch.log(det) - LOG_2PI


def isotropic_cov(std: Tensor) -> Tensor:
    """``std [...]`` (m) -> ``std^2 I`` as ``[..., 2, 2]``."""
    var = std * std
    zero = torch.zeros_like(var)
    return torch.stack((torch.stack((var, zero), -1), torch.stack((zero, var), -1)), -2)


@dataclass
class TrajectoryMixture:
    """``p(y) = sum_c exp(log_weights_c) prod_k N(y_k; means_ck, covs_ck)`` per agent.

    - ``log_weights [*b, C]``: normalised log mixture weights (``-inf`` for an unused component;
      at least one finite per agent).
    - ``means [*b, C, T, 2]`` (m, agent frame); ``covs [*b or 1s, C or 1, T, 2, 2]`` (m^2),
      broadcastable against ``means[..., None]`` (e.g. one isotropic covariance per step shared
      by every component).
    """

    log_weights: Tensor
    means: Tensor
    covs: Tensor

    @property
    def horizon(self) -> int:
        return self.means.shape[-2]

    @property
    def num_components(self) -> int:
        return self.means.shape[-3]

    def first_steps(self, steps: int) -> "TrajectoryMixture":
        """The marginal over the first ``steps`` steps (a mixture of per-step Gaussians
        marginalises step by step)."""
        return TrajectoryMixture(self.log_weights, self.means[..., :steps, :], self.covs[..., :steps, :, :])

    def component_log_probs(self, future: Tensor, mask: Tensor | None = None) -> Tensor:
        """``log prod_k N(y_k; mean_ck, cov_ck)`` per component ``[*b, C]`` for ``future
        [*b, T', 2]`` (``T' <= T``, the first ``T'`` steps), summed over the steps in ``mask
        [*b, T']`` (default all)."""
        steps = future.shape[-2]
        if steps > self.horizon:
            raise ValueError(f"TrajectoryMixture.log_prob: future has {steps} steps, the density {self.horizon}")
        means, covs = self.means[..., :steps, :], self.covs[..., :steps, :, :]
        log_n = gaussian2d_log_prob(future[..., None, :, :], means, covs)  # [*b, C, T']
        if mask is not None:
            log_n = torch.where(mask[..., None, :], log_n, torch.zeros((), dtype=log_n.dtype, device=log_n.device))
        return log_n.sum(-1)

    def log_prob(self, future: Tensor, mask: Tensor | None = None) -> Tensor:
        """``log p(y) [*b]`` of ``future [*b, T', 2]`` over the steps in ``mask`` (see
        :meth:`component_log_probs`); an agent with no step in the mask gets 0 (``p = 1``)."""
        return torch.logsumexp(self.log_weights + self.component_log_probs(future, mask), dim=-1)

    def to(self, device) -> "TrajectoryMixture":
        return TrajectoryMixture(self.log_weights.to(device), self.means.to(device), self.covs.to(device))

    def reshape(self, *shape: int) -> "TrajectoryMixture":
        """Reshape the leading batch dims (those of ``log_weights[..., 0]``); a tensor that
        only broadcasts over them (size-1 leading dims) gets size-1 dims of the new rank."""
        nb = self.log_weights.dim() - 1
        new_shape = self.log_weights[..., 0].reshape(*shape).shape  # checks the number of agents, resolves -1

        def r(v: Tensor, tail: int) -> Tensor:
            lead = v.shape[: v.dim() - tail]
            if all(n == 1 for n in lead):
                return v.reshape(*([1] * len(new_shape)), *v.shape[v.dim() - tail :])
            if len(lead) != nb:
                raise ValueError(f"TrajectoryMixture.reshape: a tensor of shape {tuple(v.shape)} does not follow the batch dims")
            return v.reshape(*new_shape, *v.shape[nb:])

        return TrajectoryMixture(r(self.log_weights, 1), r(self.means, 3), r(self.covs, 4))

    def index(self, idx: Tensor) -> "TrajectoryMixture":
        """Index the (single) leading batch dim with a long tensor ``idx`` of any shape; the
        result has batch dims ``idx.shape`` (broadcast-only tensors keep size-1 dims)."""
        if self.log_weights.dim() != 2:
            raise ValueError("TrajectoryMixture.index needs one batch dim; reshape first")

        B = self.log_weights.shape[0]

        def i(v: Tensor) -> Tensor:
            return v[idx] if v.shape[0] == B else v.reshape(*([1] * idx.dim()), *v.shape[1:])

        return TrajectoryMixture(self.log_weights[idx], self.means[idx], i(self.covs))

    @staticmethod
    def cat(parts: list["TrajectoryMixture"]) -> "TrajectoryMixture":
        """Concatenate along the (single) leading batch dim; a broadcast-only covariance
        (leading size 1) is kept once when every part has the same one."""
        lw = torch.cat([p.log_weights for p in parts], 0)
        means = torch.cat([p.means for p in parts], 0)
        covs = [p.covs for p in parts]
        if all(c.shape[0] == 1 for c in covs) and all(c.shape == covs[0].shape and torch.equal(c, covs[0]) for c in covs):
            cov = covs[0]
        else:
            cov = torch.cat([c.expand(p.log_weights.shape[0], *c.shape[1:]) for c, p in zip(covs, parts)], 0)
        return TrajectoryMixture(lw, means, cov)

    def narrow(self, dim: int, length: int) -> "TrajectoryMixture":
        """The first ``length`` entries of batch dim ``dim`` (tensors that broadcast over it
        are kept as they are)."""
        def n(v: Tensor) -> Tensor:
            return v if v.shape[dim] == 1 else v.narrow(dim, 0, length)

        return TrajectoryMixture(n(self.log_weights), n(self.means), n(self.covs))


__all__ = ["TrajectoryMixture", "gaussian2d_log_prob", "isotropic_cov", "LOG_2PI"]
