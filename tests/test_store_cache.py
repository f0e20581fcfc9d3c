"""Cache keys follow the code that builds the store and the content of trajdata inputs;
processes open a cached store concurrently (shared lock), only a build is exclusive."""
from __future__ import annotations

import fcntl
import importlib.util
import os
import sys
import threading

import pytest

from mpf_train.data import store as store_mod
from mpf_train.data.store import get_or_build
from tests.conftest import make_recording, straight_lanes

SOURCE_MODULE = '''
from mpf_train.data.raw import SplitData

class ModSource:
    name = "modsource"

    def __init__(self, recordings, lanes):
        self.recordings, self.lanes = recordings, lanes

    def describe(self):
        return {"source": "modsource"}

    def build(self):
        return {"train": SplitData(self.recordings, {"straight": self.lanes})}
'''


def _load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_cache_key_changes_with_the_code_that_builds_the_store(tmp_path, monkeypatch):
    """Same description and parameters, edited source module: a new store (not the stale one)."""
    f = tmp_path / "modsource_v.py"
    f.write_text(SOURCE_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    mod = _load(f, "modsource_v")
    a = get_or_build(mod.ModSource([make_recording()], straight_lanes()), tmp_path / "store")
    again = get_or_build(mod.ModSource([make_recording()], straight_lanes()), tmp_path / "store")
    assert again.path == a.path
    f.write_text(SOURCE_MODULE.replace('return {"train"', '# a changed conversion\n        return {"train"'))
    mod = _load(f, "modsource_v")
    b = get_or_build(mod.ModSource([make_recording()], straight_lanes()), tmp_path / "store")
    assert b.path != a.path
    # and the store modules themselves are part of the hash
    h0 = store_mod.code_hash()
    monkeypatch.setattr(store_mod, "__file__", str(f))
    assert store_mod.code_hash() != h0


def test_opening_a_cached_store_does_not_wait_for_other_readers(tmp_path, fake_source):
    """Ranks open a built store at the same time: the lock is shared for opening (the old
    exclusive lock made every rank open, and verify, one after the other)."""
    built = get_or_build(fake_source, tmp_path)
    lock_path = built.path.parent / f".{built.path.name}.lock"
    with open(lock_path, "a") as other:
        fcntl.flock(other, fcntl.LOCK_SH)  # another process holds the store open
        result = {}
        th = threading.Thread(target=lambda: result.setdefault("store", get_or_build(fake_source, tmp_path)), daemon=True)
        th.start()
        th.join(timeout=20)
        assert not th.is_alive(), "opening a cached store blocked on a shared lock"
    assert result["store"].path == built.path and fake_source.builds == 1


def test_checksums_are_verified_once_per_open_with_verify(tmp_path, fake_source, monkeypatch):
    """prepare_data verifies every file once; setup (and other ranks under a Trainer) do not again."""
    from mpf_train.data.datamodule import MPFDataModule

    get_or_build(fake_source, tmp_path)
    calls = []
    real = store_mod._crc32
    monkeypatch.setattr(store_mod, "_crc32", lambda p: calls.append(p) or real(p))
    dm = MPFDataModule.from_flat(fake_source, store_dir=str(tmp_path))
    dm.prepare_data()
    dm.setup("fit")
    n_files = sum(len(info["files"]) for info in dm.store.manifest["splits"].values())
    assert len(calls) == n_files and len(set(calls)) == n_files


def test_trajdata_stamp_follows_file_content_not_the_folder_time(tmp_path):
    """Editing a file in place (the top folder's modification time restored, as after a copy
    or an rsync) changes the stamp; an identical tree elsewhere has the same stamp."""
    from mpf_train.data.trajdata_source import content_stamp

    root = tmp_path / "interaction"
    (root / "train").mkdir(parents=True)
    (root / "maps").mkdir()
    csv = root / "train" / "DR_X_train.csv"
    csv.write_text("case_id,track_id\n1,1\n")
    (root / "maps" / "DR_X.osm").write_text("<osm/>")
    s0 = content_stamp("interaction_multi", root)
    st = os.stat(root)
    csv.write_text("case_id,track_id\n1,2\n")  # same size, new content
    os.utime(root, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.utime(root / "train", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert content_stamp("interaction_multi", root) != s0
    csv.write_text("case_id,track_id\n1,1\n")
    assert content_stamp("interaction_multi", root) == s0  # content, not times
    (root / "maps" / "extra.osm").write_text("<osm/>")
    assert content_stamp("interaction_multi", root) != s0  # a new file counts


@pytest.mark.parametrize("family,dataset", [("nusc", "nusc_mini"), ("lyft", "lyft_val")])
def test_trajdata_stamp_globs_resolve(tmp_path, family, dataset):
    from mpf_train.data.trajdata_source import content_stamp

    d = tmp_path / "a" / "b" / "c"
    d.mkdir(parents=True)
    assert len(content_stamp(dataset, d)) == 64
