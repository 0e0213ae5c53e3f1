#!/usr/bin/env bash
# Create or reuse the project virtual environment (.venv) from environment.txt (pinned).
# Sourced by scripts/test.sh and scripts/reports.sh; re-installs only when environment.txt changes.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${RETINALIB_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
STAMP="$VENV/.environment.sha256"
WANT="$(cat "$ROOT/environment.txt" "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [[ ! -x "$VENV/bin/python" || ! -f "$STAMP" || "$(cat "$STAMP")" != "$WANT" ]]; then
  echo "[env] setting up $VENV from environment.txt" >&2
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -r "$ROOT/environment.txt"
  "$VENV/bin/python" -m pip install --quiet --no-deps -e "$ROOT"
  "$VENV/bin/python" -m ipykernel install --sys-prefix --name retinalib --display-name "retinalib (.venv)" >/dev/null
  echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
# Headless rendering: matplotlib files, pyvista through EGL without a display.
export MPLBACKEND="${MPLBACKEND:-Agg}"
export VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow PYVISTA_OFF_SCREEN=true PYVISTA_JUPYTER_BACKEND=static
