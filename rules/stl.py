"""Batched Signal Temporal Logic (STL) robustness.

Signals are tensors ``[..., T]`` (any leading batch dims, e.g. agents x branches x rules) with
time on the last axis, index 0 the first (current-most) step. Every formula maps its input to a
robustness *trace* ``[..., T]``: ``trace[..., t]`` is the robustness of the formula evaluated on
the signal from step ``t`` on; :meth:`Formula.robustness` is the trace at ``t = 0``
(``[...]``). Positive robustness means satisfied.

Temporal operators use step intervals ``[a, b]`` (``b = None`` for unbounded) relative to ``t``;
beyond its last step a signal holds its last value, so the window of step ``t`` is
``{min(tau, T - 1) : t + a <= tau <= t + b}`` (this matches ``stlcgpp`` with
``padding="last"``). Everything is vectorised: windows are gathered with one index tensor (or a
reversed cumulative min/max for unbounded exact operators), never a Python loop over time.

Min/max are exact (``approx="true"``) or smooth with a temperature ``tau > 0`` (smaller is
sharper, ``tau -> 0`` recovers the exact value):

- ``approx="logsumexp"``: ``max ~ tau * logsumexp(x / tau)``, ``min ~ -tau * logsumexp(-x / tau)``;
- ``approx="softmax"``: ``max ~ sum softmax(x / tau) * x`` (and its mirror for min).

(``stlcgpp`` calls ``1 / tau`` its "temperature".)
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from torch import Tensor

APPROX_METHODS = ("true", "logsumexp", "softmax")


# ---------------------------------------------------------------------------- reductions
def soft_max(
    x: Tensor, dim: int = -1, approx: str = "true", temperature: float | Tensor = 1.0, valid: Tensor | None = None
) -> Tensor:
    """(Smooth) maximum of ``x`` along ``dim`` (removed), over the entries where ``valid``
    (broadcastable bool, at least one true per reduction) if given."""
    if approx not in APPROX_METHODS:
        raise ValueError(f"approx must be one of {APPROX_METHODS}, got {approx!r}")
    if approx == "true":
        return (x if valid is None else x.masked_fill(~valid, float("-inf"))).amax(dim)
    z = x / temperature
    if valid is not None:
        z = z.masked_fill(~valid, float("-inf"))
    if approx == "logsumexp":
        return temperature * torch.logsumexp(z, dim)
    return (torch.softmax(z, dim) * (x if valid is None else x.masked_fill(~valid, 0.0))).sum(dim)


def soft_min(
    x: Tensor, dim: int = -1, approx: str = "true", temperature: float | Tensor = 1.0, valid: Tensor | None = None
) -> Tensor:
    """(Smooth) minimum of ``x`` along ``dim``; see :func:`soft_max`."""
    if approx == "true":
        return (x if valid is None else x.masked_fill(~valid, float("inf"))).amin(dim)
    return -soft_max(-x, dim, approx, temperature, valid)


def masked_min(x: Tensor, mask: Tensor, dim: int = -1, empty: float = 1e3) -> Tensor:
    """Exact minimum of ``x`` over the entries where ``mask`` is true; ``empty`` where none is."""
    return torch.where(mask, x, torch.full_like(x, empty)).amin(dim)


# ---------------------------------------------------------------------------- formulas
class Formula:
    """Base class: ``robustness_trace(inputs) -> [..., T]``; compose with ``&``, ``|``, ``~``."""

    def robustness_trace(self, inputs: Any, approx: str = "true", temperature: float | Tensor = 1.0) -> Tensor:
        raise NotImplementedError

    def robustness(self, inputs: Any, approx: str = "true", temperature: float | Tensor = 1.0) -> Tensor:
        """Robustness at the first step, ``[...]``."""
        return self.robustness_trace(inputs, approx, temperature)[..., 0]

    def __call__(self, inputs: Any, approx: str = "true", temperature: float | Tensor = 1.0) -> Tensor:
        return self.robustness(inputs, approx, temperature)

    def __and__(self, other: "Formula") -> "Formula":
        return And(self, other)

    def __or__(self, other: "Formula") -> "Formula":
        return Or(self, other)

    def __invert__(self) -> "Formula":
        return Not(self)


SignalFn = Callable[[Any], Tensor] | str | None


def _signal(source: SignalFn, inputs: Any) -> Tensor:
    if source is None:
        return inputs
    if isinstance(source, str):
        return inputs[source]
    return source(inputs)


class Predicate(Formula):
    """Atomic formula whose robustness trace is ``fn(inputs)`` ``[..., T]`` itself.

    ``fn`` is a callable, a key (``inputs[key]``) or ``None`` (``inputs`` is the signal)."""

    def __init__(self, fn: SignalFn = None, name: str = "x"):
        self.fn, self.name = fn, name

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return _signal(self.fn, inputs)

    def __repr__(self) -> str:
        return self.name


class GreaterThan(Predicate):
    """``signal > threshold``: robustness ``signal - threshold``."""

    def __init__(self, fn: SignalFn = None, threshold: float | Tensor = 0.0, name: str = "x"):
        super().__init__(fn, name)
        self.threshold = threshold

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return _signal(self.fn, inputs) - self.threshold

    def __repr__(self) -> str:
        return f"({self.name} > {self.threshold})"


class LessThan(Predicate):
    """``signal < threshold``: robustness ``threshold - signal``."""

    def __init__(self, fn: SignalFn = None, threshold: float | Tensor = 0.0, name: str = "x"):
        super().__init__(fn, name)
        self.threshold = threshold

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return self.threshold - _signal(self.fn, inputs)

    def __repr__(self) -> str:
        return f"({self.name} < {self.threshold})"


class Not(Formula):
    def __init__(self, subformula: Formula):
        self.subformula = subformula

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return -self.subformula.robustness_trace(inputs, approx, temperature)

    def __repr__(self) -> str:
        return f"~{self.subformula!r}"


class _NAry(Formula):
    """n-ary connective; nested instances of the same connective are flattened
    (``(a & b) & c`` is ``And(a, b, c)``: one smooth reduction, as in stlcgpp)."""

    symbol = "?"

    def __init__(self, *subformulas: Formula):
        if len(subformulas) < 2:
            raise ValueError(f"{type(self).__name__} needs at least two subformulas")
        flat: list[Formula] = []
        for f in subformulas:
            flat.extend(f.subformulas if type(f) is type(self) else (f,))
        self.subformulas = tuple(flat)

    def _stack(self, inputs, approx, temperature) -> Tensor:
        traces = [f.robustness_trace(inputs, approx, temperature) for f in self.subformulas]
        return torch.stack(torch.broadcast_tensors(*traces), -1)

    def __repr__(self) -> str:
        return "(" + f" {self.symbol} ".join(repr(f) for f in self.subformulas) + ")"


class And(_NAry):
    """Conjunction: (smooth) minimum of the subformulas' traces."""

    symbol = "&"

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return soft_min(self._stack(inputs, approx, temperature), -1, approx, temperature)


