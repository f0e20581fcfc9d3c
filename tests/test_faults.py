"""Faults: a full disk, a corrupt checkpoint, a killed process (real SIGKILL, slow stage).
Each leaves the previous good files intact and gives an error naming the file, or nothing a
later run reads as valid."""
from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from models.constant_velocity import ConstantVelocity
from mpf_train import atomic
from mpf_train.atomic import atomic_path, write_json_atomic
from tests.conftest import FakeSource
from tests.test_distributed import TINY, _train_py

ROOT = Path(__file__).resolve().parents[1]


def _enospc(*_, **__):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_full_disk_keeps_the_previous_file_and_names_the_target(tmp_path):
    target = tmp_path / "results.json"
    write_json_atomic({"v": 1}, target)
    with pytest.raises(OSError, match=f"could not write {target}") as info:
        with atomic_path(target) as tmp:
            tmp.write_text('{"v": 2, "half')  # half a file reached the disk, then the disk filled
            _enospc()
    assert info.value.errno == errno.ENOSPC
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary file left


def test_files_are_fsynced_before_the_rename_that_publishes_them(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))) or real_fsync(fd))
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: events.append(("replace", str(b))) or real_replace(a, b))
    target = tmp_path / "table1.md"
    atomic.write_text_atomic("x", target)
    kinds = [e[0] for e in events]
    assert kinds == ["fsync", "replace", "fsync"]
    assert ".table1.tmp-" in events[0][1] and events[1][1] == str(target) and events[2][1] == str(tmp_path)


def _fails_for(predicate, real, code=errno.EACCES):
    def call(path, *args, **kwargs):
        if predicate(str(path)):
            raise OSError(code, os.strerror(code), str(path))
        return real(path, *args, **kwargs)
    return call


def test_a_file_that_cannot_be_opened_for_fsync_is_an_error_and_publishes_nothing(tmp_path, monkeypatch):
    """fsync_path never skips a file silently: a file it cannot open is an OSError naming it,
    and atomic_path then keeps the previous file (the new one was never fsynced)."""
    target = tmp_path / "results.json"
    write_json_atomic({"v": 1}, target)
    monkeypatch.setattr(atomic.os, "open", _fails_for(lambda p: ".results.tmp-" in p, os.open))
    with pytest.raises(OSError, match=r"could not open .*\.results\.tmp-.* to fsync it") as direct:
        tmp = tmp_path / f".results.tmp-{os.getpid()}.json"
        tmp.write_text("x")
        atomic.fsync_path(tmp)
    assert direct.value.errno == errno.EACCES
    tmp.unlink()
    with pytest.raises(OSError, match=f"could not write {target}.*the previous file, if any, is unchanged") as info:
        write_json_atomic({"v": 2}, target)
    assert info.value.errno == errno.EACCES
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_a_folder_that_cannot_be_opened_for_fsync_warns_where_folders_open(tmp_path, monkeypatch):
    """A folder os.open refuses: a RuntimeWarning naming it where the platform opens folders
    (O_DIRECTORY); silence only where it cannot (no O_DIRECTORY, e.g. Windows). The file is
    written either way."""
    import warnings

    monkeypatch.setattr(atomic.os, "open", _fails_for(lambda p: p == str(tmp_path), os.open))
    with pytest.warns(RuntimeWarning, match=rf"could not open the folder {re.escape(str(tmp_path))} to fsync it"):
        atomic.write_text_atomic("a", tmp_path / "a.txt")
    assert (tmp_path / "a.txt").read_text() == "a"
    monkeypatch.delattr(atomic.os, "O_DIRECTORY")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        atomic.write_text_atomic("b", tmp_path / "a.txt")
    assert (tmp_path / "a.txt").read_text() == "b"


def test_a_folder_fsync_failing_after_the_rename_says_the_new_file_is_in_place(tmp_path, monkeypatch):
    """The rename has happened when the folder's fsync fails: the error says that the new file
    is in place and its rename may not be durable (not that the previous file is unchanged)."""
    target = tmp_path / "results.json"
    write_json_atomic({"v": 1}, target)
    real_fsync = os.fsync

    def fsync(fd):
        if os.path.isdir(os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    with pytest.raises(OSError) as info:
        write_json_atomic({"v": 2}, target)
    message = str(info.value)
    assert info.value.errno == errno.EIO
    assert f"{target} is written and in place" in message and "may not survive a power loss" in message
    assert "unchanged" not in message
    assert json.loads(target.read_text()) == {"v": 2}  # what the message says
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_a_store_whose_folder_fsync_fails_after_the_rename_says_it_is_published(tmp_path, monkeypatch):
    import mpf_train.data.store as store_mod

    real_fsync = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}") == str(tmp_path):  # the folder the store is renamed into
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    with pytest.raises(OSError, match="the store .*fake.* is written and published, but the fsync of its folder failed") as info:
        store_mod.get_or_build(FakeSource(), tmp_path)
    assert "nothing was published" not in str(info.value)
    monkeypatch.setattr(atomic.os, "fsync", real_fsync)
    source = FakeSource()
    assert store_mod.get_or_build(source, tmp_path).split("train").num_samples > 0 and source.builds == 0  # it is there


