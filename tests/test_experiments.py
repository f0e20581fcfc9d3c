"""Every experiment composes and runs end to end through hydra (fast_dev_run / tiny data)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
TINY_DATA = [
    "data.source.network=cologne1",
    "data.source.duration=240",
    "data.source.splits.train=[0,150]",
    "data.source.splits.val=[160,240]",
    "~data.source.splits.test",
    "data.loader.batch_size=32",
    "data.loader.eval_batch_size=64",
]


def _cfg(tmp_path, overrides, config_dir=CONFIGS):
    """``train.yaml`` of ``config_dir`` composed with ``overrides``, its paths under ``tmp_path``."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[*overrides, f"paths.root_dir={tmp_path}"], return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "out")
        cfg.hydra.runtime.output_dir = str(tmp_path / "out")
    HydraConfig().set_config(cfg)
    return cfg


def _cv_ade(batch) -> float:
    """Constant velocity's ADE over ``batch`` (flat), computed here from its definition:
    ``x_k = x_t + v k dt`` from the last history row (position, velocity), over the observed
    future steps, averaged over the agents with an observed future."""
    import torch

    cur = torch.nan_to_num(batch.hist[:, -1]).double()
    steps = torch.arange(1, batch.fut.shape[-2] + 1, dtype=torch.float64) * float(batch.dt)
    pred = cur[:, None, :2] + cur[:, None, 2:4] * steps[:, None]
    err = torch.linalg.vector_norm(pred - torch.nan_to_num(batch.fut[..., :2]).double(), dim=-1)
    mask = batch.fut_mask
    valid = mask.any(-1)
    ade = torch.where(mask, err, 0.0).sum(-1)[valid] / mask.sum(-1)[valid]
    return float(ade.mean())


def _datamodule(cfg):
    """The run's DataModule on its (already built) store."""
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup()
    return dm


def test_train_learned_short_run_logs_metrics_and_figures(tmp_path):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "trainer.max_steps=2", "trainer.val_check_interval=2", "data.limits.limit_eval_samples=128"])
    out = run(cfg)
    m = out["metrics"]
    for key in ("val/ADE", "val/FDE", "val/minADE", "val/minFDE", "val_cv/ADE", "val_cv/minFDE"):
        assert key in m and m[key] == m[key] and m[key] > 0, key
    assert abs(m["val_cv/ADE"] - m["val_cv/minADE"]) < 1e-5  # N identical CV samples
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = next((tmp_path / "out" / "tensorboard").rglob("events.out.tfevents.*"))
    assert {"val/samples", "val_rh/tree"} <= set(EventAccumulator(str(events.parent)).Reload().Tags()["images"])
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["metrics"]["val/minADE"] == pytest.approx(m["val/minADE"])


def test_last_checkpoint_holds_the_final_weights(tmp_path):
    """max_steps = 3 with validation every 2 steps: fit stops between two validations, and
    last.ckpt still holds step 3 (the weights evaluate and the pipeline use)."""
    import torch

    from mpf_train.entry import run

    out = run(_cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "trainer.max_steps=3", "trainer.val_check_interval=2",
                              "data.limits.limit_eval_samples=64", "logger=none"]))
    ck = torch.load(out["last_checkpoint"], map_location="cpu", weights_only=True)
    assert ck["global_step"] == 3 and out["last_checkpoint"].endswith("last.ckpt")


def test_train_learned_fast_dev_run(tmp_path):
    """fast_dev_run=2: two training steps, no checkpoint, and validation over 2 batches of 64,
    i.e. all 128 limited val samples (constant velocity's ADE there, computed independently)."""
    import numpy as np

    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "+trainer.fast_dev_run=2", "data.limits.limit_eval_samples=128"])
    out = run(cfg)
    m = out["metrics"]
    assert 0 < m["val/minADE"] <= m["val/ADE"] and m["val/minFDE"] <= m["val/FDE"]
    assert out["last_checkpoint"] == "" and not list((tmp_path / "out").rglob("*.ckpt"))  # fast_dev_run saves nothing
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["global_step"] == 2
    ds = _datamodule(cfg).sample_dataset("val", 128)
    assert len(ds) == 128
    expected = _cv_ade(ds.__getitems__(np.arange(len(ds))))
    assert m["val_cv/ADE"] == pytest.approx(expected, rel=1e-5)


