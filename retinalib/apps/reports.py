"""Regenerate every report headless: notebooks (papermill), benchmarks, and ``reports/index.md``.

Run as ``python -m retinalib.apps.reports [--quick] [--out DIR] [--only NN ...] [--no-benchmarks]``
(the README's main command does this inside the project environment; ``--quick`` writes
to the ignored ``reports/quick/`` so the committed full run is never overwritten). Notebooks are the jupytext
``py:percent`` sources ``notebooks/NN_*.py``, executed in order; executed copies go to
``reports/executed/`` (untracked), figures and tables to ``reports/figures/<notebook>/``
and ``reports/tables/<notebook>/`` through :func:`retinalib.viz.plotting.save_figure` and
:func:`retinalib.viz.plotting.save_table`, whose captions are gathered into the index.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from retinalib.curvature.affine.upgrade import FLATNESS_LIMIT

ROOT = Path(__file__).resolve().parents[2]
REPORTS = ROOT / "reports"
KERNEL = "retinalib"
REPORTS_ENV = "RETINALIB_REPORTS"


def notebook_sources(root: Path = ROOT) -> list[Path]:
    """Return the notebook sources in run order."""
    return sorted((root / "notebooks").glob("[0-9][0-9]*_*.py"))


#: How often a notebook's kernel is started before its failure to start is an error. Kernels started at the
#: same moment can pick the same free port (jupyter_client finds one, releases it, the kernel binds it): the
#: loser dies before it replies (seen once in a test run with two notebooks per core).
KERNEL_START_ATTEMPTS = 3


def _kernel_failed_to_start(exc: BaseException) -> bool:
    """Whether ``exc`` is jupyter_client's report that a kernel died or never answered while it started."""
    text = str(exc)
    return text.startswith("Kernel died before replying to kernel_info") or text.startswith("Kernel didn't respond")


def execute_notebook(source: Path, quick: bool, reports: Path = REPORTS, parameters: dict | None = None,
                     environment: dict | None = None) -> float:
    """Execute one jupytext notebook with papermill; return the wall time in seconds.

    ``parameters`` override the notebook's parameters cell (``QUICK`` is always set); ``environment`` holds
    variables its kernel inherits (restored here afterwards).
    """
    import jupytext
    import papermill

    out = reports / "executed" / f"{source.stem}.ipynb"
    out.parent.mkdir(parents=True, exist_ok=True)
    # the kernel inherits them: its figures and tables go to ``reports`` too
    settings = {**(environment or {}), REPORTS_ENV: str(reports)}
    before = {name: os.environ.get(name) for name in settings}
    os.environ.update(settings)
    try:
        for attempt in range(KERNEL_START_ATTEMPTS):
            t0 = time.perf_counter()  # a failed start is not the notebook's time
            try:
                papermill.execute_notebook(jupytext.read(source), str(out),
                                           parameters={**(parameters or {}), "QUICK": quick}, kernel_name=KERNEL,
                                           cwd=str(source.parent), progress_bar=False)
                break
            except RuntimeError as exc:  # no cell has run yet: start it again
                if not _kernel_failed_to_start(exc) or attempt + 1 == KERNEL_START_ATTEMPTS:
                    raise
                print(f"[reports] {source.name}: its kernel did not start ({exc}); starting it again", flush=True)
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    return time.perf_counter() - t0


#: Issue #15's speed targets: the matcher's median time over OpenCV SGBM's, measured in the same run.
STEREO_SPEED_TARGETS = {"improved": 6.0, "improved_integer": 2.0, "faithful": 8.0}
#: The stereo benchmark's rows shown in the README, in order, with their labels.
STEREO_ROWS = {"opencv_sgbm_3way": "OpenCV SGBM (3-way)", "opencv_bm": "OpenCV BM",
               "improved": "improved (default)", "improved_integer": "improved, integer stage",
               "improved_4_paths": "improved, 4 paths", "improved_strict_lr": "improved, strict LR check",
               "faithful": "faithful (the paper)", "faithful_integer": "faithful, integer stage"}
