#!/usr/bin/env bash
# The GPU check: on a machine with a CUDA device (and a CUDA build of torch in the venv), run
# the tests that exercise CUDA, then MPF's throughput on the GPU next to the CPU figure at the
# same sizes, peak GPU memory, and the scaling table on the GPU. Prints everything; takes a
# few minutes. Usage: bash benchmarks/gpu_check.sh [python]  (default: .venv/bin/python)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
"$PY" - <<'PYEOF'
import torch
if not torch.cuda.is_available():
    raise SystemExit(f"no CUDA device visible to torch {torch.__version__} (a CPU build cannot use a GPU: "
                     "install a CUDA build of the same torch version)")
p = torch.cuda.get_device_properties(0)
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {p.name}, {p.total_memory / 2**30:.0f} GiB")
PYEOF
echo "== tests on CUDA"
"$PY" -m pytest -q -p no:cacheprovider tests/test_cuda.py "tests/test_rh_predictor.py::test_runs_on_cuda"
echo "== MPF at B = 1024 episodes x 8 steps: CUDA (one call for the whole batch), then CPU"
"$PY" benchmarks/bench_mpf.py --device cuda --batch 1024 --max-batch 0 --repeats 5 | tee /tmp/mpf_gpu_check_cuda.txt
"$PY" benchmarks/bench_mpf.py --device cpu --batch 256 --repeats 3 | tee /tmp/mpf_gpu_check_cpu.txt
echo "== scaling on CUDA"
"$PY" benchmarks/bench_mpf_scaling.py --device cuda --repeats 5
"$PY" - <<'PYEOF'
import json
gpu = json.loads(open("/tmp/mpf_gpu_check_cuda.txt").read().strip().splitlines()[-1])
cpu = json.loads(open("/tmp/mpf_gpu_check_cpu.txt").read().strip().splitlines()[-1])
print(f"MPF agent-steps/s: GPU {gpu['mpf_agent_steps_per_s']:,.0f} (B = {gpu['B']}) vs CPU {cpu['mpf_agent_steps_per_s']:,.0f} "
      f"(B = {cpu['B']}, {cpu['threads']} threads): {gpu['mpf_agent_steps_per_s'] / cpu['mpf_agent_steps_per_s']:.1f}x; "
      f"peak GPU memory {gpu.get('peak_gpu_memory_MiB', float('nan')):,.0f} MiB; target >= 100,000 agent-steps/s at B = 1024")
PYEOF
