"""Rule hierarchy (rules/hierarchy.py): defaults, config validation and its error messages,
robustness evaluation through the rules, buffers (dtypes, checkpoint contents)."""
from __future__ import annotations

import math

import pytest
import torch

from rules.hierarchy import DEFAULT_RULES, RuleHierarchy
from rules.traffic import CollisionAvoidance, LaneHeading, LaneKeeping, Rule, RuleContext, SpeedLimit, TrajectorySignals


def _three_rules() -> RuleHierarchy:
    return RuleHierarchy([CollisionAvoidance(), LaneKeeping(), SpeedLimit()])


# ---------------------------------------------------------------- constructor defaults and checks
def test_constructor_defaults_are_the_documented_base_and_sharpness():
    h = RuleHierarchy([CollisionAvoidance(), LaneKeeping()])
    assert h.base == 2.01 and h.step_sharpness == 30.0
    assert h.weights.tolist() == pytest.approx([2.01**2, 2.01])
    # the smooth step uses k = 30: (tanh(30 * 0.01) + 1) / 2
    assert h.step(torch.tensor([0.01]), smooth=True).item() == pytest.approx(0.5 * (math.tanh(0.3) + 1.0))


def test_single_rule_hierarchy_is_valid():
    h = RuleHierarchy([LaneKeeping()], base=3.0)
    assert len(h) == 1 and h.names == ["lane_keeping"]
    rho = torch.tensor([[0.4], [-0.4]])
    assert h.rank(rho).tolist() == [1, 2]
    assert torch.allclose(h.reward(rho), torch.tensor([3.0 + 0.4, -0.4]))


def test_empty_hierarchy_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match=r"^RuleHierarchy: at least one rule is required$"):
        RuleHierarchy([])
    with pytest.raises(ValueError, match=r"^RuleHierarchy: at least one rule is required$"):
        RuleHierarchy.from_config({"rules": []})


# ---------------------------------------------------------------- from_config
def test_config_mapping_without_rules_uses_the_default_rules():
    h = RuleHierarchy.from_config({"base": 3.0})
    assert h.names == [r["name"] for r in DEFAULT_RULES] == ["collision", "lane_keeping", "lane_heading", "speed_limit"]
    assert h.base == 3.0 and h.step_sharpness == 30.0
    assert h.rules[0].saturation == 2.0 and h.rules[0].ignore_followers
    assert h.rules[3].relative_tolerance == 0.2


def test_config_mapping_sets_step_sharpness():
    h = RuleHierarchy.from_config({"step_sharpness": 5.0, "rules": [{"name": "collision"}]})
    assert h.step_sharpness == 5.0 and h.base == 2.01
    x = torch.tensor([0.1, -0.2])
    assert torch.allclose(h.step(x, smooth=True), 0.5 * (torch.tanh(5.0 * x) + 1.0))


def test_config_list_gets_the_default_base_and_sharpness():
    h = RuleHierarchy.from_config([{"name": "lane_heading"}, {"name": "speed_limit", "tolerance": 1.0}])
    assert h.names == ["lane_heading", "speed_limit"] and h.rules[1].tolerance == 1.0
    assert (h.base, h.step_sharpness) == (2.01, 30.0)


def test_config_unknown_keys_are_rejected_and_named():
    with pytest.raises(ValueError, match=r"^RuleHierarchy config: unknown keys \['bse', 'sharpness'\]$"):
        RuleHierarchy.from_config({"bse": 3.0, "sharpness": 1.0, "rules": [{"name": "collision"}]})


def test_config_rule_without_name_is_an_unknown_rule():
    with pytest.raises(ValueError, match=r"^unknown rule None; registered: \[.*'collision'.*\]$"):
        RuleHierarchy.from_config([{"margin": 1.0}])


