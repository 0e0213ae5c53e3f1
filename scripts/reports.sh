#!/usr/bin/env bash
# The main job: set up (or reuse) .venv, then regenerate every notebook, figure, table and benchmark into reports/.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
unset MPLBACKEND  # notebooks use the inline backend; papermill keeps their figures
python -m retinalib.reports "$@"
