"""The RH predictor's and the spline tree's setting groups (models/rh_config.py,
models/spline_tree_config.py): the grouped constructor builds exactly the predictor of the
former flat arguments, the Hydra config instantiates the groups, and an unknown or former flat
key is an error naming it.

The reference, tests/rh_reference.json, was recorded with the former flat constructor,
``RHPredictor(**FLAT[name])`` for the three settings of :data:`FLAT`, by :func:`record` (``{name:
record(RHPredictor(**flat)) for name, flat in FLAT.items()}``, written with ``json.dumps(...,
indent=1)``): the parameters and buffers (names, order, values); on a synthetic batch with one
lane-free agent the tree (validity, terminal kinds, candidates), the valid branches' trajectories, rewards, log-probabilities, the
density of the true future, samples and the gradients of the log-likelihood in training mode;
on a batch of 64 agents (the tree's two-pass stages) the tree and log-probabilities."""
from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from models.rh_config import (
    GROUPS, MOVED_KEYS, BoltzmannConfig, DensityConfig, FeasibilityConfig, ImportanceConfig, RewardConfig, RHTreeConfig,
    RouteConfig, groups_from_flat,
)
from models.rh_predictor import RHPredictor
from models.spline_tree import SplineTree
from models.spline_tree_config import GROUPS as TREE_GROUPS
from models.spline_tree_config import TreeConfig
from mpf_train.config_schema import validate_config
from mpf_train.data.synthetic import make_synthetic_batch
from tests.test_experiments import CONFIGS, _cfg

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_PATH = Path(__file__).parent / "rh_reference.json"

#: the settings the reference was recorded with, as the former flat keyword arguments: between
#: them every former argument takes a value other than its default
FLAT = {
    "default": {},
    "changed": dict(
        hierarchy=str(ROOT / "configs/rules/no_speed_limit.yaml"), temperature=0.5, learn_temperature=False,
        num_lane_hypotheses=1, route_depth=4, route_points=24, route_back=3.0, lane_max_distance=5.0,
        lane_max_heading=0.6, lane_heading_weight=1.5, max_children=(6, 5), lane_accels=(-2.0, 0.0, 1.0),
        grid_offsets=(-1.0, 0.0, 1.0), v_max=20.0, max_lateral_accel=8.0, max_curvature=0.2, accel_penalty=0.2,
        offset_penalty=0.5, heading_penalty=1.5, lane_change_penalty=1.0, brake_prior=2.9, dedup_tolerance=0.3,
        importance_weight=0.5, branch_prior="tree", smooth_reward=True, gumbel_temperature=0.5,
        stl_approx="logsumexp", stl_temperature=0.2, density_sigma=0.3, density_sigma_rate=0.5,
        learn_density_sigma=False,
    ),
    "three_stages": dict(
        num_stages=3, max_children=[4, 4, 3], branch_prior="tree", lane_changes=(0, 1), grid_accels=(-0.5, 0.0, 0.5),
        grid_heading_changes=(-0.2, 0.0, 0.2), brake_decel=-5.0, v_min=-1.0, max_heading=2.0, a_min=-5.0, a_max=3.0,
        max_yaw_rate=6.0, train_smooth_reward=False,
    ),
}


def _batch():
    """8 synthetic agents, the last one without lanes (the lane-free tree)."""
    batch = make_synthetic_batch(batch_size=8, seed=3)
    mask = batch.lane_mask.clone()
    mask[7] = False
    return dataclasses.replace(batch, lane_mask=mask)


def _large_batch():
    """64 synthetic agents: enough nodes (640 in the second stage) for the tree's two-pass stages."""
    return make_synthetic_batch(batch_size=64, seed=11)


def _per_agent(x: torch.Tensor) -> list[float]:
    """Sum of the finite entries of ``x [B, ...]`` per agent (float64)."""
    x = x.detach().double().reshape(x.shape[0], -1)
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x)).sum(-1).tolist()