def test_store_build_on_a_full_disk_is_a_clear_error_and_publishes_nothing(tmp_path, monkeypatch):
    import mpf_train.data.store as store_mod

    calls = {"n": 0}
    real_save = np.save

    def save(path, arr):
        calls["n"] += 1
        if calls["n"] == 3:
            _enospc()
        return real_save(path, arr)

    monkeypatch.setattr(store_mod.np, "save", save)
    with pytest.raises(OSError, match="could not write the store .*fake") as info:
        store_mod.get_or_build(FakeSource(), tmp_path)
    assert info.value.errno == errno.ENOSPC
    assert [p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")] == []  # no store, no temporary folder
    monkeypatch.setattr(store_mod.np, "save", real_save)
    assert store_mod.get_or_build(FakeSource(), tmp_path).split("train").num_samples > 0  # a later run builds it


def test_checkpoint_save_on_a_full_disk_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    from mpf_train.callbacks import AtomicCheckpointIO

    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "global_step": 1}, path)
    real_save = torch.save

    def partial_save(obj, f):
        Path(f).write_bytes(b"PK\x03\x04 half a checkpoint")
        _enospc()

    monkeypatch.setattr(torch, "save", partial_save)
    with pytest.raises(OSError, match=f"could not write {path}"):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(3)}, "global_step": 2}, path)
    monkeypatch.setattr(torch, "save", real_save)
    ckpt = io.load_checkpoint(path)
    assert ckpt["global_step"] == 1 and torch.equal(ckpt["state_dict"]["w"], torch.ones(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_a_corrupt_checkpoint_is_an_error_naming_it(tmp_path, damage):
    from mpf_train.callbacks import AtomicCheckpointIO
    from mpf_train.module import MPFModule, load_weights

    path = tmp_path / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"state_dict": MPFModule(cv=ConstantVelocity()).state_dict(), "global_step": 3}, path)
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": os.urandom(len(data)), "empty": b""}[damage])
    with pytest.raises(ValueError, match=f"checkpoint {path} is unreadable or corrupt"):
        AtomicCheckpointIO().load_checkpoint(path)
    with pytest.raises(ValueError, match=f"checkpoint {path} is unreadable or corrupt"):
        load_weights(MPFModule(cv=ConstantVelocity()), str(path), scope="all")


def _wait_for(predicate, proc: subprocess.Popen, timeout: float, what: str) -> None:
    t0 = time.time()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (rc {proc.returncode}) before {what}")
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _popen(tmp_path: Path, run_dir: str, overrides: list[str]) -> tuple[subprocess.Popen, Path]:
    """train.py in the background; its terminal output goes to ``<tmp_path>/<run_dir>.out``."""
    env = {k: v for k, v in os.environ.items() if k not in ("LOCAL_RANK", "RANK", "WORLD_SIZE")}
    cmd = [sys.executable, str(ROOT / "train.py"), *TINY, *overrides, f"paths.root_dir={tmp_path}",
           f"hydra.run.dir={tmp_path / run_dir}"]
    out = tmp_path / f"{run_dir}.out"
    with open(out, "w") as f:
        return subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=f, stderr=subprocess.STDOUT), out


