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
import resource
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
# a 48 MiB block, touched and freed five times: above glibc's largest default mmap threshold
# (32 MiB), so with the defaults every allocation is a fresh mapping whose pages fault in when
# touched (12,288 pages); below the tuned 64 MiB it comes from the heap and is reused
big = []
for _ in range(6):
    f0 = faults()
    torch.empty(12 * 1024 * 1024).fill_(1.0)
    big.append(faults() - f0)
big_faults = min(big[1:])
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch
b = make_synthetic_batch(256, num_neighbors=16, num_lanes=48, lane_points=10, horizon=8, seed=0)
torch.manual_seed(0)
m = Trajectron().eval()
with torch.inference_mode():
    x = [m.encode(b) for _ in range(2)][-1]
    f0 = faults()
    for _ in range(5):
        y = m.encode(b)
    encoder_faults = (faults() - f0) / 5
import hashlib
print(json.dumps({"report": report, "faults": encoder_faults, "big_faults": big_faults, "same": bool(torch.equal(x, y)), "hash": hashlib.sha256(y.numpy().tobytes()).hexdigest()}))
"""


def _run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_malloc_reuses_freed_blocks_instead_of_faulting_in_fresh_pages():
    """A freed 48 MiB block: with glibc's defaults (the largest dynamic mmap threshold is
    32 MiB) every new one is a fresh mapping that faults in its 12,288 pages; tuned, it is reused
    from the heap (no fault). The learned encoder's 16 MB temporaries: with the defaults they
    usually fault in afresh (10,500-11,300 page faults per call in 6 of 6 fresh processes on
    2026-12-21, once 181: glibc's dynamic threshold sometimes keeps a block, so that side is
    not asserted); tuned, 0-222 measured, asserted below 2,000. The encodings are the same bits
    either way."""
    default, tuned = _run("default"), _run("tuned")
    assert tuned["report"]["applied"] and tuned["report"]["reason"] == ""
    assert default["big_faults"] >= 12_000, default
    assert tuned["big_faults"] < 100, tuned
    assert tuned["faults"] < 2_000, tuned
    assert default["same"] and tuned["same"] and default["hash"] == tuned["hash"]


def test_outside_glibc_nothing_is_set_and_the_report_says_why(monkeypatch):
    from mpf_train import allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    got = allocator.tune_malloc()
    assert got["applied"] is False and "darwin" in got["reason"]
