"""Out-of-range config values are rejected at start-up with the key named, before any data is
simulated or cached; an unknown key on the command line fails to compose (unknown keys in the
config files: tests/test_config_schema.py)."""
from __future__ import annotations

import copy

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from mpf_train.config_check import check_config
from tests.test_experiments import TINY_DATA, _cfg

BAD = [
    ("model.fuser.eta=0", "model.fuser.eta"),
    ("model.fuser.eta=1.5", "model.fuser.eta"),
    ("model.fuser.gamma=1.0", "model.fuser.gamma"),
    ("model.fuser.gamma=-0.1", "model.fuser.gamma"),
    ("model.rh.hierarchy.base=2.0", "model.rh.hierarchy.base"),
    ("model.num_samples=0", "model.num_samples"),
    ("model.rh.boltzmann.temperature=0", "model.rh.boltzmann.temperature"),
    ("model.rh.boltzmann.temperature=-1", "model.rh.boltzmann.temperature"),
    ("model.fuser.performance_metric.scale=0", "model.fuser.performance_metric.scale"),
    ("data.source.dt=0.25", "data.source.dt"),  # step_length 0.1 s: 2.5 steps
    ("data.loader.batch_size=0", "data.loader.batch_size"),
    ("evaluation.cvar_alpha=0", "evaluation.cvar_alpha"),
]


@pytest.mark.parametrize("override,key", BAD)
def test_out_of_range_values_are_named_before_any_work(tmp_path, override, key):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=pipeline", *TINY_DATA, "logger=none", override])
    with pytest.raises(ValueError, match=rf"config: {key.replace('.', '[.]')} = "):
        run(cfg)
    assert not (tmp_path / "data").exists()  # no store built, nothing simulated


EDGES = {"model.fuser.eta": 1.0, "model.fuser.gamma": 0.0, "data.source.dt": 0.3, "model.sampling.max_batch": None}
# just past each edge: eta above 1, gamma below 0, dt 3.01 simulation steps of 0.1 s, max_batch below 1
PAST_EDGES = {"model.fuser.eta": 1.0 + 1e-9, "model.fuser.gamma": -1e-9, "data.source.dt": 0.301, "model.sampling.max_batch": 0}


def test_the_defaults_and_edge_values_pass(tmp_path):
    defaults = _cfg(tmp_path, ["experiment=pipeline"])
    before = OmegaConf.to_yaml(defaults)
    assert check_config(defaults) is None and OmegaConf.to_yaml(defaults) == before  # checks, changes nothing
    edges = _cfg(tmp_path, ["experiment=pipeline", *(f"{k}={'null' if v is None else v}" for k, v in EDGES.items())])
    assert {k: OmegaConf.select(edges, k) for k in EDGES} == EDGES  # the edge values are the ones checked
    assert OmegaConf.select(edges, "data.source.step_length") == 0.1
    check_config(edges)
    for key, value in PAST_EDGES.items():
        past = copy.deepcopy(edges)
        OmegaConf.update(past, key, value)
        with pytest.raises(ValueError, match=rf"config: {key.replace('.', '[.]')} = {value!r} must be"):
            check_config(past)


def test_a_string_where_a_number_belongs_is_named(tmp_path):
    with pytest.raises(ValueError, match="config: model.fuser.eta = 'fast' must be a number"):
        check_config(_cfg(tmp_path, ["experiment=evaluate", "model.fuser.eta=fast"]))


def test_an_unknown_key_fails_to_compose(tmp_path):
    with pytest.raises(ConfigCompositionException, match="etaa"):
        _cfg(tmp_path, ["experiment=evaluate", "model.fuser.etaa=0.3"])


