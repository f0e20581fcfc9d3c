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

from models.batch import EpisodeBatch, Prediction
from models.constant_velocity import ConstantVelocity
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
from models.trajectron_config import MOVED_KEYS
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
    return MPFModule.from_flat(
        learned=Trajectron.from_flat(**SMALL),
        cv=ConstantVelocity(),
        fused=[],
        optimizer=functools.partial(torch.optim.Adam, lr=1e-3),
        scheduler=functools.partial(torch.optim.lr_scheduler.ExponentialLR, gamma=0.9999),
        num_samples=5,
        **kw,
    )


def _cv_errors_numpy(batch) -> dict[str, float]:
    """Constant velocity's ADE and FDE over a batch, by hand: ``x_k = x_t + v (k + 1) dt``
    against the ground truth (every future step observed); its N samples are identical, so
    minADE = ADE and minFDE = FDE."""
    hist, fut = batch.hist.double().numpy(), batch.fut[..., :2].double().numpy()
    assert batch.fut_mask.all()
    k = np.arange(1, fut.shape[1] + 1) * batch.dt
    pos = hist[:, None, -1, :2] + hist[:, None, -1, 2:4] * k[None, :, None]
    err = np.linalg.norm(pos - fut, axis=-1)
    return {"ADE": float(err.mean()), "FDE": float(err[:, -1].mean())}


