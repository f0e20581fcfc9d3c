"""Cluster launcher and Optuna sweeper configs: they compose with real keys, and a tiny Optuna
sweep runs through submitit's local executor standing in for SLURM."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from mpf_train.entry import optimized_value
from tests.test_experiments import TINY_DATA


ROOT = Path(__file__).resolve().parents[1]


def _compose(overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="train", overrides=overrides, return_hydra_config=True)


def test_slurm_launcher_config_composes():
    cfg = _compose(["experiment=evaluate", "hparams_search=eta_sweep", "hydra/launcher=slurm", "hydra.launcher.partition=gpu"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert (launcher.partition, launcher.tasks_per_node, launcher.gpus_per_node) == ("gpu", 1, 1)
    assert launcher.array_parallelism == 16
    assert "submitit_folder: ${hydra.sweep.dir}/.submitit/%j" in OmegaConf.to_yaml(launcher)  # jobs' files beside the sweep
    assert cfg.hydra.sweeper.params["model.fuser.eta"] == "0.1,0.4,0.7,1.0"


def test_optuna_sweeper_config_searches_keys_that_exist():
    cfg = _compose(["experiment=evaluate", "hparams_search=optuna_fuser"])
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_ == "hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper"
    assert sweeper.direction == "minimize" and cfg.optimized_metric == "results.mdb.paper.mpf" and cfg.eval_split == "val"
    for key in sweeper.params:  # a typo in a swept key would otherwise only add a new, unused key
        assert OmegaConf.select(cfg, key, throw_on_missing=True) is not None, key


def test_optimized_value_walks_the_result_and_names_missing_keys():
    result = {"results": {"mdb": {"all": {"mpf": 3.5}}}, "metrics": {"val/minADE": 1.25}}
    assert optimized_value(result, "results.mdb.all.mpf") == 3.5
    assert optimized_value(result, "metrics.val/minADE") == 1.25
    assert optimized_value(result, None) is result
    with pytest.raises(KeyError, match="no 'paper' in results.mdb"):
        optimized_value(result, "results.mdb.paper.mpf")
    with pytest.raises(TypeError, match="not a number"):
        optimized_value(result, "results.mdb")


def test_tiny_optuna_sweep_runs_through_submitit_local(tmp_path):
    """Two TPE trials over eta, gamma, the update form and the scale of Gamma, each a job of
    submitit's local executor (the SLURM launcher's stand-in): the sweeper's best value is the
    smallest MDB among the trials' results.json, with the parameters of that trial; the first
    trial writes the prediction cache, the second reads it."""
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, str(ROOT / "train.py"), "experiment=evaluate", "hparams_search=optuna_fuser",
           "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10", "hydra.sweeper.n_trials=2",
           "hydra.sweeper.sampler.n_startup_trials=2", "model.learned=null", "model.fused=[rh,cv]",
           "optimized_metric=results.mdb.all.mpf", *TINY_DATA, "data.limits.limit_eval_episodes=6", "logger=none",
           "evaluation.num_bootstrap=10", f"paths.root_dir={tmp_path}", f"hydra.sweep.dir={sweep}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    best = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    trials = {}
    for job in sorted(p for p in sweep.iterdir() if p.name.isdigit()):
        res = json.loads((job / "results.json").read_text())
        overrides = dict(o.split("=", 1) for o in yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text()) if "=" in o)
        trials[job.name] = (res["mdb"]["all"]["mpf"], res["fuser"], overrides, res["prediction_cache"])
    assert len(trials) == 2
    caches = [t[3] for _, t in sorted(trials.items(), key=lambda kv: int(kv[0]))]
    assert [c["hit"] for c in caches] == [False, True] and caches[0]["path"] == caches[1]["path"]
    value, fuser, overrides, _ = min(trials.values(), key=lambda t: t[0])
    assert best["best_value"] == pytest.approx(value)
    assert float(best["best_params"]["model.fuser.eta"]) == pytest.approx(fuser["eta"], rel=1e-5)
    assert float(best["best_params"]["model.fuser.gamma"]) == pytest.approx(fuser["gamma"], rel=1e-5, abs=1e-7)
    assert overrides["model.fuser.update"] in ("paper", "likelihood") and fuser["update"] == overrides["model.fuser.update"]
    assert 0.5 <= float(overrides["model.fuser.performance_metric.scale"]) <= 8.0


def _fake_multirun(folder: Path, paper: list, mdb_all: list) -> Path:
    """A multirun folder of finished evaluate jobs (``results.json`` with MPF's MDB over the
    paper's rows, NaN / None: absent, and over all rows) and one unfinished job."""
    nan = float("nan")
    for i, (p, a) in enumerate(zip(paper, mdb_all)):
        job = folder / str(i)
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"model.fuser.eta={0.1 * (i + 1):.1f}"]))
        mdb = {"all": {"mpf": a, "static": a + 1.0}}
        if p is not None:
            mdb["paper"] = {"mpf": p}
        (job / "results.json").write_text(json.dumps({"mdb": mdb, "table": {"mpf": {"ade": {"mean": nan}}}, "split": "val"}))
    unfinished = folder / str(len(paper))
    (unfinished / ".hydra").mkdir(parents=True)
    (unfinished / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["model.fuser.eta=0.9"]))
    return folder


