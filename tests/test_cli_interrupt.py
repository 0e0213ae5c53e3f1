"""Ctrl-C during long work ends with exit code 130 and leaves no output, partial or temporary."""

import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from retinalib.synthetic.scene import SceneConfig, make_scene, save_scene


def _listing(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _interrupt_after_progress(cmd, cwd, extra_delay_s):
    """Start ``cmd``, wait for its first progress line (work is under way), then send SIGINT."""
    env = {k: v for k, v in os.environ.items() if k != "RETINALIB_DEBUG"}
    env["RETINALIB_PROGRESS_DELAY_S"] = "0.3"  # announce the stage early: the interrupt lands inside the work
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = proc.stderr.readline()  # the stage announcement, printed once a stage runs for 0.3 s
    time.sleep(extra_delay_s)
    proc.send_signal(signal.SIGINT)
    out, rest = proc.communicate(timeout=120)
    return proc.returncode, first, first + rest


@pytest.fixture(scope="module")
def stereo_pair(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (700, 1100)).astype(np.float32), (0, 0), 1.5)
    left = texture[:, 40:1040]
    right = texture[:, 52:1052]  # a fronto-parallel plane at disparity 12 px
    for name, image in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(folder / name), np.clip(image, 0, 255).astype(np.uint8))
    return folder


@pytest.fixture(scope="module")
def correspondence_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("set")
    scene = make_scene(SceneConfig(arc_deg=60.0, n_points=1500, noise_px=1.0, field_of_view_deg=60.0), 4)
    save_scene(scene, folder, in_frame_only=True)
    return folder


@pytest.mark.parametrize("extra_delay_s", [0.0, 0.5])
def test_ctrl_c_during_stereo(stereo_pair, tmp_path, extra_delay_s):
    before = _listing(tmp_path)
    cmd = [sys.executable, "-m", "retinalib.cli", "stereo", str(stereo_pair / "left.png"),
           str(stereo_pair / "right.png"), "--max-disparity", "96", "--mode", "improved",
           "--out", str(tmp_path / "d.pfm"), "--sigma-out", str(tmp_path / "s.pfm")]
    code, first, err = _interrupt_after_progress(cmd, tmp_path, extra_delay_s)
    if code == 0:
        pytest.skip("the matching ended before the interrupt arrived (fast machine)")
    assert code == 130, err
    assert "matching" in first and "interrupted" in err and "Traceback" not in err
    assert _listing(tmp_path) == before  # no disparity map, no temporary file


def test_ctrl_c_during_curvature(correspondence_set, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "retinalib.cli", "curvature", str(correspondence_set / "correspondences.csv"),
           "--out", str(out)]
    code, first, err = _interrupt_after_progress(cmd, tmp_path, 0.2)
    if code in (0, 3):
        pytest.skip("the reconstruction ended before the interrupt arrived (fast machine)")
    assert code == 130, err
    assert "reconstructing" in first and "Traceback" not in err
    assert not out.exists() and _listing(tmp_path) == []


def test_ctrl_c_is_held_back_until_a_set_of_files_has_landed(tmp_path, monkeypatch):
    """Ctrl-C between the temporary files and the renames waits for the whole set (then the handler runs)."""
    from retinalib.io import files as io

    seen_by_handler = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen_by_handler.append(_listing(tmp_path)))
    real_temporary = io._temporary

    def temporary_then_ctrl_c(path, data):
        name = real_temporary(path, data)
        os.kill(os.getpid(), signal.SIGINT)
        return name

    monkeypatch.setattr(io, "_temporary", temporary_then_ctrl_c)
    try:
        io.write_files({tmp_path / "a.json": "1", tmp_path / "b.json": "2"})
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen_by_handler == [["a.json", "b.json"]]  # one interrupt, delivered once both files were in place


def test_ctrl_c_while_the_modules_load_is_one_line_and_exit_130(monkeypatch, capsys):
    """The command's SIGINT handler is installed after numpy, OpenCV and numba load (about a second cold):
    an interrupt in that second is still one line and exit code 130, not an import traceback (#27)."""
    from retinalib.cli import entry

    def interrupted_import():
        raise KeyboardInterrupt

    monkeypatch.setattr(entry, "_load_command", interrupted_import)
    with pytest.raises(SystemExit) as exit_info:
        entry.run()
    assert exit_info.value.code == 130
    assert capsys.readouterr().err.strip().splitlines() == ["retinalib: interrupted (Ctrl-C); no output written"]


def test_ctrl_c_while_the_arguments_are_parsed(monkeypatch, capsys):
    from retinalib.cli import main as cli_main

    def interrupted_parser():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_main, "build_parser", interrupted_parser)
    assert cli_main.main(["curvature", "x.csv"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["retinalib: interrupted (Ctrl-C); no output written"]


def test_a_real_interrupt_at_start_up_never_prints_a_traceback(tmp_path):
    """SIGINT at several moments of a cold start: whatever moment it lands, no traceback reaches the user."""
    env = {k: v for k, v in os.environ.items() if k != "RETINALIB_DEBUG"}
    for delay_s in (0.4, 0.8, 1.2):  # after the interpreter itself has started (its own start-up is not ours)
        proc = subprocess.Popen([sys.executable, "-m", "retinalib.cli", "curvature", "nothing.csv", "--out", "o"],
                                cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        time.sleep(delay_s)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert "Traceback" not in err, (delay_s, err)
        assert len(err.strip().splitlines()) <= 1, (delay_s, err)
