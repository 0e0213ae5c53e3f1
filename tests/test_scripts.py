"""The set-up script a user sources by hand must leave their interactive shell as it was."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_sourcing_env_sh_changes_no_shell_options():
    script = f'set +euo pipefail; source "{ROOT}/scripts/env.sh" >/dev/null 2>&1; rc=$?; echo "$rc $-"; false; echo alive'
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=600)
    first, second = proc.stdout.splitlines()[:2]
    rc, flags = first.split()
    assert rc == "0" and "e" not in flags and "u" not in flags
    assert second == "alive"  # a failing command after sourcing does not end the shell


def test_reports_only_names_the_notebooks_when_nothing_matches(capsys):
    from retinalib.apps.reports import main

    with pytest.raises(SystemExit) as exc:
        main(["--only", "99", "--out", "unused"])
    assert exc.value.code == 2 and "01_synthetic_sphere" in capsys.readouterr().err


def test_the_main_job_runs_the_one_core_notebooks_two_at_a_time():
    """#25/#28: the notebooks with two processes of their own (02's sweep, 07's timed batch) run alone, the
    others two at a time, longest first; every notebook runs once, and every kernel on one thread."""
    from retinalib.apps import reports

    sources = reports.notebook_sources()
    alone, side_by_side = reports.notebook_schedule(sources)
    assert sorted(alone + side_by_side) == sorted(sources) and len(alone + side_by_side) == len(sources)
    assert [s.stem[:2] for s in alone] == ["02", "07"]
    assert [s.stem[:3] for s in side_by_side][:4] == ["04_", "03b", "06_", "08_"]
    assert all(reports.NOTEBOOK_ENVIRONMENT[name] == "1" for name in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS"))
    # with --only a subset, the same rule on what is left
    only = [s for s in sources if s.stem.startswith(("01", "04", "07"))]
    assert reports.notebook_schedule(only) == ([only[2]], [only[1], only[0]])


def test_a_kernel_that_dies_while_it_starts_is_started_again(tmp_path, monkeypatch):
    """Kernels started together can pick the same port and die before replying: started again, up to three times;
    any other failure, or a third failed start, is the error it was."""
    import papermill

    from retinalib.apps import reports

    calls = []

    def flaky(failures, message):
        def fake(*args, **kwargs):
            calls.append(1)
            if len(calls) <= failures:
                raise RuntimeError(message)
        return fake

    source = reports.notebook_sources()[0]
    monkeypatch.setattr(papermill, "execute_notebook", flaky(2, "Kernel died before replying to kernel_info"))
    assert reports.execute_notebook(source, True, tmp_path) >= 0.0 and len(calls) == 3
    calls.clear()
    monkeypatch.setattr(papermill, "execute_notebook", flaky(3, "Kernel didn't respond in 60 seconds"))
    with pytest.raises(RuntimeError, match="respond"):
        reports.execute_notebook(source, True, tmp_path)
    assert len(calls) == 3
    calls.clear()
    monkeypatch.setattr(papermill, "execute_notebook", flaky(1, "a cell failed"))
    with pytest.raises(RuntimeError, match="a cell failed"):
        reports.execute_notebook(source, True, tmp_path)
    assert len(calls) == 1


def test_execute_notebook_restores_the_environment(tmp_path, monkeypatch):
    """The one-thread settings reach the kernel only: after the run (or its failure) the caller's are back,
    so the benchmarks that follow keep their threads."""
    import papermill

    from retinalib.apps import reports

    seen = {}

    def fake(*args, **kwargs):
        seen.update({k: os.environ.get(k) for k in ("OMP_NUM_THREADS", reports.REPORTS_ENV)})
        raise RuntimeError("kernel died")

    monkeypatch.setattr(papermill, "execute_notebook", fake)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    monkeypatch.delenv(reports.REPORTS_ENV, raising=False)
    with pytest.raises(RuntimeError):
        reports.execute_notebook(reports.notebook_sources()[0], True, tmp_path, environment={"OMP_NUM_THREADS": "1"})
    assert seen == {"OMP_NUM_THREADS": "1", reports.REPORTS_ENV: str(tmp_path)}
    assert os.environ["OMP_NUM_THREADS"] == "2" and reports.REPORTS_ENV not in os.environ