def readme_markers(name: str) -> tuple[str, str]:
    """The README's start and end markers of block ``name``: a benchmark's (from ``reports/benchmarks/<name>.json``)
    or one of :data:`README_TABLE_BLOCKS` (from ``reports/tables``)."""
    if name in README_TABLE_BLOCKS:
        return f"<!-- {name}:start (written by the main job from reports/tables) -->", f"<!-- {name}:end -->"
    return (f"<!-- {name}-benchmark:start (written by the main job from reports/benchmarks/{name}.json) -->",
            f"<!-- {name}-benchmark:end -->")


def stereo_benchmark_markdown(result: dict) -> str:
    """Return the README's table of the stereo benchmark (``reports/benchmarks/stereo.json``).

    Per matcher: median time, ratio to SGBM (the median of per-run ratios), the slowest run
    over the median (timing stability), the target of :data:`STEREO_SPEED_TARGETS` where there is one, and the
    Motorcycle metrics with missing disparities filled.
    """
    rows = result["matchers"]
    lines = [f"Motorcycle {result['image_size'][0]} x {result['image_size'][1]}, {result['max_disparity']} "
             f"disparities, OpenCV {result['opencv']} with {result['opencv_threads']} threads, median of "
             f"{result['repeats']} runs; the ratio is to SGBM timed right before each run.", "",
             "| matcher | median ms | x SGBM | target | slowest / median | filled bad-2 % | bad-0.5 % | avgerr px "
             "| density |", "|---|---|---|---|---|---|---|---|---|"]
    for key, label in STEREO_ROWS.items():
        if key not in rows:
            continue
        r, m = rows[key], rows[key]["metrics"]
        target = STEREO_SPEED_TARGETS.get(key)
        verdict = "" if target is None else f"<= {target:g}x: {'met' if r['ratio_to_sgbm'] <= target else 'not met'}"
        lines.append(f"| {label} | {1e3 * r['median_s']:.0f} | {r['ratio_to_sgbm']:.1f} | {verdict} | "
                     f"{max(r['times_s']) / r['median_s']:.2f} | {m['filled']['bad_2']:.2f} | "
                     f"{m['filled']['bad_0.5']:.2f} | {m['filled']['avgerr']:.2f} | {m['density']:.3f} |")
    return "\n".join(lines)


def batch_benchmark_markdown(result: dict) -> str:
    """Return the README's lines on the batch benchmark (``reports/benchmarks/batch.json``)."""
    serial, batch_ = result["serial"], result["batch"]
    target = result["targets"]
    met = result["targets_met"]
    return (f"In the committed run ({result['sets']} sets, {result['method']}, {result['workers']} workers, median of "
            f"{result['repeats']} of {result['repeats_asked']} pairs, 1-minute load "
            f"{result['load_average_1min']['before']:.1f} before): serial {serial['sets_per_s']:.1f} sets/s, batch "
            f"{batch_['sets_per_s']:.1f} sets/s, x{result['ratio_batch_to_serial']:.2f} (target "
            f">= {target['ratio_at_least']:g}: {'met' if met['ratio'] else 'not met'}); the engine's overhead "
            f"{1e3 * result['overhead_per_set_s']:.1f} ms of wall time per set (target < "
            f"{1e3 * target['overhead_per_set_below_s']:g} ms: {'met' if met['overhead'] else 'not met'}) and "
            f"{1e3 * result['cpu_overhead_per_set_s']:.1f} ms of CPU, and a set took "
            f"x{result['set_slowdown_in_workers']:.2f} its serial time in a worker; CPU seconds bound the ratio two "
            f"idle cores would allow at x{result['ratio_bound_on_idle_cores']:.2f}. The cluster started in "
            f"{result['cluster_start_s']:.1f} s and its workers warmed up in {result['worker_warmup_s']:.1f} s.")


#: README blocks the main job writes: benchmark name -> renderer of its JSON.
README_BLOCKS = {"stereo": stereo_benchmark_markdown, "batch": batch_benchmark_markdown}


