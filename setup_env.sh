# Sourced by run_all.sh, run_tests.sh and .ci/run: a virtual environment with the pinned install,
# made once. CPU torch goes in first: an unpinned torch would pull a multi-GB CUDA build.
#   VENV=.venv (default) or any folder; a fresh one is made if it is missing. A failed set-up is
#   one line on stderr (pip's output is in the log it names) and status 1.
VENV=${VENV:-.venv}
export MUJOCO_GL=${MUJOCO_GL:-egl} PIP_DISABLE_PIP_VERSION_CHECK=1
if [ ! -f "$VENV/.installed" ] || [ pyproject.toml -nt "$VENV/.installed" ]; then
  echo "setting up $VENV (CPU torch, then the pinned dependencies; about a minute)" >&2
  SETUP_LOG=$(mktemp -t otirl-setup.XXXXXX)
  # An existing venv is kept as made: `python3 -m venv` over it with another python3 rewrites it.
  if ! { { [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"; } \
    && "$VENV/bin/pip" install -q torch==2.13.0 && "$VENV/bin/pip" install -q -e ".[test]"; } \
    > "$SETUP_LOG" 2>&1; then
    echo "setup_env.sh: could not set up $VENV ($(grep -v '^WARNING' "$SETUP_LOG" | tail -n 1));" \
      "pip's output: $SETUP_LOG; by hand: README, 'Quick start'" >&2
    return 1
  fi
  rm -f "$SETUP_LOG"
  touch "$VENV/.installed"
fi
. "$VENV/bin/activate"
