"""``python -m engine ... | head -1``: standard output whose reader has gone ends the engine
quietly with status 141 (128 + SIGPIPE, as the shell reports for a C tool), never with a
traceback or an "internal error: BrokenPipeError" (engine/__main__.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "sample_scenes" / "tiny"
ENGINE = [sys.executable, "-m", "engine"]


def _run_reader_gone(argv: list[str], timeout: float = 120.0) -> subprocess.CompletedProcess:
    """Run with stdout a pipe whose read end is already closed: the first byte that
    reaches the pipe fails with EPIPE, whenever the program writes it (no race)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run(argv, cwd=ROOT, stdout=w, stderr=subprocess.PIPE, text=True,
                              timeout=timeout)
    finally:
        os.close(w)


def _fit_argv(output: str) -> list[str]:
    return ENGINE + ["fit", str(TINY / "cloud.npz"), "--subject", str(TINY / "subject.json"),
                     "--particles", "20", "--output", output, "--quiet"]


def test_fit_to_stdout_read_one_line_then_closed():
    """The ``fit --output - | head -1`` case: a reader takes the header line and goes; the
    frame records that follow (one flushed line per frame) meet a closed pipe."""
    proc = subprocess.Popen(_fit_argv("-"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()
    proc.stdout.close()
    try:
        err = proc.stderr.read()
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert '"type":"header"' in first.replace(" ", ""), first
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert err == "", err  # --quiet, and a gone reader is not an error worth a line
    assert code == 141, (code, err)  # 141: the guard saw the broken pipe (not a clean end)


def test_evaluate_score_reader_gone(tmp_path):
    fit = tmp_path / "fit.jsonl"
    made = subprocess.run(_fit_argv(str(fit)) + ["--frames", "20:23"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    proc = _run_reader_gone(ENGINE + ["evaluate", "score", str(fit), str(TINY / "truth.npz")])
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert proc.stderr == ""
    assert proc.returncode == 141
    # The control: with a reader, the same command prints its table and exits 0.
    ok = subprocess.run(ENGINE + ["evaluate", "score", str(fit), str(TINY / "truth.npz")],
                        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout.startswith("joint"), ok.stdout + ok.stderr


def test_dispatcher_usage_reader_gone():
    proc = _run_reader_gone(ENGINE)
    assert proc.stderr == "" and proc.returncode == 141, proc.stderr


def test_help_reader_gone():
    """argparse's --help inside a command: its SystemExit handler must pass 141 on."""
    proc = _run_reader_gone(ENGINE + ["fit", "--help"])
    assert proc.stderr == "" and proc.returncode == 141, proc.stderr


def test_in_process_main_leaves_stdout_as_it_was(capsys):
    from engine.__main__ import main

    before = sys.stdout
    assert main([]) == 0
    assert sys.stdout is before  # the guard is only there while a command runs
    assert capsys.readouterr().out.startswith("usage: python -m engine COMMAND")