def _valid_branches(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``x [B, K, ...]`` with the branches that are not ``valid [B, K]`` zeroed (an infeasible
    branch's values are not outputs: its heading at a stop is atan2 of rounding noise, +-pi
    apart between processors)."""
    return torch.where(valid.reshape(*valid.shape, *([1] * (x.dim() - 2))), x, torch.zeros_like(x))


def _bits(mask: torch.Tensor) -> list[str]:
    """``[B, K]`` booleans as one string of 0 / 1 per agent."""
    return ["".join("1" if v else "0" for v in row) for row in mask.tolist()]


def record(model: RHPredictor) -> dict:
    """What the reference holds for ``model`` (see the module doc)."""
    out = {"parameters": [n for n, _ in model.named_parameters()],
           "state": {k: v.double().flatten().tolist() for k, v in model.state_dict().items()}}
    batch = _batch()
    model.eval()
    with torch.no_grad():
        dist = model.branch_distribution(batch)
        pred = model.sample(batch, 5, generator=torch.Generator().manual_seed(4))
        log_prob = model.log_prob(batch, batch.fut, batch.fut_mask)
    tree = dist.tree
    steps = torch.arange(1, tree.kinds.shape[-1] + 1)
    leaves = torch.arange(1, tree.kinds.shape[1] + 1)[:, None]
    out["eval"] = {
        "num_children": list(tree.num_children), "valid": _bits(dist.valid), "lane_free": dist.lane_free.tolist(),
        "no_feasible": dist.no_feasible.tolist(), "off_map": dist.off_map.tolist(), "rule_mask": dist.rule_mask.tolist(),
        "kinds": ["".join(str(k) for k in row) for row in tree.kinds.reshape(tree.kinds.shape[0], -1).tolist()],
        "candidate_checksum": (tree.candidate * steps * leaves).sum((1, 2)).tolist(),
        "hypothesis_checksum": ((tree.hypothesis + 1) * steps * leaves).sum((1, 2)).tolist(),
        "trajectories": _per_agent(_valid_branches(dist.trajectories, dist.valid)),
        "trajectories_abs": _per_agent(_valid_branches(dist.trajectories.abs(), dist.valid)),
        "speeds": _per_agent(_valid_branches(dist.speeds, dist.valid)), "importance": _per_agent(tree.importance),
        "robustness": _per_agent(dist.robustness), "rewards": _per_agent(dist.rewards),
        "log_probs": _per_agent(dist.log_probs), "log_probs_weighted": _per_agent(dist.log_probs * leaves[:, 0]),
        "log_prob": log_prob.double().tolist(), "samples": _per_agent(pred.positions),
        "samples_abs": _per_agent(pred.positions.abs()),
    }
    with torch.no_grad():
        large = model.branch_distribution(_large_batch())
    out["large"] = {"valid": _bits(large.valid), "trajectories": _per_agent(_valid_branches(large.trajectories, large.valid)),
                    "log_probs": _per_agent(large.log_probs),
                    "kinds": ["".join(str(k) for k in row) for row in large.tree.kinds.reshape(64, -1).tolist()]}
    model.train()
    model.zero_grad()
    nll = -model.log_prob(batch, batch.fut, batch.fut_mask).mean()
    nll.backward()
    soft = model.sample(batch, 5, generator=torch.Generator().manual_seed(5), differentiable=True)
    out["train"] = {
        "nll": float(nll.detach()), "samples": _per_agent(soft.positions),
        "grad": {n: p.grad.double().flatten().tolist() for n, p in model.named_parameters() if p.grad is not None},
    }
    return out


REFERENCE = json.loads(REFERENCE_PATH.read_text())


def _is_float(value) -> bool:
    """A float, or a list holding floats (compared to a tolerance)."""
    return isinstance(value, float) or (isinstance(value, list) and any(isinstance(v, float) for v in value))


def _assert_matches(got: dict, ref: dict) -> None:
    """Names, discrete outputs and counts exactly; the continuous values to float32 precision."""
    assert got["parameters"] == ref["parameters"]
    assert list(got["state"]) == list(ref["state"])  # the same state_dict keys in the same order
    for key, values in ref["state"].items():
        assert got["state"][key] == pytest.approx(values, rel=1e-6, abs=1e-7), key
    for part in ("eval", "large", "train"):
        for key, value in ref[part].items():
            if key == "grad":
                assert list(got[part][key]) == list(value)
                for name, grad in value.items():
                    assert got[part][key][name] == pytest.approx(grad, rel=1e-4, abs=1e-6), name
            elif _is_float(value):
                assert got[part][key] == pytest.approx(value, rel=1e-5, abs=1e-5), (part, key)
            else:
                assert got[part][key] == value, (part, key)


#: the same settings as :data:`FLAT`, written as groups (instances, or a mapping of a group's fields)
GROUPED = {
    "default": {},
    "changed": dict(
        hierarchy=str(ROOT / "configs/rules/no_speed_limit.yaml"),
        route=RouteConfig(num_lane_hypotheses=1, depth=4, num_points=24, back=3.0, lane_max_distance=5.0,
                          lane_max_heading=0.6, lane_heading_weight=1.5),
        tree=RHTreeConfig(max_children=(6, 5), lane_accels=(-2.0, 0.0, 1.0), grid_offsets=(-1.0, 0.0, 1.0),
                          dedup_tolerance=0.3),
        feasibility=FeasibilityConfig(v_max=20.0, max_lateral_accel=8.0, max_curvature=0.2),
        importance=ImportanceConfig(accel_penalty=0.2, offset_penalty=0.5, heading_penalty=1.5, lane_change_penalty=1.0,
                                    brake_prior=2.9),
        reward=RewardConfig(smooth=True, stl_approx="logsumexp", stl_temperature=0.2),
        boltzmann=BoltzmannConfig(temperature=0.5, learn_temperature=False, importance_weight=0.5, branch_prior="tree",
                                  gumbel_temperature=0.5),
        density=DensityConfig(sigma=0.3, sigma_rate=0.5, learn_sigma=False),
    ),
    "three_stages": dict(
        tree={"num_stages": 3, "max_children": [4, 4, 3], "lane_changes": (0, 1), "grid_accels": (-0.5, 0.0, 0.5),
              "grid_heading_changes": (-0.2, 0.0, 0.2), "brake_decel": -5.0},
        feasibility=FeasibilityConfig(v_min=-1.0, max_heading=2.0, a_min=-5.0, a_max=3.0, max_yaw_rate=6.0),
        reward=RewardConfig(train_smooth=False), boltzmann=BoltzmannConfig(branch_prior="tree"),
    ),
}


@pytest.mark.parametrize("name", sorted(GROUPED))
def test_the_grouped_constructor_gives_the_outputs_of_the_former_flat_one(name):
    got = record(RHPredictor(**GROUPED[name]))
    _assert_matches(got, REFERENCE[name])
    assert math.isfinite(got["train"]["nll"])


def _outputs(model: RHPredictor) -> dict[str, torch.Tensor]:
    """Every tensor of the state and of the branch distribution, the samples and the density."""
    batch = _batch()
    model.eval()
    with torch.no_grad():
        dist = model.branch_distribution(batch)
        out = {f"dist.{f.name}": getattr(dist, f.name) for f in dataclasses.fields(dist)
               if isinstance(getattr(dist, f.name), torch.Tensor)}
        out.update({f"tree.{f.name}": getattr(dist.tree, f.name) for f in dataclasses.fields(dist.tree)
                    if isinstance(getattr(dist.tree, f.name), torch.Tensor)})
        out["samples"] = model.sample(batch, 5, generator=torch.Generator().manual_seed(4)).positions
        out["log_prob"] = model.log_prob(batch, batch.fut, batch.fut_mask)
    return {**{f"state.{k}": v for k, v in model.state_dict().items()}, **out}


@pytest.mark.parametrize("name", sorted(FLAT))
def test_the_former_flat_arguments_build_the_same_groups_and_the_same_predictor(name):
    flat, grouped = RHPredictor.from_flat(**FLAT[name]), RHPredictor(**GROUPED[name])
    for group in GROUPS:
        assert getattr(flat, f"{group}_config") == getattr(grouped, f"{group}_config"), group
    a, b = _outputs(flat), _outputs(grouped)
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)  # bit for bit
    assert groups_from_flat(temperature=0.5, route_depth=3, density_sigma=0.2) == {
        **{g: cls() for g, cls in GROUPS.items()}, "boltzmann": BoltzmannConfig(temperature=0.5),
        "route": RouteConfig(depth=3), "density": DensityConfig(sigma=0.2)}


def test_every_former_argument_has_a_place_and_every_field_a_former_argument():
    fields = {f"{g}.{f.name}" for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    assert set(MOVED_KEYS.values()) == fields and len(MOVED_KEYS) == len(fields) == 41  # 42 former arguments with hierarchy
    assert set().union(*FLAT.values()) == set(MOVED_KEYS) | {"hierarchy"}  # the reference sets every one
    tree_fields = {f"{g}.{f.name}" for g, cls in TREE_GROUPS.items() for f in dataclasses.fields(cls)}
    assert set(SplineTree.MOVED_KEYS.values()) == tree_fields and len(tree_fields) == 22
    assert all(MOVED_KEYS[k] == v for k, v in SplineTree.MOVED_KEYS.items())  # the tree's groups are the predictor's


def test_defaults_are_the_documented_ones():
    m = RHPredictor()
    assert (m.zeta.item(), m.importance_weight.item(), m.num_lane_hypotheses, m.tree.max_children) == \
        (pytest.approx(0.326), 1.0, 2, (10, 10))
    assert (m.smooth_reward, m.train_smooth_reward, m.stl_approx, m.branch_prior is not None) == (False, True, "true", True)
    assert (m.density_sigma.item(), m.density_sigma_rate.item()) == (pytest.approx(0.175), pytest.approx(0.798))
    # the predictor's tree differs from the tree's own defaults in the lane accelerations only
    rh, own = dataclasses.asdict(RHTreeConfig()), dataclasses.asdict(TreeConfig())
    assert {k for k in rh if rh[k] != own[k]} == {"lane_accels"} and isinstance(RHTreeConfig(), TreeConfig)
    assert m.tree.lane_accel.unique().tolist() == [-3.0, -1.5, -0.5, 0.0, 0.5, 1.0, 2.0]
    assert SplineTree().lane_accel.unique().tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    for cls in {*GROUPS.values(), *TREE_GROUPS.values()}:  # every field documented in its group's docstring
        assert all(re.search(rf"\b{f.name}\b", cls.__doc__) for f in dataclasses.fields(cls)), cls


def test_an_unknown_key_is_an_error_naming_it():
    with pytest.raises(TypeError, match=r"unknown key 'temprature' in group 'boltzmann' \(BoltzmannConfig\): did you mean "
                                        r"'temperature'"):
        RHPredictor(boltzmann={"temprature": 0.5})
    with pytest.raises(TypeError, match=r"unknown key 'density_sigma' in group 'density'.*moved to density.sigma"):
        RHPredictor(density={"density_sigma": 0.3})
    with pytest.raises(TypeError, match=r"unknown key 'temperature' in group 'route'.*moved to boltzmann.temperature"):
        RHPredictor(route={"temperature": 0.3})
    with pytest.raises(TypeError, match=r"RHPredictor: unknown setting 'temprature'"):
        RHPredictor.from_flat(temprature=0.5)
    with pytest.raises(TypeError, match="group 'tree' must be a RHTreeConfig"):  # the tree's own defaults differ
        RHPredictor(tree=TreeConfig())
    with pytest.raises(TypeError):
        RHPredictor(temperature=0.5)  # the flat arguments are gone from the constructor: RHPredictor.from_flat
    with pytest.raises(TypeError, match=r"unknown key 'v_max' in group 'tree'.*moved to feasibility.v_max"):
        SplineTree(tree={"v_max": 20.0})
    with pytest.raises(TypeError, match=r"SplineTree: unknown setting 'v_maxx'"):
        SplineTree.from_flat(v_maxx=20.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        BoltzmannConfig().temperature = 1.0
    with pytest.raises(ValueError, match="temperature"):
        RHPredictor(boltzmann=BoltzmannConfig(temperature=0.0))
    with pytest.raises(ValueError, match="density_sigma_rate"):
        RHPredictor(density=DensityConfig(sigma_rate=0.0))


def test_the_tree_groups_build_the_former_flat_tree():
    batch = make_synthetic_batch(batch_size=6, seed=4)
    route = RHPredictor().router(batch, torch.full((6,), 80.0))
    for flat in ({}, {"brake_prior": 2.9, "dedup_tolerance": 0.0, "v_max": 20.0, "max_children": (4, 6)}):
        a = SplineTree.from_flat(**flat).grow(batch.current_speed, route, batch.horizon, batch.dt)
        grouped = {g: {k.split(".")[1]: flat[f] for f, k in SplineTree.MOVED_KEYS.items() if f in flat and k.startswith(g + ".")}
                   for g in TREE_GROUPS}
        b = SplineTree(**grouped).grow(batch.current_speed, route, batch.horizon, batch.dt)
        for f in dataclasses.fields(a):
            if isinstance(getattr(a, f.name), torch.Tensor):
                assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name


@pytest.mark.parametrize("name", sorted(FLAT))
def test_a_checkpoint_of_the_former_constructor_loads(name):
    """The recorded state of the flat constructor (the same keys, shapes and values a checkpoint
    of it holds) loads strictly into the grouped predictor."""
    model = RHPredictor(**GROUPED[name])
    shapes = {k: v.shape for k, v in model.state_dict().items()}
    state = {k: torch.tensor(v, dtype=torch.float32).reshape(shapes[k]) for k, v in REFERENCE[name]["state"].items()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.load_state_dict(state, strict=True)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())


def test_the_hydra_config_instantiates_the_groups(tmp_path):
    cfg = _cfg(tmp_path, ["model.rh.boltzmann.temperature=0.5", "model.rh.tree.max_children=[6,5]"])
    model = instantiate(cfg.model.rh)
    assert isinstance(model.boltzmann_config, BoltzmannConfig) and model.boltzmann_config == BoltzmannConfig(temperature=0.5)
    assert isinstance(model.tree_config, RHTreeConfig) and model.tree.max_children == (6, 5)
    assert model.route_config == RouteConfig() and model.density_config == DensityConfig()
    assert model.zeta.item() == pytest.approx(0.5)
    default = instantiate(_cfg(tmp_path, []).model.rh)  # the YAML's values are the defaults: the same outputs
    _assert_matches(record(default), REFERENCE["default"])


@pytest.fixture
def configs(tmp_path):
    import shutil

    copy = tmp_path / "configs"
    shutil.copytree(CONFIGS, copy)
    return copy


@pytest.mark.parametrize("text,message", [
    ("temperature: 0.5", "unknown key 'model.rh.temperature': 'temperature' moved to 'model.rh.boltzmann.temperature' "
                         "(not an argument of models.rh_predictor.RHPredictor)"),
    ("density_sigma: 0.3", "unknown key 'model.rh.density_sigma': 'density_sigma' moved to 'model.rh.density.sigma'"),
    ("max_children: 6", "unknown key 'model.rh.max_children': 'max_children' moved to 'model.rh.tree.max_children'"),
    ("temprature: 0.3", "unknown key 'model.rh.temprature': not an argument of models.rh_predictor.RHPredictor"),
])
def test_a_former_flat_key_in_a_file_is_named_with_its_new_place(tmp_path, configs, text, message):
    path = configs / "predictor" / "rh.yaml"
    path.write_text(path.read_text() + text + "\n")
    with pytest.raises(ValueError, match=re.escape("config: " + message)):
        validate_config(_cfg(tmp_path, [], str(configs)))


def test_a_typo_inside_a_group_is_named(tmp_path, configs):
    path = configs / "predictor" / "rh.yaml"
    path.write_text(path.read_text().replace("  temperature: 0.326", "  temprature: 0.326"))
    with pytest.raises(ValueError, match=re.escape("config: unknown key 'model.rh.boltzmann.temprature' (did you mean "
                                                   "'temperature'")):
        validate_config(_cfg(tmp_path, [], str(configs)))


def test_a_former_flat_key_on_the_command_line_is_an_error(tmp_path):
    with pytest.raises(ConfigCompositionException, match="model.rh.temperature"):
        _cfg(tmp_path, ["model.rh.temperature=0.5"])  # Hydra refuses to override a key that is not there
    added = _cfg(tmp_path, ["+model.rh.temperature=0.5"])
    with pytest.raises(ValueError, match=re.escape("unknown key 'model.rh.temperature': 'temperature' moved to "
                                                   "'model.rh.boltzmann.temperature'")):
        validate_config(added)
    assert OmegaConf.select(_cfg(tmp_path, ["model.rh.boltzmann.temperature=0.5"]), "model.rh.boltzmann.temperature") == 0.5