# ---------------------------------------------------------------- robustness through the rules
def _signals() -> TrajectorySignals:
    """One agent, two branches along a straight lane on the x axis (lane offset = y), a car ahead."""
    T = 6
    t = torch.arange(1, T + 1, dtype=torch.float32) * 0.5
    x = torch.stack((8.0 * t, 12.0 * t))  # [K, T]
    y = torch.tensor([[0.1, 0.3, 0.9, 1.4, 0.6, 0.2], [-0.2, -0.5, -0.1, 0.4, 1.1, 0.0]])
    xy = torch.stack((x, y), -1)[None]  # [1, 2, T, 2]
    heading = torch.tensor([[0.0, 0.1, 0.25, 0.05, -0.2, -0.35], [0.02, -0.1, 0.3, 0.2, 0.1, -0.05]])[None]
    speed = torch.tensor([[8.0, 9.0, 12.0, 15.0, 14.0, 10.0], [12.0, 13.0, 16.0, 18.0, 17.0, 15.0]])[None]
    R = 61
    lx = torch.linspace(-10, 110, R)
    route = torch.stack((lx, torch.zeros_like(lx), torch.zeros_like(lx)), -1).expand(1, 1, R, 3).clone()
    neigh_xy = torch.stack((30.0 + 5.0 * t, torch.zeros_like(t)), -1)[None, None]  # [1, 1, T, 2]
    ctx = RuleContext(ego_extent=torch.tensor([[4.5, 1.8]]), neigh_xy=neigh_xy, neigh_heading=torch.zeros(1, 1),
                      neigh_extent=torch.tensor([[[4.5, 1.8]]]), neigh_valid=torch.ones(1, 1, dtype=torch.bool),
                      route_points=route, route_speed_limit=torch.full((1, 1, R), 13.9),
                      route_valid=torch.ones(1, 1, dtype=torch.bool))
    return TrajectorySignals(xy, heading, speed, ctx)


def _hierarchy_for_signals() -> RuleHierarchy:
    return RuleHierarchy([LaneKeeping(threshold=1.0, scale=2.0), CollisionAvoidance(), LaneHeading(), SpeedLimit()])


def test_raw_robustness_of_lane_keeping_hand_computed_with_smooth_max():
    """Always(|y| < 1) with logsumexp: 1 - tau * logsumexp(|y| / tau) over the steps."""
    sig, h = _signals(), _hierarchy_for_signals()
    y = sig.xy[0, :, :, 1].abs()
    for tau in (0.1, 0.5):
        expected = 1.0 - tau * torch.logsumexp(y / tau, -1)
        assert torch.allclose(h.raw_robustness(sig, "logsumexp", tau)[0, :, 0], expected, atol=1e-5), tau
    # the default temperature is 0.1
    assert torch.allclose(h.raw_robustness(sig, "logsumexp")[0, :, 0],
                          1.0 - 0.1 * torch.logsumexp(y / 0.1, -1), atol=1e-5)
    # exact: 1 - max |y|
    assert torch.allclose(h.raw_robustness(sig)[0, :, 0], 1.0 - y.amax(-1), atol=1e-5)


@pytest.mark.parametrize("approx,temperature", [("logsumexp", 0.5), ("softmax", 0.3), ("true", 0.5)])
def test_raw_robustness_stacks_each_rule_with_the_given_approximation(approx, temperature):
    sig, h = _signals(), _hierarchy_for_signals()
    raw = h.raw_robustness(sig, approx, temperature)
    assert raw.shape == (1, 2, 4)
    for i, rule in enumerate(h.rules):
        assert torch.allclose(raw[..., i], rule.raw_robustness(sig, approx, temperature), atol=1e-6), rule.name
    if approx != "true":  # the temperature is passed on: it changes the result
        assert not torch.allclose(raw, h.raw_robustness(sig, approx, 0.1), atol=1e-3)


