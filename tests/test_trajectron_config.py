"""The learned predictor's setting groups (models/trajectron_config.py): the grouped config
builds exactly the model of the former flat arguments (shapes, initial weights and outputs
recorded from that code in tests/trajectron_reference.json, by the script in its docstring
below), the Hydra config instantiates the groups, and an unknown or former flat key is an
error naming it.

The reference was recorded with the former constructor, ``Trajectron(**flat)`` for
``flat`` = ``{}`` (default), ``SMALL`` and ``SMALL`` + ``feedback="sample", num_latents=5,
log_sigma_min=-9.0, pos_std_floor=0.02``: built after ``torch.manual_seed(0)``, state_dict
shapes and sums; on ``make_synthetic_batch(batch_size=6)`` drawn after ``manual_seed(1)``,
``log_prob`` (eval, generator seed 3), the sum of 5 samples (generator seed 4) and the loss
at step 450 (train mode, after ``manual_seed(5)``)."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from models.trajectron import (
    DecoderConfig, EncoderConfig, LatentConfig, ScheduleConfig, TrainingConfig, Trajectron,
)
from models.trajectron_config import GROUPS, MOVED_KEYS, groups_from_flat
from mpf_train.config_schema import validate_config
from mpf_train.data.synthetic import make_synthetic_batch
from tests.test_experiments import CONFIGS, _cfg

REFERENCE = json.loads((Path(__file__).parent / "trajectron_reference.json").read_text())
SMALL_GROUPS = dict(encoder=EncoderConfig(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16),
                    latent=LatentConfig(p_hidden=16, fut_hidden=16), decoder=DecoderConfig(hidden=32))
GROUPED = {
    "default": {},
    "small": SMALL_GROUPS,
    "small_sample_fb": {**SMALL_GROUPS, "latent": LatentConfig(num_latents=5, p_hidden=16, fut_hidden=16),
                        "decoder": DecoderConfig(hidden=32, feedback="sample", log_sigma_min=-9.0, pos_std_floor=0.02)},
}


def _record(model: Trajectron) -> dict:
    sd = model.state_dict()
    out = {"shapes": {k: list(v.shape) for k, v in sd.items()},
           "weight_sums": {k: float(v.double().sum()) for k, v in sd.items()},
           "weight_abs_sums": {k: float(v.double().abs().sum()) for k, v in sd.items()}}
    torch.manual_seed(1)
    batch = make_synthetic_batch(batch_size=6)
    model.eval()
    with torch.no_grad():
        out["log_prob"] = model.log_prob(batch, batch.fut, generator=torch.Generator().manual_seed(3)).tolist()
        pred = model.sample(batch, 5, generator=torch.Generator().manual_seed(4))
    out["sample_sum"] = float(pred.positions.double().sum())
    out["sample_abs_sum"] = float(pred.positions.double().abs().sum())
    model.train()
    torch.manual_seed(5)
    out["loss"] = {k: float(v.detach()) for k, v in model.loss(batch, 450).items()}
    return out


@pytest.mark.parametrize("name", sorted(GROUPED))
def test_the_grouped_config_builds_the_former_flat_model(name):
    torch.manual_seed(0)
    got = _record(Trajectron(**GROUPED[name]))
    ref = REFERENCE[name]
    assert got["shapes"] == ref["shapes"]  # the same state_dict keys and shapes: old checkpoints load
    for key in ("weight_sums", "weight_abs_sums"):  # the same initial weights from the same seed
        assert got[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-12)
    assert got["log_prob"] == pytest.approx(ref["log_prob"], rel=1e-4, abs=1e-4)
    for key in ("sample_sum", "sample_abs_sum"):
        assert got[key] == pytest.approx(ref[key], rel=1e-5)
    assert got["loss"] == pytest.approx(ref["loss"], rel=1e-4, abs=1e-4)


def test_the_flat_arguments_build_the_same_groups():
    flat = dict(hist_hidden=16, dec_hidden=32, num_latents=5, kl_center_step=250, augment=False, speed_scale=15.0)
    groups = groups_from_flat(**flat, autocast="bf16")
    assert groups["decoder"] == DecoderConfig(hidden=32) and groups["latent"] == LatentConfig(num_latents=5)
    assert groups["schedules"] == ScheduleConfig(kl_center_step=250) and groups["training"] == TrainingConfig(augment=False)
    assert groups["encoder"] == EncoderConfig(hist_hidden=16, speed_scale=15.0) and groups["autocast"] == "bf16"
    torch.manual_seed(0)
    a = Trajectron.from_flat(**flat)
    torch.manual_seed(0)
    b = Trajectron(**{k: dataclasses.asdict(v) for k, v in groups_from_flat(**flat).items()})  # mappings work too
    assert all(torch.equal(a.state_dict()[k], v) for k, v in b.state_dict().items())
    assert (a.num_latents, a.dec_hidden, a.augment, a.speed_scale, a.kl_anneal[2]) == (5, 32, False, 15.0, 250)


def test_every_former_argument_has_a_place_and_every_field_a_former_argument():
    fields = {f"{g}.{f.name}" for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    assert set(MOVED_KEYS.values()) == fields and len(MOVED_KEYS) == len(fields) == 31  # 32 former arguments with autocast


def test_defaults_are_the_documented_sizes():
    m = Trajectron()
    assert (m.num_latents, m.dec_hidden, m.x_dim, m.feedback, m.augment) == (25, 128, 96, "mean", True)
    assert m.kl_anneal == (0.0, 100.0, 400.0, 100.0) and m.clip_anneal == (0.05, 5.0, 300.0, 60.0)
    for cls in GROUPS.values():  # every field documented in its group's docstring
        doc = cls.__doc__
        assert all(re.search(rf"\b{f.name}\b", doc) for f in dataclasses.fields(cls)), cls


def test_an_unknown_key_in_a_group_is_an_error_naming_it():
    with pytest.raises(TypeError, match=r"unknown key 'hiden' in group 'decoder' \(DecoderConfig\): did you mean 'hidden'\?"):
        Trajectron(decoder={"hiden": 64})
    with pytest.raises(TypeError, match=r"unknown key 'dec_hidden' in group 'decoder'.*moved to decoder.hidden"):
        Trajectron(decoder={"dec_hidden": 64})
    with pytest.raises(TypeError, match=r"unknown setting 'dec_hiden'"):
        Trajectron.from_flat(dec_hiden=64)
    with pytest.raises(TypeError, match="group 'latent' must be a LatentConfig"):
        Trajectron(latent=DecoderConfig())
    with pytest.raises(TypeError):
        Trajectron(dec_hidden=64)  # the flat arguments are gone from the constructor: Trajectron.from_flat
    with pytest.raises(dataclasses.FrozenInstanceError):
        DecoderConfig().hidden = 3


def test_the_hydra_config_instantiates_the_groups(tmp_path):
    cfg = _cfg(tmp_path, ["model.learned.decoder.hidden=64", "model.learned.latent.num_latents=6"])
    model = instantiate(cfg.model.learned)
    assert isinstance(model.decoder_config, DecoderConfig) and model.decoder_config.hidden == 64
    assert model.latent_config == LatentConfig(num_latents=6)
    assert model.encoder_config == EncoderConfig() and model.training_config == TrainingConfig()
    default = OmegaConf.to_container(_cfg(tmp_path, []).model.learned)
    assert {g: {k: v for k, v in default[g].items() if k != "_target_"} for g in GROUPS} == \
        {g: dataclasses.asdict(cls()) for g, cls in GROUPS.items()}  # the YAML's values are the defaults
    recipe = _cfg(tmp_path, ["experiment=train_learned"]).model.learned.schedules
    assert instantiate(recipe) == ScheduleConfig(kl_center_step=250, kl_width_steps=50, logit_clip_center_step=200,
                                                 logit_clip_width_steps=40)


@pytest.fixture
def configs(tmp_path):
    import shutil

    copy = tmp_path / "configs"
    shutil.copytree(CONFIGS, copy)
    return copy


@pytest.mark.parametrize("text,message", [
    ("dec_hidden: 64", "unknown key 'model.learned.dec_hidden': 'dec_hidden' moved to 'model.learned.decoder.hidden' "
                       "(not an argument of models.trajectron.Trajectron)"),
    ("kl_center_step: 250", "unknown key 'model.learned.kl_center_step': 'kl_center_step' moved to "
                            "'model.learned.schedules.kl_center_step'"),
    ("hiden: 3", "unknown key 'model.learned.hiden': not an argument of models.trajectron.Trajectron"),
])
def test_a_former_flat_key_in_a_file_is_named_with_its_new_place(tmp_path, configs, text, message):
    path = configs / "predictor" / "trajectron.yaml"
    path.write_text(path.read_text() + text + "\n")
    with pytest.raises(ValueError, match=re.escape("config: " + message)):
        validate_config(_cfg(tmp_path, [], str(configs)))


def test_a_typo_inside_a_group_is_named(tmp_path, configs):
    path = configs / "predictor" / "trajectron.yaml"
    path.write_text(path.read_text().replace("  hidden: 128", "  hiden: 128"))
    with pytest.raises(ValueError, match=re.escape("config: unknown key 'model.learned.decoder.hiden' (did you mean "
                                                   "'hidden'?): not an argument of models.trajectron_config.DecoderConfig")):
        validate_config(_cfg(tmp_path, [], str(configs)))