def test_fast_dev_run(tmp_path):
    """One optimiser step of the learned predictor (Adam's first step moves every parameter
    with a gradient by the learning rate, the scheduler decays it once); validation and test
    on the same batch with the same seed give the same numbers; constant velocity's metrics
    are its errors computed by hand; the logged loss is its terms combined."""
    module = small_module()
    learned = module.predictor("learned")
    before = [p.detach().clone() for p in learned.parameters()]
    t = trainer(tmp_path, fast_dev_run=True)
    t.fit(module, loader(), loader(1, seed=10))
    assert t.global_step == 1
    lr = 1e-3
    delta = torch.cat([(p.detach() - b).abs().flatten() for p, b in zip(learned.parameters(), before)])
    assert delta.max().item() <= lr * (1 + 1e-3)
    assert delta[delta > 0].median().item() == pytest.approx(lr, rel=1e-2) and (delta > 0).float().mean() > 0.5
    assert t.optimizers[0].param_groups[0]["lr"] == pytest.approx(lr * 0.9999, rel=1e-9)
    # only the learned predictor trains: the optimiser holds exactly its parameters
    optimised = {id(p) for g in t.optimizers[0].param_groups for p in g["params"]}
    assert optimised == {id(p) for p in learned.parameters()} and not list(module.predictor("cv").parameters())
    metrics = {k: float(v) for k, v in t.callback_metrics.items()}
    for key in ("train/loss", "train/nll", "train/kl", "val/ADE", "val/FDE", "val/minADE", "val/minFDE", "val_cv/ADE", "val_cv/minFDE"):
        assert key in metrics and np.isfinite(metrics[key]), key
    kl_weight, _ = learned.annealed(0)
    assert metrics["train/loss"] == pytest.approx(metrics["train/nll"] + kl_weight * metrics["train/kl"]
                                                  - learned.mi_weight * metrics["train/mi"], rel=1e-5, abs=1e-5)
    val_batch = next(iter(loader(1, seed=10)))
    cv = _cv_errors_numpy(val_batch)
    assert metrics["val_cv/ADE"] == pytest.approx(cv["ADE"], rel=1e-5)
    assert metrics["val_cv/FDE"] == pytest.approx(cv["FDE"], rel=1e-5)
    assert metrics["val_cv/minADE"] == pytest.approx(cv["ADE"], rel=1e-5)
    assert metrics["val_cv/minFDE"] == pytest.approx(cv["FDE"], rel=1e-5)
    # five distinct samples of the learned model: the best one beats the average one
    assert 0 < metrics["val/minADE"] < metrics["val/ADE"] and 0 < metrics["val/minFDE"] < metrics["val/FDE"]
    assert metrics["val/ADE"] < metrics["val/FDE"]  # errors grow with the horizon
    t.test(module, loader(1, seed=10))
    for name in ("ADE", "FDE", "minADE", "minFDE"):
        assert float(t.callback_metrics[f"test/{name}"]) == pytest.approx(metrics[f"val/{name}"], rel=1e-6), name
        assert float(t.callback_metrics[f"test_cv/{name}"]) == pytest.approx(metrics[f"val_cv/{name}"], rel=1e-6), name
    preds = t.predict(module, loader(1, seed=10))
    assert isinstance(preds[0], Prediction) and preds[0].positions.shape == (8, 5, 8, 2)
    module.eval()
    with torch.no_grad():
        again = module.sample("learned", val_batch, module._generator(0))
    torch.testing.assert_close(preds[0].positions, again.positions)  # prediction draws with the evaluation seed
    assert not {"learned", "rh", "cv", "fuser", "optimizer", "scheduler"} & set(module.hparams)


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
    image = acc.Images("val/samples")[-1]
    assert image.step == 1 and image.width > 100 and image.height > 100
    # the logged scalars are the epoch's metrics (constant velocity's errors by hand)
    (cv_ade,) = acc.Scalars("val_cv/ADE")
    assert cv_ade.value == pytest.approx(_cv_errors_numpy(next(iter(loader(1, seed=10))))["ADE"], rel=1e-5)
    assert acc.Scalars("val/minADE")[-1].value == pytest.approx(float(module.trainer.callback_metrics["val/minADE"]), rel=1e-6)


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
    for group, field in MOVED_KEYS.items():  # SMALL in the config's groups (model.learned.decoder.hidden)
        if group in SMALL:
            OmegaConf.update(cfg.learned, field, SMALL[group])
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
    module = MPFModule.from_flat(learned=Trajectron.from_flat(**SMALL), cv=ConstantVelocity(), fuser=Fuser(eta=1.0), fused=["learned", "cv"],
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


# ---------------------------------------------------------------------- the static mixture and MPF
class _Offset(torch.nn.Module):
    """A deterministic predictor that misses the ground truth by a fixed offset (m) at every
    step: each of its errors (ADE, FDE, minADE, minFDE, the one-step error) is ``|offset|``."""

    def __init__(self, offset):
        super().__init__()
        self.offset = torch.tensor(offset)

    def sample(self, batch, num_samples, generator=None, density_steps=0, **_):
        pos = torch.nan_to_num(batch.fut[..., :2]) + self.offset
        pos = pos[..., None, :, :].expand(*batch.batch_shape, num_samples, *pos.shape[-2:])
        return Prediction(pos, torch.zeros(pos.shape[:-1]))


GOOD, BAD = 0.5, 4.0  # the errors (m) of the two predictors


def _good_and_bad_module(sampler: str, num_samples: int = 8) -> MPFModule:
    """MPF of a predictor 0.5 m off and one 4 m off, with b0 = (0.25, 0.75) (most of the prior
    on the bad one), eta = 1, gamma = 0.02: the belief leaves b0 for the good predictor."""
    from models.fusion import ExpNegADE, Fuser

    fuser = Fuser(ExpNegADE(1.0), prior=[0.25, 0.75], eta=1.0, gamma=0.02, sampler=sampler)
    return MPFModule.from_flat(learned=_Offset([0.0, GOOD]), rh=_Offset([-BAD, 0.0]), fuser=fuser, fused=["learned", "rh"],
                     num_samples=num_samples)


@pytest.fixture(scope="module")
def consistent_episodes(tmp_path_factory):
    """Episode batches of the hand-made recordings: the state observed at t + 1 is the first
    ground-truth step at t, so the one-step errors are the predictors' offsets."""
    from mpf_train.data.datamodule import MPFDataModule
    from tests.conftest import FakeSource

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path_factory.mktemp("store")), episodes_per_batch=4)
    dm.prepare_data()
    return list(dm.episode_dataloader("val"))


