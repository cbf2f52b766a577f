#!/usr/bin/env bash
# Sets up whatever is missing for BFM Studio: the .venv, the packages, the fetched assets.
# Sourced by ./run-studio and ./run-tests; safe to run again (each step is skipped when done).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON_BIN="${PYTHON:-}"
if [ -z "$PYTHON_BIN" ]; then
  for candidate in python3.11 python3; do
    if command -v "$candidate" >/dev/null && "$candidate" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      PYTHON_BIN="$candidate"; break
    fi
  done
fi
[ -n "$PYTHON_BIN" ] || { echo "setup: Python 3.11 is needed (set PYTHON=/path/to/python3.11)" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv" >&2
  "$PYTHON_BIN" -m venv .venv
fi
# Reinstall when the project's dependency list changes.
stamp=".venv/.installed-$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing packages into .venv" >&2
  .venv/bin/python -m pip install --quiet --disable-pip-version-check --upgrade pip
  # torch first and pinned: 2.13.0 is the CPU build on this machine's disk; any other pulls CUDA.
  .venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[test]"
  rm -f .venv/.installed-*
  touch "$stamp"
fi
.venv/bin/bfm assets fetch >/dev/null

# The studio's browser test drives Debian's chromium (never a downloaded browser); as root or in CI only.
if [ ! -x /usr/bin/chromium ] && { [ "$(id -u)" = "0" ] || [ -n "${CI:-}" ]; } && command -v apt-get >/dev/null; then
  echo "setup: installing chromium for the studio's browser test" >&2
  apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-liberation >/dev/null
fi