def test_robustness_is_each_rule_squashed_by_its_own_scale():
    sig, h = _signals(), _hierarchy_for_signals()
    # defaults: exact min/max; then a smooth one with the default temperature 0.1 and another
    for args in [(), ("logsumexp",), ("logsumexp", 0.5), ("softmax", 0.3)]:
        rho = h.robustness(sig, *args)
        assert rho.shape == (1, 2, 4)
        expected = torch.stack([rule(sig, *args) for rule in h.rules], -1)  # each rule's forward
        assert torch.allclose(rho, expected, atol=1e-6), args
        assert torch.allclose(rho, h.squash(h.raw_robustness(sig, *args)), atol=1e-6), args
    # by hand for lane keeping (scale 2, exact): tanh(2 * (1 - max |y|))
    y = sig.xy[0, :, :, 1].abs()
    assert torch.allclose(h.robustness(sig)[0, :, 0], torch.tanh(2.0 * (1.0 - y.amax(-1))), atol=1e-5)
    # the default temperature is 0.1, not another value
    assert torch.allclose(h.robustness(sig, "logsumexp"), h.robustness(sig, "logsumexp", 0.1), atol=1e-6)
    assert not torch.allclose(h.robustness(sig, "logsumexp"), h.robustness(sig, "logsumexp", 1.1), atol=1e-3)


# ---------------------------------------------------------------- step and dtypes
def test_step_is_exact_by_default_and_keeps_the_dtype():
    h = _three_rules()
    rho = torch.tensor([[-0.3, 0.0, 0.01], [0.5, -1e-4, -0.9]], dtype=torch.float64)
    s = h.step(rho)
    assert s.dtype == torch.float64
    assert s.tolist() == [[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]]
    assert h.step(rho.float()).dtype == torch.float32


def test_mean_robustness_with_mask_keeps_the_dtype():
    h = _three_rules()
    mask = torch.tensor([True, False, True])
    for dtype in (torch.float64, torch.float32, torch.bfloat16, torch.float16):
        rho = torch.tensor([0.5, -0.25, -0.75], dtype=dtype)
        m = h.mean_robustness(rho, mask)
        assert m.dtype == dtype, dtype
        assert m.item() == pytest.approx(-0.125)


def test_weights_are_float32_whatever_the_default_dtype():
    """A float32 robustness gives a float32 reward also when torch's default dtype is float64."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        h = RuleHierarchy([CollisionAvoidance(), LaneKeeping()], base=2.5)
    finally:
        torch.set_default_dtype(old)
    assert h.weights.dtype == torch.float32
    assert h.weights.tolist() == [6.25, 2.5]
    r = h.reward(torch.tensor([[0.5, -0.5]], dtype=torch.float32))
    assert r.dtype == torch.float32 and r.item() == pytest.approx(6.25)


def test_needs_lane_is_a_bool_mask_also_for_int_flags():
    class IntFlagRule(Rule):
        name = "int_flag"
        needs_lane = 1

        def predicate(self):
            return LaneKeeping.predicate(self)

        threshold = 1.0

    class NoLaneRule(IntFlagRule):
        name = "no_lane_flag"
        needs_lane = 0

    h = RuleHierarchy([IntFlagRule(), NoLaneRule(), CollisionAvoidance()])
    assert h.needs_lane.dtype == torch.bool and h.needs_lane.tolist() == [True, False, False]
    # the lane-free rule mask as the RH predictor builds it
    lane_free = torch.tensor([True, False])
    mask = ~(lane_free[:, None] & h.needs_lane[None])
    assert mask.tolist() == [[False, True, True], [True, True, True]]
    rho = torch.tensor([[-0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]])
    assert h.rank(rho, mask).tolist() == [1, 5]


def test_derived_buffers_are_not_saved_in_checkpoints():
    """weights / bits / needs_lane follow from the rules and the base: a checkpoint holds only the
    rules' learnable scales, and loading one into a hierarchy of another base keeps its own weights."""
    h = RuleHierarchy([CollisionAvoidance(scale=2.0), LaneKeeping()], base=3.0)
    assert set(h.state_dict()) == {"rules.0.log_scale", "rules.1.log_scale"}
    other = RuleHierarchy([CollisionAvoidance(), LaneKeeping()], base=2.5)
    other.load_state_dict(h.state_dict(), strict=True)
    assert other.weights.tolist() == [6.25, 2.5] and other.bits.tolist() == [2, 1]
    assert torch.isclose(other.rules[0].scale, torch.tensor(2.0))