def _np_mdb(values: dict[str, dict[str, np.ndarray]], alpha: float = 0.1) -> dict[str, float]:
    """MDB (%) of every row over mean and CVaR_alpha (upper tail, the boundary scene with its
    fractional weight) of ADE, FDE, minADE, minFDE, the best taken among the rows."""
    def cvar(x):
        x = np.sort(x)[::-1]
        k = alpha * len(x)
        m = int(np.floor(k + 1e-9))
        return (x[:m].sum() + (k - m) * (x[m] if m < len(x) else 0.0)) / k

    rows = list(values)
    cols = np.array([[f(values[r][m]) for f in (np.mean, cvar) for m in ("ade", "fde", "min_ade", "min_fde")] for r in rows])
    best = cols.min(0)
    return dict(zip(rows, ((cols - best) / best * 100).mean(1)))


def test_static_mixture_uses_b0_and_mpf_the_moving_belief(tmp_path, consistent_episodes):
    """Rounded belief sampler, N = 8: the static mixture takes round(8 b0) = (2, 6) samples
    every scene (ADE = FDE = (2 x 0.5 + 6 x 4) / 8 = 3.125 m, minADE = 0.5 m), whatever MPF's
    belief; MPF's errors follow Algorithm 1 from b0 with one-step errors 0.5 m and 4 m; the
    paired MDB difference MPF - static is MPF's MDB computed by hand minus static's 262.5 %."""
    from mpf_train.report import evaluation_results

    module = _good_and_bad_module("rounded")
    t = trainer(tmp_path)
    t.test(module, DataLoader(consistent_episodes, batch_size=None))
    table = module.scene_table
    n = len(table["step"])
    assert n == sum(int(eb.mask.sum()) for eb in consistent_episodes) and n > 100
    assert (table["updated"] == (table["step"] > 0)).all()  # one agent's consecutive steps per episode
    np.testing.assert_allclose(table["static/ade"], 3.125, atol=1e-4)
    np.testing.assert_allclose(table["static/fde"], 3.125, atol=1e-4)
    np.testing.assert_allclose(table["static/min_ade"], GOOD, atol=1e-4)
    assert float(t.callback_metrics["test_static/ADE"]) == pytest.approx(3.125, abs=1e-4)
    assert float(t.callback_metrics["test_static/minFDE"]) == pytest.approx(GOOD, abs=1e-4)
    # MPF: Algorithm 1 with Gamma = exp(-error), then the largest-remainder counts of 8 b
    b0 = np.array([0.25, 0.75])
    beliefs = [b0]
    for _ in range(int(table["step"].max())):
        s = np.log(beliefs[-1]) - np.array([GOOD, BAD])
        beliefs.append(0.98 * np.exp(s - np.logaddexp(*s)) + 0.02 * b0)
    beliefs = np.array(beliefs)
    good = np.floor(8 * beliefs[:, 0]) + (8 * beliefs[:, 0] % 1 > 0.5)  # two predictors: the larger remainder
    assert (np.abs(8 * beliefs[:, 0] % 1 - 0.5) > 0.05).all()  # no tie near a rounding boundary
    assert good[0] == 2 and good[1] == 7 and (good[2:] == 8).all()
    np.testing.assert_allclose(table["belief/learned"], beliefs[table["step"], 0], atol=1e-4)
    expected_mpf = (good * GOOD + (8 - good) * BAD) / 8
    np.testing.assert_allclose(table["mpf/ade"], expected_mpf[table["step"]], atol=1e-4)
    np.testing.assert_allclose(table["mpf/min_fde"], np.where(good > 0, GOOD, BAD)[table["step"]], atol=1e-4)
    # MDB over the rows, and the paired difference MPF - static
    rows = module.rows
    assert rows == ["learned", "rh", "static", "mpf"]
    values = {r: {m: np.asarray(table[f"{r}/{m}"], dtype=np.float64) for m in ("ade", "fde", "min_ade", "min_fde")} for r in rows}
    mdb = _np_mdb(values)
    assert mdb["static"] == pytest.approx((3.125 - GOOD) / GOOD * 100 / 2, rel=1e-4)  # 262.5 %: ADE, FDE off, min* best
    assert mdb["mpf"] < 0.5 * mdb["static"]
    results = evaluation_results(table, rows, module.fused_names, num_bootstrap=20)
    paired = results["paired"]["mpf_minus_static_mdb_all"]
    assert paired["difference"] == pytest.approx(mdb["mpf"] - mdb["static"], rel=1e-6)
    assert paired["difference"] < -150 and paired["ci_high"] < 0
    assert results["table"]["static"]["ade"]["mean"] == pytest.approx(3.125, abs=1e-4)


