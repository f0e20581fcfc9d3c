import math

import pytest
import torch

from models.batch import Prediction
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.metrics import ADE, FDE, MinADE, MinFDE, displacement_errors


def _case():
    """Two agents, N = 2 samples, T = 3; agent 1's last future step is unobserved."""
    batch = make_synthetic_batch(2, horizon=3)
    batch.fut[..., :2] = 0.0
    batch.fut_mask[1, 2] = False
    batch.fut[1, 2, :2] = float("nan")
    pos = torch.zeros(2, 2, 3, 2)
    pos[0, 0, :, 0] = torch.tensor([1.0, 2.0, 3.0])  # errors 1, 2, 3
    pos[0, 1, :, 1] = torch.tensor([0.0, 0.0, 4.0])  # errors 0, 0, 4
    pos[1, 0] = torch.tensor([[3.0, 4.0], [3.0, 4.0], [100.0, 0.0]])  # errors 5, 5, (masked)
    pos[1, 1, :, 0] = torch.tensor([1.0, 1.0, 50.0])  # errors 1, 1, (masked)
    return Prediction(pos, torch.zeros(2, 2, 3)), batch


def test_displacement_errors_hand_computed():
    pred, batch = _case()
    e = displacement_errors(pred, batch)
    torch.testing.assert_close(e["ade"], torch.tensor([(2.0 + 4.0 / 3) / 2, (5.0 + 1.0) / 2]))
    torch.testing.assert_close(e["min_ade"], torch.tensor([4.0 / 3, 1.0]))
    torch.testing.assert_close(e["fde"], torch.tensor([3.5, 3.0]))
    torch.testing.assert_close(e["min_fde"], torch.tensor([3.0, 1.0]))
    assert e["valid"].all()


def test_metric_classes_average_over_agents_and_skip_unobserved():
    pred, batch = _case()
    expected = {ADE: (5 / 3 + 3.0) / 2, FDE: (3.5 + 3.0) / 2, MinADE: (4 / 3 + 1.0) / 2, MinFDE: (3.0 + 1.0) / 2}
    for cls, value in expected.items():
        m = cls()
        m.update(pred, batch)
        assert m.compute().item() == pytest.approx(value)
        # a second update with an agent without any observed step changes nothing
        batch2 = batch.index(slice(0, 1))
        batch2.fut_mask = torch.zeros_like(batch2.fut_mask)
        m.update(Prediction(pred.positions[:1], pred.headings[:1]), batch2)
        assert m.compute().item() == pytest.approx(value)
        assert m.count.item() == 2
    # states are sums reduced by "sum": two half-batches equal one batch
    a, b = ADE(), ADE()
    a.update(Prediction(pred.positions[:1], pred.headings[:1]), batch.index(slice(0, 1)))
    b.update(Prediction(pred.positions[1:], pred.headings[1:]), batch.index(slice(1, 2)))
    assert a._reductions["sum"] is not None and ADE()._defaults.keys() == {"sum", "count"}
    assert ((a.sum + b.sum) / (a.count + b.count)).item() == pytest.approx(expected[ADE])


def test_unobserved_agent_gives_nan_per_sample_errors():
    pred, batch = _case()
    batch.fut_mask[0] = False
    e = displacement_errors(pred, batch)
    assert not e["valid"][0] and e["valid"][1]
    assert math.isnan(e["ade"][0]) and math.isnan(e["min_fde"][0])