def _findings(tables: Path) -> str:
    from retinalib.evaluation.readme_findings import findings_markdown

    return findings_markdown(tables)


#: README blocks written from the notebooks' tables: name -> renderer of ``reports/tables``.
README_TABLE_BLOCKS = {"findings": _findings}


#: The page each block lives on (the README keeps the findings; the benchmarks' figures are on their docs pages).
BLOCK_PAGES = {"findings": "README.md", "stereo": "docs/benchmarks.md", "batch": "docs/batch.md"}


def block_page(name: str) -> Path:
    """The file (under :data:`ROOT`) that holds block ``name``."""
    return ROOT / BLOCK_PAGES[name]


def update_readme_block(readme: Path, name: str, text: str) -> bool:
    """Replace the text of block ``name`` (:func:`readme_markers`) in ``readme`` atomically; return whether it changed."""
    from retinalib.io.files import atomic_write_text

    start_marker, end_marker = readme_markers(name)
    old = readme.read_text()
    start, end = old.index(start_marker) + len(start_marker), old.index(end_marker)
    new = old[:start] + "\n" + text + "\n" + old[end:]
    if new != old:
        atomic_write_text(readme, new)
    return new != old


#: Terms the figures and tables use, defined once for a reader of ``reports/index.md``.
GLOSSARY = {
    "e1": "3-D registration error (eq. 21): RMS distance between the reconstruction and the true points after the "
          "best similarity alignment (rotation, translation, scale, or its mirror image, which affine cameras cannot tell "
          "apart), divided by the RMS size of the true points. "
          "Dimensionless; 0 is exact; the reproduction table counts e1 < 0.1 as usable.",
    "e2": "Surface approximation error (the project's form of eq. 22): RMS distance of the reconstructed points to "
          "their fitted sphere, divided by its radius. Needs no truth, which is why the paper selects distortion "
          "models by it (table II). The paper writes eq. 22 as a signed sum of M^T Q M (table2_e2_as_written).",
    "δ/Dz": "Relative depth (eq. 7): the relief of the visible retina along the viewing axis divided by the camera "
            "distance. The affine camera is a good model when it is small (the paper: 3-6 % for one ETDRS field).",
    "σ4/σ3": "Ratio of the 4th to the 3rd singular value of the centred measurement matrix W. Exact affine views "
             "give rank 3, so this ratio measures how far the data are from affine.",
    "upgrade collapse": "The Euclidean upgrade (eq. 16) flattened the depth axis of an affine reconstruction "
                        f"(flatness below {FLATNESS_LIMIT:g}): its curvature is meaningless, and tables say \"collapsed\".",
    "ABA / CABA / CABA-LDU": "Affine bundle adjustment (eq. 11); with the ellipsoid prior (eq. 12, weight rho); "
                             "and with one lens-distortion model of table I updated too (eq. 13-15, LDU(1)-(5)).",
    "persp-caba-ldu": "The calibrated perspective route (beyond the paper): pinhole cameras, a start from the data "
                      "alone, the sphere prior and a distortion model chosen by BIC.",
    "BIC": "Bayesian information criterion of the reprojection residuals, N ln(RSS / N) + p ln N: lower is better; "
           "each extra distortion coefficient must lower the residuals by more than the ln N it costs.",
    "curvature (eq. 23)": "The angle 2 arcsin(l / 2R) that a chord of length l subtends at the centre of the "
                          "fitted sphere of radius R, for the vertical, horizontal and largest chords.",
    "noise": "Image noise is a standard deviation σ in px; fig. 7 plots its variance σ² in px², as the paper does.",
    "bad-t, filled / as bad": "Middlebury stereo metrics: the percentage of pixels whose disparity is off by more "
                              "than t px. A missing disparity counts as bad (\"as bad\"), or is first filled from "
                              "its background neighbour (\"filled\"); avgerr is the mean absolute error (px).",
}