@pytest.mark.parametrize("override,key", [("ckpt_path={missing}", "ckpt_path"), ("model.finetune.learned_init={missing}", "model.finetune.learned_init")])
def test_a_missing_checkpoint_path_is_named_before_any_work(tmp_path, override, key):
    from mpf_train.entry import run

    missing = tmp_path / "nowhere" / "last.ckpt"
    task = "experiment=finetune_fuser" if "learned_init" in key else "experiment=evaluate"
    cfg = _cfg(tmp_path, [task, *TINY_DATA, "logger=none", override.format(missing=missing)])
    with pytest.raises(ValueError, match=rf"config: {key.replace('.', '[.]')} = '{missing}' is not a file"):
        run(cfg)
    assert not (tmp_path / "data").exists()


def test_a_run_writes_only_inside_its_run_and_data_folders(tmp_path):
    """The main job from another working directory: the working directory stays empty, and every
    file written lies under <root>/data or <root>/logs (the run folder); its terminal output
    holds each log message once, no advertising and a model summary with parameter counts."""
    import subprocess
    import sys
    from pathlib import Path

    root, cwd = tmp_path / "root", tmp_path / "cwd"
    cwd.mkdir()
    train = Path(__file__).resolve().parents[1] / "train.py"
    cmd = [sys.executable, str(train), "experiment=pipeline", *TINY_DATA, "eval_split=val", "logger=none", "trainer.max_steps=2",
           "trainer.val_check_interval=2", "data.limits.limit_eval_samples=64", "data.limits.limit_eval_episodes=6",
           "evaluation.num_bootstrap=10", f"paths.root_dir={root}"]
    proc = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:]
    from tests.terminal_output import terminal_problems

    assert terminal_problems(proc.stdout) == []  # what the terminal shows: each message once, no advertising, a summary
    assert list(cwd.iterdir()) == []
    written = [p.relative_to(root) for p in root.rglob("*") if p.is_file()]
    assert written and {p.parts[0] for p in written} == {"data", "logs"}
    assert any(p.name == "results.json" for p in written) and any(p.suffix == ".ckpt" for p in written)


def test_the_pipeline_checks_its_evaluation_split_before_training(tmp_path):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=pipeline", *TINY_DATA, "logger=none", "eval_split=test"])  # tiny data: no test split
    with pytest.raises(ValueError, match="eval_split='test': the store .* has no 'test' split"):
        run(cfg)
    assert not (tmp_path / "out" / "checkpoints").exists()  # no training step ran


@pytest.mark.parametrize("windows", ["0", "null", "-1"])
def test_fused_training_without_episode_windows_is_refused_before_any_data(tmp_path, windows):
    """train_mode=fused trains on episode windows: data.episodes.train_windows 0 / null (sample batches,
    a TypeError at the first step after the data was built) or negative is named at start-up."""
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=finetune_fuser", *TINY_DATA, "logger=none", "model.finetune.learned_init=null",
                          f"data.episodes.train_windows={windows}"])
    with pytest.raises(ValueError, match=r"config: data[.]episodes[.]train_windows = (0|None|-1) must be an integer"):
        run(cfg)
    assert not (tmp_path / "data").exists()  # no store built, nothing simulated


def test_train_windows_are_checked_only_where_the_fused_mode_trains(tmp_path):
    fused = _cfg(tmp_path, ["experiment=finetune_fuser", "model.finetune.learned_init=null"])
    check_config(fused)  # its own 8 windows
    OmegaConf.update(fused, "data.episodes.train_windows", 1)
    check_config(fused)
    for override in ("data.episodes.train_windows=0", "data.episodes.train_windows=null"):
        check_config(_cfg(tmp_path, ["experiment=train_learned", override]))  # sample batches: what train_learned uses
        check_config(_cfg(tmp_path, ["experiment=evaluate", "model.finetune.train_mode=fused", override]))  # nothing trains
        check_config(_cfg(tmp_path, ["experiment=finetune_fuser", "model.finetune.learned_init=null", "train=false", override]))
    with pytest.raises(ValueError, match="config: data.episodes.train_windows = -1 must be an integer >= 0 or null"):
        check_config(_cfg(tmp_path, ["experiment=train_learned", "data.episodes.train_windows=-1"]))
