"""The fuser of Multi-Predictor Fusion (Veer, Sharma, Pavone, CoRL 2023, Section 3.3 and
Algorithm 1), and :class:`MPF`, which composes any list of predictors with it.

Per agent the fuser keeps a belief ``b`` over ``M >= 2`` predictors. At every new observation
of the agent (the state at ``t + 1``) it scores the one-step predictions each predictor made at
``t`` with a **performance metric** ``Gamma_m >= 0`` (:class:`PerformanceMetric`), updates the
belief with the eta-generalised Bayes rule and mixes it with the prior ``b0`` (the chance that
the agent switches behaviour), then the **belief sampler** takes ``N^m`` of each predictor's
``N`` samples, ``sum_m N^m = N``, as the fused prediction.

Belief update (:meth:`Fuser.update`, all in log space), two forms:

- ``update="paper"`` (Algorithm 1, the default): ``alpha = (Gamma^l b^l) / (Gamma^r b^r)`` and
  ``b' = (alpha^eta, 1) / (1 + alpha^eta)``: the prior belief ratio is raised to ``eta`` as
  well. For ``M`` predictors: ``b'_m ~ (Gamma_m b_m)^eta``.
- ``update="likelihood"`` (Grunwald's eta-generalised Bayes, only the likelihood tempered):
  ``b'_m ~ Gamma_m^eta b_m``.

then ``b = (1 - gamma) b' + gamma b0``. With ``gamma > 0`` every entry stays ``>= gamma b0_m``.
Edge cases, by construction (no NaN, never off the simplex): ``Gamma = 0`` for one predictor
gives it ``b' = 0``; ``Gamma = 0`` for all is the limit of equal ``Gamma -> 0``, the same as
any equal ``Gamma`` (paper form: ``b' ~ b^eta``, which pulls the belief towards uniform for
``eta < 1``; likelihood form: ``b' = b``); a NaN ``Gamma`` carries no information and keeps
``b' = b`` (the other predictors' evidence of that step is discarded: :attr:`MPFOutput.nan_gamma`
marks such steps, counted in ``results.json`` as ``fuser_nan_gamma_steps``); ``Gamma = inf``
for some gives them ``b'`` in proportion to ``b`` (paper form: ``b^eta``) and the others 0.

Frames: the predictions made at ``t`` are in the agent frame at ``t``; the state observed at
``t + 1`` arrives in the frame at ``t + 1`` and is moved exactly into the frame at ``t``
(:func:`geometry.frames.change_frame`).

Belief sampler (:meth:`Fuser.sample_counts`, :meth:`Fuser.combine`): ``sampler="random"`` draws
the N predictor labels from ``b`` (the paper), ``sampler="rounded"`` takes the
largest-remainder rounding of ``N b`` (deterministic). The fused prediction takes the *first*
``N^m`` samples of predictor ``m`` (the paper's choice), which is a draw from the predictor
only if its samples are i.i.d.: :class:`MPF` resamples (or rejects, ``non_iid="error"``)
predictions marked as not i.i.d. (``Prediction.log_weights``, e.g. the learned model's
``per_z`` mode).

Shapes: ``*b`` is the batch shape (``[B]`` per step, ``[B, W]`` over episodes), ``M``
predictors, ``N`` samples, ``T`` steps.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from models.batch import AgentBatch, EpisodeBatch, Prediction
from models.density import LOG_2PI
from geometry.frames import change_frame

UPDATE_FORMS = ("paper", "likelihood")
SAMPLERS = ("random", "rounded")


# ---------------------------------------------------------------------- performance metrics
class PerformanceMetric(nn.Module):
    """``log Gamma [*b]`` of one predictor's predictions made at ``t`` against the position
    observed at ``t + 1`` (both in the frame at ``t``): ``scale * base_log_gamma``.

    ``forward(prediction, observed)``: ``prediction.positions [*b, N, >=1, 2]`` (the first step
    is used), ``prediction.density`` (for metrics with ``needs_density``), ``observed [*b, 2]``
    (m). ``scale`` is the scale of Gamma (1/m for the displacement metrics, a power of the
    likelihood for the likelihood metrics), a parameter ``log_scale`` (so it stays > 0 when
    fine-tuned).
    """

    needs_density = False

    def __init__(self, scale: float = 1.0):
        super().__init__()
        if not scale > 0:
            raise ValueError(f"{type(self).__name__}: scale must be > 0, got {scale}")
        self.log_scale = nn.Parameter(torch.tensor(math.log(scale)))  # scale = exp(log_scale) > 0

    @property
    def scale(self) -> Tensor:
        return self.log_scale.exp()

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, prediction: Prediction, observed: Tensor) -> Tensor:
        return self.scale.to(observed.dtype) * self.base_log_gamma(prediction, observed)


def _one_step_errors(prediction: Prediction, observed: Tensor) -> Tensor:
    """``[*b, N]`` distances (m) of the first predicted step to ``observed``."""
    return torch.linalg.vector_norm(prediction.positions[..., 0, :] - observed[..., None, :], dim=-1)


class ExpNegADE(PerformanceMetric):
    """``Gamma = exp(-scale * ADE)`` with the one-step ADE, the mean over the N samples of the
    distance to the observed position (the paper's suggestion; over one step FDE = ADE)."""

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        return -_one_step_errors(prediction, observed).mean(-1)


class ExpNegMinDistance(PerformanceMetric):
    """``Gamma = exp(-scale * min_i d_i)``: the distance of the closest of the N samples (the
    minFDE of the one-step prediction)."""

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        return -_one_step_errors(prediction, observed).amin(-1)


class KDELikelihood(PerformanceMetric):
    """``Gamma = KDE(observed)``, a Gaussian kernel density of the N one-step samples
    (``log mean_i N(x; x_i, H)``), evaluated in log space.

    Bandwidth ``H = h^2 C + floor^2 I``: ``C`` the samples' covariance (unbiased), ``h =
    N^(-1/6)`` (Scott's rule in 2-D, as ``scipy.stats.gaussian_kde``), ``floor =
    bandwidth_floor`` (m). The floor is what makes it stable: without it, identical samples
    (constant velocity, a planner's single branch) give a singular ``H``, and an observation far
    from every sample underflows ``exp`` to 0, so ``alpha = 0 / 0``. With the floor ``H`` is
    positive definite, and in log space a far observation is a large negative number.
    """

    def __init__(self, scale: float = 1.0, bandwidth_floor: float = 0.1):
        super().__init__(scale)
        if bandwidth_floor < 0:
            raise ValueError(f"KDELikelihood: bandwidth_floor must be >= 0 m, got {bandwidth_floor}")
        self.bandwidth_floor = float(bandwidth_floor)

    def bandwidth(self, samples: Tensor) -> Tensor:
        """``H [*b, 2, 2]`` for ``samples [*b, N, 2]``."""
        N = samples.shape[-2]
        centred = samples - samples.mean(-2, keepdim=True)
        cov = centred.transpose(-1, -2) @ centred / max(N - 1, 1)
        h2 = N ** (-1.0 / 3.0)  # (N^(-1/(d+4)))^2 with d = 2
        eye = torch.eye(2, dtype=samples.dtype, device=samples.device)
        return h2 * cov + self.bandwidth_floor**2 * eye

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        samples = prediction.positions[..., 0, :]  # [*b, N, 2]
        H = self.bandwidth(samples)[..., None, :, :]
        a, b, c = H[..., 0, 0], H[..., 0, 1], H[..., 1, 1]
        det = a * c - b * b
        d = observed[..., None, :] - samples
        maha = (c * d[..., 0] ** 2 - 2.0 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
        log_k = -0.5 * maha - 0.5 * torch.log(det) - LOG_2PI  # [*b, N]
        return torch.logsumexp(log_k, -1) - math.log(samples.shape[-2])


class ExactLikelihood(PerformanceMetric):
    """``Gamma = p_m(x_{t+1})``: each predictor's own one-step density at the observed position
    (``prediction.density``, see :mod:`models.density`), no estimate from samples."""

    needs_density = True

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        if prediction.density is None:
            raise ValueError("ExactLikelihood needs the predictions' density (sample(..., density_steps=1))")
        return prediction.density.first_steps(1).log_prob(observed[..., None, :])


def _safe_norm(d: Tensor, dim: int = -1) -> Tensor:
    """``||d||`` over ``dim`` with a zero (not NaN) gradient where ``d = 0`` (identical samples)."""
    sq = (d * d).sum(dim)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


class EnergyScore(PerformanceMetric):
    """``Gamma = exp(-scale * ES)`` with the energy score of the N one-step samples ``x_i`` at
    the observed ``y``, a proper scoring rule (its expectation under the true distribution of
    ``y`` is lowest for the predictor that has that distribution):

        ES = mean_i ||x_i - y|| - 1 / (2 N (N - 1)) sum_{i != j} ||x_i - x_j||   (m)

    (the unbiased, "fair" estimate; N = 1 leaves the first term). Unlike :class:`ExpNegADE`,
    whose first term alone is lowest for a predictor that puts every sample at the mean, the
    second term rewards the spread a calibrated predictor has: constant velocity's samples, all
    one point, earn nothing there (tests/test_fusion.py). ``coordinate=True`` sums the CRPS of
    each coordinate instead (the same form with ``|.|`` per coordinate)."""

    def __init__(self, scale: float = 1.0, coordinate: bool = False):
        super().__init__(scale)
        self.coordinate = bool(coordinate)

    def base_log_gamma(self, prediction: Prediction, observed: Tensor) -> Tensor:
        x = prediction.positions[..., 0, :]  # [*b, N, 2]
        N = x.shape[-2]
        if self.coordinate:
            to_obs = (x - observed[..., None, :]).abs().sum(-1).mean(-1)
            pair = (x[..., :, None, :] - x[..., None, :, :]).abs().sum(-1)  # [*b, N, N]
        else:
            to_obs = _safe_norm(x - observed[..., None, :]).mean(-1)
            pair = _safe_norm(x[..., :, None, :] - x[..., None, :, :])
        spread = pair.sum((-1, -2)) / (2 * N * (N - 1)) if N > 1 else torch.zeros_like(to_obs)
        return -(to_obs - spread)


PERFORMANCE_METRICS = {
    "ade": ExpNegADE,
    "min_distance": ExpNegMinDistance,
    "kde": KDELikelihood,
    "likelihood": ExactLikelihood,
    "energy": EnergyScore,
}


# ---------------------------------------------------------------------- the fuser
class Fuser(nn.Module):
    """Belief update and belief sampler over ``num_predictors`` predictors (see the module doc).

    Args:
        performance_metric: a :class:`PerformanceMetric` (default :class:`ExpNegADE`).
        num_predictors: ``M >= 2``.
        prior: ``b0`` (``M`` positive entries summing to 1; default uniform).
        eta: learning rate of the eta-generalised Bayes update, in ``(0, 1]`` (paper: 0.1).
        gamma: mixing with the prior, in ``[0, 1)`` (paper: 0.02).
        update: ``"paper"`` (Algorithm 1) or ``"likelihood"`` (only the likelihood tempered).
        sampler: ``"random"`` (N draws from the belief, the paper) or ``"rounded"``.
    """

    def __init__(
        self,
        performance_metric: PerformanceMetric | None = None,
        num_predictors: int = 2,
        prior: Sequence[float] | None = None,
        eta: float = 0.1,
        gamma: float = 0.02,
        update: str = "paper",
        sampler: str = "random",
    ):
        super().__init__()
        if num_predictors < 2:
            raise ValueError(f"Fuser: num_predictors must be >= 2, got {num_predictors}")
        if not 0.0 < eta <= 1.0:
            raise ValueError(f"Fuser: eta must be in (0, 1], got {eta}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"Fuser: gamma must be in [0, 1), got {gamma}")
        if update not in UPDATE_FORMS:
            raise ValueError(f"Fuser: update must be one of {UPDATE_FORMS}, got {update!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"Fuser: sampler must be one of {SAMPLERS}, got {sampler!r}")
        prior_t = torch.full((num_predictors,), 1.0 / num_predictors, dtype=torch.float64)
        if prior is not None and not isinstance(prior, (list, tuple)):
            prior = list(prior)
        if prior is not None:
            prior_t = torch.as_tensor(list(prior), dtype=torch.float64)
            if prior_t.shape != (num_predictors,) or not (prior_t > 0).all() or abs(float(prior_t.sum()) - 1.0) > 1e-6:
                raise ValueError(f"Fuser: prior must be {num_predictors} positive numbers summing to 1, got {list(prior)}")
        self.performance_metric = performance_metric if performance_metric is not None else ExpNegADE()
        self.num_predictors = num_predictors
        self.update_form = update
        self.sampler = sampler
        self.register_buffer("log_prior", prior_t.log().float())
        # parametrised so that fine-tuning keeps them in range: eta = sigmoid(raw) in (0, 1)
        # (eta = 1 is held at 1 - 1e-6), gamma = sigmoid(raw) in (0, 1), log gamma and
        # log(1 - gamma) computed as logsigmoid (no underflow for a tiny gamma); gamma = 0 turns
        # the mixing step off (and is not learnable)
        self.raw_eta = nn.Parameter(torch.tensor(_logit(min(float(eta), 1.0 - 1e-6)), dtype=torch.float64))
        self.mixing = float(gamma) > 0.0
        self.raw_gamma = nn.Parameter(torch.tensor(_logit(float(gamma)) if self.mixing else 0.0, dtype=torch.float64),
                                      requires_grad=self.mixing)

    @property
    def eta(self) -> Tensor:
        return torch.sigmoid(self.raw_eta)

    @property
    def gamma(self) -> Tensor:
        return torch.sigmoid(self.raw_gamma) if self.mixing else torch.zeros_like(self.raw_gamma)

    # ------------------------------------------------------------------ belief update
    def initial_log_belief(self, batch_shape: Sequence[int], device=None) -> Tensor:
        """``log b0`` expanded to ``[*batch_shape, M]``."""
        lp = self.log_prior if device is None else self.log_prior.to(device)
        return lp.expand(*batch_shape, self.num_predictors).clone()

    def update(self, log_belief: Tensor, log_gamma: Tensor) -> Tensor:
        """One belief update (Algorithm 1, lines 10-13) in log space: ``log_belief [*b, M]``
        (the belief at t), ``log_gamma [*b, M]`` (each predictor's performance at t + 1) ->
        the log belief at t + 1."""
        neg_inf = torch.tensor(-math.inf, dtype=log_gamma.dtype, device=log_gamma.device)
        g = torch.where(torch.isnan(log_gamma), neg_inf, log_gamma)
        no_info = torch.isnan(log_gamma).any(-1, keepdim=True)
        pos_inf = g == math.inf
        g = torch.where(pos_inf.any(-1, keepdim=True), torch.where(pos_inf, torch.zeros_like(g), neg_inf), g)
        top = g.amax(-1, keepdim=True)
        # Gamma = 0 for every predictor: the limit of equal Gamma -> 0, i.e. equal Gamma (any
        # common value is shifted away), so log Gamma 0 for all; a common shift changes nothing
        all_zero = top == -math.inf
        g = torch.where(all_zero, torch.zeros_like(g), g - torch.where(all_zero | no_info, torch.zeros_like(top), top))
        eta = self.eta.to(g.dtype)
        log_b = log_belief.to(g.dtype)
        s = eta * (g + log_b) if self.update_form == "paper" else eta * g + log_b
        lse = torch.logsumexp(s, -1, keepdim=True)
        no_info = no_info | (lse == -math.inf)
        posterior = torch.where(no_info, log_b, s - torch.where(no_info, torch.zeros_like(lse), lse))
        if not self.mixing:
            return posterior
        keep = nn.functional.logsigmoid(-self.raw_gamma).to(g.dtype)  # log(1 - gamma)
        switch = nn.functional.logsigmoid(self.raw_gamma).to(g.dtype)  # log gamma
        mixed = torch.logaddexp(keep + posterior, switch + self.log_prior.to(g))
        return mixed - torch.logsumexp(mixed, -1, keepdim=True)  # exact normalisation (rounding only)

    # ------------------------------------------------------------------ belief sampler
    def draw_uniforms(self, batch_shape: tuple[int, ...], num_samples: int, device: torch.device,
                      generator: torch.Generator | None = None) -> Tensor | None:
        """The uniforms ``[*b, N]`` the random sampler thresholds (``None`` for ``rounded``),
        drawn from ``generator`` (on its device), returned on ``device``."""
        if self.sampler == "rounded":
            return None
        gen_device = generator.device if generator is not None else device
        return torch.rand((*batch_shape, num_samples), generator=generator, device=gen_device).to(device)

    def sample_counts(self, log_belief: Tensor, num_samples: int, generator: torch.Generator | None = None,
                      uniforms: Tensor | None = None) -> Tensor:
        """``N^m`` per predictor ``[*b, M]`` (long, summing to ``num_samples``). The random
        sampler labels sample ``j`` with the predictor whose belief interval holds ``u_j``
        (``uniforms [*b, N]``, drawn here from ``generator`` when not given): two beliefs
        sampled with the same uniforms (common random numbers) differ in their counts only where
        the beliefs differ."""
        belief = log_belief.exp()
        M, N = belief.shape[-1], num_samples
        if self.sampler == "rounded":
            raw = belief * N
            floor = raw.floor()
            rest = N - floor.sum(-1, keepdim=True)
            order = torch.argsort(floor - raw, dim=-1, stable=True)  # largest remainder first, ties by index
            rank = torch.argsort(order, dim=-1)
            return (floor + (rank < rest).to(floor.dtype)).long()
        if uniforms is None:
            u = self.draw_uniforms(belief.shape[:-1], N, belief.device, generator)
        else:
            if uniforms.shape != (*belief.shape[:-1], N):
                raise ValueError(f"sample_counts: uniforms must be {(*belief.shape[:-1], N)}, got {tuple(uniforms.shape)}")
            u = uniforms.to(belief.device)
        cdf = belief.cumsum(-1)
        cdf = torch.cat((cdf[..., :-1], torch.ones_like(cdf[..., -1:])), -1).contiguous()
        label = torch.searchsorted(cdf, u.to(cdf.dtype).contiguous(), right=True).clamp(max=M - 1)
        return nn.functional.one_hot(label, M).sum(-2)

    @staticmethod
    def combine(predictions: Sequence[Prediction], counts: Tensor) -> tuple[Prediction, Tensor]:
        """The fused prediction: the first ``counts[..., m]`` samples of ``predictions[m]`` in
        predictor order (``[*b, N, T, 2]``), and the predictor of every fused sample ``[*b, N]``."""
        positions = torch.stack([p.positions for p in predictions], -4)  # [*b, M, N, T, 2]
        headings = torch.stack([p.headings for p in predictions], -3)  # [*b, M, N, T]
        M, N, T = positions.shape[-4], positions.shape[-3], positions.shape[-2]
        b = positions.shape[:-4]
        cum = counts.cumsum(-1)
        slot = torch.arange(N, device=counts.device)
        source = (cum[..., None, :] <= slot[:, None]).sum(-1).clamp(max=M - 1)  # [*b, N]
        start = (cum - counts).gather(-1, source)
        index = source * N + (slot - start)  # into the M * N stacked samples
        pos = positions.reshape(*b, M * N, T, 2).gather(-3, index[..., None, None].expand(*b, N, T, 2))
        head = headings.reshape(*b, M * N, T).gather(-2, index[..., None].expand(*b, N, T))
        return Prediction(pos, head), source


# ---------------------------------------------------------------------- MPF
@dataclass
class FusionState:
    """What the per-step API carries from one observation of the agents to the next.

    - ``log_belief [B, M]``; ``previous``: each predictor's first-step prediction made at the
      last step (``positions [B, N, 1, 2]``, the density over one step where needed);
    - ``origin [B, 3]`` world pose of the frame of ``previous``; ``recording, agent, t [B]``
      the identity of the last sample; ``active [B]`` the slot held a valid sample.
    """

    log_belief: Tensor
    previous: list[Prediction]
    origin: Tensor
    recording: Tensor
    agent: Tensor
    t: Tensor
    active: Tensor

    @property
    def belief(self) -> Tensor:
        return self.log_belief.exp()


@dataclass
class MPFOutput:
    """MPF's output for a batch of shape ``*b`` (``[B]`` per step, ``[B, W]`` over episodes).

    - ``prediction``: the fused samples ``[*b, N, T, 2]``; ``source [*b, N]`` the predictor of
      each; ``counts [*b, M]`` the ``N^m``.
    - ``predictions``: every predictor's own samples, by name.
    - ``log_belief [*b, M]``: the belief the fused samples were drawn with (after the update
      from the state observed at this step); ``log_gamma [*b, M]`` the performance metric of
      that update (0 where ``updated`` is false); ``updated [*b]`` the belief was updated here
      (false at an episode's first step, where it is ``b0``).
    - ``uniforms [*b, N]``: the uniforms the random sampler drew the counts with (``None`` for
      the rounded sampler): :meth:`Fuser.sample_counts` with them and another belief (the
      static mixture's ``b0``) gives that belief's counts with common random numbers.
    """

    prediction: Prediction
    predictions: dict[str, Prediction]
    log_belief: Tensor
    log_gamma: Tensor
    updated: Tensor
    counts: Tensor
    source: Tensor
    names: list[str] = field(default_factory=list)
    uniforms: Tensor | None = None

    @property
    def belief(self) -> Tensor:
        return self.log_belief.exp()

    @property
    def nan_gamma(self) -> Tensor:
        """``[*b]``: the belief was updated here with a NaN ``Gamma`` for some predictor, so the
        update kept the belief and discarded the other predictors' evidence of that step."""
        return torch.isnan(self.log_gamma).any(-1) & self.updated


def first_step(prediction: Prediction) -> Prediction:
    """The first predicted step (what the next update scores) of a prediction."""
    density = None if prediction.density is None else prediction.density.first_steps(1)
    return Prediction(prediction.positions[..., :1, :], prediction.headings[..., :1], None, density)


class MPF(nn.Module):
    """Multi-Predictor Fusion of ``predictors`` (an ordered mapping name -> predictor, at least
    two) with ``fuser``; ``num_samples`` N per predictor and for the fused prediction.

    Every predictor has ``sample(batch, num_samples, generator=..., density_steps=..., **kw)``
    (``sample_kwargs[name]`` holds its extra arguments, e.g. ``{"mode": "z_sample"}``) and
    ``log_prob(batch, future, mask)``. ``non_iid``: what to do with predictions that are not
    i.i.d. (``Prediction.log_weights`` set): ``"resample"`` (N draws with replacement by their
    weights) or ``"error"``. ``max_batch``: the predictors are called on at most this many
    samples at a time (a whole episode batch is split; on CPU, batches of a few hundred run
    faster per sample than thousands; ``None``: one call). ``evidence_gradient``: whether the
    gradient of a loss on the belief flows into the predictions that the performance metric
    scores (default false: the belief is differentiable in the fuser's eta, gamma and scale of
    Gamma, and each predictor learns only through its own density; with it, a predictor that
    explains the data worse than another one can lower a fused likelihood by making its own
    one-step predictions worse, so that the fuser trusts the other one: the reason it is off,
    argued, not measured; tests/test_finetune.py::test_evidence_gradient_switch checks only
    which gradients flow, i.e. that the belief's gradient reaches the scored predictions only
    with it on and the fuser's parameters either way).

    APIs: :meth:`step` (online: one call per new observation of ``B`` agents, the
    :class:`FusionState` passed in and out) and :meth:`forward` (whole
    :class:`EpisodeBatch` ``[B, W]``: the predictors run once on all ``B * W`` samples, the
    belief is scanned over ``W``). Both give the same beliefs for the same predictions
    (:meth:`fuse_step`, :meth:`fuse_episode`).
    """

    def __init__(
        self,
        predictors: Mapping[str, nn.Module],
        fuser: Fuser,
        num_samples: int = 20,
        sample_kwargs: Mapping[str, Mapping] | None = None,
        non_iid: str = "resample",
        max_batch: int | None = 256,
        evidence_gradient: bool = False,
    ):
        super().__init__()
        if max_batch is not None and max_batch < 1:
            raise ValueError(f"MPF: max_batch must be >= 1 or None, got {max_batch}")
        if len(predictors) < 2:
            raise ValueError(f"MPF fuses at least two predictors, got {list(predictors)}")
        if fuser.num_predictors != len(predictors):
            raise ValueError(f"MPF: the fuser is built for {fuser.num_predictors} predictors, got {len(predictors)}: {list(predictors)}")
        if num_samples < 1:
            raise ValueError(f"MPF: num_samples must be >= 1, got {num_samples}")
        if non_iid not in ("resample", "error"):
            raise ValueError(f"MPF: non_iid must be 'resample' or 'error', got {non_iid!r}")
        kwargs = {k: dict(v) for k, v in (sample_kwargs or {}).items()}
        if unknown := set(kwargs) - set(predictors):
            raise ValueError(f"MPF: sample_kwargs for unknown predictors {sorted(unknown)}")
        for name, predictor in predictors.items():
            if not hasattr(predictor, "sample"):
                raise TypeError(f"MPF: predictor {name!r} has no sample(batch, num_samples)")
            if fuser.performance_metric.needs_density and not hasattr(predictor, "density"):
                raise TypeError(f"MPF: the performance metric needs a density, predictor {name!r} has none")
            if non_iid == "error" and kwargs.get(name, {}).get("mode") == "per_z":
                raise ValueError(f"MPF: predictor {name!r} samples one trajectory per latent (mode='per_z'), not "
                                 "i.i.d.; use mode='z_sample' (or 'full_dist') or non_iid='resample'")
        self.predictors = nn.ModuleDict(dict(predictors))
        self.fuser = fuser
        self.num_samples = num_samples
        self.sample_kwargs = kwargs
        self.non_iid = non_iid
        self.max_batch = max_batch
        self.evidence_gradient = evidence_gradient

    @property
    def names(self) -> list[str]:
        return list(self.predictors.keys())

    # ------------------------------------------------------------------ predictors
    def _iid(self, name: str, prediction: Prediction, generator: torch.Generator | None) -> Prediction:
        if prediction.iid:
            return prediction
        if self.non_iid == "error":
            raise ValueError(f"MPF: predictor {name!r} returned weighted (not i.i.d.) samples")
        lw = prediction.log_weights
        N = prediction.num_samples
        probs = lw.exp().reshape(-1, lw.shape[-1])
        index = torch.multinomial(probs, N, replacement=True, generator=generator).reshape(lw.shape)
        T = prediction.positions.shape[-2]
        pos = prediction.positions.gather(-3, index[..., None, None].expand(*index.shape, T, 2))
        head = prediction.headings.gather(-2, index[..., None].expand(*index.shape, T))
        return Prediction(pos, head, None, prediction.density)

    def predict(self, batch: AgentBatch, generator: torch.Generator | None = None,
                timings: dict[str, float] | None = None, density_steps: int | None = None) -> dict[str, Prediction]:
        """Every predictor's ``N`` i.i.d. samples for ``batch`` (any batch shape), with the
        density over the first ``density_steps`` steps attached (default: one step where the
        performance metric needs it, none otherwise; the whole horizon for the fused
        likelihood). ``timings``, if given, accumulates the seconds spent in each predictor
        (synchronised on CUDA)."""
        if density_steps is None:
            density_steps = 1 if self.fuser.performance_metric.needs_density else 0
        shape = batch.batch_shape
        flat = batch.flatten() if len(shape) != 1 else batch
        n = len(flat)
        step = n if self.max_batch is None or n <= self.max_batch else self.max_batch
        chunks = [flat.index(slice(i, i + step)) for i in range(0, n, step)] if n > step else [flat]
        out = {}
        for name, predictor in self.predictors.items():
            start = sync_clock(batch.device) if timings is not None else 0.0
            kw = {**self.sample_kwargs.get(name, {}), "density_steps": density_steps}
            parts = [self._iid(name, predictor.sample(c, self.num_samples, generator=generator, **kw), generator) for c in chunks]
            pred = parts[0] if len(parts) == 1 else Prediction.cat(parts)
            out[name] = pred.reshape(*shape) if len(shape) != 1 else pred
            if timings is not None:
                timings[name] = timings.get(name, 0.0) + sync_clock(batch.device) - start
        return out

    def _log_gamma(self, previous: Sequence[Prediction], observed: Tensor) -> Tensor:
        metric = self.fuser.performance_metric
        if not self.evidence_gradient:
            previous = [_detached(p) for p in previous]
        return torch.stack([metric(p, observed) for p in previous], -1)

    # ------------------------------------------------------------------ per step
    def fuse_step(self, batch: AgentBatch, predictions: Mapping[str, Prediction], state: FusionState | None = None,
                  valid: Tensor | None = None, generator: torch.Generator | None = None) -> tuple[MPFOutput, FusionState]:
        """Update the belief of ``B`` agents from ``state`` (the predictions of their last
        step) and their new samples ``batch`` (``batch_shape [B]``), then fuse
        ``predictions`` (every predictor's samples for ``batch``).

        A slot continues its episode when it held a valid sample at the last step of the same
        (recording, agent) at ``t - 1``; then its belief is updated. A valid slot that does not
        continue starts a new episode at ``b0``; an invalid slot (``valid`` false) keeps its
        belief and is not updated."""
        preds = [predictions[n] for n in self.names]
        B = batch.batch_shape[0]
        device = batch.device
        valid = torch.ones(B, dtype=torch.bool, device=device) if valid is None else valid.to(device)
        prior = self.fuser.initial_log_belief((B,), device)
        log_gamma = torch.zeros(B, len(preds), device=device)
        if state is None:
            cont = torch.zeros(B, dtype=torch.bool, device=device)
            log_belief = prior
        else:
            cont = (state.active & valid & (batch.t == state.t + 1) & (batch.agent == state.agent)
                    & (batch.recording == state.recording))
            observed = change_frame(batch.current_state[..., :2], batch.origin, state.origin)
            log_gamma = self._log_gamma(state.previous, observed)
            updated = self.fuser.update(state.log_belief, log_gamma)
            log_belief = torch.where(cont[:, None], updated, torch.where(valid[:, None], prior, state.log_belief))
            log_gamma = torch.where(cont[:, None], log_gamma, torch.zeros_like(log_gamma))
        uniforms = self.fuser.draw_uniforms(log_belief.shape[:-1], self.num_samples, log_belief.device, generator)
        counts = self.fuser.sample_counts(log_belief, self.num_samples, uniforms=uniforms)
        fused, source = self.fuser.combine(preds, counts)
        out = MPFOutput(fused, dict(zip(self.names, preds)), log_belief, log_gamma, cont, counts, source, self.names,
                        uniforms)
        new_state = FusionState(log_belief, [first_step(p) for p in preds], batch.origin, batch.recording,
                                batch.agent, batch.t, valid)
        return out, new_state

    def step(self, batch: AgentBatch, state: FusionState | None = None, valid: Tensor | None = None,
             generator: torch.Generator | None = None) -> tuple[MPFOutput, FusionState]:
        """Online MPF for one new observation of ``B`` agents: sample every predictor on
        ``batch`` and :meth:`fuse_step`. Start with ``state=None``."""
        return self.fuse_step(batch, self.predict(batch, generator), state, valid, generator)

    # ------------------------------------------------------------------ whole episodes
    def fuse_episode(self, episodes: EpisodeBatch, predictions: Mapping[str, Prediction],
                     generator: torch.Generator | None = None, timings: dict[str, float] | None = None,
                     uniforms: Tensor | None = None) -> MPFOutput:
        """Beliefs and fused samples over ``episodes`` ``[B, W]`` from every predictor's
        samples ``predictions`` (batch shape ``[B, W]``): the same beliefs as :meth:`fuse_step`
        called for ``w = 0 .. W-1`` with ``valid = episodes.mask[:, w]``. ``uniforms [B, W, N]``:
        the random sampler's uniforms (default: drawn from ``generator``)."""
        start = sync_clock(episodes.mask.device) if timings is not None else 0.0
        s = episodes.samples
        mask = episodes.mask
        B, W = mask.shape
        preds = [predictions[n] for n in self.names]
        M = len(preds)
        prior = self.fuser.initial_log_belief((B,), mask.device)
        # the state observed at w + 1, in the frame of w, against the predictions made at w
        if W > 1:
            observed = change_frame(s.current_state[:, 1:, :2], s.origin[:, 1:], s.origin[:, :-1])  # [B, W-1, 2]
            log_gamma_next = self._log_gamma([first_step(_index_steps(p, W - 1)) for p in preds], observed)  # [B, W-1, M]
        else:
            log_gamma_next = prior.new_zeros(B, 0, M)
        cont = (mask[:, 1:] & mask[:, :-1] & (s.t[:, 1:] == s.t[:, :-1] + 1) & (s.agent[:, 1:] == s.agent[:, :-1])
                & (s.recording[:, 1:] == s.recording[:, :-1]))  # [B, W-1]
        beliefs = [prior]
        log_belief = prior
        for w in range(1, W):
            updated = self.fuser.update(log_belief, log_gamma_next[:, w - 1])
            log_belief = torch.where(cont[:, w - 1, None], updated, torch.where(mask[:, w, None], prior, log_belief))
            beliefs.append(log_belief)
        log_belief = torch.stack(beliefs, 1)  # [B, W, M]
        zeros = log_gamma_next.new_zeros(B, 1, M)
        log_gamma = torch.where(cont[..., None], log_gamma_next, torch.zeros_like(log_gamma_next))
        log_gamma = torch.cat((zeros, log_gamma), 1)
        updated = torch.cat((torch.zeros(B, 1, dtype=torch.bool, device=mask.device), cont), 1)
        if uniforms is None:
            uniforms = self.fuser.draw_uniforms(log_belief.shape[:-1], self.num_samples, log_belief.device, generator)
        counts = self.fuser.sample_counts(log_belief, self.num_samples, uniforms=uniforms)
        fused, source = self.fuser.combine(preds, counts)
        if timings is not None:
            timings["fuser"] = timings.get("fuser", 0.0) + sync_clock(mask.device) - start
        return MPFOutput(fused, dict(zip(self.names, preds)), log_belief, log_gamma, updated, counts, source, self.names,
                         uniforms)

    def forward(self, episodes: EpisodeBatch, generator: torch.Generator | None = None,
                timings: dict[str, float] | None = None) -> MPFOutput:
        """Whole-episode MPF: every predictor on all valid samples of the batch at once (the
        padding is not computed), then :meth:`fuse_episode`."""
        predictions = self.predict_episodes(episodes, generator, timings)
        return self.fuse_episode(episodes, predictions, generator, timings)

    def predict_episodes(self, episodes: EpisodeBatch, generator: torch.Generator | None = None,
                         timings: dict[str, float] | None = None, density_steps: int | None = None) -> dict[str, Prediction]:
        """:meth:`predict` over the valid samples of ``episodes`` only, returned with batch
        shape ``[B, W]`` (a padded step repeats its episode's last valid one)."""
        compact, index = compact_episodes(episodes)
        preds = self.predict(compact, generator, timings, density_steps)
        return {name: p.index(index) for name, p in preds.items()}

    # ------------------------------------------------------------------ likelihood
    def fused_log_likelihood(self, predictions: Mapping[str, Prediction], log_belief: Tensor, future: Tensor,
                             mask: Tensor | None = None) -> Tensor:
        """``log sum_m b_m p_m(y) [*b]`` from the densities attached to ``predictions``
        (:meth:`predict` with ``density_steps`` covering ``future [*b, T, 2]``): the fused
        mixture's likelihood without running the predictors again. Differentiable in every
        predictor's density and, through ``log_belief``, in the fuser."""
        per = []
        for name in self.names:
            density = predictions[name].density
            if density is None or density.horizon < future.shape[-2]:
                raise ValueError(f"fused_log_likelihood: predictions of {name!r} carry no density over {future.shape[-2]} steps")
            per.append(density.log_prob(future, mask))
        return torch.logsumexp(log_belief + torch.stack(per, -1), -1)

    def log_prob(self, batch: AgentBatch, log_belief: Tensor, future: Tensor | None = None,
                 mask: Tensor | None = None) -> Tensor:
        """``log sum_m b_m p_m(y) [*b]``: the fused mixture's log-likelihood of ``future
        [*b, T, 2]`` (default ``batch.fut`` over ``batch.fut_mask``) with ``log_belief
        [*b, M]`` (e.g. :attr:`MPFOutput.log_belief`) and every predictor's ``log_prob``."""
        if future is None:
            future, mask = batch.fut[..., :2], batch.fut_mask if mask is None else mask
        per = torch.stack([p.log_prob(batch, future, mask) for p in self.predictors.values()], -1)
        return torch.logsumexp(log_belief + per, -1)


def _detached(prediction: Prediction) -> Prediction:
    d = prediction.density
    density = None if d is None else d.detach()
    return Prediction(prediction.positions.detach(), prediction.headings.detach(), None, density)


def compact_episodes(episodes: EpisodeBatch) -> tuple[AgentBatch, Tensor]:
    """The valid samples of ``episodes`` as a flat batch ``[V]``, and ``index [B, W]`` into it
    (a padded step points at its episode's last valid sample)."""
    mask = episodes.mask
    B, W = mask.shape
    flat = mask.reshape(-1)
    rank = (flat.cumsum(0) - 1).reshape(B, W)
    last = (mask.sum(1) - 1).clamp(min=0)
    step = torch.minimum(torch.arange(W, device=mask.device)[None], last[:, None])
    index = rank.gather(1, step).clamp(min=0)
    return episodes.samples.flatten().index(flat), index


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)


def _index_steps(prediction: Prediction, steps: int) -> Prediction:
    """The first ``steps`` episode steps (dim 1) of a ``[B, W, ...]`` prediction."""
    density = None if prediction.density is None else prediction.density.narrow(1, steps)
    return Prediction(prediction.positions[:, :steps], prediction.headings[:, :steps], None, density)


def sync_clock(device) -> float:
    """``time.perf_counter()`` after the device's queued work (CUDA) has finished."""
    import time

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


__all__ = [
    "PerformanceMetric", "ExpNegADE", "ExpNegMinDistance", "KDELikelihood", "ExactLikelihood", "EnergyScore",
    "PERFORMANCE_METRICS",
    "Fuser", "MPF", "MPFOutput", "FusionState", "first_step", "compact_episodes", "sync_clock", "UPDATE_FORMS", "SAMPLERS",
]
