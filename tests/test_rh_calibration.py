"""Maximum-likelihood calibration of the RH predictor's Boltzmann distribution."""
from __future__ import annotations

import pytest
import torch

from models.rh_calibration import calibrate, closest_branch
from models.rh_config import BoltzmannConfig, DensityConfig
from models.rh_predictor import RHPredictor
from mpf_train.data.synthetic import make_synthetic_batch


def test_closest_branch_and_calibration_lowers_the_nll():
    b = make_synthetic_batch(16, seed=2)
    model = RHPredictor(boltzmann=BoltzmannConfig(temperature=0.05, importance_weight=0.0))
    with torch.no_grad():
        dist = model.branch_distribution(b)
    target, has = closest_branch(dist.trajectories[..., :2], dist.valid, b)
    err = (dist.trajectories[..., :2] - b.fut[:, None, :, :2]).norm(dim=-1).mean(-1).masked_fill(~dist.valid, 1e9)
    assert torch.equal(target, err.argmin(-1)) and has.all()
    out = calibrate(model, b, importance=True, scales=True, max_iter=30)
    # 3.85 -> 2.33 on this batch under every MKL branch (the objective wants the sharpest
    # distribution: the temperature ends on its lower bound)
    assert out["loss_after"] < out["loss_before"] - 1.0
    assert torch.isclose(model.zeta, torch.tensor(out["temperature"]), rtol=1e-5)
    assert torch.isclose(model.importance_weight, torch.tensor(out["importance_weight"]))
    # the fitted model's own NLL of the closest branch (in evaluation mode: the exact reward the
    # calibration uses) is the reported one
    model.eval()
    with torch.no_grad():
        dist = model.branch_distribution(b)
    nll = -dist.log_probs.gather(1, target[:, None]).mean()
    assert abs(float(nll) - out["loss_after"]) < 1e-3


_CALIBRATE_SCRIPT = """
import json, torch
from models.rh_calibration import calibrate
from models.rh_config import BoltzmannConfig
from models.rh_predictor import RHPredictor
from mpf_train.data.synthetic import make_synthetic_batch
model = RHPredictor(boltzmann=BoltzmannConfig(temperature=0.05, importance_weight=0.0))
print(json.dumps(calibrate(model, make_synthetic_batch(16, seed=2), importance=True, scales=True, max_iter=30)))
"""


def test_calibration_is_finite_in_range_and_agrees_under_every_mkl_branch():
    """The fit above went NaN after ~10 L-BFGS iterations under MKL_CBWR=SSE4_2 / AVX / AVX2 (and
    on AVX2-only processors): the temperature ran to 0 and the rule scales to inf. Under every
    MKL code path the fit is finite, inside BOUNDS, and reaches the same loss (to 1 %)."""
    import json
    import math
    import os
    import subprocess
    import sys
    from pathlib import Path

    from models.rh_calibration import BOUNDS

    root = Path(__file__).resolve().parents[1]
    branches = ["COMPATIBLE", "SSE4_2", "AVX", "AVX2", "AVX512"]
    procs = {br: subprocess.Popen([sys.executable, "-c", _CALIBRATE_SCRIPT], cwd=root, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  env={**os.environ, "MKL_CBWR": br, "PYTHONPATH": str(root)})
             for br in branches}
    fits = {}
    for br, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, (br, err[-2000:])
        fits[br] = json.loads(out.strip().splitlines()[-1])
    lo_z, hi_z = (math.exp(v) for v in BOUNDS["log_zeta"])
    lo_s, hi_s = (math.exp(v) for v in BOUNDS["log_scale"])
    losses = []
    for br, fit in fits.items():
        assert all(math.isfinite(v) for v in fit.values() if isinstance(v, float)), (br, fit)
        assert lo_z * (1 - 1e-5) <= fit["temperature"] <= hi_z * (1 + 1e-5), (br, fit)
        assert BOUNDS["importance_weight"][0] * (1 - 1e-5) <= fit["importance_weight"] <= BOUNDS["importance_weight"][1]
        for key in (k for k in fit if k.startswith("scale_")):
            assert lo_s * (1 - 1e-5) <= fit[key] <= hi_s * (1 + 1e-5), (br, key, fit[key])
        assert fit["loss_after"] < fit["loss_before"] - 1.0, (br, fit)
        losses.append(fit["loss_after"])
    assert max(losses) - min(losses) < 0.01 * min(losses), fits


