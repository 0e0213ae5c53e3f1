"""Benchmark: the cohort batch on a 2-worker Dask LocalCluster against the serial loop over the same sets (#16).

Writes ``reports/benchmarks/batch.json``. The sets are ``--sets`` (default 200) eyes of the
synthetic cohort (``retinalib.synthetic.cohort``, seed 0, its default ranges: 40-120 points,
persp-caba-ldu, the default method), written once to a temporary folder.

Threads: this process and every worker run with one numba / BLAS / OpenMP thread
(``NUMBA_NUM_THREADS`` etc. set to 1 here before numpy is imported, and by
``retinalib.apps.dask_tasks.WORKER_ENVIRONMENT`` in the workers), and each worker has one task thread;
2 workers on 2 cores therefore never oversubscribe, and the serial loop is one core's work.

Timed, median of ``--repeats`` runs of each, run alternately (serial, then batch) so that
a change of the machine's load hits both:

* serial: :func:`retinalib.apps.batch.process_set` over the sets in this process (warmed up by one
  untimed set: numba's cached kernels loaded);
* batch: :func:`retinalib.apps.batch.run_batch` into a fresh results folder on a LocalCluster started
  once (its start and the workers' warm-up are timed apart and reported): discovery, hashing,
  the tasks, the journal (an fsync per row) and the Parquet / CSV table.

Reported: sets per second of each, their ratio (target >= 1.7 on 2 cores) and the engine's
overhead per set, ``(workers x batch wall time - sum of the sets' own run times) / sets``
(target < 50 ms): the worker time the batch spends on anything but computing sets (scheduling,
transfers, idle workers at the tail, the main process's bookkeeping); and the sets' slowdown in
the workers, the sum of their run times there over the serial loop's time (above 1 when something
else took the cores while they ran: the engine's own threads, another process). Also the round
trip of no-op tasks on the same cluster, and the end-to-end rate counting the cluster's start.

The 2 cores may be shared (a busy machine makes wall-clock ratios noisy), so CPU seconds are
recorded too (``time.process_time`` here, ``getrusage`` in each worker): the batch's extra CPU
per set over the serial loop (``cpu_overhead_per_set_s``) and the ratio two idle cores would
allow (``ratio_bound_on_idle_cores``: twice the serial CPU over all the batch's CPU), with the
1-minute load average before and after.

A repeat is not started when it would end past ``--budget-s`` (default 70 s; the main job runs 120 sets
within 45 s); the JSON says how many ran (``repeats``) of those asked.

Usage: ``python benchmarks/batch.py [--sets 200] [--repeats 3] [--workers 2] [--budget-s 70]``.
"""

from __future__ import annotations

import os

for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"  # before numpy and numba load: one thread, like each worker

import argparse  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from retinalib._version import __version__  # noqa: E402
from retinalib.apps import batch, dask_tasks  # noqa: E402
from retinalib.io.files import write_json  # noqa: E402
from retinalib.synthetic.cohort import write_cohort  # noqa: E402

SEED = 0
TARGET_RATIO = 1.7
TARGET_OVERHEAD_S = 0.05


def _noop(i):
    return i


def _warm(folder):
    return batch.process_set(folder)["runtime_s"]


def _cpu_s() -> float:
    """CPU seconds (user + system, all threads) of the calling process."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _workers_cpu_s(client) -> float:
    return sum(client.run(_cpu_s).values())


def _one_pair(client, sets: Path, folders, out: Path, n_workers: int) -> dict:
    """One serial loop, then one batch: wall and CPU seconds of each, and the batch's overhead per set."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for folder in folders:
        batch.process_set(folder)
    serial_wall, serial_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    workers0 = _workers_cpu_s(client)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    summary = batch.run_batch(sets, out, client=client)
    batch_wall, main_cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    workers_cpu = _workers_cpu_s(client) - workers0
    busy = sum(row["runtime_s"] for row in summary.rows)
    n = len(folders)
    return {"serial_s": serial_wall, "batch_s": batch_wall, "serial_cpu_s": serial_cpu,
            "batch_cpu_s": workers_cpu + main_cpu, "batch_main_process_cpu_s": main_cpu,
            "sum_of_set_runtimes_s": busy, "set_slowdown_in_workers": busy / serial_wall,
            "overhead_per_set_s": (n_workers * batch_wall - busy) / n,
            "cpu_overhead_per_set_s": (workers_cpu + main_cpu - serial_cpu) / n, "failed_sets": summary.n_failed}


