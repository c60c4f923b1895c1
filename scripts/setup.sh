#!/usr/bin/env bash
# Create .venv and install netalt with everything its demo, tests and notebooks need.
# Usage: bash scripts/setup.sh            (idempotent; reuses an existing .venv)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
PIP=".venv/bin/python -m pip"
$PIP install --quiet --upgrade pip
# torch 2.13.0 is pinned exactly: on these machines that version resolves to a local CPU
# wheel, while any looser spec can pull a multi-GB CUDA build from the registry.
$PIP install --quiet "torch==2.13.0"
$PIP install --quiet -r requirements.txt
# qpth 0.0.18 declares numpy<2 and a hard cvxpy dependency; rerun-sdk needs numpy>=2.
# qpth's batched PDIPM solver (the only part netalt uses) runs fine on numpy 2, so install
# it without its stale pins.
$PIP install --quiet --no-deps "qpth==0.0.18"
$PIP install --quiet --no-deps -e .
.venv/bin/python -c "import torch, qpth, rerun, netalt; print('netalt', netalt.__version__, 'torch', torch.__version__)"