def write_index(reports: Path = REPORTS, timings: dict | None = None) -> Path:
    """Write ``reports/index.md`` listing every figure and table with its caption, and the glossary."""
    lines = ["# retinalib reports", "", "Regenerated by `bash scripts/reports.sh`; do not edit by hand.", ""]
    if (reports / "tables" / "reproduction.md").exists():
        lines += ["- [Reproduction table: the paper's claims against ours](tables/reproduction.md)", ""]
    for kind in ("figures", "tables", "benchmarks"):
        base = reports / kind
        for captions in sorted(base.glob("*/captions.json")):
            lines += [f"## {kind}: {captions.parent.name}", ""]
            for name, caption in sorted(json.loads(captions.read_text()).items()):
                lines.append(f"- [{name}]({kind}/{captions.parent.name}/{name}): {caption}")
            lines.append("")
    bench = sorted((reports / "benchmarks").glob("*.json"))
    if bench:
        lines += ["## benchmark scripts", ""] + [f"- [{p.name}](benchmarks/{p.name})" for p in bench] + [""]
    lines += ["## glossary", ""] + [f"- **{term}**: {text}" for term, text in GLOSSARY.items()] + [""]
    if timings:
        lines += ["## run times", "", f"Each notebook's own wall time, on one thread; {' and '.join(RUN_ALONE)} ran "
                  "alone (each with two processes of its own), the others two at a time, one per core, longest "
                  "first.", ""] \
            + [f"- {k}: {v:.1f} s" for k, v in timings.items()] + [""]
    path = reports / "index.md"
    from retinalib.io.files import atomic_write_text

    reports.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, "\n".join(lines))
    return path


#: Where ``--quick`` writes unless told otherwise (ignored by git): never over the committed full run.
QUICK_REPORTS = ROOT / "reports" / "quick"


#: Notebooks that run alone: each starts two processes of its own (02's sweep pool, 07's batch cluster) and
#: 07 times its batch. Every other notebook runs on one core, two at a time (:func:`notebook_schedule`).
RUN_ALONE = ("02", "07")

#: The one-core notebooks, longest first (main job of 2026-12-24, one thread each: 04 86 s, 03b 79 s, 06 77 s,
#: 08 73 s, 05 30 s, 03 12 s, 01 4 s): the two cores take the next as each one finishes, so the long ones
#: do not meet at the end. A notebook not listed runs after these.
ONE_CORE_ORDER = ("04", "03b", "06", "08", "05", "03_", "01")

#: The thread counts of every notebook's kernel in the main job: one BLAS and one numba thread. Two
#: notebooks side by side then each have a core, and a kernel computes the same whatever runs beside it (a
#: BLAS reduction split over threads sums in another order under load). Measured here: 06 runs in 77 s on
#: one thread, 115 s on two (its parallel stereo kernels and BLAS oversubscribe two shared cores), with the
#: same tables; 02 in 131 s against 147 s.
NOTEBOOK_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                        "NUMBA_NUM_THREADS": "1"}


def notebook_schedule(sources: list[Path]) -> tuple[list[Path], list[Path]]:
    """Return ``(alone, side_by_side)``: the :data:`RUN_ALONE` notebooks in run order, then the others in
    :data:`ONE_CORE_ORDER` (unlisted ones last, in run order), for two cores to share."""
    alone = [s for s in sources if s.stem.startswith(RUN_ALONE)]
    rest = [s for s in sources if s not in alone]

    def rank(source: Path) -> int:
        return next((i for i, p in enumerate(ONE_CORE_ORDER) if source.stem.startswith(p)), len(ONE_CORE_ORDER))

    return alone, sorted(rest, key=rank)


