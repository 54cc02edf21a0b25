#!/usr/bin/env bash
# The test command: set up the environment (setup_env.sh), then pytest, ruff check, ruff format.
set -euo pipefail
cd "$(dirname "$0")"
. ./setup_env.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# torch.compile's cache does not key on ATEN_CPU_CAPABILITY: kernels cached for AVX-512 fail to
# build under ATEN_CPU_CAPABILITY=default (seen here), so each kernel level gets its own cache.
export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-${TMPDIR:-/tmp}/torchinductor_$(id -u)_${ATEN_CPU_CAPABILITY:-native}}
python -m pytest "$@"
# The numbers recorded on one CPU again on ATen's plain kernels, as another CPU would round them.
ATEN_CPU_CAPABILITY=default python -m pytest -m recorded -p no:cacheprovider
ruff check .
ruff format --check .