def test_train_then_resume_and_evaluate_agree(tmp_path):
    """Train 3 steps, then resume from last.ckpt to step 5: the step counter continues, and the
    learned predictor's weights and validation metrics equal those of an uninterrupted 5-step
    run (the resumed run starts from the checkpoint's weights, optimiser state and training
    order, not from a fresh initialisation). The cosine schedule spans the final 5 steps in all
    three (``model.scheduler.T_max=5``: extending a cosine run means saying where it ends)."""
    import torch

    from mpf_train.entry import run

    base = ["experiment=train_learned", *TINY_DATA, "trainer.val_check_interval=3", "data.limits.limit_eval_samples=64", "logger=none",
            "model.scheduler.T_max=5"]
    run(_cfg(tmp_path / "a", [*base, "trainer.max_steps=3"]))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    assert last.is_file()
    second = run(_cfg(tmp_path / "b", [*base, "trainer.max_steps=5", f"ckpt_path={last}"]))
    whole = run(_cfg(tmp_path / "w", [*base, "trainer.max_steps=5"]))

    def weights(folder):
        ck = torch.load(tmp_path / folder / "out" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
        return ck["global_step"], {k: v for k, v in ck["state_dict"].items() if k.startswith("mpf.predictors.learned.")}

    (step_a, at_3), (step_b, resumed), (step_w, uninterrupted) = weights("a"), weights("b"), weights("w")
    assert (step_a, step_b, step_w) == (3, 5, 5)
    assert resumed and resumed.keys() == uninterrupted.keys()
    worst = max(float((resumed[k].float() - uninterrupted[k].float()).abs().max()) for k in resumed)
    assert worst <= 1e-6, worst
    assert any(not torch.equal(resumed[k], at_3[k]) for k in resumed)  # steps 4 and 5 did train
    for key in ("val/ADE", "val/FDE", "val/minADE", "val/minFDE"):
        assert second["metrics"][key] == pytest.approx(whole["metrics"][key], rel=1e-5, abs=1e-6), key


def test_unknown_task_is_a_clear_error(tmp_path):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["task=nonsense"])
    with pytest.raises(ValueError, match="unknown task 'nonsense'"):
        run(cfg)


@pytest.mark.slow
def test_train_learned_ddp_spawn_two_cpu_processes(tmp_path):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "trainer=ddp_sim", "trainer.max_steps=2", "trainer.val_check_interval=2", "data.limits.limit_eval_samples=128", "logger=none"])
    out = run(cfg)
    assert out["metrics"]["val/minADE"] > 0


EVAL_FILES = ("results.json", "runtime.json", "table1.md", "table1.csv", "scenes.parquet", "test_violins.png",
              "test_ade_learned_vs_rh.png", "test_beliefs.png", "test_samples.png", "test_rh_tree.png")


