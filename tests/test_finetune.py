"""End-to-end fine-tuning through the fuser (MPFModule(train_mode="fused"), experiment=finetune_fuser)."""
from __future__ import annotations

import functools
import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn
from torch.func import functional_call

from models.constant_velocity import ConstantVelocity
from models.density import TrajectoryMixture, isotropic_cov
from models.fusion import ExpNegADE, Fuser
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.data.datamodule import MPFDataModule
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.module import MPFModule
from tests.conftest import FakeSource
from tests.test_experiments import CONFIGS, TINY_DATA, _cfg

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def _module(**kw) -> MPFModule:
    torch.manual_seed(0)
    args = dict(learned=Trajectron.from_flat(**SMALL), rh=RHPredictor(), cv=ConstantVelocity(),
                fuser=Fuser(ExpNegADE(scale=2.0), eta=0.5, gamma=0.05), num_samples=8, train_mode="fused",
                optimizer=functools.partial(torch.optim.Adam, lr=1e-3), scalar_lr=0.05)
    args.update(kw)
    return MPFModule.from_flat(**args)


@pytest.fixture
def episodes(tmp_path):
    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), episodes_per_batch=4, train_windows=6, windows_per_batch=4)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch.mask[:, 1:].any()  # windows of consecutive steps: the belief is updated inside them
    return batch


def test_gradients_reach_every_parameter_group(episodes):
    module = _module()
    module.train()
    terms = module.fused_loss(episodes, log=False)
    assert torch.isfinite(terms["loss"]) and "elbo" in terms
    terms["loss"].backward()
    groups = {g: module.parameter_group(g) for g in ("learned", "rh", "fuser")}
    for name, params in groups.items():
        grads = [p.grad for p in params if p.requires_grad]
        assert grads and all(g is not None and torch.isfinite(g).all() for g in grads), name
    rh, fuser = module.predictor("rh"), module.fuser
    named = {"zeta": rh.log_zeta, "importance": rh.importance_weight, "sigma": rh.log_density_sigma,
             "sigma_rate": rh.log_density_sigma_rate, "eta": fuser.raw_eta, "gamma": fuser.raw_gamma,
             "scale": fuser.performance_metric.log_scale}
    for name, p in named.items():
        assert p.grad.abs() > 0, name
    assert any(r.log_scale.grad.abs() > 0 for r in rh.hierarchy.rules)  # the smooth reward in training
    assert sum(float(p.grad.abs().sum()) for p in groups["learned"]) > 0
    # every trained parameter receives a gradient (DDP without find_unused_parameters)
    assert [n for n, p in module.named_parameters() if p.requires_grad and p.grad is None] == []
    # with elbo_weight = 0, q(z|x, y) gets nothing and is frozen (every trained parameter has a gradient)
    bare = _module(elbo_weight=0.0)
    assert not any(p.requires_grad for p in bare.predictor("learned").q_z.parameters())
    bare.fused_loss(episodes, log=False)["loss"].backward()
    assert all(p.grad is not None for p in bare.parameters() if p.requires_grad)


class _Update(nn.Module):
    def __init__(self, fuser: Fuser):
        super().__init__()
        self.fuser = fuser

    def forward(self, log_belief, log_gamma):
        return self.fuser.update(log_belief, log_gamma)


@pytest.mark.parametrize("form", ["paper", "likelihood"])
def test_gradcheck_belief_update(form):
    fuser = Fuser(num_predictors=3, eta=0.6, gamma=0.1, update=form).double()
    wrap = _Update(fuser)
    lb = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]], dtype=torch.float64).log()
    lg = torch.randn(2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0), requires_grad=True)
    re = fuser.raw_eta.detach().clone().requires_grad_(True)
    rg = fuser.raw_gamma.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda g, e, m: functional_call(wrap, {"fuser.raw_eta": e, "fuser.raw_gamma": m}, (lb, g)),
                                    (lg, re, rg))


