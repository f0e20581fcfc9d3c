"""Batched STL robustness (rules/stl.py) against hand-computed values and the stlcgpp oracle."""
from __future__ import annotations

import random

import pytest
import torch

from rules import stl

try:  # the oracle, for the comparisons below; the hand-computed tests run without it
    import stlcgpp.formula as S
except ImportError:  # pragma: no cover - stlcgpp is a dev dependency
    S = None
needs_oracle = pytest.mark.skipif(S is None, reason="stlcgpp (the oracle) is not installed")

SIG = torch.tensor([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0])


# ---------------------------------------------------------------------------- hand-computed
@pytest.mark.parametrize(
    "formula, trace",
    [
        (stl.Always(stl.Predicate()), [1, 1, 1, 1, 2, 2, 2, 6]),
        (stl.Eventually(stl.Predicate()), [9, 9, 9, 9, 9, 9, 6, 6]),
        (stl.Always(stl.Predicate(), [1, 3]), [1, 1, 1, 2, 2, 2, 6, 6]),
        (stl.Eventually(stl.Predicate(), [1, 3]), [4, 5, 9, 9, 9, 6, 6, 6]),
        (stl.Always(stl.Predicate(), [2, None]), [1, 1, 2, 2, 2, 6, 6, 6]),
        (stl.Eventually(stl.Predicate(), [5, 9]), [9, 6, 6, 6, 6, 6, 6, 6]),
        (stl.GreaterThan(None, 2.0), [1, -1, 2, -1, 3, 7, 0, 4]),
        (stl.LessThan(None, 2.0), [-1, 1, -2, 1, -3, -7, 0, -4]),
        (stl.Not(stl.GreaterThan(None, 2.0)), [-1, 1, -2, 1, -3, -7, 0, -4]),
        (stl.And(stl.GreaterThan(None, 2.0), stl.LessThan(None, 5.0)), [1, -1, 1, -1, 0, -4, 0, -1]),
        (stl.Or(stl.GreaterThan(None, 2.0), stl.LessThan(None, 5.0)), [2, 4, 2, 4, 3, 7, 3, 4]),
        # x - 4 = [-1, -3, 0, -3, 1, 5, -2, 2]; F_[0,2] -> [0, 0, 1, 5, 5, 5, 2, 2]; G_[0,1] of that:
        (stl.Always(stl.Eventually(stl.GreaterThan(None, 4.0), [0, 2]), [0, 1]), [0, 0, 1, 5, 5, 2, 2, 2]),
    ],
)
def test_hand_computed_traces(formula, trace):
    got = formula.robustness_trace(SIG)
    assert torch.allclose(got, torch.tensor(trace, dtype=torch.float32))
    assert torch.isclose(formula.robustness(SIG), torch.tensor(float(trace[0])))


def test_smooth_min_max_hand_computed():
    x = torch.tensor([0.0, 1.0])
    tau = 0.5
    lse = tau * torch.log(torch.exp(torch.tensor(0.0)) + torch.exp(torch.tensor(2.0)))
    assert torch.isclose(stl.soft_max(x, approx="logsumexp", temperature=tau), lse)
    assert torch.isclose(stl.soft_min(x, approx="logsumexp", temperature=tau), -tau * torch.log(1 + torch.exp(torch.tensor(-2.0))))
    w = torch.softmax(x / tau, 0)
    assert torch.isclose(stl.soft_max(x, approx="softmax", temperature=tau), (w * x).sum())
    # smooth -> exact as the temperature goes to 0
    y = torch.randn(50)
    assert torch.isclose(stl.soft_min(y, approx="logsumexp", temperature=1e-4), y.min(), atol=1e-3)
    assert torch.isclose(stl.soft_max(y, approx="softmax", temperature=1e-4), y.max(), atol=1e-3)
    with pytest.raises(ValueError):
        stl.soft_max(y, approx="nope")


def test_batched_leading_dims_and_fast_path():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 4, 5, 12, generator=g)
    for approx in stl.APPROX_METHODS:
        for f in (stl.Always(stl.Predicate(), [2, 6]), stl.Eventually(stl.Predicate()), stl.Always(stl.Predicate(), [3, None]),
                  stl.Always(stl.Predicate(), [9, 15])):
            trace = f.robustness_trace(x, approx, 0.3)
            assert trace.shape == x.shape
            # the t = 0 fast path equals the trace's first step
            assert torch.allclose(f.robustness(x, approx, 0.3), trace[..., 0], atol=1e-5)
            # batching: one element evaluated alone gives the same trace
            assert torch.allclose(f.robustness_trace(x[1, 2, 3], approx, 0.3), trace[1, 2, 3], atol=1e-5)


def test_invalid_interval():
    with pytest.raises(ValueError):
        stl.Always(stl.Predicate(), [3, 1])
    with pytest.raises(ValueError):
        stl.And(stl.Predicate())


