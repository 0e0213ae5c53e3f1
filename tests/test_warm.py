"""#27, item 4: set-up compiles the numba kernels once, so that a newcomer's first command starts in seconds."""

import io

import pytest

from retinalib.cli import warm


def test_a_warmed_cache_is_left_alone(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (tmp_path / warm.STAMP_NAME).write_text("warmed\n")
    monkeypatch.setattr(warm, "warm", lambda *a, **k: pytest.fail("warmed again"))
    assert warm.is_warm() and warm.main([]) == 0


def test_a_failing_command_is_reported_and_leaves_no_stamp(tmp_path, monkeypatch, capsys):
    """Set-up goes on (exit 1, one line naming the command); without a stamp the next set-up tries again."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(warm, "COMMANDS", (("curvature", "{d}/missing.csv", "--out", "{d}/o"),))
    assert warm.main([]) == 1
    err = capsys.readouterr().err.splitlines()
    assert "compiling the numba kernels once" in err[0]
    assert "warming the kernels failed" in err[-1] and "retinalib curvature exited with 2" in err[-1]
    assert not warm.is_warm() and not (tmp_path / warm.STAMP_NAME).exists()


@pytest.mark.slow
def test_every_warm_up_command_runs_and_the_stamp_is_written(tmp_path):
    """In the suite's own (warm) cache: each command ends with 0 or 3, one log line each, then the stamp."""
    log = io.StringIO()
    seconds = warm.warm(log, stamp_folder=tmp_path)
    lines = log.getvalue().splitlines()
    assert [line.split()[1].rstrip(":") for line in lines] == [c[0] for c in warm.COMMANDS]
    assert warm.is_warm(tmp_path) and seconds > 0
