"""Many short jobs on Dask distributed: the cluster, and tasks of several jobs whose results come back one by one.

The cohort batch (:mod:`retinalib.apps.batch`) runs each set as a job: a picklable function of one
argument that returns a dict and never raises. A Dask task costs about 6 ms of CPU between the
scheduler, the worker and the client, so a job of 0.1 s run as a task of its own spends 5 % of a
2-core machine on scheduling. :func:`run_tasks` therefore puts several jobs in a task
(:func:`task_sizes`: long tasks first, single jobs last) and sends each job's result to the client
as a worker event the moment it is done, so the caller can record it then and not when the whole
task ends.
"""

from __future__ import annotations

import contextlib
import os
import time

from retinalib.errors import InputError, argument

#: Seconds to wait for a ``--scheduler`` before saying it cannot be reached.
CONNECT_TIMEOUT_S = 5.0
#: The most jobs one Dask task runs (see :func:`task_sizes`).
MAX_JOBS_PER_TASK = 8

#: Environment of each LocalCluster worker process, set before it starts: one worker thread per
#: process and one numba / BLAS thread per worker, so that N workers on N cores do not oversubscribe.
WORKER_ENVIRONMENT = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                      "MKL_NUM_THREADS": "1"}

#: Dask settings of the LocalCluster's scheduler (in this process), nannies and workers: the event loops'
#: 20 ms watchdog tick and the workers' 10 ms statistical profiler took 0.61 CPU seconds per 5 s at rest
#: (a 2-worker cluster: 6 % of 2 cores, busy or not); at 1 s and 100 ms, 0.18 s. The dashboard's
#: profile keeps a sample every 100 ms.
LOCAL_CLUSTER_CONFIG = {"distributed.admin.tick.interval": "1s", "distributed.worker.profile.interval": "100ms"}


