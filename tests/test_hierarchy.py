"""Rule hierarchy: rank, rank-preserving reward (exact and smooth), YAML / hydra loading."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from rules.hierarchy import RuleHierarchy
from rules.traffic import CollisionAvoidance, LaneHeading, LaneKeeping, SpeedLimit

ROOT = Path(__file__).resolve().parents[1]


def _random_rho(n_vectors: int, n_rules: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rho = torch.rand(n_vectors, n_rules, generator=g) * 2 - 1  # squashed robustness in (-1, 1)
    return rho.clamp(-0.999999, 0.999999)


def test_rank_definition_two_rules():
    h = RuleHierarchy([CollisionAvoidance(), LaneKeeping()])
    rho = torch.tensor([[0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, -0.5]])
    assert h.rank(rho).tolist() == [1, 2, 3, 4]  # the paper's 2-rule example
    # dropped rules count as satisfied
    mask = torch.tensor([True, False])
    assert h.rank(rho, mask).tolist() == [1, 1, 3, 3]


def test_reward_formula_hand_computed():
    h = RuleHierarchy([CollisionAvoidance(), LaneKeeping(), SpeedLimit()], base=3.0)
    rho = torch.tensor([0.2, -0.4, 0.6])
    expected = 27 * 1 + 9 * 0 + 3 * 1 + (0.2 - 0.4 + 0.6) / 3
    assert torch.isclose(h.reward(rho), torch.tensor(expected))
    mask = torch.tensor([True, True, False])
    assert torch.isclose(h.reward(rho, mask), torch.tensor(27 + (0.2 - 0.4) / 2))


@pytest.mark.parametrize("n_rules", [2, 4, 6])
def test_reward_preserves_rank_exactly(n_rules):
    rules = [CollisionAvoidance(), LaneKeeping(), LaneHeading(), SpeedLimit()]
    rules += [LaneKeeping(), SpeedLimit()]
    rules = rules[:n_rules]
    for i, r in enumerate(rules):
        r.name = f"{r.name}_{i}"  # allow repeated classes in this synthetic hierarchy
    h = RuleHierarchy(rules, base=2.01)
    rho = _random_rho(12_000, n_rules, seed=n_rules)
    rho[:500] = rho[:500].sign() * 0.999999  # extreme vectors
    rank, reward = h.rank(rho), h.reward(rho)
    order = torch.argsort(reward, descending=True)
    # sorted by reward, ranks never decrease: rank(x) < rank(y) => R(x) > R(y)
    assert (torch.diff(rank[order]) >= 0).all()
    assert rank.unique().numel() == 2**n_rules
    # the same with a rule dropped (lane-free agents)
    mask = torch.ones(n_rules, dtype=torch.bool)
    mask[1] = False
    rank, reward = h.rank(rho, mask), h.reward(rho, mask)
    assert (torch.diff(rank[torch.argsort(reward, descending=True)]) >= 0).all()


def test_smooth_reward_preserves_rank_mostly():
    h = RuleHierarchy.default()
    rho = _random_rho(10_000, len(h), seed=11)
    rank, reward = h.rank(rho), h.reward(rho, smooth=True)
    g = torch.Generator().manual_seed(0)
    i, j = torch.randint(0, len(rho), (2, 200_000), generator=g)
    differ = rank[i] != rank[j]
    agree = (rank[i] < rank[j]) == (reward[i] > reward[j])
    fraction = agree[differ].float().mean().item()
    assert fraction >= 0.98, fraction
    # and it is really smooth: gradients reach the robustness
    x = rho[:10].clone().requires_grad_(True)
    h.reward(x, smooth=True).sum().backward()
    assert (x.grad.abs() > 1e-6).all()


@pytest.mark.parametrize("base", [2.0, 1.5, -3.0])
def test_base_must_exceed_two(base):
    with pytest.raises(ValueError, match="must be > 2"):
        RuleHierarchy([CollisionAvoidance()], base=base)
    with pytest.raises(ValueError, match="must be > 2"):
        RuleHierarchy.from_config({"base": base, "rules": [{"name": "collision"}]})


def test_default_yaml_matches_code_default():
    h = RuleHierarchy.from_yaml(ROOT / "configs/rules/default.yaml")
    d = RuleHierarchy.default()
    assert h.names == d.names == ["collision", "lane_keeping", "lane_heading", "speed_limit"]
    for a, b in zip(h.rules, d.rules):  # every setting of every rule, not only some
        public = lambda r: {k: repr(v) for k, v in vars(r).items() if not k.startswith("_") and k != "training"}  # noqa: E731
        assert public(a) == public(b) and public(a), a.name
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), a.name
    assert (h.base, h.step_sharpness) == (d.base, d.step_sharpness) and h.base > 2


def test_yaml_reordered_dropped_and_unknown(tmp_path):
    (tmp_path / "reordered.yaml").write_text(
        "base: 2.5\nrules:\n"
        "  - {name: speed_limit, tolerance: 1.0, scale: 2.0}\n"
        "  - name: collision\n    params: {margin: 0.5}\n"
        "  - {name: lane_heading, threshold: 0.1}\n"
    )
    h = RuleHierarchy.from_yaml(tmp_path / "reordered.yaml")
    assert h.names == ["speed_limit", "collision", "lane_heading"]
    assert h.base == 2.5 and h.rules[0].tolerance == 1.0 and h.rules[1].margin == 0.5
    assert torch.isclose(h.rules[0].scale, torch.tensor(2.0))
    assert h.weights.tolist() == pytest.approx([2.5**3, 2.5**2, 2.5])
    assert h.needs_lane.tolist() == [True, False, True]
    dropped = RuleHierarchy.from_yaml(ROOT / "configs/rules/no_speed_limit.yaml")
    assert dropped.names == ["collision", "lane_keeping", "lane_heading"]
    with pytest.raises(ValueError, match="unknown rule"):
        RuleHierarchy.from_config({"rules": [{"name": "no_such_rule"}]})
    with pytest.raises(TypeError):
        RuleHierarchy.from_config({"rules": [{"name": "collision", "no_such_param": 1}]})
    with pytest.raises(ValueError, match="duplicate"):
        RuleHierarchy.from_config([{"name": "collision"}, {"name": "collision"}])


def test_hydra_config_picks_hierarchy():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("predictor/rh")
        assert [r["name"] for r in cfg.predictor.hierarchy.rules] == ["collision", "lane_keeping", "lane_heading", "speed_limit"]
        # in the main config: `python train.py rules@model.rh.hierarchy=no_speed_limit`
        main = compose("train", overrides=["rules@model.rh.hierarchy=no_speed_limit", "model.rh.boltzmann.temperature=0.25"])
        model = instantiate(main.model.rh)
    assert type(model).__name__ == "RHPredictor"
    assert model.hierarchy.names == ["collision", "lane_keeping", "lane_heading"]
    assert torch.isclose(model.zeta, torch.tensor(0.25))


def test_rh_yaml_lists_every_parameter_with_the_code_defaults():
    import dataclasses
    import inspect

    import yaml

    from models.rh_config import GROUPS
    from models.rh_predictor import RHPredictor

    cfg = yaml.safe_load((ROOT / "configs/predictor/rh.yaml").read_text())
    assert cfg["_target_"] == "models.rh_predictor.RHPredictor"
    assert set(inspect.signature(RHPredictor).parameters) == {"hierarchy", *GROUPS}
    for group, cls in GROUPS.items():  # every group with its dataclass, every field with its default
        node = cfg[group]
        assert node.pop("_target_") == f"{cls.__module__}.{cls.__qualname__}", group
        fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert set(node) == set(fields), (group, set(fields) ^ set(node))
        for name, default in fields.items():
            value = node[name]
            assert (list(default) if isinstance(default, tuple) else default) == pytest.approx(value), f"{group}.{name}"