def test_gradcheck_smooth_reward():
    rh = RHPredictor().double()
    rho = (torch.rand(3, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 1.6 - 0.8).requires_grad_(True)
    mask = torch.ones(3, 1, 4, dtype=torch.bool)
    mask[1, 0, 1:3] = False
    assert torch.autograd.gradcheck(lambda r: rh.hierarchy.reward(r, mask, smooth=True), (rho,))


class _RHTail(nn.Module):
    """log p(y) of the RH predictor from a fixed plan (tree, raw robustness): the part of
    ``log_prob`` every parameter enters (the tree and the STL signals depend on the data only)."""

    def __init__(self, rh: RHPredictor, raw, plan, usable, rule_mask, trajectories, future, mask, dt):
        super().__init__()
        self.rh = rh
        self.raw, self.plan, self.usable, self.rule_mask = raw, plan, usable, rule_mask
        self.trajectories, self.future, self.mask, self.dt = trajectories, future, mask, dt

    def forward(self):
        importance = self.rh.prior(*self.plan)  # the fitted branch prior: its weights are parameters
        _, _, log_probs = self.rh.distribution_from_raw(self.raw, importance, self.usable, self.rule_mask, smooth=True)
        T = self.future.shape[-2]
        covs = isotropic_cov(self.rh.density_spread(T, self.dt))
        density = TrajectoryMixture(log_probs, self.trajectories[..., :T, :2], covs.expand(1, 1, T, 2, 2))
        return density.log_prob(self.future, self.mask)


def test_gradcheck_rh_log_prob():
    rh = RHPredictor()
    batch = make_synthetic_batch(2, num_neighbors=2, seed=3)
    with torch.no_grad():
        route, tree, signals = rh.plan(batch)
        raw = rh.hierarchy.raw_robustness(signals)
        dist = rh.branch_distribution(batch)
    usable = dist.log_probs > -float("inf")
    rule_mask = dist.rule_mask
    d = lambda t: t.double()  # noqa: E731
    rh = rh.double()
    wrap = _RHTail(rh, d(raw), (tree, route, batch), usable, rule_mask, d(dist.trajectories), d(batch.fut[..., :2]),
                   batch.fut_mask, float(batch.dt))
    # the tail reproduces log_prob (same plan, the smooth reward of training mode)
    with torch.no_grad():
        torch.testing.assert_close(wrap().float(), RHPredictor().train().log_prob(batch, batch.fut[..., :2], batch.fut_mask),
                                   atol=1e-3, rtol=1e-4)
    names = ["rh.log_zeta", "rh.importance_weight", "rh.log_density_sigma", "rh.log_density_sigma_rate",
             "rh.hierarchy.rules.0.log_scale", "rh.hierarchy.rules.1.log_scale", "rh.hierarchy.rules.3.log_scale",
             "rh.branch_prior.stage_weights", "rh.branch_prior.accel_interactions", "rh.branch_prior.bias"]
    params = dict(wrap.named_parameters())
    # the prior share is clamped to [0, 1] and defaults to its bound 1, where the clamp has no
    # two-sided derivative: check the gradients at an interior value
    point = {"rh.importance_weight": torch.tensor(0.7, dtype=torch.float64)}
    inputs = tuple(point.get(n, params[n]).detach().clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(lambda *xs: functional_call(wrap, dict(zip(names, xs)), ()), inputs)


def test_frozen_groups_stay_bit_identical_and_the_loss_falls_when_overfitting(episodes):
    module = _module(train_groups=["fuser", "rh"])
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    opt = module.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt
    module.train()
    losses = []
    for _ in range(25):
        opt.zero_grad()
        loss = module.fused_loss(episodes, log=False)["loss"]
        loss.backward()
        opt.step()
        losses.append(float(loss))
    changed = {n for n, p in module.named_parameters() if not torch.equal(p, before[n])}
    assert not any(n.startswith("mpf.predictors.learned.") for n in changed)  # frozen: bit-identical
    assert "mpf.fuser.raw_eta" in changed and "mpf.predictors.rh.log_zeta" in changed
    assert losses[-1] < losses[0] - 0.03, (losses[0], losses[-1])  # (the joint likelihood: -0.154 -> -0.203)


@pytest.mark.parametrize("frozen", ["rh", "fuser"])
def test_a_frozen_rh_or_fuser_group_stays_bit_identical(episodes, frozen):
    """Fine-tuning steps with the RH group, or the fuser group, left out of ``train_groups``: its
    parameters and buffers are bit-identical afterwards (it gets no gradient and is not in the
    optimiser), the trained groups moved, and the model summary counts none of it as trained."""
    from mpf_train.callbacks import ParameterSummary

    trained = [g for g in ("learned", "rh", "fuser") if g != frozen]
    module = _module(train_groups=trained)
    prefix = {"rh": "mpf.predictors.rh.", "fuser": "mpf.fuser."}[frozen]
    before = {k: v.detach().clone() for k, v in module.state_dict().items()}
    opt = module.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt
    module.train()
    for _ in range(3):
        opt.zero_grad()
        module.fused_loss(episodes, log=False)["loss"].backward()
        opt.step()
    after = module.state_dict()
    frozen_keys = [k for k in before if k.startswith(prefix)]
    assert len(frozen_keys) >= {"rh": 10, "fuser": 3}[frozen]
    assert [k for k in frozen_keys if not torch.equal(after[k], before[k])] == []  # bit-identical
    assert all(p.grad is None for p in module.parameter_group(frozen))
    in_optimizer = {id(p) for g in opt.param_groups for p in g["params"]}
    assert not any(id(p) in in_optimizer for p in module.parameter_group(frozen))
    names = {id(p): n for n, p in module.named_parameters()}
    for group in trained:
        moved = [names[id(p)] for p in module.parameter_group(group) if not torch.equal(after[names[id(p)]], before[names[id(p)]])]
        assert moved, group
    moved = {k for k in before if not torch.equal(after[k], before[k])}
    assert ({"mpf.fuser.raw_eta", "mpf.fuser.raw_gamma"} if frozen == "rh" else {"mpf.predictors.rh.log_zeta"}) <= moved
    rows = {name: (total, n_trained) for name, _, total, n_trained in ParameterSummary().rows(module)}
    key = {"rh": "mpf.predictors.rh", "fuser": "mpf.fuser"}[frozen]
    assert rows[key][0] > 0 and rows[key][1] == 0
    assert rows["mpf.predictors.learned"][1] > 0


@pytest.mark.parametrize("evidence_gradient", [False, True])
def test_evidence_gradient_switch(episodes, evidence_gradient):
    """The belief's gradient reaches the scored predictions only with ``evidence_gradient``; the
    fuser's own parameters get one either way."""
    module = _module(fused=["learned", "cv"], evidence_gradient=evidence_gradient)
    module.train()
    predictions = module.mpf.predict_episodes(episodes)
    out = module.mpf.fuse_episode(episodes, predictions)
    belief = out.log_belief[..., 0][episodes.mask].sum()
    learned = [p for p in module.predictor("learned").parameters() if p.requires_grad]
    grads = torch.autograd.grad(belief, learned + [module.fuser.raw_eta], allow_unused=True)
    reach = any(g is not None and g.abs().sum() > 0 for g in grads[:-1])
    assert reach == evidence_gradient
    assert grads[-1] is not None and grads[-1].abs() > 0


def test_finetune_experiment_then_compare(tmp_path):
    """train_learned (2 steps) -> finetune_fuser (fast_dev_run and 2 steps with a checkpoint) ->
    evaluate loads the fine-tuned RH / fuser values -> compare_finetune writes the table."""
    from mpf_train.entry import run
    from tests.test_experiments import _cv_ade, _datamodule

    common = [*TINY_DATA, "logger=none", "evaluation.num_bootstrap=20"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "data.limits.limit_eval_samples=64", "trainer.max_steps=2",
                              "trainer.val_check_interval=2"]))
    learned = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    ft = ["experiment=finetune_fuser", *common, f"model.finetune.learned_init={learned}", "data.limits.limit_eval_episodes=6", "data.episodes.windows_per_batch=4"]
    cfg = _cfg(tmp_path / "b", [*ft, "+trainer.fast_dev_run=1"])
    out = run(cfg)
    m = out["metrics"]
    assert 0 < m["val_mpf/minADE"] <= m["val_mpf/ADE"]
    assert out["last_checkpoint"] == "" and not list((tmp_path / "b" / "out").rglob("*.ckpt"))  # fast_dev_run saves nothing
    assert json.loads((tmp_path / "b" / "out" / "metrics.json").read_text())["global_step"] == 1
    # validation on the 6 val episodes (one batch): constant velocity's ADE on their steps
    episodes = _datamodule(cfg).episode_dataset("val", 6)
    val = episodes.__getitems__(list(range(len(episodes))))
    assert m["val_cv/ADE"] == pytest.approx(_cv_ade(val.samples.flatten().index(val.mask.reshape(-1))), rel=1e-5)
    out = run(_cfg(tmp_path / "c", [*ft, "trainer.max_steps=2", "trainer.val_check_interval=2"]))
    tuned = tmp_path / "c" / "out" / "checkpoints" / "last.ckpt"
    ck = torch.load(tuned, map_location="cpu", weights_only=True)
    assert ck["global_step"] == 2 and ck["hyper_parameters"]["train_mode"] == "fused"
    assert int(ck["state_dict"]["learned_step_offset"]) == 2  # the learned schedules continue from step 2
    start = torch.load(learned, map_location="cpu", weights_only=True)["state_dict"]
    assert float(start["mpf.predictors.rh.log_zeta"].exp()) == pytest.approx(cfg.model.rh.boltzmann.temperature, rel=1e-6)  # the config's zeta
    # two Adam steps (Adam moves a parameter by at most ~lr a step) of the scalars' lr, scalar_lr =
    # 0.01: log zeta left its start, by more than the learned group's lr (3e-4) could have moved it
    moved = float(ck["state_dict"]["mpf.predictors.rh.log_zeta"] - start["mpf.predictors.rh.log_zeta"])
    assert 2 * 3e-4 < abs(moved) <= 2 * 0.01 * 1.003, moved
    raw_eta = float(ck["state_dict"]["mpf.fuser.raw_eta"])
    tuned_eta = 1.0 / (1.0 + math.exp(-raw_eta))  # eta = sigmoid(raw_eta)
    chosen_eta = OmegaConf.load(f"{CONFIGS}/fuser_setting/chosen.yaml").eta  # the val-chosen setting both experiments use
    assert cfg.model.fuser.eta == chosen_eta
    assert 0 < abs(tuned_eta - chosen_eta) < 0.01, tuned_eta  # the config's eta, moved by two small steps
    res = run(_cfg(tmp_path / "d", ["experiment=compare_finetune", *common, f"before_ckpt={learned}", f"after_ckpt={tuned}",
                                    "data.limits.limit_eval_episodes=6"]))
    comp = json.loads((tmp_path / "d" / "out" / "comparison.json").read_text())
    assert {"mpf@before", "mpf@after", "learned@after"} <= set(comp["rows"]) and comp["num_aligned"] > 0
    assert comp["num_aligned"] == comp["num_before"] == comp["num_after"]
    assert res["runs"]["before"]["fuser"]["eta"] == pytest.approx(chosen_eta, abs=1e-9)  # a train_learned checkpoint: the config's eta
    assert res["runs"]["after"]["fuser"]["eta"] == pytest.approx(tuned_eta, abs=1e-9)  # the fine-tuned eta was loaded