def test_a_non_finite_step_is_rejected_and_the_best_finite_point_kept():
    """A loss that is NaN beyond x = 5 (its unconstrained minimum at x = 10 lies there): the
    guarded L-BFGS rejects every non-finite evaluation, restarts from the best finite point and
    ends finite, below the start, on the finite side; plain L-BFGS ends on NaN or crashes in
    its line search."""
    from models.rh_calibration import _minimise

    def loss_of(x):
        return torch.where(x < 5.0, (x - 10.0) ** 2, torch.full_like(x, float("nan"))).sum()

    x = torch.zeros(1, requires_grad=True)
    counts = _minimise([x], lambda: loss_of(x), max_iter=50)
    assert counts["restarts"] >= 1 and counts["iterations"] <= 50
    assert torch.isfinite(x).all() and float(x.detach()) < 5.0
    assert float(loss_of(x.detach())) < 100.0 - 50.0  # the start's loss is 100; 4.9.. gives ~26
    # unguarded, the same problem ends on a NaN point: the guard is what keeps it finite
    y = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS([y], max_iter=50, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = loss_of(y)
        loss.backward()
        return loss

    try:
        opt.step(closure)
    except IndexError:  # torch's strong-Wolfe zoom, on a NaN bracket
        return
    assert not torch.isfinite(loss_of(y.detach()))


def test_a_fit_that_starts_non_finite_is_a_clear_error():
    from models.rh_calibration import NonFiniteFitError, calibrate, fit_density_sigma

    b = make_synthetic_batch(4, seed=0)
    b.fut[0, :, :2] = float("inf")  # a corrupt ground truth: no finite likelihood anywhere
    b.fut_mask[0] = True
    with pytest.raises(NonFiniteFitError, match="loss at the starting point is"):
        fit_density_sigma(RHPredictor(), b, steps=2)


def test_calibration_command_line(tmp_path, capsys):
    import json

    from mpf_train.data.store import get_or_build
    from mpf_train.rh_calibrate import main
    from tests.conftest import FakeSource

    store = get_or_build(FakeSource(), tmp_path)
    record_path = tmp_path / "cal" / "record.json"
    argv = ["--store", str(store.path), "--samples", "48", "--importance", "--set", "num_lane_hypotheses=2",
            "--max-iter", "5", "--out", str(record_path)]
    returned = main(argv)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[0])
    assert out["temperature"] > 0 and 0.0 <= out["importance_weight"] <= 1.0
    # the record: values, loss, data, split, date and command, as written
    record = json.loads(record_path.read_text())
    assert record == returned and record["fit"] == out
    assert record["loss"]["before"] == out["loss_before"] and record["loss"]["after"] == out["loss_after"]
    assert record["fitted"] == ["temperature", "importance_weight"] and record["settings"] == {"num_lane_hypotheses": 2}
    assert record["store"] == store.path.name and record["split"] == "train" and record["samples"] == 48
    assert record["argv"] == argv and record["command"].startswith("python -m mpf_train.rh_calibrate --store ")
    import datetime

    assert datetime.datetime.fromisoformat(record["date"]).tzinfo is not None


def test_shipped_defaults_cite_their_calibration_record():
    """configs/predictor/rh.yaml cites docs/calibration/ records whose fitted values are the
    shipped defaults of the Boltzmann distribution and the density (the records name the settings
    by their flat names, :data:`models.rh_config.MOVED_KEYS`)."""
    import json
    import re
    from pathlib import Path

    import yaml

    from models.rh_config import MOVED_KEYS

    root = Path(__file__).resolve().parents[1]
    text = (root / "configs/predictor/rh.yaml").read_text()
    cfg = yaml.safe_load(text)

    def setting(name: str):
        """The config's value of a setting under its flat name (as the records name them)."""
        group, field = MOVED_KEYS[name].split(".")
        return cfg[group][field]

    cited = sorted(set(re.findall(r"docs/calibration/[\w.-]+\.json", text)))
    assert {"docs/calibration/rh_boltzmann.json", "docs/calibration/rh_density_sigma.json",
            "docs/calibration/rh_branch_prior.json"} <= set(cited)
    boltzmann = json.loads((root / "docs/calibration/rh_boltzmann.json").read_text())
    assert setting("importance_weight") == pytest.approx(boltzmann["fit"]["importance_weight"], abs=5e-3)
    prior = json.loads((root / "docs/calibration/rh_branch_prior.json").read_text())
    density = json.loads((root / "docs/calibration/rh_density_sigma.json").read_text())
    assert prior["split"] == "train" and prior["fit"]["objective"] == "metrics"
    assert setting("temperature") == pytest.approx(prior["fit"]["temperature"], abs=5e-3)
    assert setting("branch_prior") == "fitted" and setting("importance_weight") == prior["fit"]["importance_weight"]
    from models.branch_prior import FITTED

    assert FITTED == prior["fit"]["branch_prior"]
    for record in (prior, density):  # the tree they were fitted with is the shipped one
        for key, value in record["settings"].items():
            assert setting(key) == value, key
        model = record["model"]
        assert model["lane_accels"] == sorted(setting("lane_accels")) and model["lane_changes"] == sorted(setting("lane_changes"))
        assert model["num_lane_hypotheses"] == setting("num_lane_hypotheses") and model["num_stages"] == setting("num_stages")
        assert model["max_children"] == [setting("max_children")] * setting("num_stages")
        assert model["branch_prior"] == setting("branch_prior")
    # the density was fitted under the shipped Boltzmann distribution
    assert density["start"]["temperature"] == pytest.approx(setting("temperature"), abs=1e-4)
    for key in ("stage_weights", "accel_interactions", "bias"):
        assert torch.allclose(torch.tensor(density["start"]["branch_prior"][key]), torch.tensor(FITTED[key]), atol=1e-5), key
    for key in ("density_sigma", "density_sigma_rate"):
        assert setting(key) == pytest.approx(density["fit"][key], abs=5e-3), key