class _NaNEveryFifthStep(_Offset):
    """The good predictor, but its first predicted step is NaN at every t divisible by 5."""

    def sample(self, batch, num_samples, generator=None, density_steps=0, **_):
        out = super().sample(batch, num_samples, generator, density_steps)
        pos = out.positions.clone()
        pos[..., 0, :] = torch.where((batch.t % 5 == 0)[..., None, None], torch.nan, pos[..., 0, :])
        return Prediction(pos, out.headings)


def test_updates_with_a_nan_gamma_are_counted_in_the_results(tmp_path, consistent_episodes):
    """A NaN Gamma keeps the belief (the other predictor's evidence of that step discarded):
    the scene table marks each such update (``nan_gamma``: the prediction made at t - 1, t - 1
    divisible by 5, scored at t) and evaluation_results counts them as
    ``fuser_nan_gamma_steps``; there the belief is the previous one mixed with b0."""
    from models.fusion import ExpNegADE, Fuser
    from mpf_train.report import evaluation_results

    fuser = Fuser(ExpNegADE(1.0), prior=[0.25, 0.75], eta=1.0, gamma=0.02, sampler="rounded")
    module = MPFModule.from_flat(learned=_NaNEveryFifthStep([0.0, GOOD]), rh=_Offset([-BAD, 0.0]), fuser=fuser,
                       fused=["learned", "rh"], num_samples=8)
    trainer(tmp_path).test(module, DataLoader(consistent_episodes, batch_size=None))
    table = module.scene_table
    expected = table["updated"] & ((table["t"] - 1) % 5 == 0)
    assert 0 < expected.sum() < table["updated"].sum()
    np.testing.assert_array_equal(table["nan_gamma"], expected)
    results = evaluation_results(table, module.rows, module.fused_names, num_bootstrap=10)
    assert results["fuser_nan_gamma_steps"] == int(expected.sum())
    # where the update met a NaN the belief is the previous one mixed with b0 (no evidence used)
    order = np.lexsort((table["step"], table["episode"]))
    b = np.asarray(table["belief/learned"], dtype=np.float64)[order]
    nan_at = np.asarray(table["nan_gamma"])[order]
    same_episode = np.asarray(table["episode"])[order][1:] == np.asarray(table["episode"])[order][:-1]
    kept = nan_at[1:] & same_episode
    assert kept.any()
    np.testing.assert_allclose(b[1:][kept], 0.98 * b[:-1][kept] + 0.02 * 0.25, atol=1e-5)
    assert evaluation_results({k: v for k, v in table.items() if k != "nan_gamma"}, module.rows, module.fused_names,
                              num_bootstrap=10)["fuser_nan_gamma_steps"] is None  # not known: not claimed 0


def test_static_mixture_draws_its_own_counts_from_b0(tmp_path, consistent_episodes):
    """Random belief sampler: the static mixture's N = 8 samples hold Binomial(8, 0.75) of the
    bad predictor in every scene, MPF's almost none once its belief has moved."""
    module = _good_and_bad_module("random")
    trainer(tmp_path).test(module, DataLoader(consistent_episodes, batch_size=None))
    table = module.scene_table
    bad = (np.asarray(table["static/ade"], dtype=np.float64) - GOOD) * 8 / (BAD - GOOD)  # samples of the bad predictor
    np.testing.assert_allclose(bad, np.round(bad), atol=1e-3)
    n = len(bad)
    assert abs(bad.mean() / 8 - 0.75) < 4 * np.sqrt(0.75 * 0.25 / (8 * n))
    assert bad.var() == pytest.approx(8 * 0.75 * 0.25, rel=0.35)
    later = table["step"] > 1
    mpf_bad = (np.asarray(table["mpf/ade"], dtype=np.float64) - GOOD) * 8 / (BAD - GOOD)
    assert mpf_bad[later].mean() < 0.5 and bad[later].mean() > 5


