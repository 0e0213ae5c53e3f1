#!/usr/bin/env bash
# The main job: set up (or reuse) .venv, then regenerate every notebook, figure, table and benchmark into reports/.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
# Benchmark-only peer (Open3D, for benchmarks/sequence.py), pinned in benchmarks/peers.txt: installed once into the
# environment; its wheel needs the system's libusb-1.0 (installed with apt-get when run as root). Without it the
# sequence benchmark says why and still times our side.
if ! python -c "import open3d" >/dev/null 2>&1; then
  python -m pip install --quiet -r benchmarks/peers.txt >/dev/null 2>&1 \
    || echo "[reports] could not install benchmarks/peers.txt (Open3D): the sequence benchmark runs without it" >&2
  if ! python -c "import open3d" >/dev/null 2>&1 && [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null; then
    if ! apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1; then
      apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || true
    fi
  fi
fi
unset MPLBACKEND  # notebooks use the inline backend; papermill keeps their figures
python -m retinalib.apps.reports "$@"