def test_train_then_evaluate_mpf_writes_table_1_and_is_deterministic(tmp_path):
    """Train a few steps; evaluate MPF with the checkpoint twice: every output is written, the
    per-scene table holds every sample of the split once, and the two results.json are
    byte-identical."""
    from mpf_train.report import read_scenes
    from mpf_train.entry import run

    common = [*TINY_DATA, "logger=none"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "data.limits.limit_eval_samples=64", "trainer.max_steps=2",
                              "trainer.val_check_interval=2"]))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    ev = ["experiment=evaluate", *common, "eval_split=val", f"ckpt_path={last}", "evaluation.num_bootstrap=50"]
    first = run(_cfg(tmp_path / "b", ev))["results"]
    out = tmp_path / "b" / "out"
    for name in EVAL_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert first["rows"] == ["learned", "rh", "cv", "static", "mpf"]
    assert set(first["mdb"]["paper"]) == {"learned", "rh", "mpf"} and min(first["mdb"]["all"].values()) >= 0.0
    scenes = read_scenes(out / "scenes.parquet")
    ids = set(zip(scenes["recording"].tolist(), scenes["agent"].tolist(), scenes["t"].tolist()))
    from mpf_train.data.store import Store

    stores = [p for p in (tmp_path / "b" / "data" / "store").iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert len(stores) == 1, stores  # one store; its lock file sits beside it
    val = Store.open(stores[0]).split("val")
    assert len(ids) == len(scenes["t"]) == val.num_samples == first["num_scenes"]
    fb = first["fallbacks"]["rh"]  # the RH planner saw each evaluated agent-step exactly once
    assert fb["agents"] == first["num_scenes"], fb
    assert set(fb) == {"agents", "lane_free", "no_feasible", "off_map"} and all(0 <= v <= fb["agents"] for v in fb.values())
    t = first["table"]
    for row in first["rows"]:  # the table's means are those of the per-scene values it was built from
        for key in ("ade", "fde", "min_ade", "min_fde"):
            assert t[row][key]["mean"] == pytest.approx(float(np.mean(scenes[f"{row}/{key}"], dtype=np.float64)), rel=1e-7), (row, key)
        assert t[row]["ade"]["cvar"] >= t[row]["ade"]["mean"]
        assert t[row]["ade"]["mean_ci"] > 0 and t[row]["ade"]["cvar_ci"] > 0
    assert 0.0 <= first["belief"]["learned"]["q05"] <= first["belief"]["learned"]["q95"] <= 1.0
    run(_cfg(tmp_path / "c", ev))
    assert (out / "results.json").read_bytes() == (tmp_path / "c" / "out" / "results.json").read_bytes()
    assert "| MPF |" in (out / "table1.md").read_text()


def test_evaluate_fast_dev_run(tmp_path):
    """fast_dev_run=1: only the first batch of val episodes (16) is evaluated: its steps are the
    scenes, and constant velocity's ADE is that of those samples."""
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=evaluate", *TINY_DATA, "eval_split=val", "model.learned=null", "model.fused=[rh,cv]",
                          "+trainer.fast_dev_run=1", "logger=none", "evaluation.num_bootstrap=20"])
    res = run(cfg)["results"]
    assert res["rows"] == ["rh", "cv", "static", "mpf"]
    dm = _datamodule(cfg)
    ds = dm.episode_dataset("val")
    assert len(ds) > dm.episodes_per_batch == 16  # more than one batch: fast_dev_run stopped after the first
    first = ds.__getitems__(list(range(16)))
    samples = first.samples.flatten().index(first.mask.reshape(-1))
    assert res["num_scenes"] == int(first.lengths.sum()) == len(samples)
    assert res["table"]["cv"]["ade"]["mean"] == pytest.approx(_cv_ade(samples), rel=1e-5)


