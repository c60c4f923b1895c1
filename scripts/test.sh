#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite: unit tests, property tests, notebooks.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
# Tests run small batches, where extra torch threads only add overhead (docs/performance.md,
# "Threads"); set OMP_NUM_THREADS yourself to override.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
.venv/bin/python -m pytest -q "$@"