def test_static_mixture_uses_mpfs_uniforms_so_it_differs_only_where_the_belief_moved(tmp_path, consistent_episodes):
    """Common random numbers: the static row thresholds MPF's own uniforms at b0. Where MPF's
    belief is b0 (every episode's first step) the two rows are the same samples; where the belief
    has moved to the good predictor, every scene of MPF holds at most as many samples of the bad
    one as the static row (independent draws break this in many scenes)."""
    module = _good_and_bad_module("random")
    trainer(tmp_path).test(module, DataLoader(consistent_episodes, batch_size=None))
    table = module.scene_table
    static = (np.asarray(table["static/ade"], dtype=np.float64) - GOOD) * 8 / (BAD - GOOD)
    mpf = (np.asarray(table["mpf/ade"], dtype=np.float64) - GOOD) * 8 / (BAD - GOOD)
    first = table["step"] == 0
    assert first.sum() >= 3
    np.testing.assert_allclose(mpf[first], static[first], atol=1e-4)
    moved = np.asarray(table["belief/learned"]) >= 0.25
    assert (~first & moved).sum() > 20
    assert (mpf[moved] <= static[moved] + 1e-3).all()
    assert (mpf[~first] < static[~first] - 0.5).mean() > 0.5  # and the belief's effect is visible


# ---------------------------------------------------------------------- the fused fine-tuning loss
def _fused_module(**kw) -> MPFModule:
    from models.fusion import ExpNegADE, Fuser
    from tests.test_fusion_reference import _ShiftedCV

    fuser = Fuser(ExpNegADE(1.5), prior=[0.35, 0.65], eta=0.6, gamma=0.05)
    return MPFModule.from_flat(rh=_ShiftedCV(offset=(0.8, -0.4), density_std=0.2, density_std_rate=0.1),
                     cv=ConstantVelocity(density_std=0.3, density_std_rate=0.4), fuser=fuser, fused=["rh", "cv"],
                     num_samples=3, train_mode="fused", train_groups=("fuser",), **kw)


def _fused_window_batch():
    """Three windows of 6 steps (the second padded after 3) in rotated frames, each frame
    placed about 0.1 m from where constant velocity expected it from the previous step (so
    the belief moves towards it); some future steps unobserved (NaN), one scene with no
    observed future at all."""
    from geometry.frames import agent_to_world
    from tests.test_fusion_reference import _episodes

    eb = _episodes(B=3, W=6, pad=True, spread=3.0, curvature=0.01)
    s = eb.samples
    g = torch.Generator().manual_seed(5)
    first_step = s.hist[..., -1, :2] + s.hist[..., -1, 2:4] * s.dt
    for w in range(1, eb.max_len):
        target = first_step[:, w - 1] + 0.1 * torch.randn(3, 2, generator=g)
        s.origin[:, w, :2] = agent_to_world(target, s.origin[:, w - 1])
    s.fut_mask[0, 2, 5:] = False
    s.fut_mask[2, 1, :3] = False
    s.fut_mask[2, 4] = False
    s.fut[..., :2][~s.fut_mask] = float("nan")
    return eb


