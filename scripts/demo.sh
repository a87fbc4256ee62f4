#!/usr/bin/env bash
# Install pilco-agent into .venv and run the main job: the GP agent learns the pendulum swing-up.
# Prints the per-iteration log and the result; writes figures to out/.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q -e .
python examples/pendulum_gp.py "$@"
