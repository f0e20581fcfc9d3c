"""Predictive densities over future positions: one mixture type shared by every predictor.

Each predictor's distribution over the future positions ``y [T, 2]`` of an agent is (exactly,
or in the predictor's own approximation) a finite mixture of Gaussians over the whole future,

    p(y) = sum_c w_c N(y; mean_c, Sigma_c),

- the learned CVAE: one component per latent value z (``w = p(z|x)``), the control Gaussians
  propagated through the linearised dynamics: a joint Gaussian over the steps, whose steps are
  correlated (each step's position depends on every earlier control; ``joint_covs``)
  (:mod:`models.trajectron`);
- the RH predictor: one component per tree branch (``w`` the Boltzmann probabilities), an
  isotropic Gaussian of learnable spread around each branch, independent per step
  (:mod:`models.rh_predictor`);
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
    """``p(y) = sum_c exp(log_weights_c) N(y; means_c, Sigma_c)`` per agent, each component a
    Gaussian over the whole future ``y [T, 2]``.

    - ``log_weights [*b, C]``: normalised log mixture weights (``-inf`` for an unused component;
      at least one finite per agent).
    - ``means [*b, C, T, 2]`` (m, agent frame); ``covs [*b or 1s, C or 1, T, 2, 2]`` (m^2), each
      step's marginal covariance, broadcastable against ``means[..., None]`` (e.g. one isotropic
      covariance per step shared by every component).
    - ``joint_covs [*b, C, 2T, 2T]`` (m^2, optional): each component's joint covariance over
      the steps, time-major (entry ``2k + d`` is coordinate ``d`` of step ``k``; its 2 x 2
      diagonal blocks are ``covs``). Without it the steps of a component are independent
      (``Sigma_c`` block-diagonal: the RH predictor's and constant velocity's densities are
      defined so); the learned predictor's linearised dynamics correlate them and give it.
    """

    log_weights: Tensor
    means: Tensor
    covs: Tensor
    joint_covs: Tensor | None = None

    @property
    def horizon(self) -> int:
        return self.means.shape[-2]

    @property
    def num_components(self) -> int:
        return self.means.shape[-3]

    def first_steps(self, steps: int) -> "TrajectoryMixture":
        """The marginal over the first ``steps`` steps (a Gaussian's marginal is its leading
        block; one step's is its ``covs``, so the joint is dropped there)."""
        joint = None if self.joint_covs is None or steps <= 1 else self.joint_covs[..., : 2 * steps, : 2 * steps]
        return TrajectoryMixture(self.log_weights, self.means[..., :steps, :], self.covs[..., :steps, :, :], joint)

    def component_log_probs(self, future: Tensor, mask: Tensor | None = None) -> Tensor:
        """``log N(y; mean_c, Sigma_c)`` per component ``[*b, C]`` for ``future [*b, T', 2]``
        (``T' <= T``, the first ``T'`` steps), marginalised onto the steps in ``mask [*b, T']``
        (default all): with ``joint_covs`` the joint Gaussian of those steps (float64 Cholesky
        of the observed block), else the product of the per-step Gaussians."""
        steps = future.shape[-2]
        if steps > self.horizon:
            raise ValueError(f"TrajectoryMixture.log_prob: future has {steps} steps, the density {self.horizon}")
        means, covs = self.means[..., :steps, :], self.covs[..., :steps, :, :]
        if self.joint_covs is not None:
            return _joint_log_prob(future[..., None, :, :] - means, self.joint_covs[..., : 2 * steps, : 2 * steps], mask)
        log_n = gaussian2d_log_prob(future[..., None, :, :], means, covs)  # [*b, C, T']
        if mask is not None:
            log_n = torch.where(mask[..., None, :], log_n, torch.zeros((), dtype=log_n.dtype, device=log_n.device))
        return log_n.sum(-1)

    def log_prob(self, future: Tensor, mask: Tensor | None = None) -> Tensor:
        """``log p(y) [*b]`` of ``future [*b, T', 2]`` over the steps in ``mask`` (see
        :meth:`component_log_probs`); an agent with no step in the mask gets 0 (``p = 1``)."""
        return torch.logsumexp(self.log_weights + self.component_log_probs(future, mask), dim=-1)

    def to(self, device) -> "TrajectoryMixture":
        return TrajectoryMixture(self.log_weights.to(device), self.means.to(device), self.covs.to(device),
                                 None if self.joint_covs is None else self.joint_covs.to(device))

    def detach(self) -> "TrajectoryMixture":
        return TrajectoryMixture(self.log_weights.detach(), self.means.detach(), self.covs.detach(),
                                 None if self.joint_covs is None else self.joint_covs.detach())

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

        return TrajectoryMixture(r(self.log_weights, 1), r(self.means, 3), r(self.covs, 4),
                                 None if self.joint_covs is None else r(self.joint_covs, 3))

    def index(self, idx: Tensor) -> "TrajectoryMixture":
        """Index the (single) leading batch dim with a long tensor ``idx`` of any shape; the
        result has batch dims ``idx.shape`` (broadcast-only tensors keep size-1 dims)."""
        if self.log_weights.dim() != 2:
            raise ValueError("TrajectoryMixture.index needs one batch dim; reshape first")

        B = self.log_weights.shape[0]

        def i(v: Tensor) -> Tensor:
            return v[idx] if v.shape[0] == B else v.reshape(*([1] * idx.dim()), *v.shape[1:])

        return TrajectoryMixture(self.log_weights[idx], self.means[idx], i(self.covs),
                                 None if self.joint_covs is None else self.joint_covs[idx])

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
        joints = [p.joint_covs for p in parts]
        if any(j is None for j in joints) and not all(j is None for j in joints):
            raise ValueError("TrajectoryMixture.cat: some parts have joint covariances and some not")
        return TrajectoryMixture(lw, means, cov, None if joints[0] is None else torch.cat(joints, 0))

    def narrow(self, dim: int, length: int) -> "TrajectoryMixture":
        """The first ``length`` entries of batch dim ``dim`` (tensors that broadcast over it
        are kept as they are)."""
        def n(v: Tensor) -> Tensor:
            return v if v.shape[dim] == 1 else v.narrow(dim, 0, length)

        return TrajectoryMixture(n(self.log_weights), n(self.means), n(self.covs),
                                 None if self.joint_covs is None else n(self.joint_covs))


def _joint_log_prob(residual: Tensor, joint: Tensor, mask: Tensor | None) -> Tensor:
    """``log N(r; 0, S)`` of ``residual [*b, C, T, 2]`` under ``joint [*b, C, 2T, 2T]`` on the
    steps in ``mask [*b, T]`` -> ``[*b, C]``: the unobserved coordinates get residual 0, unit
    variance and no correlation, which adds nothing to the quadratic form or the log
    determinant, and are left out of the ``log 2 pi`` count: the observed block's density."""
    dtype = residual.dtype
    r = residual.flatten(-2).double()  # [*b, C, 2T], time-major
    S = joint.double()
    n = r.shape[-1]
    if mask is not None and bool(mask.all()):  # every step observed: the unmasked path (half the work)
        mask = None
    if mask is not None:
        m = mask.repeat_interleave(2, -1)[..., None, :]  # [*b, 1, 2T]
        r = torch.where(m, r, torch.zeros((), dtype=r.dtype, device=r.device))
        both = m[..., :, None] & m[..., None, :]
        eye = torch.eye(n, dtype=S.dtype, device=S.device)
        S = torch.where(both, S, eye)
        count = m.sum(-1).to(r.dtype)  # [*b, 1]
    else:
        count = torch.full(r.shape[:-1], float(n), dtype=r.dtype, device=r.device)
    L = torch.linalg.cholesky(S)
    z = torch.linalg.solve_triangular(L, r[..., None], upper=False)[..., 0]
    log_det = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return (-0.5 * ((z * z).sum(-1) + log_det) - 0.5 * count * LOG_2PI).to(dtype)


__all__ = ["TrajectoryMixture", "gaussian2d_log_prob", "isotropic_cov", "LOG_2PI"]
