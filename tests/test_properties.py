"""Property-based tests (hypothesis) of the numerical core: the reward keeps the rank order, STL
robustness obeys its algebra, the metrics ignore the order of the samples, frame changes
round-trip. (The belief's simplex property and finite log_prob are in test_fusion.py and
test_log_prob.py.) The example counts are listed in docs/reliability.md."""
from __future__ import annotations

import math

import hypothesis.strategies as st
import numpy as np
import pytest
import torch
from hypothesis import given, settings

from models.batch import Prediction
from geometry.frames import agent_to_world, change_frame, world_to_agent
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.metrics import displacement_errors
from rules.hierarchy import DEFAULT_RULES, RuleHierarchy
from rules.stl import Always, And, Eventually, GreaterThan, LessThan, Not, Or

unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=500, deadline=None)
@given(n=st.integers(1, 4), a=st.floats(2.0, 50.0, exclude_min=True), data=st.data())
def test_the_reward_keeps_the_rank_order(n, a, data):
    """For any robustness vectors in [-1, 1]^n and any a > 2: a better satisfaction pattern (lower
    rank) gets a strictly higher reward (float64)."""
    h = RuleHierarchy.from_config({"base": a, "rules": DEFAULT_RULES[:n]})
    r1 = torch.tensor(data.draw(st.lists(unit, min_size=n, max_size=n)), dtype=torch.float64)
    r2 = torch.tensor(data.draw(st.lists(unit, min_size=n, max_size=n)), dtype=torch.float64)
    k1, k2 = int(h.rank(r1)), int(h.rank(r2))
    w1, w2 = float(h.reward(r1)), float(h.reward(r2))
    if k1 < k2:
        assert w1 > w2, (r1.tolist(), r2.tolist(), a)
    elif k2 < k1:
        assert w2 > w1, (r1.tolist(), r2.tolist(), a)


signals = st.lists(st.floats(-100.0, 100.0, allow_nan=False), min_size=1, max_size=12)


def _x(values):
    return {"x": torch.tensor(values, dtype=torch.float64)[None], "y": torch.tensor(values[::-1], dtype=torch.float64)[None]}


@settings(max_examples=300, deadline=None)
@given(values=signals, c=st.floats(-50.0, 50.0), d=st.floats(-50.0, 50.0),
       approx=st.sampled_from(["true", "logsumexp", "softmax"]), temperature=st.floats(0.05, 5.0))
def test_stl_robustness_obeys_its_algebra(values, c, d, approx, temperature):
    inputs = _x(values)
    p, q = GreaterThan("x", c), LessThan("y", d)
    kw = dict(approx=approx, temperature=temperature)
    # not not phi = phi; De Morgan (exact: negation commutes with the smooth min and max too)
    torch.testing.assert_close(Not(Not(p)).robustness_trace(inputs, **kw), p.robustness_trace(inputs, **kw))
    torch.testing.assert_close(Not(And(p, q)).robustness_trace(inputs, **kw), Or(Not(p), Not(q)).robustness_trace(inputs, **kw))
    torch.testing.assert_close(Not(Or(p, q)).robustness_trace(inputs, **kw), And(Not(p), Not(q)).robustness_trace(inputs, **kw))
    # G phi = not F not phi
    torch.testing.assert_close(Always(p, [0, 3]).robustness(inputs, **kw), Not(Eventually(Not(p), [0, 3])).robustness(inputs, **kw))
    # always / eventually over one step = the predicate at that step
    T = len(values)
    for k in {0, T - 1, min(2, T - 1)}:
        at_k = p.robustness_trace(inputs, **kw)[..., k]
        torch.testing.assert_close(Always(p, [k, k]).robustness(inputs, **kw), at_k)
        torch.testing.assert_close(Eventually(p, [k, k]).robustness(inputs, **kw), at_k)
    # exact robustness against NumPy: G (x > c) = min x - c, F (y < d) = d - min y over the trace
    x = np.asarray(values)
    assert float(Always(p).robustness(inputs)) == pytest.approx(x.min() - c, abs=1e-9)
    assert float(Eventually(q).robustness(inputs)) == pytest.approx(d - x.min(), abs=1e-9)  # y is x reversed


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 30))
def test_the_metrics_ignore_the_order_of_the_samples(seed, n):
    batch = make_synthetic_batch(4, seed=seed % 13)
    g = torch.Generator().manual_seed(seed)
    T = batch.fut.shape[-2]
    positions = batch.fut[:, None, :, :2] + 3.0 * torch.randn(4, n, T, 2, generator=g, dtype=batch.fut.dtype)
    perm = torch.randperm(n, generator=g)
    a = displacement_errors(Prediction(positions, torch.zeros(4, n, T)), batch)
    b = displacement_errors(Prediction(positions[:, perm], torch.zeros(4, n, T)), batch)
    for key in ("ade", "fde", "min_ade", "min_fde"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-6, atol=1e-6)


poses = st.tuples(st.floats(-5e6, 5e6), st.floats(-5e6, 5e6), st.floats(-10 * math.pi, 10 * math.pi))


@settings(max_examples=300, deadline=None)
@given(p=poses, q=poses, xy=st.tuples(st.floats(-500, 500), st.floats(-500, 500)))
def test_frame_changes_round_trip(p, q, xy):
    """Agent -> world -> agent is the identity, and a change of frame and its reverse cancel, at
    UTM-sized coordinates (float64 throughout)."""
    pts = torch.tensor([xy], dtype=torch.float64)
    a, b = torch.tensor(p, dtype=torch.float64), torch.tensor(q, dtype=torch.float64)
    torch.testing.assert_close(world_to_agent(agent_to_world(pts, a), a), pts, rtol=0, atol=1e-6)
    torch.testing.assert_close(change_frame(change_frame(pts, a, b), b, a), pts, rtol=0, atol=1e-6)
    # distances between points do not depend on the frame
    other = pts + torch.tensor([[3.0, -4.0]], dtype=torch.float64)
    d = torch.linalg.vector_norm(change_frame(other, a, b) - change_frame(pts, a, b))
    assert abs(float(d) - 5.0) < 1e-6
