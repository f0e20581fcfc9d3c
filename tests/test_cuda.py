"""The same code on CUDA (skipped without a CUDA device; `benchmarks/gpu_check.sh` runs them;
``MPF_TEST_DEVICE=cpu`` runs them on the CPU instead, to check the tests themselves):
densities equal the CPU ones, MPF's beliefs and the evaluation step's deterministic values equal
the CPU ones, a fine-tuning step's loss and gradients equal the CPU ones, bf16 autocast stays
close to float32."""
from __future__ import annotations

import copy
import functools
import os

import pytest
import torch

from models.constant_velocity import ConstantVelocity
from models.fusion import MPF, ExactLikelihood, Fuser
from models.rh_predictor import RHPredictor
from models.trajectron import TrainingConfig, Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.module import MPFModule
from tests.test_fusion import _episodes

CUDA = torch.device(os.environ.get("MPF_TEST_DEVICE", "cuda"))  # MPF_TEST_DEVICE=cpu: a dry run of these tests
pytestmark = pytest.mark.skipif(CUDA.type == "cuda" and not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(autouse=True)
def _float32_math():
    """Full float32 in cuDNN (no TF32), so that the CUDA values can be held to the CPU ones."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _predictors():
    torch.manual_seed(0)
    return {"learned": Trajectron().eval(), "rh": RHPredictor().eval(), "cv": ConstantVelocity()}


def test_log_prob_of_every_predictor_matches_the_cpu():
    batch = make_synthetic_batch(16, seed=2)
    future = batch.fut[..., :2] + 0.3
    for name, model in _predictors().items():
        with torch.no_grad():
            cpu = model.log_prob(batch, future)
            gpu = model.to(CUDA).log_prob(batch.to(CUDA), future.to(CUDA))
        assert gpu.device.type == CUDA.type, name
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-3, msg=name)


def test_mpf_and_the_evaluation_step_run_on_cuda():
    p = _predictors()
    episodes = _episodes(B=4, W=6)
    mpf = MPF({"learned": p["learned"], "rh": p["rh"]}, Fuser(), num_samples=20)
    mpf_cpu = copy.deepcopy(mpf)
    mpf.to(CUDA)
    gpu_episodes = episodes.to(CUDA)
    with torch.no_grad():
        predictions = mpf.predict_episodes(gpu_episodes, torch.Generator(CUDA).manual_seed(0))
        out = mpf.fuse_episode(gpu_episodes, predictions, torch.Generator(CUDA).manual_seed(0))
        # the same samples fused on the CPU: the same beliefs
        ref = mpf_cpu.fuse_episode(episodes, {n: q.to("cpu") for n, q in predictions.items()}, torch.Generator().manual_seed(0))
    belief = out.belief[gpu_episodes.mask]
    assert belief.device.type == CUDA.type and torch.isfinite(out.prediction.positions).all()
    torch.testing.assert_close(belief.sum(-1), torch.ones_like(belief[:, 0]))
    torch.testing.assert_close(belief.cpu(), ref.belief[episodes.mask], rtol=1e-4, atol=1e-5)
    assert (ref.belief[episodes.mask][:, 0] - 0.5).abs().max() > 1e-3  # the beliefs did move from b0
    module = MPFModule(learned=p["learned"], rh=p["rh"], cv=p["cv"], fuser=Fuser(num_predictors=2)).eval()
    module_cpu = copy.deepcopy(module)
    module.to(CUDA)
    with torch.no_grad():
        rows, source = module.evaluate_episodes(gpu_episodes, 0)
        module_cpu.evaluate_episodes(episodes, 0)
    assert set(rows) == {"learned", "rh", "cv", "static", "mpf"} and source.device.type == CUDA.type
    module._finish_evaluation()
    module_cpu._finish_evaluation()
    table, ref_table = module.scene_table, module_cpu.scene_table
    assert len(table["mpf/ade"]) == int(episodes.mask.sum())
    for key in ("t", "agent", "step"):  # the same scenes in the same order
        assert (table[key] == ref_table[key]).all(), key
    for key in ("cv/ade", "cv/fde", "cv/min_ade"):  # the deterministic row: the CPU's values
        torch.testing.assert_close(torch.as_tensor(table[key]), torch.as_tensor(ref_table[key]), rtol=1e-4, atol=1e-4, msg=key)
    for row in rows:
        assert (table[f"{row}/min_ade"] <= table[f"{row}/ade"] + 1e-5).all(), row


def test_fused_fine_tuning_step_on_cuda_matches_the_cpu():
    """With a deterministic loss (the learned model without augmentation noise, Gamma the exact
    likelihood: no sampled value enters it), the CUDA loss and gradients are the CPU ones."""
    torch.manual_seed(0)
    p = {"learned": Trajectron(training=TrainingConfig(augment=False)), "rh": RHPredictor()}
    module = MPFModule(learned=p["learned"], rh=p["rh"], fuser=Fuser(ExactLikelihood(), num_predictors=2), finetune={"train_mode": "fused"},
                       optimizer=functools.partial(torch.optim.Adam, lr=1e-3)).train()
    module_cpu = copy.deepcopy(module)
    module.to(CUDA)
    episodes = _episodes(B=3, W=5)
    loss = module.fused_loss(episodes.to(CUDA), log=False)["loss"]
    loss.backward()
    ref = module_cpu.fused_loss(episodes, log=False)["loss"]
    ref.backward()
    assert loss.device.type == CUDA.type and torch.isfinite(loss)
    torch.testing.assert_close(loss.detach().cpu(), ref.detach(), rtol=1e-3, atol=1e-3)
    grads = {n: q.grad for n, q in module.named_parameters() if q.requires_grad}
    ref_grads = {n: q.grad for n, q in module_cpu.named_parameters() if q.requires_grad}
    assert grads and grads.keys() == ref_grads.keys()
    for name, g in grads.items():
        assert g is not None and torch.isfinite(g).all(), name
        r = ref_grads[name]
        err = float((g.cpu().double() - r.double()).norm())
        assert err <= 1e-2 * float(r.double().norm()) + 1e-5, (name, err, float(r.norm()))
    assert sum(float(g.abs().sum()) for g in ref_grads.values()) > 0


def test_bf16_autocast_on_cuda():
    """bf16 on CUDA: float32 outputs, close to the float32 model on the CPU with the same weights
    (the deterministic most-likely trajectories), but not equal to them (bf16 ran)."""
    torch.manual_seed(0)
    ref = Trajectron().eval()
    model = Trajectron(autocast="bf16").eval()
    model.load_state_dict(ref.state_dict())
    model.to(CUDA)
    batch = make_synthetic_batch(64, seed=1)
    with torch.no_grad():
        pred = model.sample(batch.to(CUDA), 20, generator=torch.Generator(CUDA).manual_seed(0))
        assert pred.positions.dtype == torch.float32 and torch.isfinite(pred.positions).all()
        a = ref.sample(batch, 1, mode="most_likely", gmm_mode=True).positions
        b = model.sample(batch.to(CUDA), 1, mode="most_likely", gmm_mode=True).positions
    assert b.dtype == torch.float32 and b.device.type == CUDA.type
    diff = (a - b.cpu()).norm(dim=-1)
    assert 0 < diff.max() < 0.5 and diff.mean() < 0.1
