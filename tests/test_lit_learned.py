import functools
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
from mpf_train.lit_learned import LearnedPredictorModule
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
    return LearnedPredictorModule(
        net=Trajectron(**SMALL),
        optimizer=functools.partial(torch.optim.Adam, lr=1e-3),
        scheduler=functools.partial(torch.optim.lr_scheduler.ExponentialLR, gamma=0.9999),
        num_samples=5,
        baselines={"cv": ConstantVelocity()},
        **kw,
    )


def test_fast_dev_run(tmp_path):
    module = small_module()
    before = [p.detach().clone() for p in module.net.parameters()]
    t = trainer(tmp_path, fast_dev_run=True)
    t.fit(module, loader(), loader(1, seed=10))
    assert t.global_step == 1
    assert any((p != b).any() for p, b in zip(module.net.parameters(), before))
    for key in ("train/loss", "train/nll", "train/kl", "val/ADE", "val/FDE", "val/minADE", "val/minFDE", "val_cv/ADE", "val_cv/minFDE"):
        assert key in t.callback_metrics and torch.isfinite(t.callback_metrics[key]), key
    assert t.callback_metrics["val/minADE"] <= t.callback_metrics["val/ADE"]
    t.test(module, loader(1, seed=10))
    assert "test/minFDE" in t.callback_metrics and "test_cv/ADE" in t.callback_metrics
    preds = t.predict(module, loader(1, seed=10))
    assert isinstance(preds[0], Prediction) and preds[0].positions.shape == (8, 5, 8, 2)
    assert not {"net", "baselines", "optimizer", "scheduler"} & set(module.hparams)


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
    raw = module.net.loss(make_synthetic_batch(8, num_neighbors=2), 0)["loss"]
    raw.backward()
    assert max(p.grad.abs().max() for p in module.net.parameters() if p.grad is not None) > 0.01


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
    cfg = _model_cfg("trajectron")
    OmegaConf.set_struct(cfg, False)
    del cfg.baselines["rh"]
    cfg.net.update(SMALL)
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
    clip_after_first = m1.net.logit_clip.item()
    t2, m2 = run(2, ckpt_path=str(ckpt_dir / "last.ckpt"))
    assert t2.global_step == 6 and t2.current_epoch == 2
    lr = t2.optimizers[0].param_groups[0]["lr"]
    assert lr == pytest.approx(cfg.optimizer.lr * cfg.scheduler.gamma**6, rel=1e-9)
    assert m2.net.logit_clip.item() > clip_after_first  # annealing continued from step 3
    ckpt = torch.load(ckpt_dir / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 6 and "net" not in ckpt["hyper_parameters"]


def test_constant_velocity_config_evaluates_without_optimiser(tmp_path):
    module = instantiate(_model_cfg("constant_velocity"))
    assert module.configure_optimizers() is None
    val = loader(2, seed=20)
    t = trainer(tmp_path)
    t.validate(module, val)
    errors = [displacement_errors(module.net.sample(b, 20), b) for b in val]
    expected = torch.cat([e["ade"] for e in errors]).mean()
    assert t.callback_metrics["val/ADE"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert "val_cv/ADE" not in t.callback_metrics
    t.test(module, val)
    assert t.callback_metrics["test/minFDE"].item() == pytest.approx(torch.cat([e["min_fde"] for e in errors]).mean().item(), rel=1e-5)


def test_trajectron_config_has_the_default_sizes():
    module = instantiate(_model_cfg("trajectron"))
    ref = Trajectron()
    assert [p.shape for p in module.net.parameters()] == [p.shape for p in ref.parameters()]
    assert isinstance(module.baselines["cv"], ConstantVelocity)
    assert type(module.baselines["rh"]).__name__ == "RHPredictor"
    opt = module.configure_optimizers()
    assert opt["lr_scheduler"]["interval"] == "step" and opt["lr_scheduler"]["scheduler"].gamma == 0.9999