def _execute_job(job) -> tuple[str, float]:
    """:func:`execute_notebook` of one ``(source, quick, reports, parameters)`` in a worker process."""
    return job[0].stem, execute_notebook(*job, environment=NOTEBOOK_ENVIRONMENT)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Regenerate notebooks, figures, tables and benchmarks.")
    parser.add_argument("--quick", action="store_true",
                        help="QUICK = True in every notebook (fewer trials); writes to reports/quick/ unless --out")
    parser.add_argument("--out", default=None,
                        help="reports folder (default reports/, or reports/quick/ with --quick); the notebooks get it "
                             f"through ${REPORTS_ENV}")
    parser.add_argument("--only", nargs="+", default=None, metavar="NN",
                        help="run only the notebooks whose name starts with these prefixes (e.g. --only 02 03b); "
                             "the reproduction table and benchmarks are then skipped")
    parser.add_argument("--no-benchmarks", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else (QUICK_REPORTS if args.quick else REPORTS)
    out = out.resolve()
    os.environ[REPORTS_ENV] = str(out)  # the notebooks' kernels inherit it (retinalib.viz.plotting.reports_dir)
    sources = notebook_sources()
    if args.only:
        sources = [s for s in sources if any(s.stem.startswith(p) for p in args.only)]
        if not sources:
            parser.error(f"--only {' '.join(args.only)}: no notebook matches "
                         f"({', '.join(s.stem for s in notebook_sources())})")
    timings = {}
    alone, side_by_side = notebook_schedule(sources)
    jobs = {s: (s, args.quick, out, {"OUT_DIR": str(out / "set")} if s.stem.startswith("01") and out != REPORTS
                else {}) for s in sources}
    for source in alone:
        print(f"[reports] {source.name}", flush=True)
        timings[source.stem] = execute_notebook(*jobs[source], environment=NOTEBOOK_ENVIRONMENT)
    if side_by_side:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        print(f"[reports] two at a time: {', '.join(s.name for s in side_by_side)}", flush=True)
        with ProcessPoolExecutor(min(2, len(side_by_side))) as pool:
            for done in as_completed([pool.submit(_execute_job, jobs[s]) for s in side_by_side]):
                stem, seconds = done.result()
                print(f"[reports] {stem} done ({seconds:.0f} s)", flush=True)
                timings[stem] = seconds
        timings = {s.stem: timings[s.stem] for s in sources}  # run order in the index
    if args.only:
        return 0
    from retinalib.evaluation.reproduction import write_reproduction_table

    print(f"[reports] wrote {write_reproduction_table(out)}")
    if not args.quick and out == REPORTS:  # the README quotes the committed full run only
        for name, render in README_TABLE_BLOCKS.items():
            if update_readme_block(block_page(name), name, render(out / "tables")):
                print(f"[reports] {BLOCK_PAGES[name]}: the {name} written from the tables")
    if not args.no_benchmarks:
        # (script, quick arguments, full-run arguments): three repeats give a median in the main job's budget (10
        # minutes on 2 cores): the sequence on 6 frames, the batch on 120 sets within 45 s
        for script, quick_args, full_args in (("bundle.py", ["--quick"], ["--repeats", "3"]),
                                              ("stereo.py", ["--repeats", "2"], ["--repeats", "5"]),
                                              ("correspondences.py", ["--repeats", "1"], ["--repeats", "3"]),
                                              ("sequence.py", ["--repeats", "1", "--frames", "3"],
                                               ["--repeats", "3", "--frames", "6"]),
                                              ("batch.py", ["--repeats", "1", "--sets", "20"],
                                               ["--repeats", "3", "--sets", "120", "--budget-s", "45"]),
                                              ("first_command.py", ["--repeats", "1"], ["--repeats", "3"])):
            t0 = time.perf_counter()
            name = script.replace(".py", ".json")
            cmd = [sys.executable, str(ROOT / "benchmarks" / script), "--out", str(out / "benchmarks" / name)]
            subprocess.run(cmd + (quick_args if args.quick else full_args), check=True, cwd=ROOT)
            timings[f"benchmarks/{script}"] = time.perf_counter() - t0
    if not (args.no_benchmarks or args.quick) and out == REPORTS:  # the README quotes the committed full run only
        for name, render in README_BLOCKS.items():
            result = json.loads((out / "benchmarks" / f"{name}.json").read_text())
            if update_readme_block(block_page(name), name, render(result)):
                print(f"[reports] {BLOCK_PAGES[name]}: the {name} benchmark's figures updated")
    print(f"[reports] wrote {write_index(out, timings=timings)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