@pytest.mark.slow
def test_a_store_build_killed_midway_leaves_nothing_read_as_valid(tmp_path):
    """SIGKILL while the store's files are being written (its temporary folder exists): no
    store is published, and the next run removes the leftover and builds a complete one."""
    store_root = tmp_path / "data" / "store"
    proc, _ = _popen(tmp_path, "prep", ["experiment=prepare_data", "num_scene_plots=0"])
    _wait_for(lambda: store_root.is_dir() and any(p.name.startswith(".cologne1") and ".tmp-" in p.name and any(p.rglob("*.npy"))
                                                  for p in store_root.iterdir()), proc, 300, "the store's files being written")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = [p for p in store_root.iterdir() if not p.name.endswith(".lock")]
    assert left and all(p.name.startswith(".") and ".tmp-" in p.name for p in left)  # only the hidden leftover
    from mpf_train.data.store import Store

    _train_py(tmp_path, "prep2", ["experiment=prepare_data", "num_scene_plots=0"])
    stores = [p for p in store_root.iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert len(stores) == 1 and not any(".tmp-" in p.name for p in store_root.iterdir())
    assert Store.open(stores[0], verify=True).split("val").num_samples > 0
    assert stores[0].name.startswith("cologne1-")


@pytest.mark.slow
def test_an_evaluation_killed_midway_leaves_no_results(tmp_path):
    """SIGKILL during the test loop: no results.json (written last), nor any table."""
    run = tmp_path / "eval"
    _train_py(tmp_path, "prep", ["experiment=prepare_data", "num_scene_plots=0"])  # the store first
    proc, out = _popen(tmp_path, "eval", ["experiment=evaluate", "eval_split=val", "model.learned=null", "model.fused=[rh,cv]",
                                          "data.loader.episodes_per_batch=2"])
    # the test loop has run some batches: its progress bar has moved past 0
    _wait_for(lambda: re.search(r"Testing DataLoader 0:\s+\d*[1-9]\d*%", out.read_text(errors="replace")) is not None,
              proc, 180, "the evaluation loop running")
    assert proc.poll() is None, "the evaluation finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    names = {p.name for p in run.iterdir()}
    assert not names & {"results.json", "table1.md", "table1.csv", "scenes.parquet", "runtime.json"}, names


def _global_step(ckpt: Path) -> int:
    try:
        return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])
    except Exception:  # not there yet
        return -1


@pytest.mark.slow
def test_training_killed_mid_epoch_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL a 24-step run after its step-12 checkpoint (mid-epoch: 168 batches per epoch),
    resume from last.ckpt: the final weights and validation metrics equal the uninterrupted run's
    (the training order continues where it stopped and the RNG state is restored)."""
    common = ["experiment=train_learned", "trainer.max_steps=24", "trainer.val_check_interval=6", "data.limits.limit_eval_samples=64"]
    _train_py(tmp_path, "whole", common)
    proc, _ = _popen(tmp_path, "cut", common)
    ckpt = tmp_path / "cut" / "checkpoints" / "last.ckpt"
    _wait_for(lambda: ckpt.is_file() and _global_step(ckpt) >= 12, proc, 300, "the step-12 checkpoint")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    step = _global_step(ckpt)
    assert 12 <= step < 24, step  # killed mid-run
    _train_py(tmp_path, "cut", [*common, f"ckpt_path={ckpt}"])
    whole = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    resumed = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert resumed["global_step"] == whole["global_step"] == 24
    a = torch.load(tmp_path / "whole" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(ckpt, weights_only=True)["state_dict"]
    worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    assert worst <= 1e-6, worst
    for key in ("val/ADE", "val/minADE", "val/FDE", "val/minFDE"):
        assert resumed["metrics"][key] == pytest.approx(whole["metrics"][key], rel=1e-6, abs=1e-6), key


def test_checkpoints_are_never_unpickled(tmp_path):
    from mpf_train.callbacks import AtomicCheckpointIO

    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": {}, "payload": Path("x")}, path)  # an object only an unpickler can rebuild
    with pytest.raises(ValueError, match="unreadable or corrupt"):
        AtomicCheckpointIO().load_checkpoint(path)
    with pytest.raises(ValueError, match="refusing to unpickle"):
        AtomicCheckpointIO().load_checkpoint(path, weights_only=False)


def test_a_set_is_published_with_results_last_and_replaces_the_previous_set(tmp_path, monkeypatch):
    """publish_set moves every staged file in, results.json after all the others; the previous
    set's files that the new set lacks (figures of a run that made none) are removed, files
    that were never part of a set (a checkpoint folder, a log) are kept, no staging is left."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "train.log").write_text("log")
    with atomic.publish_set(run) as stage:
        for name in ("results.json", "table1.md", "fig.png"):
            (stage / name).write_text(f"first {name}")
    assert (run / "fig.png").read_text() == "first fig.png"
    moved = []
    real_replace = os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (moved.append(Path(b).name), real_replace(a, b)))
    with atomic.publish_set(run) as stage:
        for name in ("table1.md", "results.json", "scenes.parquet"):
            (stage / name).write_text(f"second {name}")
    assert moved[-1] == "results.json" and set(moved) == {"table1.md", "scenes.parquet", "results.json", ".results.json.set"}
    assert not (run / "fig.png").exists()  # the first set's figure: not beside the second set's results
    assert (run / "results.json").read_text() == "second results.json" and (run / "train.log").read_text() == "log"
    assert (run / "checkpoints").is_dir()
    assert not [p for p in run.iterdir() if p.name.startswith(atomic.STAGING_PREFIX)]


