#!/usr/bin/env bash
# The test command: set up the environment (setup_env.sh), then pytest, ruff check, ruff format.
set -euo pipefail
cd "$(dirname "$0")"
. ./setup_env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
python -m pytest "$@"
ruff check .
ruff format --check .
