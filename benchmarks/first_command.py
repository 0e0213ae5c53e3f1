"""Benchmark: a newcomer's first commands after set-up, ``retinalib synth`` then ``retinalib curvature`` (target,
#27: under 5 s on 2 cores after ``source scripts/env.sh`` on a fresh clone).

``scripts/env.sh`` compiles the numba kernels once per version of their sources (:mod:`retinalib.cli.warm`);
this times the two commands of the README's quick start as a user runs them (separate processes, in an empty
folder) with that cache in place: the median of several runs, each the sum of both. ``--cold`` also measures,
each once in a new empty cache, what the warm-up itself takes and what the same ``curvature`` takes without it
(the wait the warm-up moves to set-up); the main job leaves that out (two minutes of compiling).

Writes ``reports/benchmarks/first_command.json``. Usage: ``python benchmarks/first_command.py [--repeats 3]
[--cold]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from retinalib._version import __version__
from retinalib.cli.warm import STAMP_NAME
from retinalib.io.files import write_json

TARGET_S = 5.0
SYNTH = ["synth", "--out", "s", "--noise-px", "0.5"]
CURVATURE = ["curvature", "s/correspondences.csv", "--baseline-mm", "2.4", "--baseline-images", "0", "1",
             "--out", "r", "--quiet"]


def _timed(argv, folder: Path, env: dict) -> float:
    """Wall time of ``retinalib ARGV`` in ``folder`` (exit 0 or 3 expected)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", "from retinalib.cli.entry import run; run()", *argv], cwd=folder,
                          env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"retinalib {argv[0]} exited with {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return seconds


def _first_commands(env: dict) -> tuple[float, float]:
    with tempfile.TemporaryDirectory(prefix="retinalib-first-") as folder:
        return _timed(SYNTH, Path(folder), env), _timed(CURVATURE, Path(folder), env)


def run(repeats: int, cold: bool) -> dict:
    env = dict(os.environ)
    cache = env.get("NUMBA_CACHE_DIR")
    stamp = Path(cache) / STAMP_NAME if cache else None
    runs = [_first_commands(env) for _ in range(repeats)]
    totals = [a + b for a, b in runs]
    result = {"benchmark": "first commands after set-up: retinalib synth, then retinalib curvature (README quick "
                           "start), separate processes, warm numba cache", "retinalib_version": __version__,
              "repeats": repeats, "cache_warmed_by_env_sh": bool(stamp and stamp.is_file()),
              "synth_s": [a for a, _ in runs], "curvature_s": [b for _, b in runs],
              "median_total_s": statistics.median(totals), "target_s": TARGET_S,
              "target_met": statistics.median(totals) < TARGET_S}
    print(f"synth then curvature: median {result['median_total_s']:.2f} s over {repeats} runs (synth "
          f"{statistics.median(result['synth_s']):.2f} s, curvature {statistics.median(result['curvature_s']):.2f} s;"
          f" target < {TARGET_S:g} s: {'met' if result['target_met'] else 'not met'})", flush=True)
    if cold:
        with tempfile.TemporaryDirectory(prefix="retinalib-cold-") as empty:
            cold_env = {**env, "NUMBA_CACHE_DIR": str(Path(empty) / "a")}
            synth_s, curvature_s = _first_commands(cold_env)  # no warm-up: curvature compiles its kernels
            warm_env = {**env, "NUMBA_CACHE_DIR": str(Path(empty) / "b")}
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "retinalib.cli.warm"], env=warm_env, check=True,
                           capture_output=True)
            warm_s = time.perf_counter() - t0
        result["cold"] = {"curvature_without_warm_up_s": curvature_s, "synth_without_warm_up_s": synth_s,
                          "warm_up_s": warm_s}
        print(f"in an empty cache: curvature {curvature_s:.1f} s without the warm-up; the warm-up itself "
              f"{warm_s:.0f} s (at set-up)", flush=True)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cold", action="store_true", help="also time the warm-up and a cold first command")
    parser.add_argument("--out", default="reports/benchmarks/first_command.json")
    args = parser.parse_args(argv)
    print(f"wrote {write_json(args.out, run(args.repeats, args.cold))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
