"""An unknown key in any config file is an error naming the key (mpf_train/config_schema.py):
the run's own keys against the ``train_schema`` dataclasses when Hydra composes, every
``_target_`` node against its target's signature in ``validate_config`` (``run`` calls it
first). Every shipped config composes and validates; the val-chosen fuser setting lives in one
file that both fine-tuning experiments use."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from mpf_train.config_schema import validate_config
from tests.test_experiments import CONFIGS, TINY_DATA, _cfg

ROOT = Path(CONFIGS).parent


def _compose(config_dir, overrides, tmp_path):
    return _cfg(tmp_path, overrides, config_dir)


def _names(group):
    return sorted(p.stem for p in (Path(CONFIGS) / group).glob("*.yaml"))


# every shipped experiment, data config and sweep, and every option of the other groups
SHIPPED = ([[]] + [[f"experiment={n}"] for n in _names("experiment")] + [[f"data={n}"] for n in _names("data")]
           + [["experiment=evaluate", f"hparams_search={n}"] for n in _names("hparams_search")]
           + [[f"{group}={n}"] for group, folder in (
               ("trainer", "trainer"), ("callbacks", "callbacks"), ("logger", "logger"), ("debug", "debug"),
               ("fuser@model.fuser", "fuser"), ("performance_metric@model.fuser.performance_metric", "performance_metric"),
               ("rules@model.rh.hierarchy", "rules"), ("scheduler@model.scheduler", "scheduler"),
               ("predictor@model.learned", "predictor")) for n in _names(folder)]
           + [["experiment=evaluate", "hparams_search=eta_sweep", "hydra/launcher=slurm"]])


@pytest.mark.parametrize("overrides", SHIPPED, ids=lambda o: " ".join(o) or "train")
def test_every_shipped_config_composes_and_validates(tmp_path, overrides):
    cfg = _compose(CONFIGS, overrides, tmp_path)
    before = OmegaConf.to_yaml(cfg)
    assert validate_config(cfg) is None and OmegaConf.to_yaml(cfg) == before  # checks, changes nothing


@pytest.fixture
def configs(tmp_path):
    """A copy of configs/ to inject typos into."""
    copy = tmp_path / "configs"
    shutil.copytree(CONFIGS, copy)
    return copy


def _append(path: Path, text: str | tuple[str, str]) -> None:
    """Append ``text`` to the file, or replace ``text[0]`` (once, present) by ``text[1]``."""
    old = path.read_text()
    if isinstance(text, tuple):
        assert old.count(text[0]) == 1, text
        path.write_text(old.replace(*text))
    else:
        path.write_text(old + "\n" + text + "\n")


@pytest.mark.parametrize("file,overrides,text,key,where", [
    ("experiment/evaluate.yaml", ["experiment=evaluate"], "evaluation:\n  num_bootsrap: 5", "num_bootsrap", "experiment/evaluate"),
    ("fuser_selection/val_grid.yaml", ["experiment=pipeline"], ("  gamma: [", "  gama: ["), "gama", "fuser_selection/val_grid"),
    ("experiment/finetune_fuser.yaml", ["experiment=finetune_fuser"], "seeed: 3", "seeed", "experiment/finetune_fuser"),
    ("hparams_search/eta_sweep.yaml", ["experiment=evaluate", "hparams_search=eta_sweep"], ("  figures: false", "  figurs: false"),
     "figurs", "hparams_search/eta_sweep"),
    ("debug/fast.yaml", ["debug=fast"], "ckpt_pth: null", "ckpt_pth", "debug/fast"),
    ("train.yaml", [], "eval_splt: val", "eval_splt", "train"),
    ("paths/default.yaml", [], "dat_dir: x", "dat_dir", "paths/default"),
])
def test_a_typo_in_a_file_of_the_run_keys_fails_to_compose_naming_key_and_file(tmp_path, configs, file, overrides, text, key, where):
    _append(configs / file, text)
    with pytest.raises(ConfigCompositionException, match=rf"(?s)In '{where}'.*Key '{key}' not in"):
        _compose(configs, overrides, tmp_path)


@pytest.mark.parametrize("file,overrides,text,message", [
    ("experiment/evaluate.yaml", ["experiment=evaluate"], "model:\n  fuser:\n    etaa: 0.3",
     "unknown key 'model.fuser.etaa' (did you mean 'eta'?): not an argument of models.fusion.Fuser"),
    ("experiment/evaluate.yaml", ["experiment=evaluate"], "model:\n  fuser:\n    performance_metric:\n      scael: 2.0",
     "unknown key 'model.fuser.performance_metric.scael' (did you mean 'scale'?): not an argument of models.fusion.ExpNegADE"),
    ("fuser/paper.yaml", ["experiment=evaluate"], "etaa: 0.3",
     "unknown key 'model.fuser.etaa' (did you mean 'eta'?): not an argument of models.fusion.Fuser [group fuser@model.fuser=paper"),
    ("model/mpf.yaml", [], "num_sample: 5", "unknown key 'model.num_sample' (did you mean 'num_samples'?): not an argument of mpf_train.module.MPFModule"),
    ("predictor/rh.yaml", [], ("  temperature: 0.326", "  temprature: 0.326"), "unknown key 'model.rh.boltzmann.temprature' (did you "
     "mean 'temperature' or"),
    ("data/sumo_cologne8.yaml", [], ("  batch_size: 256", "  batch_sise: 256"), "unknown key 'data.loader.batch_sise' (did you mean 'batch_size' or "
     "'eval_batch_size'?): not an argument of mpf_train.data.datamodule_config.DataLoaderConfig [group data=sumo_cologne8]"),
    ("data/sumo_cologne8.yaml", [], "batch_size: 64", "unknown key 'data.batch_size': 'batch_size' moved to 'data.loader.batch_size' (not an "
     "argument of mpf_train.data.datamodule.MPFDataModule) [group data=sumo_cologne8]"),
    ("data/sumo_cologne8.yaml", [], ("  horizon: 8", "  horizn: 8"), "unknown key 'data.store.horizn' (did you mean 'horizon'?): not an argument of "
     "mpf_train.data.store.StoreParams"),
    ("data/files.yaml", ["data=files"], ("  min_lane_coverage: 0.5", "  min_lane_coverge: 0.5"), "unknown key 'data.source.min_lane_coverge' (did you mean "
     "'min_lane_coverage'?): not an argument of mpf_train.data.files_source.FilesSource"),
    ("data/trajdata_nuscenes.yaml", ["data=trajdata_nuscenes"], ("  scene_fraction: null", "  scene_fractio: null"),
     "unknown key 'data.source.scene_fractio' (did you mean 'scene_fraction'?)"),
    ("data/av2.yaml", ["data=av2"], ("  max_scenarios: null", "  max_scenario: null"),
     "unknown key 'data.source.max_scenario' (did you mean 'max_scenarios'?): not an argument of mpf_train.data.av2_source.Av2Source"),
    ("trainer/default.yaml", [], "max_step: 3", "unknown key 'trainer.max_step' (did you mean 'max_steps'"),
    ("callbacks/default.yaml", [], ("  logging_interval: step", "  logging_intervl: step"), "unknown key 'callbacks.lr_monitor.logging_intervl'"),
    ("scheduler/exponential.yaml", [], "gama: 0.9", "unknown key 'model.scheduler.gama' (did you mean 'gamma'?)"),
    ("rules/default.yaml", [], "step_sharpnes: 3.0", "unknown key 'model.rh.hierarchy.step_sharpnes' (did you mean 'step_sharpness'?)"),
])
def test_a_typo_in_an_instantiated_group_is_named_by_the_check(tmp_path, configs, file, overrides, text, message):
    _append(configs / file, text)
    cfg = _compose(configs, overrides, tmp_path)  # these nodes compose: their keys are their targets' arguments
    with pytest.raises(ValueError, match=re.escape("config: " + message)):
        validate_config(cfg)


def test_a_typo_in_a_rule_of_the_hierarchy_is_named(tmp_path, configs):
    path = configs / "rules" / "default.yaml"
    path.write_text(path.read_text().replace("    margin: 0.0", "    margn: 0.0"))
    with pytest.raises(ValueError, match=r"unknown key 'model[.]rh[.]hierarchy[.]rules\[0\][.]margn' \(did you mean 'margin'\?\): "
                                         r"not an argument of rule 'collision'"):
        validate_config(_compose(configs, [], tmp_path))


def test_every_unknown_key_is_listed_at_once(tmp_path, configs):
    _append(configs / "experiment" / "evaluate.yaml", "model:\n  fuser:\n    etaa: 0.3\n  num_sample: 3\ndata:\n  batch_sise: 8")
    with pytest.raises(ValueError) as err:
        validate_config(_compose(configs, ["experiment=evaluate"], tmp_path))
    assert [line.split("'")[1] for line in str(err.value).splitlines()] == ["data.batch_sise", "model.num_sample", "model.fuser.etaa"]


def test_keys_added_on_the_command_line_are_checked_too(tmp_path):
    cfg = _compose(CONFIGS, ["experiment=evaluate", "+evaluation.num_bootsrap=5", "+model.fuser.etaa=0.3"], tmp_path)
    with pytest.raises(ValueError, match=r"(?s)'evaluation[.]num_bootsrap' \(did you mean 'num_bootstrap'\?\).*'model[.]fuser[.]etaa'"):
        validate_config(cfg)


@pytest.mark.parametrize("override,key", [("seed=fast", "seed"), ("evaluation.num_bootstrap=many", "evaluation.num_bootstrap"),
                                          ("evaluation.figures=maybe", "evaluation.figures")])
def test_a_wrong_type_for_a_run_key_fails_to_compose(tmp_path, override, key):
    with pytest.raises(ConfigCompositionException, match=re.escape(override)) as err:
        _compose(CONFIGS, ["experiment=evaluate", override], tmp_path)
    assert f"full_key: {key}\n" in str(err.value.__cause__)  # the schema's type, not a string stored


@pytest.mark.parametrize("text,key,value", [
    ("evaluation:\n  num_bootstrap: 5", "evaluation.num_bootstrap", 5),
    ("model:\n  fuser:\n    eta: 0.3", "model.fuser.eta", 0.3),
    ("data:\n  store:\n    horizon: 6", "data.store.horizon", 6),
    ("trainer:\n  max_steps: 7", "trainer.max_steps", 7),
])
def test_a_correct_key_in_the_same_place_passes(tmp_path, configs, text, key, value):
    _append(configs / "experiment" / "evaluate.yaml", text)
    cfg = _compose(configs, ["experiment=evaluate"], tmp_path)
    validate_config(cfg)
    assert OmegaConf.select(cfg, key) == value


def test_run_names_a_typo_before_any_data_is_built(tmp_path, configs):
    from mpf_train.entry import run

    _append(configs / "experiment" / "pipeline.yaml", "model:\n  fuser:\n    etaa: 0.3")
    cfg = _compose(configs, ["experiment=pipeline", *TINY_DATA, "logger=none"], tmp_path)
    with pytest.raises(ValueError, match=r"unknown key 'model[.]fuser[.]etaa'"):
        run(cfg)
    assert not (tmp_path / "data").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("multirun", [False, True], ids=["run", "multirun"])
def test_train_py_names_a_typo_in_a_file_in_runs_and_multirun_jobs(tmp_path, configs, multirun):
    """The real entry point on a copied config folder (--config-path) with a typo in a nested
    ``_target_`` group: a run, and a multirun's job whose swept choice (fuser@model.fuser=likelihood)
    brings the file with the typo, stop with the key named and no data built."""
    if multirun:
        _append(configs / "fuser" / "likelihood.yaml", "etaa: 0.3")
        flags, choice = ["--multirun"], ["fuser@model.fuser=likelihood"]
    else:
        _append(configs / "experiment" / "evaluate.yaml", "model:\n  fuser:\n    etaa: 0.3")
        flags, choice = [], []
    cmd = [sys.executable, str(ROOT / "train.py"), *flags, f"--config-path={configs}", "experiment=evaluate", *choice,
           "model.learned=null", "model.fused=[rh,cv]", *TINY_DATA, "logger=none", f"paths.root_dir={tmp_path / 'root'}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "unknown key 'model.fuser.etaa' (did you mean 'eta'?)" in proc.stderr + proc.stdout, proc.stderr[-3000:]
    if multirun:
        assert "#0 : " in proc.stdout + proc.stderr and "fuser@model.fuser=likelihood" in proc.stderr  # the job's own config
    assert not (tmp_path / "root" / "data").exists()


# ------------------------------------------------------------------ the val-chosen fuser setting
def test_both_finetune_experiments_use_the_one_val_chosen_setting(tmp_path):
    chosen = OmegaConf.load(Path(CONFIGS) / "fuser_setting" / "chosen.yaml")
    assert set(chosen) == {"eta", "gamma", "performance_metric"} and set(chosen.performance_metric) == {"scale"}
    for experiment in ("finetune_fuser", "compare_finetune"):
        fuser = _compose(CONFIGS, [f"experiment={experiment}"], tmp_path).model.fuser
        assert (fuser.eta, fuser.gamma, fuser.performance_metric.scale) == (chosen.eta, chosen.gamma, chosen.performance_metric.scale)
        assert fuser["update"] == "paper"  # the fuser group's update form
        # the fuser group and the command line still choose
        other = _compose(CONFIGS, [f"experiment={experiment}", "fuser@model.fuser=likelihood", "model.fuser.eta=0.2"], tmp_path).model.fuser
        assert (other["update"], other.eta, other.performance_metric.scale) == ("likelihood", 0.2, chosen.performance_metric.scale)
    for text in (Path(CONFIGS) / "experiment" / "finetune_fuser.yaml", Path(CONFIGS) / "experiment" / "compare_finetune.yaml"):
        assert "eta:" not in text.read_text() and "scale:" not in text.read_text()  # no second copy of the values
    # the README's setting chosen on val by the main job (its 48-setting grid, seed 42)
    readme = (ROOT / "README.md").read_text()
    assert (f"Fuser chosen on the val split by MPF's MDB over all rows (the static mixture and constant velocity included), from 48 "
            f"settings: paper update, eta {chosen.eta:g}, gamma {chosen.gamma:g}, scale {chosen.performance_metric.scale:g} ") in readme
