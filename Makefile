# make run   : set up, then the main job on the embedded SUMO data (build the store, print its
#              statistics, train the learned predictor briefly, evaluate MPF, print Table 1)
# make test  : set up, then the default test suite (under 10 minutes on 2 cores)
# make test-other-cpu : the default suite again under an emulated AVX2-only processor with MKL's
#              compatible code path (other BLAS / oneDNN / ATen kernels: other last bits)
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: setup run test test-other-cpu test-slow test-trajdata bench mutation clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -c constraints.txt -e '.[dev,sweep]'
	touch $@

run: setup
	$(PY) train.py experiment=pipeline

test: setup
	$(PY) -m pytest -q

# the processor CI does not have: MKL's compatible branch, oneDNN and ATen limited to AVX2
OTHER_CPU := MKL_CBWR=COMPATIBLE ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2

test-other-cpu: setup
	$(OTHER_CPU) $(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

test-trajdata:
	bash .ci/trajdata_env.sh

bench: setup
	$(PY) benchmarks/bench_data.py
	$(PY) benchmarks/bench_learned.py
	$(PY) benchmarks/bench_rules.py
	$(PY) benchmarks/bench_mpf.py
	$(PY) benchmarks/bench_mpf_scaling.py

# mutation testing of fusion, metrics, densities, the rule hierarchy and the learned loss
# (tests/mutation.py; about an hour on 2 cores; MODULES="fusion metrics" for some of them)
mutation: setup
	$(PIP) install -q -c constraints.txt -e '.[mutation]'
	$(PY) tests/mutation.py $(MODULES)

clean:
	rm -rf data/store logs .mutation
