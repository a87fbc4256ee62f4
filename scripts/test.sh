#!/usr/bin/env bash
# Install pilco-agent with its test extras into .venv and run the default test suite.
# Usage: bash scripts/test.sh [extra pytest arguments]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
# torch first, pinned to the CPU wheel on this machine's disk: letting stable-baselines3 pull
# torch itself downloads a multi-GB CUDA build.
python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[test]"
python -m pytest -q -n 2 -p no:cacheprovider tests "$@"