class Or(_NAry):
    """Disjunction: (smooth) maximum of the subformulas' traces."""

    symbol = "|"

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        return soft_max(self._stack(inputs, approx, temperature), -1, approx, temperature)


class _Temporal(Formula):
    name = "?"

    def __init__(self, subformula: Formula, interval: Sequence[int | None] | None = None):
        a, b = (0, None) if interval is None else (int(interval[0]), interval[1])
        if b is not None and (b == float("inf")):
            b = None
        if a < 0 or (b is not None and int(b) < a):
            raise ValueError(f"invalid step interval [{a}, {b}]")
        self.subformula = subformula
        self.a, self.b = a, (None if b is None else int(b))

    def _reduce(self, x: Tensor, dim: int, approx: str, temperature, valid: Tensor | None = None) -> Tensor:
        raise NotImplementedError

    def _cumulative(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def robustness_trace(self, inputs, approx="true", temperature=1.0):
        x = self.subformula.robustness_trace(inputs, approx, temperature)
        T = x.shape[-1]
        t = torch.arange(T, device=x.device)
        if self.b is None:
            start = (t + self.a).clamp(max=T - 1)
            if approx == "true":
                # exact unbounded: reversed cumulative min/max read at min(t + a, T - 1)
                return self._cumulative(x)[..., start]
            # smooth unbounded: window [min(t + a, T - 1), T - 1], each step once
            idx = start[:, None] + torch.arange(max(T - self.a, 1), device=x.device)[None]
            valid = idx <= T - 1
            return self._reduce(x[..., idx.clamp(max=T - 1)], -1, approx, temperature, valid)
        idx = (t[:, None] + self.a + torch.arange(self.b - self.a + 1, device=x.device)[None]).clamp(max=T - 1)
        return self._reduce(x[..., idx], -1, approx, temperature)  # [..., T, width] -> [..., T]

    def robustness(self, inputs, approx="true", temperature=1.0):
        """Fast path for ``t = 0``: one reduction over the window ``[a, b]``. Over a threshold
        predicate the reduction runs on the raw signal (min/max commute with ``x - c`` and
        ``c - x``, their smooth versions too), saving a pass over the signal."""
        sub = self.subformula
        if type(sub) in (GreaterThan, LessThan):
            x = _signal(sub.fn, inputs)
            if type(sub) is GreaterThan:
                return self._window(x, self._reduce, approx, temperature) - sub.threshold
            return sub.threshold - self._window(x, self._dual, approx, temperature)
        return self._window(sub.robustness_trace(inputs, approx, temperature), self._reduce, approx, temperature)

    def steps_read(self, horizon: int) -> int:
        """How many leading steps of a ``horizon``-step signal :meth:`robustness` (``t = 0``)
        reads: ``min(b + 1, horizon)`` over a pointwise predicate with a bounded window (its
        trace at step ``t`` depends on step ``t`` alone), else ``horizon``. Evaluating
        :meth:`robustness` on the signal cut to that many steps gives the same value."""
        if self.b is None or self.a >= horizon or not isinstance(self.subformula, Predicate):
            return horizon
        return min(self.b + 1, horizon)

    def _dual(self, x, dim, approx, temperature, valid=None):
        return -self._reduce(-x, dim, approx, temperature, valid)

    def _window(self, x: Tensor, reduce, approx, temperature) -> Tensor:
        T = x.shape[-1]
        if self.a >= T:
            return x[..., -1]
        stop = T if self.b is None else min(self.b + 1, T)
        window = x[..., self.a:stop]
        if approx != "true" and self.b is not None and self.b + 1 > T:
            # held last value: the window repeats x[T-1]; matters for the smooth variants only
            reps = self.b + 1 - T
            window = torch.cat((window, x[..., -1:].expand(*x.shape[:-1], reps)), -1)
        return reduce(window, -1, approx, temperature)

    def __repr__(self) -> str:
        b = "inf" if self.b is None else self.b
        return f"{self.name}[{self.a},{b}]{self.subformula!r}"


class Always(_Temporal):
    """``G_[a,b] phi``: (smooth) minimum of ``phi`` over the window."""

    name = "G"

    def _reduce(self, x, dim, approx, temperature, valid=None):
        return soft_min(x, dim, approx, temperature, valid)

    def _cumulative(self, x):
        return x.flip(-1).cummin(-1).values.flip(-1)


class Eventually(_Temporal):
    """``F_[a,b] phi``: (smooth) maximum of ``phi`` over the window."""

    name = "F"

    def _reduce(self, x, dim, approx, temperature, valid=None):
        return soft_max(x, dim, approx, temperature, valid)

    def _cumulative(self, x):
        return x.flip(-1).cummax(-1).values.flip(-1)


__all__ = [
    "APPROX_METHODS", "soft_max", "soft_min", "masked_min", "Formula", "Predicate",
    "GreaterThan", "LessThan", "Not", "And", "Or", "Always", "Eventually",
]