def test_smooth_is_differentiable():
    x = torch.randn(4, 10, requires_grad=True)
    f = stl.Always(stl.GreaterThan(None, 0.1), [0, 5]) & stl.Eventually(stl.LessThan(None, 1.0))
    f.robustness(x, "logsumexp", 0.5).sum().backward()
    assert x.grad is not None and (x.grad.abs() > 0).sum() > 4


# ---------------------------------------------------------------------------- against stlcgpp
def _random_formula(rng: random.Random, depth: int, T: int):
    """A random formula pair (ours, stlcgpp's) over a [.., T, 2] signal (channel predicates)."""
    if depth == 0 or rng.random() < 0.25:
        d, c = rng.randrange(2), round(rng.uniform(-1, 1), 2)
        fn = (lambda s, d=d: s[..., d])
        if rng.random() < 0.5:
            return stl.GreaterThan(fn, c, f"x{d}"), S.GreaterThan(S.Predicate(f"x{d}", fn), c)
        return stl.LessThan(fn, c, f"x{d}"), S.LessThan(S.Predicate(f"x{d}", fn), c)
    op = rng.choice(["not", "and", "or", "always", "eventually"])
    if op == "not":
        a, b = _random_formula(rng, depth - 1, T)
        return stl.Not(a), S.Negation(b)
    if op in ("and", "or"):
        a1, b1 = _random_formula(rng, depth - 1, T)
        a2, b2 = _random_formula(rng, depth - 1, T)
        return (stl.And(a1, a2), S.And(b1, b2)) if op == "and" else (stl.Or(a1, a2), S.Or(b1, b2))
    a, b = _random_formula(rng, depth - 1, T)
    lo = rng.randrange(0, 3)
    hi = None if rng.random() < 0.3 else lo + rng.randrange(0, 4)
    ours = (stl.Always if op == "always" else stl.Eventually)(a, [lo, hi])
    theirs = (S.Always if op == "always" else S.Eventually)(b, interval=[lo, torch.inf if hi is None else hi])
    return ours, theirs


def _complete(f, T: int) -> torch.Tensor:
    """Steps whose windows (recursively) lie inside the signal: there stlcgpp's default
    padding and our held-last-value semantics coincide."""
    if isinstance(f, stl.Predicate):
        return torch.ones(T, dtype=torch.bool)
    if isinstance(f, stl.Not):
        return _complete(f.subformula, T)
    if isinstance(f, (stl.And, stl.Or)):
        out = torch.ones(T, dtype=torch.bool)
        for sub in f.subformulas:
            out &= _complete(sub, T)
        return out
    sub = _complete(f.subformula, T)
    out = torch.zeros(T, dtype=torch.bool)
    for t in range(T):
        hi = T - 1 if f.b is None else t + f.b
        if t + f.a <= T - 1 and hi <= T - 1:
            out[t] = bool(sub[t + f.a: hi + 1].all())
    return out


@pytest.mark.parametrize("approx", ["true", "logsumexp", "softmax"])
@needs_oracle
def test_random_formulas_against_stlcgpp(approx):
    # Only stlcgpp's maxish/minish dispatch is used (through its formulas); its
    # utils.minish_softmax / minish_logsumexp pass their arguments in the wrong order.
    rng = random.Random(7)
    T, n_signals, tau = 10, 6, 0.5
    signals = torch.randn(n_signals, T, 2, generator=torch.Generator().manual_seed(3))
    kwargs = dict(approx_method=approx, temperature=1.0 / tau)  # stlcgpp's "temperature" is 1 / tau
    checked = 0
    for _ in range(40):
        ours, theirs = _random_formula(rng, 3, T)
        mask = _complete(ours, T)
        if not mask.any():
            continue
        mine = ours.robustness_trace(signals, approx, tau)  # one batched call
        ref = torch.vmap(lambda s: theirs(s, **kwargs))(signals)
        assert mine.shape == ref.shape == (n_signals, T)
        assert torch.allclose(mine[:, mask], ref[:, mask], atol=1e-4, rtol=1e-4), f"{ours!r}"
        if bool(mask[0]):
            assert torch.allclose(ours.robustness(signals, approx, tau), ref[:, 0], atol=1e-4, rtol=1e-4)
        checked += int(mask.sum()) * n_signals
    assert checked > 500


@pytest.mark.parametrize("approx", ["true", "logsumexp", "softmax"])
@needs_oracle
def test_bounded_windows_match_stlcgpp_last_padding(approx):
    """Bounded windows past the end: ours holds the last value, like stlcgpp's padding='last'."""
    x = torch.randn(T := 9, generator=torch.Generator().manual_seed(1))
    for cls_ours, cls_ref in ((stl.Always, S.Always), (stl.Eventually, S.Eventually)):
        for a, b in ((0, 2), (1, 4), (3, 12)):
            mine = cls_ours(stl.GreaterThan(None, 0.2), [a, b]).robustness_trace(x, approx, 0.5)
            ref = cls_ref(S.GreaterThan("x", 0.2), interval=[a, b])(x, padding="last", approx_method=approx, temperature=2.0)
            assert mine.shape == (T,)
            assert torch.allclose(mine, ref, atol=1e-4), (cls_ours, a, b)
