#!/usr/bin/env bash
# dial_trl's one entry point for people and CI.
#
#   bash tools/run.sh main   # set up .venv if needed, then run the main job on the embedded default
#   bash tools/run.sh test   # set up .venv if needed, then run the default test suite (not the `slow` tier)
#   bash tools/run.sh test-all  # the same, with the `slow` end-to-end tier (what CI runs)
#   bash tools/run.sh setup  # only create/refresh .venv from requirements.lock
#   bash tools/run.sh py ARGS...  # run the project's Python with ARGS (e.g. recipes/sft.py --preset smoke)
#
# The environment is .venv at the repository root, built from requirements.lock (every transitive version
# pinned) with uv. It is rebuilt when requirements.lock or pyproject.toml changes.
# Set DIAL_PYTHON=/path/to/python3.12 to choose the interpreter yourself.
# DIAL_STACK=lowest uses requirements-lowest.lock (the oldest versions pyproject.toml admits) in .venv-lowest
# instead: CI's second lane, and how to check a change against the bottom of the ranges.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
case "${DIAL_STACK:-newest}" in
  newest) LOCK="requirements.lock"; VENV="$ROOT/.venv" ;;
  lowest) LOCK="requirements-lowest.lock"; VENV="$ROOT/.venv-lowest" ;;
  *) echo "DIAL_STACK must be 'newest' (requirements.lock, the default) or 'lowest' (requirements-lowest.lock)" >&2
     exit 2 ;;
esac
UV_VERSION="0.13.14"

find_python312() {
  local cand
  if [ -n "${DIAL_PYTHON:-}" ]; then
    echo "$DIAL_PYTHON"; return 0
  fi
  for cand in python3.12 python3 python; do
    if command -v "$cand" >/dev/null 2>&1 && \
       "$cand" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; then
      command -v "$cand"; return 0
    fi
  done
  # pyenv keeps 3.12 installs that are not on PATH: ask pyenv for the newest 3.12.x it has.
  if command -v pyenv >/dev/null 2>&1; then
    local ver
    ver="$(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$' | sort -V | tail -n 1 || true)"
    if [ -n "$ver" ]; then
      PYENV_VERSION="$ver" pyenv which python; return 0
    fi
  fi
  # A uv on PATH may manage its own interpreters.
  if command -v uv >/dev/null 2>&1; then
    uv python find 3.12 2>/dev/null && return 0
  fi
  return 1
}

# Bump when setup() changes what it builds, so existing environments are rebuilt.
SETUP_VERSION="2"  # 2: bytecode compiled at install

lock_stamp() {
  { cat "$LOCK" pyproject.toml; echo "setup $SETUP_VERSION"; } | sha256sum | cut -c1-16
}

setup() {
  local stamp
  stamp="$(lock_stamp)"
  if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.dial_lock_stamp" 2>/dev/null)" = "$stamp" ]; then
    return 0
  fi
  local py
  if ! py="$(find_python312)"; then
    cat >&2 <<'MSG'
dial_trl needs Python 3.12 and none was found (looked at DIAL_PYTHON, python3.12/python3/python on PATH,
pyenv's installed versions, and `uv python find 3.12`).
Fix: install Python 3.12 (e.g. `pyenv install 3.12`, `uv python install 3.12`, or your OS package), then rerun,
or point DIAL_PYTHON at a 3.12 interpreter: DIAL_PYTHON=/path/to/python3.12 bash tools/run.sh test
MSG
    exit 2
  fi
  echo "[setup] Python 3.12 at $py; building $VENV from $LOCK" >&2
  if [ ! -x "$VENV/bin/python" ]; then
    "$py" -m venv "$VENV"
  fi
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check "uv==$UV_VERSION"
  # Bytecode compiled once here: with PYTHONDONTWRITEBYTECODE set (as on some CI machines) every process would
  # otherwise recompile torch, sympy and tensordict from source on import (18.9 s -> 7.5 s per process measured
  # on a 2-core machine; reports/perf.md).
  "$VENV/bin/uv" pip sync --python "$VENV/bin/python" --compile-bytecode "$LOCK"
  "$VENV/bin/uv" pip install --python "$VENV/bin/python" --no-deps -e .
  echo "$stamp" > "$VENV/.dial_lock_stamp"
}

# Logging never reaches the network unless a user asks for it explicitly.
export WANDB_MODE="${WANDB_MODE:-offline}"
export WANDB_SILENT="${WANDB_SILENT:-true}"
export HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
export HF_DATASETS_OFFLINE="${HF_DATASETS_OFFLINE:-1}"
export SDL_VIDEODRIVER="${SDL_VIDEODRIVER:-offscreen}"
export PYGAME_HIDE_SUPPORT_PROMPT=1
# Idle OpenMP threads sleep instead of spinning: no collapse on shared cores (dial_trl/runtime/threads.py).
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
  setup)
    setup ;;
  test|test-all)
    setup
    # `test` is the default suite: everything but the long end-to-end checks marked `slow` (torchrun, the report
    # driver, kill -9 and resume, worker pools, recipes as subprocesses, simulator episodes, extra builds);
    # `test-all` runs those too, as CI does. A -m of the caller's own comes later on the command line and wins.
    # pytest exits 5 when it collected no test: that is a failure here, never a silent pass.
    # --durations: every run lists its slowest tests, so where the suite's time goes is always on record.
    tier=(-m "not slow")
    [ "$cmd" = "test-all" ] && tier=()
    set +e
    "$VENV/bin/python" -m pytest --durations=25 "${tier[@]}" "$@"
    rc=$?
    set -e
    if [ "$rc" -eq 5 ]; then echo "[test] pytest collected no tests: failing." >&2; exit 1; fi
    exit "$rc" ;;
  main)
    setup
    exec "$VENV/bin/python" recipes/main_job.py "$@" ;;
  py)
    setup
    exec "$VENV/bin/python" "$@" ;;
  *)
    echo "usage: bash tools/run.sh {main|test|test-all|setup|py ARGS...}" >&2
    exit 2 ;;
esac
