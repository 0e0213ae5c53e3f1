"""The cohort batch (issue #16) on a real Dask LocalCluster of 2 worker processes.

One cluster serves the module. Acceptance: rows equal to the serial loop, row for row; a corrupt
set is an error row; a rerun does no work; an interrupted batch resumes with every row once;
bad input (empty SETS_DIR, a set with missing files, an unreachable scheduler, an --out that is
a file) is a clear one-line error.
"""

import json
import os
import shutil
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

from retinalib.apps import batch, dask_tasks
from retinalib.cli.main import main
from retinalib.errors import InputError
from retinalib.findings import Finding
from retinalib.synthetic.cohort import write_cohort

N_EYES = 6


#: This process's environment before any cluster started (the worker settings must not leak into it).
_ENV_BEFORE = {k: os.environ.get(k) for k in dask_tasks.WORKER_ENVIRONMENT}


@pytest.fixture(scope="module")
def client():
    with dask_tasks.dask_client(n_workers=2, dashboard=False) as c:
        yield c


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """Six synthetic eyes, a corrupt set (bad number in the CSV) and a set without its sidecar."""
    root = tmp_path_factory.mktemp("cohort")
    write_cohort(root, N_EYES, seed=7)
    bad = root / "eye_corrupt"
    shutil.copytree(root / "eye_0000", bad)
    text = (bad / "correspondences.csv").read_text().splitlines()
    text[3] = text[3].rsplit(",", 1)[0] + ",12.5.3"
    (bad / "correspondences.csv").write_text("\n".join(text) + "\n")
    lonely = root / "eye_nosidecar"
    lonely.mkdir()
    shutil.copy(root / "eye_0001" / "correspondences.csv", lonely)
    return root


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k != "runtime_s"} == {k: v for k, v in b.items() if k != "runtime_s"}


