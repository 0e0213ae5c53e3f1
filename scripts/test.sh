#!/usr/bin/env bash
# The test command: set up (or reuse) .venv, then run pytest with doctests and warnings as errors.
# The tests run in parallel, one pytest-xdist worker per core (at most 4; RETINALIB_TEST_WORKERS=1 runs them
# in this process), each test file on one worker (its studies share their fits; the longest files first), and each worker's numba,
# BLAS and OpenMP on one thread, so that N workers on N cores do not oversubscribe.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
workers="${RETINALIB_TEST_WORKERS:-$(nproc)}"
(( workers > 4 )) && workers=4
if (( workers > 1 )); then
  export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" \
    MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}" NUMBA_NUM_THREADS="${NUMBA_NUM_THREADS:-1}"
  set -- -n "$workers" --dist loadfile --no-loadscope-reorder "$@"  # the longest files first (tests/conftest.py)
fi
python -m pytest "$@"
