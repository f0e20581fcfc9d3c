"""A fine-tuned checkpoint and the config: which settings come from where (load_scope=auto/all)."""
from __future__ import annotations

import functools
import math

import pytest
import torch

from models.constant_velocity import ConstantVelocity
from models.fusion import ExactLikelihood, ExpNegADE, Fuser
from models.rh_config import BoltzmannConfig
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.module import MPFModule, explicit_model_keys, load_weights
from tests.test_experiments import TINY_DATA, _cfg

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def _module(metric=None, update: str = "paper", eta: float = 0.5, temperature: float = 0.326) -> MPFModule:
    torch.manual_seed(0)
    return MPFModule.from_flat(learned=Trajectron.from_flat(**SMALL), rh=RHPredictor(boltzmann=BoltzmannConfig(temperature=temperature)), cv=ConstantVelocity(),
                     fuser=Fuser(metric if metric is not None else ExpNegADE(scale=2.0), eta=eta, gamma=0.05, update=update),
                     num_samples=8, train_mode="fused", optimizer=functools.partial(torch.optim.Adam, lr=1e-3))


def _tuned_checkpoint(path, module: MPFModule, eta: float = 0.3, scale: float = 5.0, temperature: float = 0.8):
    """A checkpoint of the fused mode whose fine-tuned scalars differ from every config's."""
    with torch.no_grad():
        module.fuser.raw_eta.fill_(math.log(eta / (1 - eta)))
        module.fuser.performance_metric.log_scale.fill_(math.log(scale))
        module.predictor("rh").log_zeta.fill_(math.log(temperature))
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": {"train_mode": "fused"}, "global_step": 7}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


def test_overrides_name_the_model_keys_they_set():
    assert explicit_model_keys(["model.fuser.eta=0.7", "seed=3", "+model.rh.boltzmann.temperature=0.5",
                                "performance_metric@model.fuser.performance_metric=likelihood", "fuser@model.fuser=paper",
                                "data.loader.batch_size=8"]) == {"fuser.eta", "rh.boltzmann.temperature", "fuser.performance_metric", "fuser"}
    assert explicit_model_keys(None) == set()


def test_an_explicit_setting_wins_over_the_checkpoint_and_each_value_says_where_it_came_from(tmp_path):
    """The checkpoint's eta 0.3 / scale 5 / temperature 0.8 load unless the command line set the
    key: eta set explicitly keeps the config's 0.5 (a sweep over a fine-tuned checkpoint sweeps);
    a group choice (fuser@model.fuser=...) keeps every fuser setting; the RH temperature still
    comes from the checkpoint."""
    ckpt = _tuned_checkpoint(tmp_path / "t.ckpt", _module())
    plain = _module()
    info = load_weights(plain, str(ckpt), scope="auto")
    assert info["scope"] == "all"
    assert float(plain.fuser.eta) == pytest.approx(0.3) and float(plain.fuser.performance_metric.scale) == pytest.approx(5.0)
    assert info["sources"]["fuser.eta"] == {"value": pytest.approx(0.3), "from": "checkpoint"}
    kept = _module()
    info = load_weights(kept, str(ckpt), keep={"fuser.eta"})
    assert float(kept.fuser.eta) == pytest.approx(0.5) and float(kept.fuser.performance_metric.scale) == pytest.approx(5.0)
    assert float(kept.predictor("rh").log_zeta.exp()) == pytest.approx(0.8)
    assert info["sources"]["fuser.eta"]["from"] == "command line"
    assert info["sources"]["fuser.performance_metric.scale"]["from"] == "checkpoint"
    group = _module()
    load_weights(group, str(ckpt), keep={"fuser"})
    assert float(group.fuser.eta) == pytest.approx(0.5) and float(group.fuser.performance_metric.scale) == pytest.approx(2.0)
    assert float(group.predictor("rh").log_zeta.exp()) == pytest.approx(0.8)
    rh = _module(temperature=0.4)
    load_weights(rh, str(ckpt), keep={"rh.boltzmann.temperature"})
    assert float(rh.predictor("rh").log_zeta.exp()) == pytest.approx(0.4) and float(rh.fuser.eta) == pytest.approx(0.3)


def test_a_checkpoint_of_another_performance_metric_is_an_error_and_another_update_form_a_note(tmp_path):
    """A Gamma of another class with a parameter of the same name (log_scale) does not load
    silently; the update form, a setting and not a weight, comes from the config and is named."""
    ckpt = _tuned_checkpoint(tmp_path / "t.ckpt", _module())
    with pytest.raises(ValueError, match="performance metric is models.fusion.ExpNegADE, the config's models.fusion.ExactLikelihood"):
        load_weights(_module(metric=ExactLikelihood()), str(ckpt), scope="all")
    info = load_weights(_module(update="likelihood"), str(ckpt), scope="all")
    assert info["notes"] == ["fuser update: likelihood (config), the checkpoint was fine-tuned with paper"]
    old = torch.load(ckpt, weights_only=True)
    old.pop("mpf_components")
    torch.save(old, tmp_path / "old.ckpt")
    assert "not checked" in load_weights(_module(metric=ExactLikelihood(scale=2.0)), str(tmp_path / "old.ckpt"))["notes"][0]


def test_evaluate_with_an_override_of_a_fine_tuned_checkpoint_uses_the_override(tmp_path):
    """experiment=evaluate on a fine-tuned checkpoint: model.fuser.eta on the command line is the
    eta evaluated (results.json's fuser and settings_source say so), the scale is the checkpoint's."""
    from hydra.utils import instantiate

    from mpf_train.entry import run

    common = ["experiment=evaluate", "eval_split=val", *TINY_DATA, "data.limits.limit_eval_episodes=2", "logger=none",
              "evaluation.num_bootstrap=5", "evaluation.figures=false"]
    module = instantiate(_cfg(tmp_path / "m", common).model)
    ckpt = _tuned_checkpoint(tmp_path / "t.ckpt", module)
    res = run(_cfg(tmp_path / "e", [*common, f"ckpt_path={ckpt}", "model.fuser.eta=0.9"]))["results"]
    assert res["fuser"]["eta"] == pytest.approx(0.9) and res["fuser"]["metric_scale"] == pytest.approx(5.0)
    assert res["settings_source"]["fuser.eta"]["from"] == "command line"
    assert res["settings_source"]["rh.boltzmann.temperature"] == {"value": pytest.approx(0.8), "from": "checkpoint"}
