#!/usr/bin/env bash
# The test command: set up (or reuse) .venv, then run pytest with doctests and warnings as errors.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
python -m pytest "$@"
