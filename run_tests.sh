#!/usr/bin/env bash
# The test command: set up the environment (setup_env.sh), then pytest, ruff check, ruff format.
set -euo pipefail
cd "$(dirname "$0")"
. ./setup_env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
python -m pytest "$@"
# The numbers recorded on one CPU again on ATen's plain kernels, as another CPU would round them.
ATEN_CPU_CAPABILITY=default python -m pytest -m recorded -p no:cacheprovider
ruff check .
ruff format --check .