def default_workers() -> int:
    """One worker per usable core."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None, dashboard: bool = True):
    """Yield a ``distributed.Client``: on the running ``scheduler`` address, or on a new LocalCluster.

    The LocalCluster has ``n_workers`` (default one per core) worker processes of one thread each
    (:data:`WORKER_ENVIRONMENT`, :data:`LOCAL_CLUSTER_CONFIG`); its dashboard takes a free port. An
    unreachable scheduler is an :class:`~retinalib.errors.InputError` after :data:`CONNECT_TIMEOUT_S`.
    """
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        from distributed.comm import parse_address

        try:
            protocol, location = parse_address(scheduler)
        except (ValueError, TypeError) as exc:
            raise InputError(f"{argument('scheduler')} {scheduler!r}: not an address ({exc}); e.g. tcp://host:8786") from None
        if protocol not in ("tcp", "tls", "ws", "wss") or not location or ":" not in location:
            raise InputError(f"{argument('scheduler')} {scheduler!r}: not a scheduler address; e.g. tcp://host:8786")
        try:
            client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
        except (OSError, ValueError, TypeError) as exc:
            raise InputError(f"{argument('scheduler')} {scheduler}: cannot connect ({str(exc).splitlines()[0][:160]})") from None
        with client:
            yield client
        return
    environ = {f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in WORKER_ENVIRONMENT.items()}
    # the nannies set these in this process's own environment before spawning (os.environ.update): put
    # ours back, or this process's numba would later launch, or re-read, one thread only (and fail)
    saved = {k: os.environ.get(k) for k in WORKER_ENVIRONMENT}
    try:
        with dask.config.set({**environ, **LOCAL_CLUSTER_CONFIG}):
            # without a dashboard: distributed still starts the scheduler's HTTP server (health routes) on
            # dashboard_address, and None means its default :8787 (dask/distributed#8136, #7207); a free
            # local port with the dashboard switched off opens no dashboard and never 8787
            cluster = LocalCluster(n_workers=n_workers or default_workers(), threads_per_worker=1, processes=True,
                                   dashboard_address=":0" if dashboard else "127.0.0.1:0",
                                   scheduler_kwargs=None if dashboard else {"dashboard": False},
                                   silence_logs=logging.ERROR)
    finally:
        _restore_environment(saved)
    try:
        with cluster, Client(cluster, set_as_default=False) as client:
            yield client
    finally:  # a worker the nannies restarted (after a crash) wrote its environment here again
        _restore_environment(saved)


def _restore_environment(saved: dict) -> None:
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def task_sizes(n_jobs: int, n_slots: int, largest: int = MAX_JOBS_PER_TASK) -> list[int]:
    """Jobs per task, in submission order: a quarter of each slot's share of the jobs still left
    (guided self-scheduling), at most ``largest`` and at least 1.

    Dask starts tasks in submission order, so the first tasks are long (few scheduling costs) and
    the last are single jobs, so that no worker waits long for another's last task.
    """
    sizes, left = [], int(n_jobs)
    while left > 0:
        sizes.append(max(1, min(largest, left // (4 * max(n_slots, 1)))))
        left -= sizes[-1]
    return sizes


def run_jobs(function, jobs, topic: str | None = None) -> list:
    """One task's work: ``[(key, function(arg)) for key, arg in jobs]``, one job after another.

    With ``topic``, in a Dask worker, each job's key and result are also sent to the client as a
    worker event (``log_event``) the moment the job is done, as JSON text (msgpack, the events'
    transport, turns lists into tuples and refuses strings that are not UTF-8, such as a path's raw
    bytes). The returned list is the record: an event lost, unsendable or repeated changes nothing
    (:func:`run_tasks` keeps the first result of each key). Keys are strings.
    """
    import json

    worker = _this_worker() if topic else None
    done = []
    for key, arg in jobs:
        done.append((key, function(arg)))
        if worker is not None:
            try:
                worker.log_event(topic, {"job": json.dumps({"key": key, "result": done[-1][1]}, sort_keys=True)})
            except Exception:  # noqa: BLE001 - a result JSON cannot hold still comes back with the task
                pass
    return done


def _this_worker():
    from distributed import get_worker

    try:
        return get_worker()
    except ValueError:  # not in a worker (called directly): nobody to tell
        return None


def run_tasks(client, jobs: list, function, commit, failed) -> None:
    """Run the ``(key, arg)`` pairs ``jobs`` on ``client`` as ``function(arg)``; ``commit(key, result)`` once per key.

    Jobs are submitted in the order given (put the longest first) in tasks of :func:`task_sizes`
    jobs for the cluster's threads. Each result is committed when its event arrives
    (:func:`run_jobs`); a finished task's own result then supplies any job whose event has not
    come. A task of several jobs that fails on the cluster (a job raised, or killed its worker) runs
    its uncommitted jobs again, each in a task of its own, so one bad job costs no other its
    result; for a single job that fails the result is ``failed(key, why)``. ``commit`` is called
    from the calling thread only. On Ctrl-C the results already received are committed and the
    tasks still running are cancelled.
    """
    import queue
    import uuid

    slots = max(1, sum(client.nthreads().values()))
    topic = f"retinalib-jobs-{uuid.uuid4().hex}"
    inbox: queue.Queue = queue.Queue()  # ("job", (key, result)) from the events, ("done", future) from the futures
    client.subscribe_topic(topic, lambda event: inbox.put(("job", _event_job(event))))
    tasks: dict = {}
    waiting = {key for key, _ in jobs}

    def submit(part):
        future = client.submit(run_jobs, function, part, topic, pure=False,
                               key=f"retinalib-jobs-{part[0][0]}-{len(part)}-{time.time_ns()}")
        tasks[future] = part
        future.add_done_callback(lambda f: inbox.put(("done", f)))

    def take(key, result):
        if key in waiting:
            waiting.discard(key)
            commit(key, result)

    try:
        start = 0
        for size in task_sizes(len(jobs), slots):
            submit(jobs[start:start + size])
            start += size
        while tasks:
            try:
                kind, value = inbox.get(timeout=0.5)  # a timeout, so that Ctrl-C is seen at once
            except queue.Empty:
                continue
            if kind == "job":
                take(*value)
                continue
            part = tasks.pop(value)
            try:
                results = value.result()
            except Exception as exc:  # noqa: BLE001 - never a crash of the caller's loop
                left = [job for job in part if job[0] in waiting]
                if len(part) > 1:
                    for job in left:
                        submit([job])
                    continue
                why = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                results = [(key, failed(key, why)) for key, _ in left]
            for key, result in results:
                take(key, result)
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt):  # what reached this process is kept
            while not inbox.empty():
                kind, value = inbox.get_nowait()
                if kind == "job":
                    take(*value)
        with contextlib.suppress(Exception):
            client.cancel(list(tasks))
        raise
    finally:
        with contextlib.suppress(Exception):  # the client may be closing (Ctrl-C): nothing left to unsubscribe
            client.unsubscribe_topic(topic)


def _event_job(event) -> tuple:
    """The ``(key, result)`` a worker event of :func:`run_jobs` carries; ``(None, None)`` for anything else."""
    import json

    message = event[1] if isinstance(event, (tuple, list)) and len(event) == 2 else None
    try:
        job = json.loads(message["job"])
        return job["key"], job["result"]
    except (TypeError, KeyError, ValueError):
        return None, None
