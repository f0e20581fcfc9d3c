"""The same code on CUDA (skipped without a CUDA device; `benchmarks/gpu_check.sh` runs them;
``MPF_TEST_DEVICE=cpu`` runs them on the CPU instead, to check the tests themselves):
densities equal the CPU ones, MPF and the evaluation step run on the GPU, a fine-tuning step
gives finite gradients, bf16 autocast works."""
from __future__ import annotations

import functools
import os

import pytest
import torch

from models.constant_velocity import ConstantVelocity
from models.fusion import MPF, Fuser
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.module import MPFModule
from tests.test_fusion import _episodes

CUDA = torch.device(os.environ.get("MPF_TEST_DEVICE", "cuda"))  # MPF_TEST_DEVICE=cpu: a dry run of these tests
pytestmark = pytest.mark.skipif(CUDA.type == "cuda" and not torch.cuda.is_available(), reason="no CUDA device")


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
    episodes = _episodes(B=4, W=6).to(CUDA)
    mpf = MPF({"learned": p["learned"], "rh": p["rh"]}, Fuser(), num_samples=20).to(CUDA)
    with torch.no_grad():
        out = mpf(episodes, torch.Generator(CUDA).manual_seed(0))
    belief = out.belief[episodes.mask]
    assert belief.device.type == CUDA.type and torch.isfinite(out.prediction.positions).all()
    torch.testing.assert_close(belief.sum(-1), torch.ones_like(belief[:, 0]))
    module = MPFModule(learned=p["learned"], rh=p["rh"], cv=p["cv"], fuser=Fuser(num_predictors=2)).to(CUDA).eval()
    with torch.no_grad():
        rows, source = module.evaluate_episodes(episodes, 0)
    assert set(rows) == {"learned", "rh", "cv", "static", "mpf"} and source.device.type == CUDA.type
    module._finish_evaluation()
    assert len(module.scene_table["mpf/ade"]) == int(episodes.mask.sum())


def test_fused_fine_tuning_step_on_cuda_has_finite_gradients():
    p = _predictors()
    module = MPFModule(learned=p["learned"], rh=p["rh"], fuser=Fuser(num_predictors=2), train_mode="fused",
                       optimizer=functools.partial(torch.optim.Adam, lr=1e-3)).to(CUDA).train()
    loss = module.fused_loss(_episodes(B=3, W=5).to(CUDA), log=False)["loss"]
    loss.backward()
    grads = [q.grad for q in module.parameters() if q.requires_grad]
    assert torch.isfinite(loss) and grads and all(g is not None and torch.isfinite(g).all() for g in grads)


def test_bf16_autocast_on_cuda():
    model = Trajectron(autocast="bf16").to(CUDA).eval()
    pred = model.sample(make_synthetic_batch(64, seed=1).to(CUDA), 20, generator=torch.Generator(CUDA).manual_seed(0))
    assert pred.positions.dtype == torch.float32 and torch.isfinite(pred.positions).all()
