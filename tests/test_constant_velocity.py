import math

import torch

from models.constant_velocity import ConstantVelocity
from mpf_train.data.synthetic import make_synthetic_batch


def test_straight_line_is_extrapolated_exactly():
    batch = make_synthetic_batch(3, curvature=0.0, speed=torch.tensor([4.0, 8.0, 12.0]), horizon=5)
    pred = ConstantVelocity().sample(batch, 20)
    assert pred.positions.shape == (3, 20, 5, 2) and pred.headings.shape == (3, 20, 5)
    assert pred.log_weights is None
    expected = batch.fut[:, None, :, :2].expand(3, 20, 5, 2)
    torch.testing.assert_close(pred.positions, expected, atol=1e-4, rtol=0)
    assert (pred.headings.abs() < 1e-5).all()
    assert (pred.positions == pred.positions[:, :1]).all()  # N identical copies


def test_uses_backward_difference_velocity_and_heading_rules():
    batch = make_synthetic_batch(2, horizon=3)
    batch.hist[0, -1, 2:4] = torch.tensor([0.0, 2.0])  # moving left
    batch.hist[1, -1, 2:4] = torch.tensor([0.1, 0.1])  # stopped: keep the current heading
    batch.hist[1, -1, 6:8] = torch.tensor([math.sin(0.4), math.cos(0.4)])
    pred = ConstantVelocity(stop_speed=0.5).sample(batch, 4)
    torch.testing.assert_close(pred.positions[0, 0, :, 1], torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(pred.positions[0, 0, :, 0], torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(pred.headings[0], torch.full((4, 3), math.pi / 2))
    torch.testing.assert_close(pred.headings[1], torch.full((4, 3), 0.4))


def test_episode_batch_shape():
    batch = make_synthetic_batch(6).reshape(2, 3)
    pred = ConstantVelocity().sample(batch, 5)
    assert pred.positions.shape == (2, 3, 5, 8, 2) and pred.headings.shape == (2, 3, 5, 8)
    assert len(list(ConstantVelocity().parameters())) == 0
