"""mpf_train.allocator: glibc's malloc thresholds (``tune_malloc``), measured by the page faults
of the learned encoder's large temporaries, each case in a fresh process."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = r"""
import json, resource, sys, torch
report = None
if sys.argv[1] == "tuned":
    from mpf_train.allocator import tune_malloc
    report = tune_malloc()
    assert tune_malloc() is report  # once per process
torch.set_num_threads(1)
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
b = make_synthetic_batch(256, num_neighbors=16, num_lanes=48, lane_points=10, horizon=8, seed=0)
torch.manual_seed(0)
m = Trajectron().eval()
with torch.inference_mode():
    x = [m.encode(b) for _ in range(2)][-1]
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        y = m.encode(b)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5
import hashlib
print(json.dumps({"report": report, "faults": faults, "same": bool(torch.equal(x, y)), "hash": hashlib.sha256(y.numpy().tobytes()).hexdigest()}))
"""


def _run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_malloc_reuses_freed_blocks_instead_of_faulting_in_fresh_pages():
    """With glibc's defaults an encoder call usually faults in its 16 MB temporaries afresh
    (measured 10,500-11,300 page faults per call in 6 of 6 fresh processes on 2026-12-21, once 181
    over 3 calls: glibc's dynamic threshold sometimes keeps a block); tuned, the freed blocks are
    reused (measured 0-69). The encodings are the same bits either way."""
    default, tuned = _run("default"), _run("tuned")
    assert tuned["report"]["applied"] and tuned["report"]["reason"] == ""
    assert tuned["faults"] < 200
    assert default["same"] and tuned["same"] and default["hash"] == tuned["hash"]


def test_outside_glibc_nothing_is_set_and_the_report_says_why(monkeypatch):
    from mpf_train import allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    got = allocator.tune_malloc()
    assert got["applied"] is False and "darwin" in got["reason"]
