"""MPFModule's setting groups (mpf_train/module_config.py): the grouped settings build the module
of the former flat arguments (the same state, the same flat ``hparams`` a checkpoint records),
the Hydra config instantiates the groups with today's defaults, an unknown or former key is an
error naming it, and a checkpoint written before the groups (flat ``hyper_parameters``) loads."""
from __future__ import annotations

import dataclasses
import re

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from models.constant_velocity import ConstantVelocity
from models.fusion import Fuser
from models.trajectron import Trajectron
from mpf_train.callbacks import AtomicCheckpointIO
from mpf_train.config_schema import validate_config
from mpf_train.module import MPFModule, load_weights
from mpf_train.module_config import (
    GROUPS, MOVED_KEYS, MPFEvaluationConfig, MPFFinetuneConfig, MPFSamplingConfig, MPFTrainingConfig, groups_from_flat,
)
from tests.test_experiments import CONFIGS, _cfg

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)
# the keyword arguments of the constructor before the groups, and their defaults
FORMER_DEFAULTS = dict(sample_kwargs=None, non_iid="resample", train_predictor="learned", grad_clip_value=1.0, eval_seed=0,
                       static_mixture=True, num_plot_scenes=4, max_batch=256, train_mode="learned", learned_init=None,
                       elbo_weight=0.1, train_groups=("learned", "rh", "fuser"), scalar_lr=0.01, evidence_gradient=False)
# settings added since, with defaults that keep the former behaviour (a flat argument of from_flat too)
ADDED_DEFAULTS = dict(noise_seed=None)
FLAT_DEFAULTS = {**FORMER_DEFAULTS, **ADDED_DEFAULTS}


def _parts(seed=0):
    torch.manual_seed(seed)
    return dict(learned=Trajectron.from_flat(**SMALL), cv=ConstantVelocity(), fuser=Fuser(eta=0.5), fused=["learned", "cv"])


def test_every_former_argument_is_in_one_group_with_its_default():
    assert set(MOVED_KEYS) == set(FLAT_DEFAULTS)
    grouped = {f.name: f.default for cls in GROUPS.values() for f in dataclasses.fields(cls)}
    assert grouped == FLAT_DEFAULTS
    for cls in GROUPS.values():  # every field documented in its group's docstring
        assert all(re.search(rf"\b{f.name}\b", cls.__doc__) for f in dataclasses.fields(cls)), cls


def test_the_groups_build_the_module_of_the_flat_arguments():
    flat = dict(num_samples=6, sample_kwargs={"learned": {"mode": "per_z"}}, non_iid="resample", max_batch=64,
                eval_seed=3, static_mixture=False, num_plot_scenes=0, train_mode="fused", elbo_weight=0.0,
                train_groups=["learned", "fuser"], scalar_lr=0.05, evidence_gradient=True, grad_clip_value=0.5)
    a = MPFModule.from_flat(**_parts(), **flat)
    b = MPFModule(**_parts(), num_samples=6,
                  sampling=MPFSamplingConfig(sample_kwargs={"learned": {"mode": "per_z"}}, max_batch=64),
                  training=MPFTrainingConfig(grad_clip_value=0.5),
                  evaluation={"eval_seed": 3, "static_mixture": False, "num_plot_scenes": 0},  # a mapping works too
                  finetune=MPFFinetuneConfig(train_mode="fused", elbo_weight=0.0, train_groups=["learned", "fuser"],
                                             scalar_lr=0.05, evidence_gradient=True))
    assert a.state_dict().keys() == b.state_dict().keys()
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    assert dict(a.hparams) == dict(b.hparams) == {"fused": ["learned", "cv"], "num_samples": 6, **FLAT_DEFAULTS, **flat}
    assert [n for n, p in a.named_parameters() if p.requires_grad] == [n for n, p in b.named_parameters() if p.requires_grad]
    assert a.rows == b.rows == ["learned", "cv", "mpf"] and a.mpf.max_batch == 64 and a.mpf.evidence_gradient
    assert a.sample_kwargs == {"learned": {"mode": "per_z"}} and a.train_mode == "fused"
    default = MPFModule(**_parts())
    assert dict(default.hparams) == {"fused": ["learned", "cv"], "num_samples": 20, **FLAT_DEFAULTS}


