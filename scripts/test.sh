#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite: unit tests, property tests, notebooks.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
.venv/bin/python -m pytest -q "$@"
