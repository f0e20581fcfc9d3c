"""Every experiment composes and runs end to end through hydra (fast_dev_run / tiny data)."""
from __future__ import annotations

import json
from pathlib import Path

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
    "data.batch_size=32",
    "data.eval_batch_size=64",
]


def _cfg(tmp_path, overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(config_name="train", overrides=[*overrides, f"paths.root_dir={tmp_path}"], return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "out")
        cfg.hydra.runtime.output_dir = str(tmp_path / "out")
    HydraConfig().set_config(cfg)
    return cfg


def test_train_learned_short_run_logs_metrics_and_figures(tmp_path):
    from mpf_train.run import run

    cfg = _cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "trainer.max_steps=2", "trainer.val_check_interval=2", "data.limit_eval_samples=128"])
    out = run(cfg)
    m = out["metrics"]
    for key in ("val/ADE", "val/FDE", "val/minADE", "val/minFDE", "val_cv/ADE", "val_cv/minFDE"):
        assert key in m and m[key] == m[key] and m[key] > 0, key
    assert m["val/minADE"] <= m["val/ADE"] + 1e-6
    assert abs(m["val_cv/ADE"] - m["val_cv/minADE"]) < 1e-5  # N identical CV samples
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = next((tmp_path / "out" / "tensorboard").rglob("events.out.tfevents.*"))
    assert {"val/samples", "val_rh/tree"} <= set(EventAccumulator(str(events.parent)).Reload().Tags()["images"])
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["metrics"]["val/minADE"] == pytest.approx(m["val/minADE"])


def test_train_learned_fast_dev_run(tmp_path):
    from mpf_train.run import run

    out = run(_cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "+trainer.fast_dev_run=2", "data.limit_eval_samples=128"]))
    assert out["metrics"]["val/minADE"] > 0


def test_train_then_resume_and_evaluate_agree(tmp_path):
    """Train a few steps, then resume from last.ckpt: the step counter continues."""
    from mpf_train.run import run

    base = ["experiment=train_learned", *TINY_DATA, "trainer.max_steps=3", "trainer.val_check_interval=3", "data.limit_eval_samples=64", "logger=none"]
    first = run(_cfg(tmp_path / "a", base))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    assert last.is_file()
    second = run(_cfg(tmp_path / "b", [*base[:-1], "trainer.max_steps=5", f"ckpt_path={last}", "logger=none"]))
    assert second["metrics"]["val/minADE"] > 0
    import torch

    ck = torch.load(tmp_path / "b" / "out" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == 5
    assert first["metrics"]["val_cv/ADE"] == pytest.approx(second["metrics"]["val_cv/ADE"], rel=1e-5)


def test_unknown_task_is_a_clear_error(tmp_path):
    from mpf_train.run import run

    cfg = _cfg(tmp_path, ["task=nonsense"])
    with pytest.raises(ValueError, match="unknown task 'nonsense'"):
        run(cfg)


@pytest.mark.slow
def test_train_learned_ddp_spawn_two_cpu_processes(tmp_path):
    from mpf_train.run import run

    cfg = _cfg(tmp_path, ["experiment=train_learned", *TINY_DATA, "trainer=ddp_sim", "trainer.max_steps=2", "trainer.val_check_interval=2", "data.limit_eval_samples=128", "logger=none"])
    out = run(cfg)
    assert out["metrics"]["val/minADE"] > 0


def test_train_then_evaluate_metrics_agree(tmp_path):
    """Validation metrics at the end of training equal those of evaluating the saved weights."""
    from mpf_train.run import run

    common = [*TINY_DATA, "data.limit_eval_samples=96", "logger=none"]
    trained = run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "trainer.max_steps=3", "trainer.val_check_interval=3"]))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    ev = run(_cfg(tmp_path / "b", ["experiment=evaluate", *common, "eval_split=val", f"ckpt_path={last}"]))["metrics"]
    for name in ("minADE", "ADE", "minFDE"):
        assert ev[f"test/{name}"] == pytest.approx(trained["metrics"][f"val/{name}"], rel=1e-5), name
        assert ev[f"test_rh/{name}"] == pytest.approx(trained["metrics"][f"val_rh/{name}"], rel=1e-5), name


def test_evaluate_needs_a_checkpoint_for_the_learned_model(tmp_path):
    from mpf_train.run import run

    with pytest.raises(ValueError, match="needs ckpt_path"):
        run(_cfg(tmp_path, ["experiment=evaluate", *TINY_DATA]))
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.ckpt is unreadable or corrupt"):
        run(_cfg(tmp_path, ["experiment=evaluate", *TINY_DATA, f"ckpt_path={bad}"]))


def test_evaluate_loads_only_the_learned_weights(tmp_path):
    """A checkpoint initialises model.net only: the baselines follow the evaluate config (here a
    3-rule hierarchy instead of the 4 rules it was trained beside), and a bad split is an error."""
    from mpf_train.run import run

    common = [*TINY_DATA, "data.limit_eval_samples=64", "logger=none"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "trainer.max_steps=2", "trainer.val_check_interval=2"]))
    last = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    m = run(_cfg(tmp_path / "b", ["experiment=evaluate", *common, "eval_split=val", f"ckpt_path={last}",
                                  "rules@model.baselines.rh.hierarchy=no_speed_limit"]))["metrics"]
    assert m["test_rh/minADE"] > 0
    with pytest.raises(ValueError, match="eval_split='train'"):
        run(_cfg(tmp_path / "c", ["experiment=evaluate", *common, "eval_split=train", f"ckpt_path={last}"]))


def test_evaluate_rh_without_checkpoint(tmp_path):
    from mpf_train.run import run

    m = run(_cfg(tmp_path, ["experiment=evaluate", "model=rh", *TINY_DATA, "eval_split=val", "data.limit_eval_samples=64", "logger=none"]))["metrics"]
    assert m["test/minADE"] > 0 and m["test/minADE"] <= m["test/ADE"]
    tree = tmp_path / "out" / "test_tree.png"  # the paper's Fig. 3 for the first scene
    assert tree.stat().st_size > 10_000 and (tmp_path / "out" / "test_samples.png").is_file()


def test_debug_fast_composes_with_train_learned(tmp_path):
    from mpf_train.run import run

    out = run(_cfg(tmp_path, ["experiment=train_learned", "debug=fast", *TINY_DATA, "logger=none"]))
    assert out["metrics"]["val/minADE"] > 0