@pytest.fixture(scope="module")
def first_run(cohort, client, tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    return out, batch.run_batch(cohort, out, client=client)


def test_batch_equals_serial_loop_row_for_row(cohort, first_run):
    out, summary = first_run
    serial = batch.serial_rows(cohort)
    table = batch.read_table(out)
    assert [r["set_id"] for r in table] == sorted(p.name for p in cohort.iterdir() if p.is_dir())
    assert len(table) == len(serial) == N_EYES + 2
    for got, want in zip(table, serial, strict=True):
        assert _same(got, want), (got, want)
    assert summary.n_computed == N_EYES + 2 and summary.n_failed == 2
    ok = [r for r in table if r["status"] == "ok"]
    assert len(ok) >= N_EYES - 1  # the cohort's own geometry may defeat one eye; what fails is reported
    assert all(r["length_unit"] == "mm" and 8 < r["radius"] < 16 for r in ok)  # the sidecar's metric scale


def test_workers_run_one_thread_each(client):
    env = client.run(lambda: {k: os.environ.get(k) for k in dask_tasks.WORKER_ENVIRONMENT})
    assert len(env) == 2 and all(e == dask_tasks.WORKER_ENVIRONMENT for e in env.values())
    assert all(n == 1 for n in client.nthreads().values())


def test_the_local_cluster_runs_with_the_light_watchdog_and_profiler(client):
    """The settings that took the cluster's idle CPU from 0.61 to 0.18 s per 5 s reach every worker."""
    import dask

    got = client.run(lambda: {k: dask.config.get(k) for k in dask_tasks.LOCAL_CLUSTER_CONFIG})
    assert len(got) == 2 and all(v == dask_tasks.LOCAL_CLUSTER_CONFIG for v in got.values())


@pytest.mark.parametrize("n_jobs, n_slots", [(1, 2), (7, 2), (30, 2), (120, 2), (1000, 2), (120, 16), (5, 1)])
def test_tasks_take_fewer_sets_as_the_batch_ends(n_jobs, n_slots):
    sizes = dask_tasks.task_sizes(n_jobs, n_slots)
    assert sum(sizes) == n_jobs and all(1 <= s <= dask_tasks.MAX_JOBS_PER_TASK for s in sizes)
    assert sizes == sorted(sizes, reverse=True)  # long tasks first, single sets last
    assert sizes[-min(n_slots, n_jobs):] == [1] * min(n_slots, n_jobs)  # no slot waits on a long last task
    if n_jobs >= 120 and n_slots == 2:
        assert len(sizes) <= n_jobs / 3  # the scheduler's cost per set cut by 3 or more


def test_each_row_of_a_task_reaches_the_client_when_its_set_is_done(cohort, client):
    """A task of three sets sends each row as an event when that set finishes, before the task ends."""
    import functools
    import queue

    events: queue.Queue = queue.Queue()
    topic = f"test-rows-{time.time_ns()}"
    client.subscribe_topic(topic, events.put)
    try:
        jobs = [(f"eye_{i:04d}", (str(cohort / f"eye_{i:04d}"), "")) for i in range(3)]
        future = client.submit(dask_tasks.run_jobs, functools.partial(batch.process_job, None), jobs, topic,
                               pure=False)
        done = future.result()
        ended = time.time()
        got = [events.get(timeout=10) for _ in jobs]
    finally:
        client.unsubscribe_topic(topic)
    rows = [row for _, row in done]
    assert [dask_tasks._event_job(e) for e in got] == done
    assert [k for k, _ in done] == [r["set_id"] for r in rows] == ["eye_0000", "eye_0001", "eye_0002"]
    assert "worker" not in rows[0]  # the event's wrapper, not the row, carries the worker's address
    later = rows[1]["runtime_s"] + rows[2]["runtime_s"]
    assert got[0][0] < ended - 0.5 * later  # the first row left the worker while the other two sets still ran


def _run(client, jobs, function):
    """``run_tasks`` of ``jobs``: {key: result}, each key's commit time, and every key committed (in order)."""
    got, when, order = {}, {}, []

    def commit(key, result):
        got[key], when[key] = result, time.time()
        order.append(key)

    dask_tasks.run_tasks(client, jobs, function, commit, lambda key, why: {"failed": why})
    return got, when, order


def test_each_job_is_committed_once_when_it_ends_not_when_its_task_does(client):
    def nap(key):
        time.sleep(0.1)
        return {"key": key, "end": time.time()}

    jobs = [(f"j{i:02d}", f"j{i:02d}") for i in range(20)]
    assert dask_tasks.task_sizes(20, 2)[0] == 2  # j00 and j01 share the first task
    got, when, order = _run(client, jobs, nap)
    assert sorted(order) == [k for k, _ in jobs] and all(got[k]["key"] == k for k, _ in jobs)
    assert when["j00"] < got["j01"]["end"]  # j00's row arrived while its task mate still ran


def test_a_result_the_events_cannot_carry_comes_with_its_task(client):
    got, _, order = _run(client, [("a", 1), ("b", 2)], lambda x: {"x": x, "not json": {x}})
    assert sorted(order) == ["a", "b"] and got["a"] == {"x": 1, "not json": {1}}


def test_a_failing_job_costs_no_other_job_its_result(client):
    def job(i):
        if i == 3:
            raise ValueError("bad set")
        return {"i": i}

    got, _, order = _run(client, [(f"j{i:02d}", i) for i in range(20)], job)
    assert sorted(order) == [f"j{i:02d}" for i in range(20)]  # each once
    assert got["j03"] == {"failed": "ValueError: bad set"}  # j02 shared its task and kept its result
    assert all(got[f"j{i:02d}"] == {"i": i} for i in range(20) if i != 3)
    row = batch._lost_row((batch.SetInputs("eye_3", Path("/sets/eye_3"), "csv", ()), "sha3"), "persp-caba",
                          got["j03"]["failed"])
    assert row["status"] == "error" and row["inputs_sha256"] == "sha3"
    assert row["error"] == "/sets/eye_3: the task failed on the cluster (ValueError: bad set)"


@pytest.mark.slow
def test_a_job_that_kills_its_worker_once_is_run_again(tmp_path):
    """The worker dies (os._exit) in the middle of a task of two jobs; the cluster restarts it and reruns the task."""
    marker = tmp_path / "died"

    def job(i):
        if i == 1 and not marker.exists():
            marker.write_text("x")
            os._exit(1)
        return {"i": i}

    with dask_tasks.dask_client(n_workers=2, dashboard=False) as own:
        got, _, order = _run(own, [(f"j{i:02d}", i) for i in range(20)], job)
    assert marker.exists() and sorted(order) == [f"j{i:02d}" for i in range(20)]
    assert {k: os.environ.get(k) for k in dask_tasks.WORKER_ENVIRONMENT} == _ENV_BEFORE  # the restart's put back
    assert all(got[f"j{i:02d}"] == {"i": i} for i in range(20))


def test_corrupt_and_incomplete_sets_are_error_rows(first_run):
    out, _ = first_run
    rows = {r["set_id"]: r for r in batch.read_table(out)}
    corrupt, lonely = rows["eye_corrupt"], rows["eye_nosidecar"]
    assert corrupt["status"] == "error" and "eye_corrupt" in corrupt["error"] and "12.5.3" in corrupt["error"]
    assert lonely["status"] == "error" and "no sidecar correspondences.json" in lonely["error"]
    assert corrupt["curvature_deg"] is None and corrupt["reliable"] is None
    csv_lines = (out / batch.TABLE_CSV).read_text().splitlines()
    assert csv_lines[0].split(",") == list(batch.COLUMN_NAMES) and len(csv_lines) == N_EYES + 3


def test_command_and_batch_give_the_same_answer(cohort, first_run, tmp_path):
    out, _ = first_run
    row = next(r for r in batch.read_table(out) if r["set_id"] == "eye_0002")
    assert main(["curvature", str(cohort / "eye_0002" / "correspondences.csv"), "--out", str(tmp_path / "r"),
                 "--quiet"]) in (0, 3)
    result = json.loads((tmp_path / "r" / "result.json").read_text())
    assert result["curvature_deg"]["largest_chord"] == row["curvature_deg"]
    assert result["radius_mm"] == row["radius"] and result["reliable"] == row["reliable"]
    assert result["curvature_sigma_deg"]["largest_chord"] == row["curvature_sigma_deg"]
    assert result["curvature_interval95_deg"]["largest_chord"] == [row["curvature_lo95_deg"], row["curvature_hi95_deg"]]
    assert (result["radius_sigma_mm"], result["reprojection_rms_px"]) == (row["radius_sigma"], row["reprojection_rms_px"])
    assert (result["distortion_model"], result["n_points"], result["warnings"]) == \
        (row["distortion_model"], row["n_points"], row["warnings"])
    assert [Finding(**f).text for f in result["findings"]] == result["warnings"]  # each warning: the message and its remedy
    assert [f["check"] for f in result["findings"]] == row["checks"]


def test_every_check_the_library_can_raise_has_a_short_reason():
    """A new check id without a reason would count its eyes as "other": the table must name every id."""
    import ast

    root = Path(batch.__file__).parents[1] / "curvature"
    ids = set()
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Finding" and node.args \
                    and isinstance(node.args[0], ast.Constant):
                ids.add(node.args[0].value)
    assert len(ids) >= 15, ids  # the scan found the checks
    assert ids <= set(batch.CHECK_REASONS), ids - set(batch.CHECK_REASONS)


def test_reasons_come_from_check_ids_not_from_warning_texts():
    row = batch.empty_row("s", "0", "persp-caba-ldu")
    row.update(status="ok", reliable=False, warnings=["reworded text", "another", "a note"],
               checks=["surface side", "eye size", "assumption"])
    assert batch.reasons(row) == ["sphere centre on the wrong side", "a radius no eye has"]
    row.update(checks=["a check from a newer version"])
    assert batch.reasons(row) == ["other"]
    row.update(reliable=True)
    assert batch.reasons(row) == []
    failed = batch.error_row("s", "0", "persp-caba-ldu", "x.csv: image 2 shares only 3 points with the others")
    assert batch.reasons(failed) == ["too few points shared with the other images"]


def test_a_journal_from_before_the_checks_column_keeps_its_rows_and_their_reasons(cohort, first_run, tmp_path):
    out, _ = first_run
    old = tmp_path / "old"
    old.mkdir()
    rows = [json.loads(line) for line in (out / batch.JOURNAL).read_text().splitlines()]
    legacy = batch.empty_row("eye_gone", "0" * 64, "caba-ldu")  # a set no longer in the folder: never recomputed
    legacy.update(status="ok", reliable=False, warnings=["the fitted radius 30 mm is no human eye's (9-15 mm): ...",
                                                         "a note the old version wrote"])
    for row in [*rows, legacy]:
        del row["checks"]
    (old / batch.JOURNAL).write_text("".join(json.dumps(r) + "\n" for r in [*rows, legacy]))
    done = batch.read_journal(old)
    assert all(len(r["checks"]) == len(r["warnings"]) for r in done.values())
    assert done[("eye_gone", "caba-ldu")]["checks"] == ["eye size", "unknown"]
    assert batch.reasons(done[("eye_gone", "caba-ldu")]) == ["a radius no eye has", "other"]
    current = {(r["set_id"], r["method"]): r for r in rows}
    assert {key: done[key]["checks"] for key in current} == {key: r["checks"] for key, r in
                                                           ((k, v) for k, v in batch.read_journal(out).items())
                                                           if key in current}
    assert batch.plan(batch.discover_sets(cohort), done, batch.DEFAULT_METHOD, retry_failed=False) == []


@pytest.mark.parametrize("method", [None, "persp-caba", "caba-ldu"])
def test_the_batch_requests_what_the_command_parses(cohort, tmp_path, method):
    """The batch builds its request itself: it must be the one the command parses from the same files."""
    from retinalib.cli.main import build_parser
    from retinalib.curvature.request import CurvatureOptions

    chosen = method or batch.DEFAULT_METHOD
    entry, files, options = batch._request(batch.classify_set(cohort / "eye_0002"), chosen)
    parsed = build_parser().parse_args(["curvature", files, "--out", str(tmp_path), "--method", chosen])
    assert entry.__name__ == "curvature_from_csv" and options == CurvatureOptions.from_namespace(parsed)
    images = [str(tmp_path / f"{r}.png") for r in ("F1A", "F1B", "F2A", "F2B")]
    inputs = batch.SetInputs("s", tmp_path, "images", (*map(Path, images), tmp_path / "calibration.json"))
    entry, files, options = batch._request(inputs, chosen)
    parsed = build_parser().parse_args(["curvature-images", *images, "--calibration", str(tmp_path / "calibration.json"),
                                        "--out", str(tmp_path), "--method", chosen])
    assert entry.__name__ == "curvature_from_images" and files == images
    assert options == CurvatureOptions.from_namespace(parsed)


def test_results_folder_inside_the_sets_folder_is_not_a_set(tmp_path, client):
    write_cohort(tmp_path, 2, seed=5)
    summary = batch.run_batch(tmp_path, tmp_path / "results", client=client)
    assert summary.n_sets == 2 and [r["set_id"] for r in summary.rows] == ["eye_0000", "eye_0001"]
    assert batch.run_batch(tmp_path, tmp_path / "results", client=client).n_computed == 0


def test_a_set_folder_given_as_results_folder_is_refused(tmp_path, capsys):
    """``--out`` naming one of the sets would drop that set from the batch and write among its files (#27)."""
    write_cohort(tmp_path, 2, seed=5)
    before = sorted(p.name for p in (tmp_path / "eye_0001").iterdir())
    code, err = _command(["batch", str(tmp_path), "--out", str(tmp_path / "eye_0001"), "--no-dashboard"], capsys)
    assert code == 2 and len(err) == 1 and "--out" in err[0] and "is the set eye_0001" in err[0], err
    assert sorted(p.name for p in (tmp_path / "eye_0001").iterdir()) == before


def test_rerun_does_no_work(cohort, first_run):
    out, _ = first_run
    journal = (out / batch.JOURNAL).read_text()
    # an unreachable scheduler: a rerun that tried to compute anything would fail
    summary = batch.run_batch(cohort, out, scheduler=f"tcp://127.0.0.1:{_free_port()}")
    assert summary.n_computed == 0 and summary.n_skipped == N_EYES + 2
    assert (out / batch.JOURNAL).read_text() == journal


def test_retry_failed_recomputes_only_the_failed(cohort, first_run, client):
    out, _ = first_run
    summary = batch.run_batch(cohort, out, client=client, retry_failed=True)
    assert summary.n_computed == 2 + sum(r["status"] != "ok" for r in summary.rows
                                         if r["set_id"] not in ("eye_corrupt", "eye_nosidecar"))
    assert len(batch.read_table(out)) == N_EYES + 2


def test_changed_inputs_and_torn_journal_line_are_recomputed(cohort, first_run, client, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(first_run[0], out)
    with open(out / batch.JOURNAL, "a") as f:
        f.write('{"set_id": "eye_00')  # a crash while appending
    sets = tmp_path / "sets"
    shutil.copytree(cohort, sets)
    sidecar = json.loads((sets / "eye_0003" / "correspondences.json").read_text())
    sidecar["baseline_mm"] *= 2
    (sets / "eye_0003" / "correspondences.json").write_text(json.dumps(sidecar))
    summary = batch.run_batch(sets, out, client=client)
    assert summary.n_computed == 1
    rows = {r["set_id"]: r for r in batch.read_table(out)}
    before = {r["set_id"]: r for r in batch.read_table(first_run[0])}
    if rows["eye_0003"]["status"] == "ok":
        assert rows["eye_0003"]["radius"] == pytest.approx(2 * before["eye_0003"]["radius"], rel=1e-6)
    assert len(rows) == N_EYES + 2 and batch.read_journal(out).keys() == {(k, batch.DEFAULT_METHOD) for k in rows}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_interrupted_batch_resumes_with_every_row_once(tmp_path, client, capsys):
    """Ctrl-C (a real SIGINT) during ``retinalib batch --scheduler`` on the module's cluster, then a rerun."""
    sets, out = tmp_path / "sets", tmp_path / "out"
    write_cohort(sets, 30, seed=11)

    def interrupt_after_two_rows():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            journal = out / batch.JOURNAL
            if journal.exists() and 2 <= journal.read_text().count("\n") < 20:
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.01)

    watcher = threading.Thread(target=interrupt_after_two_rows, daemon=True)
    watcher.start()
    code, err = _command(["batch", str(sets), "--out", str(out), "--scheduler", client.scheduler.address], capsys)
    watcher.join()
    assert code == 130 and "interrupted" in err[-1] and "every finished row is kept" in err[-1]
    kept = batch.read_journal(out)
    assert 2 <= len(kept) < 30
    assert {r["set_id"] for r in batch.read_table(out)} == {k for k, _ in kept}  # the table holds every finished row
    summary = batch.run_batch(sets, out, client=client)
    assert summary.n_computed == 30 - len(kept)
    table = batch.read_table(out)
    assert [r["set_id"] for r in table] == [f"eye_{i:04d}" for i in range(30)]
    assert (out / batch.JOURNAL).read_text().count("\n") == 30


def _command(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines()


@pytest.mark.slow
def test_bad_input_is_a_one_line_error(tmp_path, capsys, cohort):
    (tmp_path / "empty").mkdir()
    code, err = _command(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and len(err) == 1 and "no set folders" in err[0]
    (tmp_path / "afile").write_text("x")
    code, err = _command(["batch", str(cohort), "--out", str(tmp_path / "afile")], capsys)
    assert code == 2 and len(err) == 1 and "not a folder" in err[0]
    t0 = time.perf_counter()
    code, err = _command(["batch", str(cohort), "--out", str(tmp_path / "o"), "--scheduler",
                          f"tcp://127.0.0.1:{_free_port()}"], capsys)
    assert code == 2 and len(err) == 1 and "--scheduler" in err[0] and "cannot connect" in err[0]
    assert time.perf_counter() - t0 < dask_tasks.CONNECT_TIMEOUT_S + 5
    assert not (tmp_path / "o").exists()
    code, err = _command(["batch", str(cohort), "--out", str(tmp_path / "o"), "--scheduler", "tcp://x:1",
                          "--workers", "2"], capsys)
    assert code == 2 and "--workers" in err[0]


def test_a_set_with_missing_files_is_named(tmp_path, capsys):
    sets = tmp_path / "sets"
    (sets / "eye_a").mkdir(parents=True)
    for name in ("F1A.png", "F1B.png", "F2A.png"):
        (sets / "eye_a" / name).write_bytes(b"not really")
    (sets / "eye_b").mkdir()
    (sets / "eye_b" / "notes.txt").write_text("nothing here")
    code, err = _command(["batch", str(sets), "--out", str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 3
    assert any("eye_a" in line and "missing F2B, calib.json" in line for line in err)
    assert any("eye_b" in line and "no correspondences.csv" in line for line in err)
    rows = batch.read_table(tmp_path / "o")
    assert [r["status"] for r in rows] == ["error", "error"]


def test_sidecar_metric_scale_is_checked(cohort, tmp_path, capsys):
    set_dir = tmp_path / "eye"
    shutil.copytree(cohort / "eye_0000", set_dir)
    sidecar = json.loads((set_dir / "correspondences.json").read_text())
    (set_dir / "correspondences.json").write_text(json.dumps({**sidecar, "baseline_mm": "2.4"}))
    code, err = _command(["curvature", str(set_dir / "correspondences.csv"), "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and "correspondences.json: baseline_mm must be a length in mm" in err[-1]
    row = batch.process_set(set_dir)
    assert row["status"] == "error" and "baseline_mm must be a length in mm" in row["error"]
    (set_dir / "correspondences.json").write_text(json.dumps({**sidecar, "baseline_images": ["F1A", "nope"]}))
    assert "no image 'nope'" in batch.process_set(set_dir)["error"]
    (set_dir / "correspondences.json").write_text(json.dumps({**sidecar, "camera_distance_mm": 4.5}))
    assert "not both" in batch.process_set(set_dir)["error"]


def test_progress_counts_done_failed_unreliable_and_rate():
    import io

    stream = io.StringIO()
    progress = batch.Progress(3, stream=stream)
    for status, reliable in (("ok", True), ("error", None), ("ok", False)):
        progress.update({"status": status, "reliable": reliable})
    last = stream.getvalue().strip().splitlines()[-1]
    assert "3/3 sets, 1 failed, 1 unreliable" in last and last.endswith("sets/s") and "[" + "#" * 20 + "]" in last
    quiet = io.StringIO()
    batch.Progress(1, quiet=True, stream=quiet).update({"status": "ok", "reliable": True})
    assert quiet.getvalue() == ""


def test_a_whole_last_row_without_its_newline_is_kept(tmp_path):
    """A crash between a row's closing brace and its newline: the row counts as done and stays in the journal."""
    row = batch.error_row("eye_0000", "0" * 64, batch.DEFAULT_METHOD, "boom")
    (tmp_path / batch.JOURNAL).write_text(json.dumps(row, sort_keys=True))
    assert list(batch.read_journal(tmp_path)) == [("eye_0000", batch.DEFAULT_METHOD)]
    batch.Journal(tmp_path).close()
    assert (tmp_path / batch.JOURNAL).read_text().endswith("}\n")
    assert list(batch.read_journal(tmp_path)) == [("eye_0000", batch.DEFAULT_METHOD)]


def test_hostile_inputs_found_by_the_sweep_are_one_line_errors(tmp_path, capsys, cohort):
    """A malformed scheduler address, a journal that is not UTF-8 or holds a NaN, a set folder that is not
    UTF-8: each one line, exit 2 (before: a traceback at exit, or exit 1)."""
    for address in ("foo", "tcp://", "inproc://x"):
        code, err = _command(["batch", str(cohort), "--out", str(tmp_path / "o"), "--scheduler", address], capsys)
        assert code == 2 and len(err) == 1 and "not a scheduler address" in err[0], err
    out = tmp_path / "journal"
    out.mkdir()
    (out / batch.JOURNAL).write_bytes(b"\xff\xfe\n")
    with pytest.raises(InputError, match="not UTF-8"):
        batch.read_journal(out)
    row = batch.error_row("eye_0000", "0" * 64, batch.DEFAULT_METHOD, "boom")
    (out / batch.JOURNAL).write_text(json.dumps({**row, "curvature_deg": float("nan")}) + "\n" + json.dumps(row) + "\n")
    with pytest.raises(InputError, match="line 1: .*curvature_deg holds nan"):
        batch.read_journal(out)
    sets = tmp_path / "sets"
    try:
        (sets / os.fsdecode(b"bad\xff")).mkdir(parents=True)
    except (OSError, UnicodeError):
        pytest.skip("this file system refuses names that are not UTF-8")
    with pytest.raises(InputError, match="not UTF-8; rename it"):
        batch.discover_sets(sets)


def test_the_local_cluster_leaves_this_process_environment_alone(client):
    """Dask's nannies write the worker environment into the process that starts them; it is put back, or this
    process's numba would run on one thread (or refuse to run: 'Cannot set NUMBA_NUM_THREADS ...')."""
    assert {k: os.environ.get(k) for k in dask_tasks.WORKER_ENVIRONMENT} == _ENV_BEFORE
    env = client.run(lambda: {k: os.environ.get(k) for k in dask_tasks.WORKER_ENVIRONMENT})
    assert all(e == dask_tasks.WORKER_ENVIRONMENT for e in env.values())  # the workers still get theirs


def test_no_dashboard_serves_no_dashboard_and_leaves_port_8787_alone(client):
    """``--no-dashboard``: distributed's scheduler still runs an HTTP server (health checks), but on a free
    local port, with no dashboard behind it; the default dashboard port 8787 is never taken (#27)."""
    import urllib.error
    import urllib.request

    scheduler = client.cluster.scheduler
    port = scheduler.http_server.port
    assert port != 8787
    with pytest.raises(urllib.error.HTTPError) as not_found:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=10).close()
    not_found.value.close()
    assert not_found.value.code == 404
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=10) as health:
        assert health.status == 200


def test_exit_3_names_every_failed_and_unreliable_set_up_to_a_limit():
    """#27 item 5: batch says which sets made it exit 3 and why, not only how many."""
    from retinalib.cli.batch import MAX_FAILURES_SHOWN, named_sets

    rows = [{"set_id": f"eye_{i:02d}", "status": "ok", "error": None, "reliable": False,
             "checks": ["eye size", "assumption"]} for i in range(MAX_FAILURES_SHOWN + 5)]
    rows.append({"set_id": "eye_bad", "status": "error", "error": "eye_bad/correspondences.csv: line 4: not a number",
                 "reliable": None, "checks": None})
    rows.append({"set_id": "eye_fine", "status": "ok", "error": None, "reliable": True, "checks": []})
    lines = named_sets(rows, "o")
    assert lines[0] == "set eye_bad failed: eye_bad/correspondences.csv: line 4: not a number"
    flagged = [line for line in lines if "flagged unreliable" in line]
    assert len(flagged) == MAX_FAILURES_SHOWN and "eye_00 flagged unreliable: a radius no eye has (" in flagged[0]
    assert lines[-1].startswith("... and 5 more unreliable sets") and not any("eye_fine" in line for line in lines)
