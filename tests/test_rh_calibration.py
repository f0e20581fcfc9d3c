"""Maximum-likelihood calibration of the RH predictor's Boltzmann distribution."""
from __future__ import annotations

import pytest
import torch

from models.rh_calibration import calibrate, closest_branch
from models.rh_predictor import RHPredictor
from mpf_train.data.synthetic import make_synthetic_batch


def test_closest_branch_and_calibration_lowers_the_nll():
    b = make_synthetic_batch(16, seed=2)
    model = RHPredictor(temperature=0.05, importance_weight=0.0)
    with torch.no_grad():
        dist = model.branch_distribution(b)
    target, has = closest_branch(dist.trajectories[..., :2], dist.valid, b)
    err = (dist.trajectories[..., :2] - b.fut[:, None, :, :2]).norm(dim=-1).mean(-1).masked_fill(~dist.valid, 1e9)
    assert torch.equal(target, err.argmin(-1)) and has.all()
    out = calibrate(model, b, importance=True, scales=True, max_iter=30)
    assert out["loss_after"] < out["loss_before"]
    assert torch.isclose(model.zeta, torch.tensor(out["temperature"]), rtol=1e-5)
    assert torch.isclose(model.importance_weight, torch.tensor(out["importance_weight"]))
    # the fitted model's own NLL of the closest branch (in evaluation mode: the exact reward the
    # calibration uses) is the reported one
    model.eval()
    with torch.no_grad():
        dist = model.branch_distribution(b)
    nll = -dist.log_probs.gather(1, target[:, None]).mean()
    assert abs(float(nll) - out["loss_after"]) < 1e-3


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
    shipped defaults of the Boltzmann distribution and the density."""
    import json
    import re
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[1]
    text = (root / "configs/predictor/rh.yaml").read_text()
    cfg = yaml.safe_load(text)
    cited = sorted(set(re.findall(r"docs/calibration/[\w.-]+\.json", text)))
    assert {"docs/calibration/rh_boltzmann.json", "docs/calibration/rh_density_sigma.json",
            "docs/calibration/rh_branch_prior.json"} <= set(cited)
    boltzmann = json.loads((root / "docs/calibration/rh_boltzmann.json").read_text())
    assert cfg["importance_weight"] == pytest.approx(boltzmann["fit"]["importance_weight"], abs=5e-3)
    prior = json.loads((root / "docs/calibration/rh_branch_prior.json").read_text())
    density = json.loads((root / "docs/calibration/rh_density_sigma.json").read_text())
    assert prior["split"] == "train" and prior["fit"]["objective"] == "metrics"
    assert cfg["temperature"] == pytest.approx(prior["fit"]["temperature"], abs=5e-3)
    assert cfg["branch_prior"] == "fitted" and cfg["importance_weight"] == prior["fit"]["importance_weight"]
    from models.branch_prior import FITTED

    assert FITTED == prior["fit"]["branch_prior"]
    for record in (prior, density):  # the tree they were fitted with is the shipped one
        for key, value in record["settings"].items():
            assert cfg[key] == value, key
        model = record["model"]
        assert model["lane_accels"] == sorted(cfg["lane_accels"]) and model["lane_changes"] == sorted(cfg["lane_changes"])
        assert model["num_lane_hypotheses"] == cfg["num_lane_hypotheses"] and model["num_stages"] == cfg["num_stages"]
        assert model["max_children"] == [cfg["max_children"]] * cfg["num_stages"]
        assert model["branch_prior"] == cfg["branch_prior"]
    # the density was fitted under the shipped Boltzmann distribution
    assert density["start"]["temperature"] == pytest.approx(cfg["temperature"], abs=1e-4)
    for key in ("stage_weights", "accel_interactions", "bias"):
        assert torch.allclose(torch.tensor(density["start"]["branch_prior"][key]), torch.tensor(FITTED[key]), atol=1e-5), key
    for key in ("density_sigma", "density_sigma_rate"):
        assert cfg[key] == pytest.approx(density["fit"][key], abs=5e-3), key


def test_density_sigma_fit_is_the_likelihood_maximum():
    import math

    from models.rh_calibration import fit_density_sigma
    from models.rh_predictor import RHPredictor
    from mpf_train.data.synthetic import make_synthetic_batch

    batch = make_synthetic_batch(32, num_neighbors=2, seed=4)
    g = torch.Generator().manual_seed(0)
    batch.fut[..., :2] += 0.3 * torch.randn(batch.fut[..., :2].shape, generator=g)
    model = RHPredictor(density_sigma=1.5)
    fit = fit_density_sigma(model, batch, steps=2)
    assert fit["log_lik_after"] > fit["log_lik_before"]
    assert float(model.density_sigma) == pytest.approx(fit["density_sigma"])

    rate = fit["density_sigma_rate"]

    def mean_ll(sigma):
        m = RHPredictor(density_sigma=sigma, density_sigma_rate=rate)
        with torch.no_grad():
            return float(m.log_prob(batch, batch.fut[:, :2]).mean())

    best = mean_ll(fit["density_sigma"])
    assert best == pytest.approx(fit["log_lik_after"], abs=1e-4)
    assert best > mean_ll(fit["density_sigma"] * 1.1) and best > mean_ll(fit["density_sigma"] / 1.1)
    assert not math.isnan(best)