def run(n_sets: int, repeats: int, n_workers: int, budget_s: float) -> dict:
    started, load_before = time.perf_counter(), os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="retinalib-batch-bench-") as tmp:
        sets = Path(tmp) / "sets"
        write_cohort(sets, n_sets, seed=SEED)
        folders = [s.folder for s in batch.discover_sets(sets)]
        batch.process_set(folders[0])  # numba's cached kernels loaded in this process
        t0 = time.perf_counter()
        with dask_tasks.dask_client(n_workers=n_workers, dashboard=False) as client:
            start_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            client.run(_warm, str(folders[0]))  # the same warm-up in every worker
            warm_s = time.perf_counter() - t0
            pairs = []
            for r in range(repeats):
                if pairs and time.perf_counter() - started + pairs[-1]["serial_s"] + pairs[-1]["batch_s"] > budget_s:
                    break  # another pair would overrun the main job's budget: fewer repeats, said in the JSON
                pairs.append(_one_pair(client, sets, folders, Path(tmp) / f"out{r}", n_workers))
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(n_sets), pure=False))
            noop_s = time.perf_counter() - t0
    med = {k: statistics.median(p[k] for p in pairs) for k in pairs[0]}
    ratio, overhead = med["serial_s"] / med["batch_s"], med["overhead_per_set_s"]
    return {
        "benchmark": f"cohort batch: {n_sets} synthetic sets, serial loop vs {n_workers}-worker Dask LocalCluster",
        "retinalib_version": __version__,
        "sets": n_sets, "repeats": len(pairs), "repeats_asked": repeats, "budget_s": budget_s,
        "workers": n_workers, "cores": dask_tasks.default_workers(), "method": batch.DEFAULT_METHOD,
        "cohort": {"seed": SEED, "points_per_set": "40-120 (cohort default)", "failed_sets": pairs[0]["failed_sets"]},
        "threads": "1 numba / BLAS / OpenMP thread in this process and in each worker; 1 task thread per worker",
        "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
        "serial": {"median_s": med["serial_s"], "sets_per_s": n_sets / med["serial_s"]},
        "batch": {"median_s": med["batch_s"], "sets_per_s": n_sets / med["batch_s"]},
        "ratio_batch_to_serial": ratio,
        "overhead_per_set_s": overhead,
        # a set's wall time in a worker over its time in the serial loop: what else took the cores meanwhile
        # (the engine's own threads, another process), or the two cores slowing each other down
        "set_slowdown_in_workers": med["set_slowdown_in_workers"],
        # CPU seconds do not depend on what else the machine runs: the batch's extra CPU per set, and the ratio
        # two otherwise idle cores would allow (all its CPU work spread over them)
        "cpu_overhead_per_set_s": med["cpu_overhead_per_set_s"],
        "ratio_bound_on_idle_cores": n_workers * med["serial_cpu_s"] / med["batch_cpu_s"],
        "runs": pairs,
        "cluster_start_s": start_s, "worker_warmup_s": warm_s,
        "end_to_end_sets_per_s": n_sets / (start_s + warm_s + med["batch_s"]),
        "noop_task_round_trip_s": noop_s / n_sets,
        "targets": {"ratio_at_least": TARGET_RATIO, "overhead_per_set_below_s": TARGET_OVERHEAD_S},
        "targets_met": {"ratio": ratio >= TARGET_RATIO, "overhead": overhead < TARGET_OVERHEAD_S},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--budget-s", type=float, default=70.0,
                        help="no further repeat is started once it would end past this many seconds")
    parser.add_argument("--out", default="reports/benchmarks/batch.json")
    args = parser.parse_args(argv)
    result = run(args.sets, args.repeats, args.workers, args.budget_s)
    print(f"serial {result['serial']['sets_per_s']:.2f} sets/s, batch {result['batch']['sets_per_s']:.2f} sets/s: "
          f"x{result['ratio_batch_to_serial']:.2f}; overhead {1000 * result['overhead_per_set_s']:.1f} ms per set")
    print(f"wrote {write_json(args.out, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
