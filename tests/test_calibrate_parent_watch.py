"""``python -m engine calibrate --parent-watch``: the engine ends, with one line and status
130, when the program that started it closes its stdin (how the add-on's Calibrate Subject
makes sure a calibration never outlives Blender)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLOUD = ROOT / "sample_scenes" / "tiny" / "cloud.npz"


def _start(tmp_path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "engine", "calibrate", str(CLOUD), "--output",
         str(tmp_path / "subject.json"), *extra],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True)


def _close_and_wait(proc: subprocess.Popen, timeout: float = 15.0) -> tuple[int, str, float]:
    t0 = time.monotonic()
    try:
        # With no input, communicate() closes our end of stdin first (that is the "parent
        # gone"), then collects stderr until the engine exits.
        err = proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        proc.stderr.close()
        pytest.fail(f"calibrate --parent-watch still running {timeout:.0f} s after stdin closed")
    return proc.returncode, err, time.monotonic() - t0


def test_stdin_closed_early_ends_calibrate(tmp_path):
    proc = _start(tmp_path, "--parent-watch")
    time.sleep(1.0)  # still starting up (imports, reading the sequence)
    code, err, took = _close_and_wait(proc)
    assert code == 130, err
    assert "stdin closed" in err and "Traceback" not in err, err
    assert not (tmp_path / "subject.json").exists()  # no half-made subject left behind


def test_stdin_closed_mid_calibration_ends_it(tmp_path):
    proc = _start(tmp_path, "--parent-watch")
    first = proc.stderr.readline()  # the engine has read the sequence and is choosing frames
    assert first.startswith("calibrate:"), first
    time.sleep(2.0)  # inside the fitting kernels now (the whole run takes ~100 s)
    code, err, took = _close_and_wait(proc)
    assert code == 130, first + err
    assert "stdin closed" in err and "Traceback" not in err, err
    assert took < 15.0


def test_without_the_flag_stdin_closing_is_ignored(tmp_path):
    """The control: without --parent-watch, a closed stdin does not stop calibrate (so the
    two tests above measure the flag, not some other way the engine ends)."""
    proc = _start(tmp_path)
    assert proc.stderr.readline().startswith("calibrate:")
    proc.stdin.close()
    time.sleep(3.0)
    still_running = proc.poll() is None
    proc.kill()
    proc.wait()
    proc.stderr.close()
    assert still_running