def test_an_unknown_key_in_a_group_is_an_error_naming_it():
    with pytest.raises(TypeError, match=r"unknown key 'scalar_lrr' in group 'finetune' \(MPFFinetuneConfig\): did you mean 'scalar_lr'\?"):
        MPFModule(**_parts(), finetune={"scalar_lrr": 0.1})
    with pytest.raises(TypeError, match=r"unknown key 'eval_seed' in group 'finetune'.*moved to evaluation.eval_seed"):
        MPFModule(**_parts(), finetune={"eval_seed": 1})
    with pytest.raises(TypeError):
        MPFModule(**_parts(), scalar_lr=0.1)  # the former flat arguments: MPFModule.from_flat
    with pytest.raises(ValueError, match="model.finetune.train_mode must be 'learned' or 'fused'"):
        MPFModule(**_parts(), finetune={"train_mode": "both"})
    assert groups_from_flat(rh=None, scalar_lr=0.2)["finetune"] == MPFFinetuneConfig(scalar_lr=0.2)


def test_the_hydra_config_instantiates_the_groups_with_the_defaults(tmp_path):
    cfg = _cfg(tmp_path, ["model.learned=null", "model.fused=[rh,cv]", "model.evaluation.eval_seed=5"])
    module = instantiate(cfg.model)
    assert module.evaluation_config == MPFEvaluationConfig(eval_seed=5) and module.hparams.eval_seed == 5
    assert module.sampling_config == MPFSamplingConfig(sample_kwargs={"learned": {"mode": "z_sample"}})
    assert module.training_config == MPFTrainingConfig() and module.finetune_config == MPFFinetuneConfig(train_groups=["learned", "rh", "fuser"])
    assert isinstance(module.hparams.sample_kwargs, dict) and isinstance(module.hparams.train_groups, list)  # plain: weights_only loads
    ft = _cfg(tmp_path, ["experiment=finetune_fuser", "model.finetune.learned_init=null"]).model.finetune
    assert instantiate(ft) == MPFFinetuneConfig(train_mode="fused", train_groups=["learned", "rh", "fuser"])


@pytest.fixture
def configs(tmp_path):
    import shutil

    copy = tmp_path / "configs"
    shutil.copytree(CONFIGS, copy)
    return copy


@pytest.mark.parametrize("text,message", [
    ("scalar_lr: 0.1", "unknown key 'model.scalar_lr': 'scalar_lr' moved to 'model.finetune.scalar_lr' "
                       "(not an argument of mpf_train.module.MPFModule)"),
    ("eval_seed: 1", "unknown key 'model.eval_seed': 'eval_seed' moved to 'model.evaluation.eval_seed'"),
])
def test_a_former_top_level_key_in_a_file_is_named_with_its_new_place(tmp_path, configs, text, message):
    path = configs / "model" / "mpf.yaml"
    path.write_text(path.read_text() + text + "\n")
    with pytest.raises(ValueError, match=re.escape("config: " + message)):
        validate_config(_cfg(tmp_path, [], str(configs)))


def test_a_typo_inside_a_group_is_named(tmp_path, configs):
    path = configs / "model" / "mpf.yaml"
    path.write_text(path.read_text().replace("  num_plot_scenes: 4", "  num_plot_scene: 4"))
    with pytest.raises(ValueError, match=re.escape("config: unknown key 'model.evaluation.num_plot_scene' (did you mean "
                                                   "'num_plot_scenes'?): not an argument of mpf_train.module_config.MPFEvaluationConfig")):
        validate_config(_cfg(tmp_path, [], str(configs)))


def test_a_checkpoint_with_the_former_flat_hyper_parameters_loads(tmp_path):
    """A fine-tuned checkpoint as the code before the groups wrote it: flat hyper_parameters
    (``train_mode`` read by ``load_weights``: scope ``auto`` -> ``all``), the same state keys."""
    source = MPFModule.from_flat(**_parts(seed=1), train_mode="fused")
    with torch.no_grad():
        source.mpf.fuser.raw_eta.fill_(1.5)
    hparams = {"fused": ["learned", "cv"], "num_samples": 20, **FORMER_DEFAULTS, "train_groups": ["learned", "rh", "fuser"],
               "train_mode": "fused"}
    path = tmp_path / "former.ckpt"
    AtomicCheckpointIO().save_checkpoint({"state_dict": source.state_dict(), "hyper_parameters": hparams, "global_step": 7}, path)
    target = MPFModule(**_parts(seed=2))
    info = load_weights(target, str(path))
    assert info["scope"] == "all" and info["train_mode"] == "fused" and info["global_step"] == 7
    assert all(torch.equal(v, source.state_dict()[k]) for k, v in target.state_dict().items())
