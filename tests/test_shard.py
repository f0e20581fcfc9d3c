"""Training across processes equals one process: :class:`models.shard.BatchShard`.

The W processes of a data-parallel run each see every W-th sample of the global batch; DDP
applies the average of their gradients. Here the processes are simulated in one process (the
shards' ``all_sum`` returns the sum of every shard's statistics, recorded in a first pass), so
the average of the shards' gradients can be compared with the one-process gradient of the whole
batch in the training mode (history noise, dropout, clipped logits). The real two-process run
(gloo, through train.py) is in tests/test_distributed.py (slow)."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from models.shard import BatchShard
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)
B = 8


def _model(**kw) -> Trajectron:
    torch.manual_seed(0)
    return Trajectron.from_flat(**{**SMALL, **kw}).train()


def _batch():
    batch = make_synthetic_batch(B, seed=3)
    fut_mask = batch.fut_mask.clone()
    fut_mask[0] = False  # no observed future: left out of the likelihood's mean (both shards' counts differ)
    fut_mask[2, 5:] = False
    fut_mask[5, 3:] = False
    return dataclasses.replace(batch, fut_mask=fut_mask)


def _gen(seed: int = 11) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _loss_and_grads(model, batch, step, shard):
    model.zero_grad()
    out = model.loss(batch, step, shard)
    out["loss"].backward()
    return out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _sharded(model, batch, step, world, global_stats=True, seed=11):
    """Each shard's loss outputs and the average of the shards' gradients (DDP's update)."""
    recorded: dict[int, torch.Tensor] = {}

    def all_sum(rank, final):
        def fn(t):
            if not final:
                recorded[rank] = t.clone()
                return t
            return sum(recorded.values()) if global_stats else t
        return fn

    rows = [torch.arange(r, B, world) for r in range(world)]
    with torch.no_grad():  # first pass: every shard's statistics
        for r in range(world):
            model.loss(batch.index(rows[r]), step, BatchShard(r, world, all_sum(r, False), _gen(seed)))
    outs, grads = [], []
    for r in range(world):
        out, g = _loss_and_grads(model, batch.index(rows[r]), step, BatchShard(r, world, all_sum(r, True), _gen(seed)))
        outs.append(out)
        grads.append(g)
    mean = {n: sum(g[n] for g in grads) / world for n in grads[0]}
    return outs, mean


@pytest.mark.parametrize("world", [2, 4])
@pytest.mark.parametrize("kl_min", [0.0, 1e6])  # the KL above its floor (gradient) and below it (constant)
def test_shards_of_the_global_batch_give_the_one_process_loss_and_gradient(world, kl_min):
    model, batch, step = _model(kl_min=kl_min), _batch(), 300
    one, grad_one = _loss_and_grads(model, batch, step, BatchShard(generator=_gen()))
    outs, grad_mean = _sharded(model, batch, step, world)
    for out in outs:  # every process reports the global batch's values
        for key in ("loss", "nll", "kl", "kl_raw", "mi"):
            torch.testing.assert_close(out[key], one[key], rtol=1e-5, atol=1e-6, msg=key)
    assert set(grad_mean) == set(grad_one)
    for name in grad_one:
        torch.testing.assert_close(grad_mean[name], grad_one[name], rtol=1e-4, atol=1e-6, msg=name)


def test_without_the_global_statistics_the_average_gradient_is_not_the_one_process_gradient():
    """The statistics matter: each shard using its own (the behaviour without all_sum) moves
    the average gradient away from the one-process gradient, well above the tolerance above."""
    model, batch, step = _model(), _batch(), 300
    _, grad_one = _loss_and_grads(model, batch, step, BatchShard(generator=_gen()))
    _, grad_mean = _sharded(model, batch, step, 2, global_stats=False)
    worst = max(float(((grad_mean[n] - grad_one[n]).abs() / (grad_one[n].abs() + 1e-3)).max()) for n in grad_one)
    assert worst > 1e-2


def test_the_training_noise_of_a_row_does_not_depend_on_the_number_of_processes():
    """``randn`` and ``dropout`` of shard r are rows r, r + W, ... of the one-process draws."""
    like = torch.zeros(())
    one = BatchShard(generator=_gen(5)).randn((B, 3, 4), like)
    x = torch.ones(B, 64)
    drop_one = BatchShard(generator=_gen(6)).dropout(x, 0.25)
    assert set(drop_one.unique().tolist()) == {0.0, torch.tensor(1.0 / 0.75).item()}
    assert 0.15 < float((drop_one == 0).float().mean()) < 0.35
    for world in (2, 4):
        for r in range(world):
            shard = BatchShard(r, world, all_sum=lambda t: t, generator=_gen(5))
            torch.testing.assert_close(shard.randn((B // world, 3, 4), like), one[r::world], rtol=0, atol=0)
            shard = BatchShard(r, world, all_sum=lambda t: t, generator=_gen(6))
            torch.testing.assert_close(shard.dropout(x[: B // world], 0.25), drop_one[r::world], rtol=0, atol=0)


def test_a_shard_without_a_generator_leaves_the_one_process_training_unchanged():
    """No generator and one process: the loss is bit-identical to the loss without a shard
    (the global RNG draws the same noise)."""
    model, batch = _model(), _batch()
    torch.manual_seed(123)
    plain = model.loss(batch, 300)["loss"]
    torch.manual_seed(123)
    shard = model.loss(batch, 300, BatchShard())["loss"]
    assert torch.equal(plain, shard)


def test_bad_shards_are_errors():
    with pytest.raises(ValueError, match="rank 2 is not in"):
        BatchShard(2, 2, all_sum=lambda t: t)
    with pytest.raises(ValueError, match="need all_sum"):
        BatchShard(0, 2)
