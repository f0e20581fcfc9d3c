"""The README's results block (mpf_train.readme_results) and the training progress bar."""
from __future__ import annotations

import json

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from mpf_train import readme_results as rr
from mpf_train.callbacks import StepsProgressBar


def _results(mpf_ade: float, mdb_mpf: float) -> dict:
    rows = ["learned", "rh", "static", "mpf"]
    stat = {"mean": 1.0, "mean_ci": 0.1, "cvar": 2.0, "cvar_ci": 0.2, "n": 10}
    table = {r: {m: dict(stat) for m in ("ade", "fde", "min_ade", "min_fde")} for r in rows}
    table["mpf"]["ade"]["mean"] = mpf_ade
    return {"rows": rows, "table": table, "num_scenes": 10, "num_episodes": 2, "interval": "test", "belief": {}, "cvar_alpha": 0.1,
            "paired": {"mpf_minus_static_mdb_all": {"difference": -0.5, "ci_low": -0.7, "ci_high": -0.2, "num_bootstrap": 10}},
            "mdb": {"paper": {"learned": 3.0, "rh": 2.0, "mpf": mdb_mpf}, "all": {r: 4.0 for r in rows} | {"mpf": mdb_mpf + 1}}}


def _run(tmp_path, name, mpf_ade, mdb):
    run = tmp_path / name
    (run / "chosen").mkdir(parents=True)
    (run / "results.json").write_text(json.dumps(_results(mpf_ade, mdb)))
    (run / "chosen" / "results.json").write_text(json.dumps(_results(mpf_ade - 0.1, mdb - 1)))
    setting = {"update": "likelihood", "eta": 1.0, "gamma": 0.1, "scale": 4.0}
    (run / "fuser_selection.json").write_text(json.dumps({"split": "val", "criterion": "c", "setting": setting,
                                                           "table": [{**setting, "mdb_all": 4.5, "mdb_paper": 3.0}]}))
    return run


def test_spread_of_the_seed_runs_against_numpy(tmp_path):
    ades = [2.1, 2.4, 2.2]
    runs = []
    for i, a in enumerate(ades):
        r = rr.load_run(_run(tmp_path, f"s{i}", a, 5.0 + i))
        r["seed"] = i
        runs.append(r)
    s = rr.spread(ades)
    assert s["std"] == pytest.approx(np.std(ades, ddof=1)) and s["mean"] == pytest.approx(np.mean(ades))
    assert (s["min"], s["max"]) == (2.1, 2.4)
    text = rr.spread_markdown(runs)
    line = next(row for row in text.splitlines() if row.startswith("| MPF mean ADE (m) | paper"))
    assert "2.100 | 2.400 | 2.200" in line and f"{np.mean(ades):.3f} ± {np.std(ades, ddof=1):.3f}" in line and "2.100 to 2.400" in line
    chosen = next(row for row in text.splitlines() if row.startswith("| MPF mean ADE (m) | chosen"))
    assert "2.000 | 2.300 | 2.100" in chosen


def test_the_block_replaces_only_what_is_between_the_markers(tmp_path):
    main = rr.load_run(_run(tmp_path, "main", 2.0, 5.0))
    block = rr.results_block(main, [], context="made by a test")
    readme = f"# Title\n\nbefore\n\n{rr.BEGIN}\nold numbers\n{rr.END}\n\nafter\n"
    once = rr.replace_block(readme, block)
    assert once.startswith("# Title\n\nbefore\n\n" + rr.BEGIN) and once.endswith(rr.END + "\n\nafter\n")
    assert "old numbers" not in once and "made by a test" in once and "likelihood update, eta 1" in once
    assert "Table 1, test split, the fuser settings chosen on val" in once
    assert rr.replace_block(once, block) == once  # idempotent
    with pytest.raises(ValueError, match="exactly one"):
        rr.replace_block("no markers", block)
    with pytest.raises(FileNotFoundError, match="pipeline run folder"):
        rr.load_run(tmp_path / "absent")


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Linear(1, 1)

    def training_step(self, batch, _):
        return self.w(batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


@pytest.mark.parametrize("max_steps, accumulate, expected", [(3, 1, [3]), (7, 1, [5, 2]), (-1, 1, [5, 5]), (2, 2, [4])])
def test_the_progress_bar_total_is_the_batches_that_will_run(tmp_path, max_steps, accumulate, expected):
    """10 samples in batches of 2: 5 batches per epoch; the bar's total per epoch counts the
    steps left (Lightning's own bar showed 5 for a 3-step run)."""
    totals = []

    class Record(L.Callback):
        def on_train_epoch_start(self, trainer, *_):
            bar = next(c for c in trainer.callbacks if isinstance(c, StepsProgressBar))
            totals.append(bar.total_train_batches)

    loader = DataLoader(TensorDataset(torch.ones(10, 1)), batch_size=2)
    trainer = L.Trainer(max_steps=max_steps, max_epochs=2, accumulate_grad_batches=accumulate, logger=False,
                        enable_checkpointing=False, enable_model_summary=False, default_root_dir=tmp_path,
                        callbacks=[StepsProgressBar(), Record()])
    trainer.fit(_Tiny(), loader)
    assert totals == expected


def test_the_main_jobs_schedule_decays_to_eta_min_at_max_steps_and_needs_max_steps():
    """experiment=train_learned: Adam at 3e-3 decayed by a cosine over trainer.max_steps to
    3e-5 (the main job's training budget); without max_steps the cosine is refused."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    with initialize_config_dir(config_dir=str(root / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=train_learned", "trainer.max_steps=20", f"paths.root_dir={root}", "paths.output_dir=."])
        unset = compose("train", overrides=["experiment=train_learned", "trainer.max_steps=-1", f"paths.root_dir={root}", "paths.output_dir=."])
    module = instantiate(cfg.model)
    opt = module.configure_optimizers()
    optimizer, scheduler = opt["optimizer"], opt["lr_scheduler"]["scheduler"]
    lrs = []
    for _ in range(20):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == pytest.approx(3e-3) and optimizer.param_groups[0]["lr"] == pytest.approx(3e-5)
    half = 3e-5 + (3e-3 - 3e-5) * 0.5 * (1 + np.cos(np.pi * 10 / 20))
    assert lrs[10] == pytest.approx(half, rel=1e-6) and all(a > b for a, b in zip(lrs, lrs[1:]))
    with pytest.raises(ValueError, match="trainer.max_steps"):
        instantiate(unset.model).configure_optimizers()
