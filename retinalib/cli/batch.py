"""The ``batch`` subcommand: curvature for every set of a cohort folder on Dask.

``retinalib batch SETS_DIR --out RESULTS_DIR [--scheduler ADDRESS] [--workers N] [--method M]
[--retry-failed]``: the set layout and the results folder are described in :mod:`retinalib.apps.batch`.
Exit codes: 0 every set has a reliable result; 3 the table is written but some sets failed or
are flagged unreliable; 2 bad input (one line, nothing written); 130 interrupted (every finished
row is kept, and the table holds them). Registered into :mod:`retinalib.cli` by :func:`add_parsers`.
"""

from __future__ import annotations

import argparse
import signal
import sys

from retinalib.errors import RetinalibError

EXIT_UNRELIABLE = 3
EXIT_INTERRUPTED = 130
#: Failed sets named on stderr at the end (the rest are in the table).
MAX_FAILURES_SHOWN = 20


EXIT_CODES_HELP = """exit codes:
  0  every set has a reliable result
  3  the table is written, but some sets failed or are flagged unreliable (each named on stderr, with why)
  2  bad input (an empty SETS_DIR, an --out that is a file, an unreachable scheduler): nothing written
  130  interrupted (Ctrl-C): every finished row is kept and in the table; rerun to resume"""