def test_sweep_sorts_jobs_without_a_value_last(tmp_path, capsys):
    """mdb_paper NaN (or absent) for some jobs: the others ascending first, then these in job
    order; the unfinished job is listed as missing."""
    from mpf_train.sweep import main

    nan = float("nan")
    folder = _fake_multirun(tmp_path / "m", [nan, 3.0, 1.0, None, 2.0, nan], [5.0, 4.0, 3.0, 2.0, 1.0, 0.5])
    rows = main([str(folder)])
    assert [r["job"] for r in rows] == ["2", "4", "1", "0", "3", "5"]
    out = capsys.readouterr().out
    assert "jobs without results.json: 6" in out and "sorted by" not in out
    lines = (folder / "sweep.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines[1:]] == ["2", "4", "1", "0", "3", "5"]


def test_sweep_falls_back_to_mdb_all_when_no_job_has_mdb_paper(tmp_path, capsys):
    """Without a learned predictor mdb_paper is NaN for every job: the table is sorted by
    mdb_all and says so (terminal and sweep.md); a column no job has falls back the same way."""
    from mpf_train.sweep import main

    nan = float("nan")
    folder = _fake_multirun(tmp_path / "m", [nan, None, nan, nan], [2.0, 0.5, 3.0, 1.0])
    rows = main([str(folder)])
    assert [r["job"] for r in rows] == ["1", "3", "0", "2"]
    assert "sorted by mdb_all: mdb_paper has no value in any job" in capsys.readouterr().out.replace("\n", " ")
    assert "Sorted by mdb_all: mdb_paper has no value in any job" in (folder / "sweep.md").read_text()
    assert [r["job"] for r in main([str(folder), "--sort", "mdb_all"])] == ["1", "3", "0", "2"]
    assert "sorted by" not in capsys.readouterr().out
    from mpf_train.sweep import sort_rows

    sorted_rows, used, note = sort_rows([{"job": "0", "x": 2.0}, {"job": "1", "x": 1.0}], "no_such_column")
    assert used == "job"  # no mdb_all, minADE or ADE either
    assert [r["job"] for r in sorted_rows] == ["0", "1"] and "no_such_column has no value" in note
    # swept values are strings: sorted as numbers, never compared with text
    sorted_rows, used, _ = sort_rows([{"job": "0", "eta": "1.0"}, {"job": "1", "eta": "0.4"}, {"job": "2", "eta": "nan"}], "eta")
    assert used == "eta" and [r["job"] for r in sorted_rows] == ["1", "0", "2"]
