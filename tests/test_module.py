import functools

import numpy as np
from pathlib import Path

import lightning as L
import pytest
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from models.batch import Prediction
from models.constant_velocity import ConstantVelocity
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.module import MPFModule
from mpf_train.metrics import displacement_errors


CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "model"
SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def loader(n_batches=3, batch_size=8, seed=0):
    batches = [make_synthetic_batch(batch_size, num_neighbors=2, seed=seed + i) for i in range(n_batches)]
    return DataLoader(batches, batch_size=None)


def trainer(tmp_path, **kw):
    defaults = dict(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False, enable_model_summary=False,
                    enable_checkpointing=False, default_root_dir=tmp_path)
    return L.Trainer(**{**defaults, **kw})


def small_module(**kw):
    torch.manual_seed(0)
    return MPFModule(
        learned=Trajectron(**SMALL),
        cv=ConstantVelocity(),
        fused=[],
        optimizer=functools.partial(torch.optim.Adam, lr=1e-3),
        scheduler=functools.partial(torch.optim.lr_scheduler.ExponentialLR, gamma=0.9999),
        num_samples=5,
        **kw,
    )


def test_fast_dev_run(tmp_path):
    module = small_module()
    before = [p.detach().clone() for p in module.predictor("learned").parameters()]
    t = trainer(tmp_path, fast_dev_run=True)
    t.fit(module, loader(), loader(1, seed=10))
    assert t.global_step == 1
    assert any((p != b).any() for p, b in zip(module.predictor("learned").parameters(), before))
    for key in ("train/loss", "train/nll", "train/kl", "val/ADE", "val/FDE", "val/minADE", "val/minFDE", "val_cv/ADE", "val_cv/minFDE"):
        assert key in t.callback_metrics and torch.isfinite(t.callback_metrics[key]), key
    t.test(module, loader(1, seed=10))
    assert "test/minFDE" in t.callback_metrics and "test_cv/ADE" in t.callback_metrics
    preds = t.predict(module, loader(1, seed=10))
    assert isinstance(preds[0], Prediction) and preds[0].positions.shape == (8, 5, 8, 2)
    assert not {"learned", "rh", "cv", "fuser", "optimizer", "scheduler"} & set(module.hparams)
    # only the learned predictor trains
    assert all(not p.requires_grad for p in module.predictor("cv").parameters())


def test_gradients_are_clipped_by_value(tmp_path):
    seen = []

    class RecordingSGD(torch.optim.SGD):
        def step(self, closure=None):
            loss = closure() if closure is not None else None
            seen.append(max(p.grad.abs().max().item() for g in self.param_groups for p in g["params"] if p.grad is not None))
            super().step()
            return loss

    module = small_module(grad_clip_value=0.01)
    module.optimizer_factory = functools.partial(RecordingSGD, lr=1e-3)
    trainer(tmp_path, max_steps=2, limit_val_batches=0).fit(module, loader())
    assert len(seen) == 2 and max(seen) <= 0.01 + 1e-7
    raw = module.predictor("learned").loss(make_synthetic_batch(8, num_neighbors=2), 0)["loss"]
    raw.backward()
    assert max(p.grad.abs().max() for p in module.predictor("learned").parameters() if p.grad is not None) > 0.01


def test_validation_figure_is_logged_to_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    module = small_module(num_plot_scenes=2)
    logger = TensorBoardLogger(tmp_path, name="tb")
    trainer(tmp_path, logger=logger, max_epochs=1, limit_train_batches=1, limit_val_batches=1, num_sanity_val_steps=0).fit(
        module, loader(), loader(1, seed=10)
    )
    acc = EventAccumulator(logger.log_dir).Reload()
    assert "val/samples" in acc.Tags()["images"]
    assert "val/minADE" in acc.Tags()["scalars"] and "val_cv/ADE" in acc.Tags()["scalars"]