def test_pipeline_trains_then_evaluates(tmp_path):
    from mpf_train.entry import run

    out = run(_cfg(tmp_path, ["experiment=pipeline", *TINY_DATA, "trainer.max_steps=2", "trainer.val_check_interval=2",
                              "data.limits.limit_eval_samples=64", "data.limits.limit_eval_episodes=12", "eval_split=val", "logger=none",
                              "evaluation.num_bootstrap=20", "fuser_selection.grid.eta=[0.1,1.0]",
                              "fuser_selection.grid.gamma=[0.02]", "fuser_selection.grid.scale=[1.0,4.0]"]))
    assert out["metrics"]["val/minADE"] > 0
    assert out["results"]["ckpt_path"].endswith("last.ckpt") and out["results"]["num_episodes"] == 12
    assert (tmp_path / "out" / "table1.md").is_file() and (tmp_path / "out" / "chosen" / "table1.md").is_file()
    # the fuser chosen on val: the lowest MPF MDB of the 8 settings; evaluated again on the same
    # split (the same prediction cache) it gives the MDB the selection saw
    sel = out["selection"]
    assert len(sel["table"]) == 8 and sel["split"] == "val"
    best = min(sel["table"], key=lambda r: r["mdb_all"])
    assert sel["setting"] == {k: best[k] for k in ("update", "eta", "gamma", "scale")}
    chosen = out["results_chosen"]
    assert chosen["fuser"]["update"] == best["update"] and chosen["fuser"]["eta"] == pytest.approx(best["eta"], rel=1e-5)
    assert chosen["fuser"]["metric_scale"] == pytest.approx(best["scale"], rel=1e-6)
    assert chosen["mdb"]["all"]["mpf"] == pytest.approx(best["mdb_all"], rel=1e-6)
    assert chosen["prediction_cache"]["hit"] and out["results"]["prediction_cache"]["hit"]
    paper = next(r for r in sel["table"] if r["update"] == "paper" and r["eta"] == 0.1 and r["scale"] == 1.0)
    assert out["results"]["mdb"]["all"]["mpf"] == pytest.approx(paper["mdb_all"], rel=1e-6)

    # train=false ckpt_path=<last.ckpt>: the stages after training on the trained weights give the same tables
    again = run(_cfg(tmp_path / "again", ["experiment=pipeline", *TINY_DATA, "train=false", f"ckpt_path={out['results']['ckpt_path']}",
                                          "data.limits.limit_eval_samples=64", "data.limits.limit_eval_episodes=12",
                                          "eval_split=val", "logger=none", "evaluation.num_bootstrap=20",
                                          "fuser_selection.grid.eta=[0.1,1.0]", "fuser_selection.grid.gamma=[0.02]",
                                          "fuser_selection.grid.scale=[1.0,4.0]"]))
    assert again["results"]["ckpt_path"] == out["results"]["ckpt_path"] and again["selection"]["setting"] == sel["setting"]
    for key in ("results", "results_chosen"):
        assert again[key]["mdb"] == out[key]["mdb"]
        assert again[key]["table"]["learned"]["min_ade"]["mean"] == out[key]["table"]["learned"]["min_ade"]["mean"]


def test_evaluate_needs_a_checkpoint_for_the_learned_model(tmp_path):
    from mpf_train.entry import run

    with pytest.raises(ValueError, match="needs ckpt_path"):
        run(_cfg(tmp_path, ["experiment=evaluate", *TINY_DATA]))
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.ckpt is unreadable or corrupt"):
        run(_cfg(tmp_path, ["experiment=evaluate", *TINY_DATA, f"ckpt_path={bad}"]))


def test_evaluate_loads_only_the_learned_weights(tmp_path, monkeypatch):
    """A checkpoint initialises the learned predictor only: its weights are the checkpoint's,
    while the RH predictor and the fuser follow the evaluate config (here a 3-rule hierarchy
    instead of the 4 rules it was trained beside, and eta = 0.7), and a bad split is an error."""
    import torch
    from hydra.utils import instantiate

    import mpf_train.run as run_module
    from mpf_train.entry import run

    common = [*TINY_DATA, "data.limits.limit_eval_samples=64", "data.limits.limit_eval_episodes=8", "logger=none", "evaluation.num_bootstrap=20"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "trainer.max_steps=2", "trainer.val_check_interval=2"]))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    loaded = []
    real = run_module.load_weights
    monkeypatch.setattr(run_module, "load_weights", lambda module, *a, **k: loaded.append(module) or real(module, *a, **k))
    cfg = _cfg(tmp_path / "b", ["experiment=evaluate", *common, "eval_split=val", f"ckpt_path={last}",
                                "rules@model.rh.hierarchy=no_speed_limit", "model.fuser.eta=0.7"])
    out = run(cfg)
    assert len(loaded) == 1
    module = loaded[0]
    state = torch.load(last, map_location="cpu", weights_only=True)["state_dict"]
    learned = module.predictor("learned").state_dict()
    ckpt_learned = {k[len("mpf.predictors.learned."):]: v for k, v in state.items() if k.startswith("mpf.predictors.learned.")}
    assert learned.keys() == ckpt_learned.keys()
    assert all(torch.equal(learned[k], ckpt_learned[k]) for k in learned)
    torch.manual_seed(123)
    fresh = instantiate(cfg.model)  # the config's values
    assert any(not torch.equal(learned[k], v) for k, v in fresh.predictor("learned").state_dict().items())
    rh = module.predictor("rh")
    assert rh.hierarchy.names == ["collision", "lane_keeping", "lane_heading"]
    for part, default in ((rh, fresh.predictor("rh")), (module.fuser, fresh.fuser)):
        got, want = dict(part.named_parameters()), dict(default.named_parameters())
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in got)
    assert out["results"]["fuser"]["eta"] == pytest.approx(0.7, abs=1e-6)
    m = out["metrics"]
    assert 0 < m["test_rh/minADE"] < m["test_rh/ADE"]
    assert m["test/minADE"] == pytest.approx(out["results"]["table"]["learned"]["min_ade"]["mean"], rel=1e-5)
    with pytest.raises(ValueError, match="eval_split = 'train' must be 'val' or 'test'"):
        run(_cfg(tmp_path / "c", ["experiment=evaluate", *common, "eval_split=train", f"ckpt_path={last}"]))


