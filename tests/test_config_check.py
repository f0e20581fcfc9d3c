"""Out-of-range config values are rejected at start-up with the key named, before any data is
simulated or cached; unknown keys fail to compose."""
from __future__ import annotations

import pytest
from hydra.errors import ConfigCompositionException

from mpf_train.config_check import check_config
from tests.test_experiments import TINY_DATA, _cfg

BAD = [
    ("model.fuser.eta=0", "model.fuser.eta"),
    ("model.fuser.eta=1.5", "model.fuser.eta"),
    ("model.fuser.gamma=1.0", "model.fuser.gamma"),
    ("model.fuser.gamma=-0.1", "model.fuser.gamma"),
    ("model.rh.hierarchy.base=2.0", "model.rh.hierarchy.base"),
    ("model.num_samples=0", "model.num_samples"),
    ("model.rh.temperature=0", "model.rh.temperature"),
    ("model.rh.temperature=-1", "model.rh.temperature"),
    ("model.fuser.performance_metric.scale=0", "model.fuser.performance_metric.scale"),
    ("data.source.dt=0.25", "data.source.dt"),  # step_length 0.1 s: 2.5 steps
    ("data.batch_size=0", "data.batch_size"),
    ("evaluation.cvar_alpha=0", "evaluation.cvar_alpha"),
]


@pytest.mark.parametrize("override,key", BAD)
def test_out_of_range_values_are_named_before_any_work(tmp_path, override, key):
    from mpf_train.run import run

    cfg = _cfg(tmp_path, ["experiment=pipeline", *TINY_DATA, "logger=none", override])
    with pytest.raises(ValueError, match=rf"config: {key.replace('.', '[.]')} = "):
        run(cfg)
    assert not (tmp_path / "data").exists()  # no store built, nothing simulated


def test_the_defaults_and_edge_values_pass(tmp_path):
    for extra in ([], ["model.fuser.eta=1.0", "model.fuser.gamma=0.0", "data.source.dt=0.3", "model.max_batch=null"]):
        check_config(_cfg(tmp_path, ["experiment=pipeline", *extra]))


def test_a_string_where_a_number_belongs_is_named(tmp_path):
    with pytest.raises(ValueError, match="config: model.fuser.eta = 'fast' must be a number"):
        check_config(_cfg(tmp_path, ["experiment=evaluate", "model.fuser.eta=fast"]))


def test_an_unknown_key_fails_to_compose(tmp_path):
    with pytest.raises(ConfigCompositionException, match="etaa"):
        _cfg(tmp_path, ["experiment=evaluate", "model.fuser.etaa=0.3"])