def _model_cfg(name: str):
    """``configs/model/<name>.yaml`` composed by hydra (its defaults pull in configs/predictor)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONFIGS.parent), version_base="1.3"):
        return compose(f"model/{name}").model


def test_resume_from_last_checkpoint_continues_global_step(tmp_path):
    cfg = _model_cfg("mpf")
    OmegaConf.set_struct(cfg, False)
    cfg.rh = None
    cfg.fused = []
    cfg.learned.update(SMALL)
    cfg.num_samples = 3
    ckpt_dir = tmp_path / "ckpt"

    def run(max_epochs, ckpt_path=None):
        module = instantiate(cfg)
        t = trainer(tmp_path, max_epochs=max_epochs, limit_val_batches=1, enable_checkpointing=True,
                    callbacks=[ModelCheckpoint(dirpath=ckpt_dir, save_last=True)])
        t.fit(module, loader(), loader(1, seed=10), ckpt_path=ckpt_path)
        return t, module

    t1, m1 = run(1)
    assert t1.global_step == 3 and (ckpt_dir / "last.ckpt").exists()
    clip_after_first = m1.predictor("learned").logit_clip.item()
    t2, m2 = run(2, ckpt_path=str(ckpt_dir / "last.ckpt"))
    assert t2.global_step == 6 and t2.current_epoch == 2
    lr = t2.optimizers[0].param_groups[0]["lr"]
    assert lr == pytest.approx(cfg.optimizer.lr * cfg.scheduler.gamma**6, rel=1e-9)
    assert m2.predictor("learned").logit_clip.item() > clip_after_first  # annealing continued from step 3
    ckpt = torch.load(ckpt_dir / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 6 and "learned" not in ckpt["hyper_parameters"]


def test_a_module_without_a_learned_predictor_evaluates_without_optimiser(tmp_path):
    cfg = _model_cfg("mpf")
    OmegaConf.set_struct(cfg, False)
    cfg.learned, cfg.rh, cfg.fused = None, None, []
    module = instantiate(cfg)
    assert module.configure_optimizers() is None and not module.trainable
    val = loader(2, seed=20)
    t = trainer(tmp_path)
    t.validate(module, val)
    errors = [displacement_errors(module.predictor("cv").sample(b, 20), b) for b in val]
    expected = torch.cat([e["ade"] for e in errors]).mean()
    assert t.callback_metrics["val_cv/ADE"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert "val/ADE" not in t.callback_metrics
    t.test(module, val)
    assert t.callback_metrics["test_cv/minFDE"].item() == pytest.approx(torch.cat([e["min_fde"] for e in errors]).mean().item(), rel=1e-5)


def test_mpf_config_has_the_default_sizes_and_fuses_learned_and_rh():
    module = instantiate(_model_cfg("mpf"))
    ref = Trajectron()
    assert [p.shape for p in module.predictor("learned").parameters()] == [p.shape for p in ref.parameters()]
    assert isinstance(module.predictor("cv"), ConstantVelocity)
    assert type(module.predictor("rh")).__name__ == "RHPredictor"
    assert module.fused_names == ["learned", "rh"] and module.fuser.num_predictors == 2
    assert float(module.fuser.eta) == pytest.approx(0.1) and float(module.fuser.gamma) == pytest.approx(0.02)
    assert module.rows == ["learned", "rh", "cv", "static", "mpf"]
    # trainable: the learned predictor only (the RH temperature is a parameter, frozen here)
    trainable = {n.split(".")[2] for n, p in module.named_parameters() if p.requires_grad}
    assert trainable == {"learned"}
    opt = module.configure_optimizers()
    assert opt["lr_scheduler"]["interval"] == "step" and opt["lr_scheduler"]["scheduler"].gamma == 0.9999
    with pytest.raises(ValueError, match="not configured"):
        MPFModule(rh=module.predictor("rh"), fused=["learned", "rh"])


def test_episode_evaluation_counts_every_sample_once_and_matches_the_rollout(tmp_path):
    """test_step on EpisodeBatches: the per-scene table has every valid sample once, and its
    MPF errors are those of MPF's own rollout with the same generator."""
    from models.batch import EpisodeBatch
    from models.fusion import Fuser

    torch.manual_seed(0)
    module = MPFModule(learned=Trajectron(**SMALL), cv=ConstantVelocity(), fuser=Fuser(eta=1.0), fused=["learned", "cv"],
                       num_samples=6)
    base = make_synthetic_batch(12, num_neighbors=2, seed=3)
    base.t = torch.arange(4).repeat(3)
    base.agent = torch.arange(3).repeat_interleave(4)
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[2, 2:] = False
    eb = EpisodeBatch(base.reshape(3, 4), mask, torch.arange(3))
    t = trainer(tmp_path)
    t.test(module, DataLoader([eb], batch_size=None))
    table = module.scene_table
    assert len(table["t"]) == 10 and len(set(zip(table["agent"].tolist(), table["t"].tolist()))) == 10
    module.eval()  # as in trainer.test (the learned model's history noise and dropout are off)
    with torch.no_grad():
        out = module.mpf(eb, module._generator(0))
    mpf_ade = displacement_errors(out.prediction, eb.samples)["ade"][mask]
    np.testing.assert_allclose(np.sort(table["mpf/ade"]), np.sort(mpf_ade.numpy()), rtol=1e-5)
    assert set(table) >= {"learned/min_fde", "cv/ade", "static/ade", "mpf/fde", "belief/learned", "belief/cv", "episode", "step"}
    assert module.runtime["mpf_ms_per_agent_step"] > 0 and module.runtime["agent_steps"] == 10
