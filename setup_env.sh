# Sourced by run_all.sh --quick, run_tests.sh and .ci/run: a virtual environment with the pinned
# install, made once. CPU torch goes in first: an unpinned torch would pull a multi-GB CUDA build.
#   VENV=.venv (default) or any folder; a fresh one is made if it is missing.
VENV=${VENV:-.venv}
export MUJOCO_GL=${MUJOCO_GL:-egl} PIP_DISABLE_PIP_VERSION_CHECK=1
if [ ! -f "$VENV/.installed" ] || [ pyproject.toml -nt "$VENV/.installed" ]; then
  echo "setting up $VENV (CPU torch, then the pinned dependencies; about a minute)" >&2
  python3 -m venv "$VENV" || return 1
  "$VENV/bin/pip" install -q torch==2.13.0 || return 1
  "$VENV/bin/pip" install -q -e ".[test]" || return 1
  touch "$VENV/.installed"
fi
. "$VENV/bin/activate"