def test_evaluate_without_a_learned_predictor_needs_no_checkpoint(tmp_path):
    from mpf_train.entry import run

    res = run(_cfg(tmp_path, ["experiment=evaluate", "model.learned=null", "model.fused=[rh,cv]", *TINY_DATA, "eval_split=val",
                              "data.limits.limit_eval_episodes=8", "logger=none", "evaluation.num_bootstrap=20"]))["results"]
    assert res["table"]["rh"]["min_ade"]["mean"] < res["table"]["rh"]["ade"]["mean"]  # RH's samples spread
    assert res["table"]["cv"]["min_ade"]["mean"] == pytest.approx(res["table"]["cv"]["ade"]["mean"])  # CV's do not
    assert "paper" not in res["mdb"]  # no learned row: the paper's three are not all there
    tree = tmp_path / "out" / "test_rh_tree.png"  # the paper's Fig. 3 for the first scene
    assert tree.stat().st_size > 10_000 and (tmp_path / "out" / "test_samples.png").is_file()


def test_eta_sweep_runs_and_collects(tmp_path):
    """hparams_search=eta_sweep composes; a two-job multirun (eta 0.1 and 1.0) through hydra's
    local launcher, then the collector builds the MDB table. Run as the README runs it: the
    default paths (project root = the working directory) and the default sweep folder under
    logs/ (a root taken from ${hydra:runtime.cwd} cannot resolve the sweep folder: a multirun
    failed before its first job)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "train.py"), "experiment=evaluate", "hparams_search=eta_sweep", "model.learned=null",
           "model.fused=[rh,cv]", *TINY_DATA, "data.limits.limit_eval_episodes=6", "logger=none", "evaluation.num_bootstrap=10",
           "model.fuser.eta=0.1,1.0", "model.fuser.update=likelihood", "model.fuser.performance_metric.scale=1.0"]
    env = {k: v for k, v in os.environ.items() if k != "MPF_ROOT"}
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sweeps = list((tmp_path / "logs" / "evaluate" / "multiruns").iterdir())
    assert len(sweeps) == 1 and (tmp_path / "data" / "store").is_dir()  # data and logs under the working directory
    from mpf_train.sweep import main as collect

    rows = collect([str(sweeps[0])])
    assert sorted(r["eta"] for r in rows) == ["0.1", "1.0"] and "update" not in rows[0]  # only swept keys
    assert all(r["split"] == "val" and r["mdb_all"] >= 0 for r in rows)
    assert (sweeps[0] / "sweep.md").read_text().count("\n") >= 4


def test_evaluate_is_byte_identical_with_0_and_2_workers(tmp_path):
    """The same seed gives the same results.json whether the episodes are assembled in the main
    process or in 2 DataLoader workers (the draws come from per-batch generators in the main
    process, not from the workers' seeds)."""
    from mpf_train.entry import run

    common = [*TINY_DATA, "logger=none", "eval_split=val", "model.learned=null", "model.fused=[rh,cv]",
              "data.limits.limit_eval_episodes=24", "data.loader.episodes_per_batch=4", "evaluation.num_bootstrap=50"]
    outs = []
    for workers in (0, 2):
        run(_cfg(tmp_path / f"w{workers}", ["experiment=evaluate", *common, f"data.loader.num_workers={workers}"]))
        outs.append((tmp_path / f"w{workers}" / "out" / "results.json").read_bytes())
    assert outs[0] == outs[1]
    assert json.loads(outs[0])["num_scenes"] > 100