def add_parsers(sub, commands: dict) -> None:
    """Add ``batch`` to the command line's subparsers and its runner to ``commands``."""
    from retinalib.curvature.methods import AFFINE_METHODS, PERSPECTIVE_METHODS

    b = sub.add_parser("batch", help="curvature of every set (subfolder) of a cohort folder, on Dask distributed",
                       description="Every subfolder of SETS_DIR is one set: correspondences.csv + correspondences.json "
                                   "(the sidecar: image_size, focal_px, optionally baseline_mm + baseline_images), "
                                   "or F1A F1B F2A F2B images + calib.json. One row per set goes to "
                                   "RESULTS_DIR/results.parquet and results.csv; a rerun computes only new or changed "
                                   "sets.",
                       epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("sets", metavar="SETS_DIR", help="folder with one subfolder per set")
    b.add_argument("--out", required=True, metavar="RESULTS_DIR", help="results folder (rows.jsonl journal, results.parquet, results.csv); "
                                                "an earlier run's rows there are kept and reused")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (e.g. tcp://10.0.0.5:8786); default: start a "
                        "LocalCluster on this machine")
    b.add_argument("--workers", type=_workers, default=None, metavar="N",
                   help="LocalCluster worker processes, one thread each (default one per core); not with --scheduler")
    b.add_argument("--method", choices=PERSPECTIVE_METHODS + AFFINE_METHODS, default=None,
                   help="reconstruction method of every set, as for `retinalib curvature` (default persp-caba-ldu)")
    b.add_argument("--retry-failed", action="store_true", help="recompute the sets whose row is an error")
    b.add_argument("--no-dashboard", action="store_true", help="do not start the LocalCluster's dashboard")
    b.add_argument("--json", action="store_true", help="print a JSON summary on stdout instead of the short one")
    b.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    from retinalib.cli.common import _preview_option

    _preview_option(b, "RESULTS_DIR/preview.png (curvature per set, against the truth where a set has truth.json, "
                       "and the sets computed, flagged and failed)")
    commands.setdefault("batch", run_batch_command)


def _workers(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 1024:
        raise argparse.ArgumentTypeError(f"expected a whole number of workers from 1 to 1024, got {text!r}")
    return int(text)


def run_batch_command(args) -> int:
    """Run ``retinalib batch``; Ctrl-C stops it with every finished row kept (exit 130)."""
    import json

    from retinalib.apps.batch import run_batch

    if args.scheduler is not None and args.workers is not None:
        raise RetinalibError("--workers applies to the LocalCluster; a --scheduler has its own workers")

    def dashboard(link):
        if not args.quiet:
            sys.stderr.write(f"retinalib: Dask dashboard at {link}\n")

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # finish the table, then exit 130
    try:
        summary = run_batch(args.sets, args.out, method=args.method, scheduler=args.scheduler, n_workers=args.workers,
                            retry_failed=args.retry_failed, quiet=args.quiet, dashboard=not args.no_dashboard,
                            on_dashboard=dashboard)
    except KeyboardInterrupt:
        sys.stderr.write(f"\nretinalib: interrupted (Ctrl-C); every finished row is kept in {args.out} (rerun to "
                         "resume)\n")
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGINT, previous)
    rows = summary.current_rows()
    preview = None if args.no_preview else _write_preview(rows, args.sets, args.out)
    d = {"sets": summary.n_sets, "computed": summary.n_computed, "skipped": summary.n_skipped,
         "failed": summary.n_failed, "unreliable": summary.n_unreliable, "wall_s": round(summary.wall_s, 3),
         "dashboard": summary.dashboard, "out": str(args.out), "preview": None if preview is None else str(preview)}
    if args.json:
        sys.stdout.write(json.dumps(d, indent=2) + "\n")
    else:
        sys.stdout.write(f"{summary.n_sets} sets: {summary.n_computed} computed, {summary.n_skipped} already done; "
                         f"{summary.n_failed} failed, {summary.n_unreliable} unreliable; {summary.wall_s:.1f} s\n"
                         f"wrote {args.out}/results.parquet, {args.out}/results.csv"
                         + ("" if preview is None else f", {preview}") + "\n")
    for line in named_sets(rows, args.out):  # shown even with --quiet: they explain exit 3
        sys.stderr.write(f"retinalib: {line}\n")
    return EXIT_UNRELIABLE if summary.n_failed or summary.n_unreliable else 0


def _write_preview(rows, sets_dir, out):
    """Write RESULTS_DIR/preview.png (:func:`retinalib.viz.previews.batch_preview`), each row joined with its set's
    true curvature where the set has a ``truth.json`` (:mod:`retinalib.synthetic.cohort`'s sets); return its path."""
    from pathlib import Path

    from retinalib.io.files import atomic_write_bytes
    from retinalib.synthetic.cohort import read_truth
    from retinalib.viz.previews import batch_preview

    joined = []
    for row in rows:
        folder = Path(sets_dir) / str(row["set_id"])
        try:
            true_deg = read_truth(folder).get("true_curvature_deg") if (folder / "truth.json").is_file() else None
        except (OSError, ValueError, AttributeError):
            true_deg = None  # a set's own truth file that cannot be read is no reason to fail the batch
        joined.append({**row, "true_curvature_deg": true_deg})
    path = Path(out) / "preview.png"
    computed = sum(r.get("error") is None for r in rows)
    atomic_write_bytes(path, batch_preview(joined, f"{len(rows)} sets, {computed} computed ({rows[0]['method']})"
                                           if rows else "no sets"))
    return path


def named_sets(rows, out) -> list[str]:
    """One line per failed set (its error) and per set flagged unreliable (the short reasons of its checks,
    :func:`retinalib.apps.batch.reasons`), at most :data:`MAX_FAILURES_SHOWN` of each, then how many more.

    >>> rows = [{"set_id": "a", "status": "error", "error": "a.csv: line 3:\\nbad", "reliable": None, "checks": None},
    ...         {"set_id": "b", "status": "ok", "error": None, "reliable": False, "checks": ["residual structure"]},
    ...         {"set_id": "c", "status": "ok", "error": None, "reliable": True, "checks": []}]
    >>> for line in named_sets(rows, "out"):
    ...     print(line)
    set a failed: a.csv: line 3: bad
    set b flagged unreliable: structure left in the residuals (its warnings: out/results.csv)
    """
    from retinalib.apps.batch import reasons

    failed = [r for r in rows if r["status"] != "ok"]
    flagged = [r for r in rows if r["status"] == "ok" and r["reliable"] is False]
    lines = [" ".join(f"set {r['set_id']} failed: {r['error']}".split()) for r in failed[:MAX_FAILURES_SHOWN]]
    if len(failed) > MAX_FAILURES_SHOWN:
        lines.append(f"... and {len(failed) - MAX_FAILURES_SHOWN} more failed sets (see the error column of "
                     f"{out}/results.csv)")
    for r in flagged[:MAX_FAILURES_SHOWN]:  # a name may hold a newline: one line each
        why = ", ".join(reasons(r)) or "see its warnings"
        lines.append(" ".join(f"set {r['set_id']} flagged unreliable: {why} (its warnings: {out}/results.csv)".split()))
    if len(flagged) > MAX_FAILURES_SHOWN:
        lines.append(f"... and {len(flagged) - MAX_FAILURES_SHOWN} more unreliable sets (see the reliable and "
                     f"warnings columns of {out}/results.csv)")
    return lines