def test_a_failure_while_a_set_is_written_keeps_the_previous_set_and_one_while_it_moves_shows_no_results(
        tmp_path, monkeypatch):
    """An error after the new tables are written (the figures failing): the folder still holds
    the previous complete set; an error while the files are moved in: no results.json beside
    the files already moved (the set is incomplete, and seen as such)."""
    run = tmp_path / "run"
    with atomic.publish_set(run) as stage:
        (stage / "results.json").write_text("first")
        (stage / "table1.md").write_text("first table")
    with pytest.raises(RuntimeError, match="figure"):
        with atomic.publish_set(run) as stage:
            (stage / "table1.md").write_text("second table")
            raise RuntimeError("the figure failed")
    assert (run / "results.json").read_text() == "first" and (run / "table1.md").read_text() == "first table"
    real_replace, calls = os.replace, []

    def failing_replace(a, b):
        calls.append(b)
        if len(calls) == 2:
            raise OSError(errno.EIO, "I/O error")
        return real_replace(a, b)

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    with pytest.raises(OSError):
        with atomic.publish_set(run) as stage:
            (stage / "results.json").write_text("third")
            (stage / "scenes.parquet").write_text("third scenes")
            (stage / "table1.md").write_text("third table")
    assert not (run / "results.json").exists()
    assert not [p for p in run.iterdir() if p.name.startswith(atomic.STAGING_PREFIX)]


@pytest.mark.slow
def test_an_evaluation_killed_after_its_tables_keeps_the_previous_results_of_a_reused_folder(tmp_path):
    """A run folder reused by a second evaluation (fixed hydra.run.dir) that is SIGKILLed while
    its figures are saved (its tables and per-scene values already written): the folder holds
    the first run's results.json and tables, byte for byte."""
    _train_py(tmp_path, "prep", ["experiment=prepare_data", "num_scene_plots=0"])
    common = ["experiment=evaluate", "eval_split=val", "model.learned=null", "model.fused=[rh,cv]",
              "data.loader.episodes_per_batch=2", "data.limits.limit_eval_episodes=4", "evaluation.num_bootstrap=20"]
    _train_py(tmp_path, "eval", [*common, "model.fuser.eta=0.1"])
    run = tmp_path / "eval"
    first = {n: (run / n).read_bytes() for n in ("results.json", "table1.md", "table1.csv", "scenes.parquet")}
    env = {k: v for k, v in os.environ.items() if k not in ("LOCAL_RANK", "RANK", "WORLD_SIZE")}
    argv = [str(ROOT / "train.py"), *TINY, *common, "model.fuser.eta=0.9", f"paths.root_dir={tmp_path}",
            f"hydra.run.dir={run}"]
    script = ("import os, runpy, signal, sys\n"
              "import mpf_train.run as r\n"
              "def killed(fig, path, *a, **k):\n"
              "    assert (path.parent / 'table1.md').is_file()  # the tables are written: die now\n"
              "    os.kill(os.getpid(), signal.SIGKILL)\n"
              "r.save_figure = killed\n"
              f"sys.argv = {argv!r}\n"
              f"sys.path.insert(0, {str(ROOT)!r})\n"
              f"runpy.run_path({str(ROOT / 'train.py')!r}, run_name='__main__')\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == -signal.SIGKILL, proc.stdout[-2000:] + proc.stderr[-3000:]
    for name, data in first.items():
        assert (run / name).read_bytes() == data, name


@pytest.mark.slow
def test_two_training_runs_of_one_command_give_bit_identical_weights(tmp_path):
    """The determinism claim (trainer.deterministic on CPU): the same train_learned command run
    twice, each in its own process, ends with bit-identical weights and optimiser state."""
    _train_py(tmp_path, "prep", ["experiment=prepare_data", "num_scene_plots=0"])
    cmd = ["experiment=train_learned", "trainer.max_steps=4", "trainer.val_check_interval=4", "trainer.limit_val_batches=1",
           "data.limits.limit_eval_samples=32", "num_scene_plots=0"]
    states = []
    for run in ("one", "two"):
        _train_py(tmp_path, run, cmd)
        ckpt = torch.load(tmp_path / run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
        assert ckpt["global_step"] == 4
        states.append(ckpt)
    a, b = states
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    for sa, sb in zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
