"""No leakage at the source level: a sample's inputs at t are the same whether or not the
source saw (or how it saw) frames after t. The store-level test (tests/test_data_store.py)
feeds arrays straight into the store; these go through the sources' own processing."""
from __future__ import annotations

import types

import numpy as np
import pandas as pd
import torch

from mpf_train.data.datamodule import SampleDataset
from mpf_train.data.store import get_or_build
from tests.conftest import FakeSource, straight_lanes

INPUTS_ONLY = ("fut", "fut_mask")  # the targets may (must) differ


def _inputs_by_key(split, keys_of):
    samples = np.asarray(split["samples"])
    batch = SampleDataset(split).__getitems__(np.arange(len(samples)))
    return {k: i for i, k in enumerate(keys_of(split, samples))}, batch


def _assert_same_inputs(sa, sb, keys_of, t_max=None, at_least=20):
    ka, ba = _inputs_by_key(sa, keys_of)
    kb, bb = _inputs_by_key(sb, keys_of)
    common = [k for k in ka if k in kb and (t_max is None or k[-1] <= t_max)]
    assert len(common) >= at_least
    ia = torch.tensor([ka[k] for k in common])
    ib = torch.tensor([kb[k] for k in common])
    for name, va in ba.tensors():
        if name in INPUTS_ONLY or name in ("recording", "agent"):
            continue
        assert torch.equal(va[ia], getattr(bb, name)[ib]), name
    return common


def test_sumo_inputs_do_not_depend_on_later_simulation():
    """A longer simulation (same seed) gives every sample of the shorter one the same inputs:
    the recorder, its track splitting and its observation noise are causal."""
    from mpf_train.data.sumo import SumoSource

    def keys_of(split, samples):
        names = split.names["agents"]
        rec = np.asarray(split["rec"])
        return [(names[int(rec[r, 2]) + int(a)], int(t)) for r, a, t in samples]

    import tempfile

    with tempfile.TemporaryDirectory() as d:
        short = get_or_build(SumoSource(network="cologne1", duration=90.0, splits={"train": [0.0, 90.0]}, seed=7), d).split("train")
        long = get_or_build(SumoSource(network="cologne1", duration=150.0, splits={"train": [0.0, 150.0]}, seed=7), d).split("train")
        common = _assert_same_inputs(short, long, keys_of)
        assert len(common) == short.num_samples  # every sample of the short run is one of the long run


# ---------------------------------------------------------------------------- trajdata
def _nusc_style_scene(perturb_after: int | None, seed: int = 0):
    """A fake trajdata scene + dataset whose velocity columns are made as trajdata's nuScenes
    loader makes them: differences of positions, the first frame's from the next frame.
    Frames after ``perturb_after`` get random position changes (velocities recomputed)."""
    dt, T = 0.5, 24
    rows = []
    g = np.random.default_rng(seed)
    tracks = {  # name: (first frame, last frame, x0, y, speed)
        "car0": (0, T - 1, 5.0, 0.0, 10.0),
        "car1": (6, T - 1, 30.0, 3.5, 8.0),  # enters at frame 6, next to car0
        "car2": (3, 15, 0.0, 3.5, 9.0),
    }
    for name, (f0, f1, x0, y, v) in tracks.items():
        f = np.arange(f0, f1 + 1)
        x = x0 + v * dt * (f - f0)
        yy = np.full(len(f), y)
        if perturb_after is not None:
            late = f > perturb_after
            x = x + np.where(late, g.normal(0, 1.0, len(f)), 0.0)
            yy = yy + np.where(late, g.normal(0, 0.3, len(f)), 0.0)
        px = np.concatenate([[2 * x[0] - x[1]], x])  # trajdata: prepend p0 - (p1 - p0)
        py = np.concatenate([[2 * yy[0] - yy[1]], yy])
        vx, vy = np.diff(px) / dt, np.diff(py) / dt
        for k in range(len(f)):
            rows.append((name, int(f[k]), x[k], yy[k], vx[k], vy[k], 0.0))
    df = pd.DataFrame(rows, columns=["agent_id", "scene_ts", "x", "y", "vx", "vy", "heading"]).set_index(["agent_id", "scene_ts"])
    agents = [types.SimpleNamespace(name=n, type=types.SimpleNamespace(name="VEHICLE"),
                                    extent=types.SimpleNamespace(length=4.5, width=1.8)) for n in tracks]
    scene = types.SimpleNamespace(agents=agents, length_timesteps=T, env_name="nusc_mini", name="scene-0001", location="straight",
                                  env_metadata=types.SimpleNamespace(dt=dt))
    dataset = types.SimpleNamespace(cache_path=None, cache_class=lambda path, sc, aug: types.SimpleNamespace(scene_data_df=df))
    return dataset, scene


def test_trajdata_first_frame_speeds_do_not_leak_the_next_frame(tmp_path):
    """trajdata's nuScenes / Lyft velocities at a track's first frame are forward differences:
    a neighbour entering at t must not carry frame t + 1 into the inputs at t."""
    from mpf_train.data.trajdata_source import TrajdataSource

    src = TrajdataSource.__new__(TrajdataSource)  # _scene_recording needs no trajdata import
    src.dt, src.default_extent = 0.5, (4.5, 1.9)
    t_star = 6
    recs = []
    for perturb in (None, t_star):
        rec = src._scene_recording(*_nusc_style_scene(perturb))
        rec.map_name = "straight"
        recs.append(rec)
    assert recs[0].counts["track_start_speeds_unknown"] == 3
    sa = get_or_build(FakeSource({"train": [recs[0]]}, straight_lanes(), tag="td-a"), tmp_path / "a").split("train")
    sb = get_or_build(FakeSource({"train": [recs[1]]}, straight_lanes(), tag="td-b"), tmp_path / "b").split("train")

    def keys_of(split, samples):
        names = split.names["agents"]
        return [(names[int(a)], int(t)) for _, a, t in samples]

    common = _assert_same_inputs(sa, sb, keys_of, t_max=t_star, at_least=9)
    assert ("car0", t_star) in common
    # car1 enters at t_star beside car0: a neighbour whose first frame (velocity unknown) is masked
    b = SampleDataset(sa).__getitems__([dict((k, i) for i, k in enumerate(keys_of(sa, np.asarray(sa["samples"]))))[("car0", t_star)]])
    assert b.neigh_mask[0].sum() == 2 and not b.neigh_hist_mask[0, :, -1].all()