def test_finetune_fuser_resumed_from_a_mid_run_checkpoint_ends_at_the_uninterrupted_result(tmp_path):
    """experiment=finetune_fuser for 4 steps with a checkpoint at each validation (steps 2 and
    4), then again from its step-2 checkpoint (``ckpt_path``, mid-epoch): the same final weights
    (every predictor and the fuser), optimiser state and validation metrics as the uninterrupted
    run. The state after validation is what the checkpoint holds (the global RNG state, the
    training order's place, Adam's moments of both learning-rate groups, the learned schedules'
    offset), so the resumed run repeats the uninterrupted one's arithmetic: equal to 1e-6 (bit for
    bit on one processor; 1e-6 leaves room for the last bits that MKL's compatible code path can
    change with a process's allocation history, docs/reliability.md)."""
    from mpf_train.entry import run

    common = [*TINY_DATA, "logger=none"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "data.limits.limit_eval_samples=64", "trainer.max_steps=1",
                              "trainer.val_check_interval=1"]))
    learned = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    ft = ["experiment=finetune_fuser", *common, f"model.finetune.learned_init={learned}", "data.limits.limit_eval_episodes=6",
          "data.episodes.windows_per_batch=4", "trainer.max_steps=4", "trainer.val_check_interval=2",
          "callbacks.model_checkpoint.save_top_k=-1"]  # keep every validation's checkpoint
    whole = run(_cfg(tmp_path / "whole", ft))
    (mid,) = (tmp_path / "whole" / "out" / "checkpoints").glob("step_000002-*.ckpt")
    resumed = run(_cfg(tmp_path / "resumed", [*ft, f"ckpt_path={mid}"]))
    load = lambda run_dir: torch.load(tmp_path / run_dir / "out" / "checkpoints" / "last.ckpt", weights_only=True)  # noqa: E731
    a, b, start = load("whole"), load("resumed"), torch.load(mid, weights_only=True)
    assert a["global_step"] == b["global_step"] == 4 and start["global_step"] == 2
    assert start["loops"]["fit_loop"]["epoch_progress"]["current"]["completed"] == 0  # mid-epoch
    assert a["state_dict"].keys() == b["state_dict"].keys()
    worst = max(float((a["state_dict"][k].double() - b["state_dict"][k].double()).abs().max()) for k in a["state_dict"])
    assert worst <= 1e-6, worst
    moved = [k for k in ("mpf.fuser.raw_eta", "mpf.predictors.rh.log_zeta", "mpf.predictors.learned.decoder.weight_ih")
             if k in start["state_dict"] and not torch.equal(a["state_dict"][k], start["state_dict"][k])]
    assert "mpf.fuser.raw_eta" in moved and "mpf.predictors.rh.log_zeta" in moved  # steps 3-4 trained, the same in both
    (sa,), (sb,) = a["optimizer_states"], b["optimizer_states"]
    assert len(sa["param_groups"]) == len(sb["param_groups"]) == 2  # the learned group and the scalars' group
    for key in sa["state"]:
        for name in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(sa["state"][key][name], sb["state"][key][name], atol=1e-6, rtol=0)
    for key, value in whole["metrics"].items():
        if key.startswith("val"):
            assert resumed["metrics"][key] == pytest.approx(value, rel=1e-6, abs=1e-6), key


def test_mismatched_learned_checkpoint_is_a_clear_error(tmp_path):
    from mpf_train.entry import run

    common = [*TINY_DATA, "logger=none"]
    run(_cfg(tmp_path / "a", ["experiment=train_learned", *common, "data.limits.limit_eval_samples=64", "trainer.max_steps=1",
                              "trainer.val_check_interval=1", "model.learned.decoder.hidden=64"]))
    other = tmp_path / "a" / "out" / "checkpoints" / "last.ckpt"
    from hydra.errors import InstantiationException  # hydra wraps what the module's constructor raises

    with pytest.raises(InstantiationException, match="does not fit the model: .*size mismatch for decoder"):
        run(_cfg(tmp_path / "b", ["experiment=finetune_fuser", *common, f"model.finetune.learned_init={other}"]))
    with pytest.raises(ValueError, match="config: model.finetune.learned_init = .*missing.ckpt' is not a file"):  # checked at start-up
        run(_cfg(tmp_path / "c", ["experiment=finetune_fuser", *common, f"model.finetune.learned_init={tmp_path / 'missing.ckpt'}"]))