def _brute_force_fused_nll(eb, b0=(0.35, 0.65), eta=0.6, gamma=0.05, scale=1.5) -> float:
    """The fused mode's loss written out: per valid scene with an observed future, ``-log sum_m
    b_m prod_k N(y_k; mu_mk, s_mk^2 I) / #observed steps``, averaged; ``mu`` the two predictors'
    extrapolations ``x_t + v (k + 1) dt`` (one moved by (0.8, -0.4) m), ``s_k = 0.2 + 0.1 (k + 1)
    dt`` and ``0.3 + 0.4 (k + 1) dt``, the belief by Algorithm 1 from b0 with Gamma =
    exp(-1.5 x the first step's miss of the next observed position)."""
    from tests.test_fusion_reference import _observed_in_previous_frame, _paper_update

    s = eb.samples
    hist, fut = s.hist.double().numpy(), s.fut[..., :2].double().numpy()
    fut_mask, mask = s.fut_mask.numpy(), eb.mask.numpy()
    B, W, T = fut_mask.shape
    k = np.arange(1, T + 1) * s.dt
    cv = hist[..., None, -1, :2] + hist[..., None, -1, 2:4] * k[:, None]  # [B, W, T, 2]
    means = [cv + np.array([0.8, -0.4]), cv]
    stds = [0.2 + 0.1 * k, 0.3 + 0.4 * k]
    obs = _observed_in_previous_frame(eb)
    b0 = np.array(b0)
    per_scene = []
    for b in range(B):
        belief = b0
        for w in range(W):
            if not mask[b, w]:
                break
            if w > 0:
                miss = np.array([np.linalg.norm(mu[b, w - 1, 0] - obs[b, w - 1]) for mu in means])
                belief = _paper_update(belief, -scale * miss, eta, gamma, b0)
            seen = fut_mask[b, w]
            if not seen.any():
                continue
            log_p = [np.sum(-0.5 * np.sum((fut[b, w] - mu[b, w]) ** 2, -1) / sd**2 - np.log(2 * np.pi * sd**2), where=seen)
                     for mu, sd in zip(means, stds)]
            ll = np.logaddexp(np.log(belief[0]) + log_p[0], np.log(belief[1]) + log_p[1])
            per_scene.append(ll / seen.sum())
    return -float(np.mean(per_scene))


def test_fused_loss_is_the_brute_force_mixture_nll():
    """``fused_loss`` on windows with padding, partly and wholly unobserved futures and a
    belief that moves: the mean over valid scenes of minus the per-step fused log-likelihood,
    against the computation by hand (Algorithm 1, Gaussian densities in NumPy)."""
    module = _fused_module()
    eb = _fused_window_batch()
    terms = module.fused_loss(eb, log=False)
    assert set(terms) == {"fused_nll", "loss"}  # no learned predictor: no ELBO
    expected = _brute_force_fused_nll(eb)
    assert terms["loss"].item() == pytest.approx(expected, rel=1e-6)
    assert terms["fused_nll"].item() == pytest.approx(expected, rel=1e-6)
    # the belief moved: with b0 held at every step the loss is another number
    held = _brute_force_fused_nll(eb, gamma=1 - 1e-12)
    assert abs(held - expected) > 1e-3 * abs(expected)
    # it is differentiable in the fuser's parameters only (the trained group)
    terms["loss"].backward()
    fuser = module.fuser
    assert all(p.grad is not None and p.grad.abs() > 0 for p in (fuser.raw_eta, fuser.raw_gamma, fuser.performance_metric.log_scale))


def test_fused_loss_of_a_window_ignores_the_steps_after_it():
    """The loss over the first w + 1 steps of the windows (the rest masked out) is the hand
    computation over those steps, and bit-identical when every later sample changes."""
    from tests.test_fusion_reference import _perturb_after

    module = _fused_module()
    eb = _fused_window_batch()
    for w in (1, 3):
        mask = eb.mask.clone()
        mask[:, w + 1:] = False
        cut = EpisodeBatch(eb.samples, mask, eb.episode)
        loss = module.fused_loss(cut, log=False)["loss"]
        assert loss.item() == pytest.approx(_brute_force_fused_nll(cut), rel=1e-6)
        for new_agent in (False, True):
            moved = _perturb_after(cut, w, new_agent)
            assert module.fused_loss(moved, log=False)["loss"].item() == loss.item()
