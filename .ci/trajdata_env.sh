#!/usr/bin/env bash
# The trajdata environment (.venv-trajdata, NumPy 1) and the tests of the real-data path.
#
# trajdata 1.4.0 pins protobuf==3.19.4, which no tensorboard >= 2.14 accepts (they need
# >= 3.19.6), so `pip install -e '.[trajdata]'` cannot resolve. trajdata is therefore installed
# with --no-deps after its own dependencies (protobuf 3.20.3: same generated-code API, accepted
# by tensorboard); its other dependencies are the `trajdata` extra of pyproject.toml. Idempotent:
# an existing environment is reused when pyproject.toml is unchanged since its last install
# (a stamp file in the venv) and it imports trajdata and the project.
#
# Usage: bash .ci/trajdata_env.sh [extra pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${TRAJDATA_VENV:-.venv-trajdata}
PY=${PYTHON:-python3}

STAMP="$VENV/.mpf-trajdata-stamp"
WANT=$(sha256sum pyproject.toml | cut -d' ' -f1)

ready() {
  [ -x "$VENV/bin/python" ] && [ "$(cat "$STAMP" 2>/dev/null)" = "$WANT" ] && "$VENV/bin/python" - <<'EOF' 2>/dev/null
import numpy, trajdata, lanelet2, torch, pyarrow, lightning, hydra  # noqa: F401
import mpf_train.data.trajdata_source, mpf_train.data.datamodule  # noqa: F401
from mpf_train.data import sumo
sumo._ensure_sumo_home()
import libsumo  # noqa: F401  (built against the Arrow version pyproject pins)
from importlib.metadata import version
assert int(numpy.__version__.split(".")[0]) == 1, numpy.__version__
assert version("trajdata") == "1.4.0"
EOF
}

if ready; then
  echo "trajdata_env: reusing $VENV"
else
  echo "trajdata_env: creating $VENV"
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  CONSTRAINTS=()
  [ -f constraints.txt ] && CONSTRAINTS=(-c constraints.txt)  # keeps the CPU torch build
  "$VENV/bin/python" -m pip install -q "${CONSTRAINTS[@]}" -e ".[dev,trajdata]"  # trajdata's own dependencies
  "$VENV/bin/python" -m pip install -q --no-deps "trajdata==1.4.0"
  echo "$WANT" > "$STAMP"
  ready || { echo "trajdata_env: $VENV does not import trajdata + the project" >&2; exit 1; }
fi

"$VENV/bin/python" -m pytest tests/test_trajdata_source.py -q -m "not slow" "$@"