def test_density_sigma_fit_is_the_likelihood_maximum():
    import math

    from models.rh_calibration import fit_density_sigma
    from models.rh_predictor import RHPredictor
    from mpf_train.data.synthetic import make_synthetic_batch

    batch = make_synthetic_batch(32, num_neighbors=2, seed=4)
    g = torch.Generator().manual_seed(0)
    batch.fut[..., :2] += 0.3 * torch.randn(batch.fut[..., :2].shape, generator=g)
    model = RHPredictor(density=DensityConfig(sigma=1.5))
    fit = fit_density_sigma(model, batch, steps=2)
    assert fit["log_lik_after"] > fit["log_lik_before"]
    assert float(model.density_sigma) == pytest.approx(fit["density_sigma"])

    rate = fit["density_sigma_rate"]

    def mean_ll(sigma, training=False):  # the evaluated predictor's likelihood (eval mode: the hard reward)
        m = RHPredictor(density=DensityConfig(sigma=sigma, sigma_rate=rate)).train(training)
        with torch.no_grad():
            return float(m.log_prob(batch, batch.fut[:, :2]).mean())

    best = mean_ll(fit["density_sigma"])
    assert best == pytest.approx(fit["log_lik_after"], abs=1e-4)
    assert best > mean_ll(fit["density_sigma"] * 1.1) and best > mean_ll(fit["density_sigma"] / 1.1)
    assert not math.isnan(best)
    assert model.training  # the mode it was given back
    # the training-mode (smooth-reward) likelihood is another function: not the one fitted
    assert abs(mean_ll(fit["density_sigma"], training=True) - best) > 1e-3


def test_constant_velocity_density_fit_is_the_likelihood_maximum():
    """The fitted (std, rate) maximise the constant-velocity density's log-likelihood: the fit
    equals log_prob's mean at the fitted values, beats +-10 % in either, and recovers the spread
    of futures made as the extrapolation plus noise of a known std_k = 0.3 + 0.6 (k + 1) dt."""
    from models.constant_velocity import ConstantVelocity
    from models.rh_calibration import fit_constant_velocity_density
    from mpf_train.data.synthetic import make_synthetic_batch

    batch = make_synthetic_batch(2000, num_neighbors=1, seed=2)
    cv = ConstantVelocity()
    positions, _ = cv.extrapolate(batch)
    T = positions.shape[-2]
    lead = torch.arange(1, T + 1, dtype=torch.float32) * batch.dt
    noise = torch.randn(positions.shape, generator=torch.Generator().manual_seed(0)) * (0.3 + 0.6 * lead)[:, None]
    batch.fut[..., :2] = positions + noise
    batch.fut_mask[:] = True
    fit = fit_constant_velocity_density(cv, batch, steps=T)
    assert fit["density_std"] == pytest.approx(0.3, abs=0.05) and fit["density_std_rate"] == pytest.approx(0.6, abs=0.03)

    def mean_ll(std, rate):
        with torch.no_grad():
            return float(ConstantVelocity(density_std=std, density_std_rate=rate).log_prob(batch, batch.fut).mean())

    best = mean_ll(fit["density_std"], fit["density_std_rate"])
    assert best == pytest.approx(fit["log_lik_after"], abs=1e-3) and fit["log_lik_after"] > fit["log_lik_before"]
    for f in (1.1, 1 / 1.1):
        assert best > mean_ll(fit["density_std"] * f, fit["density_std_rate"])
        assert best > mean_ll(fit["density_std"], fit["density_std_rate"] * f)
