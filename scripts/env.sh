#!/usr/bin/env bash
# Create or reuse the project virtual environment (.venv) from environment.txt (pinned).
# Sourced by scripts/test.sh and scripts/reports.sh, or by hand (`source scripts/env.sh`) to work in
# the environment: it changes no shell options of the caller and returns non-zero if a step fails.
# Re-installs only when environment.txt or pyproject.toml changes.
_retinalib_env() {
  local root venv py stamp want
  root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
  venv="${RETINALIB_VENV:-$root/.venv}"
  py="${PYTHON:-python3}"
  stamp="$venv/.environment.sha256"
  want="$(cat "$root/environment.txt" "$root/pyproject.toml" | sha256sum | cut -d' ' -f1)" || return 1
  if [[ ! -x "$venv/bin/python" || ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
    echo "[env] setting up $venv from environment.txt" >&2
    "$py" -m venv "$venv" || return 1
    "$venv/bin/python" -m pip install --quiet --upgrade pip || return 1
    "$venv/bin/python" -m pip install --quiet -r "$root/environment.txt" || return 1
    "$venv/bin/python" -m pip install --quiet --no-deps -e "$root" || return 1
    "$venv/bin/python" -m ipykernel install --sys-prefix --name retinalib --display-name "retinalib (.venv)" \
      >/dev/null || return 1
    echo "$want" > "$stamp"
  fi
  ROOT="$root"
  export PATH="$venv/bin:$PATH"
  # numba's cache, one folder per version of the compiled kernels' sources: numba checks only the
  # file of a cached function, not the kernel files it calls (see retinalib/cli/entry.py).
  if [[ -z "${NUMBA_CACHE_DIR:-}" || "$NUMBA_CACHE_DIR" == "$root/.numba-cache/"* ]]; then
    export NUMBA_CACHE_DIR="$root/.numba-cache/$("$venv/bin/python" -c \
      'from retinalib.cli.entry import kernel_sources_digest as d; print(d())')" || return 1
  fi
  # Headless rendering: matplotlib files, pyvista through EGL without a display.
  export MPLBACKEND="${MPLBACKEND:-Agg}"
  export VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow PYVISTA_OFF_SCREEN=true PYVISTA_JUPYTER_BACKEND=static
  # Compile the kernels once per version of their sources (about 1.5 min), so that the first command
  # starts in seconds; it says so while it runs. A failure is reported and set-up goes on (they then
  # compile on first use). RETINALIB_NO_WARM=1 skips it.
  if [[ -z "${RETINALIB_NO_WARM:-}" && ! -f "$NUMBA_CACHE_DIR/.warmed" ]]; then
    "$venv/bin/python" -m retinalib.cli.warm || true
  fi
}
_retinalib_env
