"""Engine faults, each in a real ``python -m engine fit`` process: killed mid-sequence, a
rank dying under MPI, the disk full (``/dev/full``, a file-size limit mid-run, a writer
that fails after k lines), its parent gone (``--parent-watch``), bad subject files.

What every case proves: the run ends (a timeout guards each one), the user gets one line
naming the file, and the JSON Lines written before the fault read back as valid records.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from engine import io as eio
from engine import wire
from engine.cli import common
from engine.cli import fit as cli

ROOT = Path(__file__).resolve().parents[1]
WAVE = ROOT / "sample_scenes" / "wave" / "cloud.npz"
MPIEXEC = Path(sys.executable).with_name("mpiexec")
# The wave's own subject: no calibration pass before the fit (it is not what is tested).
FAST = ["--particles", "10", "--max-iter", "4", "--starts", "1", "--local-search", "0",
        "--threads", "1", "--quiet", "--subject", str(WAVE.with_name("subject.json"))]
TIMEOUT = 60  # no case may hang: each run is bounded
LONG = 3000  # frames of the take the fit is stopped in


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **extra)
    env.pop("HPSO_FAULT", None)
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def long_seq(tmp_path_factory) -> Path:
    """LONG frames: the wave sample's 60 played over and over (long enough to be killed in:
    the fit runs at hundreds of frames/s with these settings)."""
    if not WAVE.exists():
        pytest.skip(f"{WAVE} missing (make samples)")
    seq = eio.open_sequence(WAVE)
    clouds = [seq.read(i).points for i in range(len(seq))]
    path = tmp_path_factory.mktemp("faults") / "long take.npz"
    eio.save_npz(path, (clouds[k % len(clouds)] for k in range(LONG)), fps=30.0,
                 viewpoints=seq.viewpoints)
    return path


def _engine(seq: Path, out: Path | str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "engine", "fit", str(seq), "--output", str(out), *FAST,
            *extra]


def _records(path: Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return list(wire.read(fh))  # raises on any malformed line but a torn last one


def _frame_lines(path: Path) -> int:
    if not path.exists():
        return 0
    return path.read_text(encoding="utf-8").count('"type":"frame"')


def _wait_for_frames(proc: subprocess.Popen, out: Path, n: int) -> None:
    deadline = time.monotonic() + TIMEOUT
    while _frame_lines(out) < n:
        assert proc.poll() is None, f"engine ended early: {proc.returncode}"
        assert time.monotonic() < deadline, "engine wrote no frames in time"
        time.sleep(0.01)


def _assert_partial(recs: list[dict], *, first_missing: int | None = None) -> list[int]:
    """header, then frames with consecutive indices from 0, and no ``end``."""
    assert recs and recs[0]["type"] == "header"
    frames = [r for r in recs if r["type"] == "frame"]
    assert [r["index"] for r in frames] == list(range(len(frames)))
    assert not [r for r in recs if r["type"] == "end"], "a run that died cannot have ended"
    if first_missing is not None:
        assert len(frames) == first_missing
    return [r["frame"] for r in frames]


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


# ---------------------------------------------------------------------------- SIGKILL
def test_engine_killed_mid_sequence_leaves_valid_jsonl(long_seq, tmp_path):
    out = tmp_path / "killed.jsonl"
    proc = subprocess.Popen(_engine(long_seq, out), cwd=ROOT, env=_env(),
                            stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_frames(proc, out, 3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    recs = _records(out)
    frames = _assert_partial(recs)
    assert 3 <= len(frames) < LONG
    header, loaded = wire.load(str(out))  # the add-on's and scripts' reader agree
    assert header is not None and [r["frame"] for r in loaded] == frames


def test_a_line_torn_anywhere_in_the_last_record_is_dropped_alone(tmp_path):
    """Wherever a SIGKILL cuts the last line, the records before it stay."""
    good = [{"type": "header", "version": wire.VERSION, "dofs": [], "joints": [], "limbs": [],
             "lengths": {}, "radii": {}},
            {"type": "frame", "frame": 7, "index": 0, "joints": {"root": [0.0, 0.0, 1.0]},
             "params": [0.5] * 24, "cost": 0.01, "iterations": 3, "seconds": 0.1,
             "mode": "track"}]
    text = "".join(wire.encode(r) + "\n" for r in good)
    last = wire.encode({**good[1], "frame": 8, "index": 1})
    for cut in range(1, len(last)):  # every byte position inside the torn line
        path = tmp_path / "torn.jsonl"
        path.write_text(text + last[:cut], encoding="utf-8")
        assert _records(path) == good, cut


# ---------------------------------------------------------------------------- MPI
def needs_mpi(test):
    skip = pytest.mark.skipif(not MPIEXEC.exists(), reason=f"no mpiexec beside {sys.executable}")
    return pytest.mark.mpi(skip(test))


@needs_mpi
@pytest.mark.parametrize("kind", ["exit", "kill"])
def test_a_rank_dying_under_mpi_ends_the_job(long_seq, tmp_path, kind):
    """Rank 1 vanishes at frame index 3 (``os._exit(3)`` or SIGKILL): the launcher ends
    rank 0 too -- no hang -- with a non-zero status; frames 0..2 stay valid."""
    out = tmp_path / f"rank_{kind}.jsonl"
    t0 = time.monotonic()
    r = subprocess.run([str(MPIEXEC), "-n", "2", *_engine(long_seq, out)], cwd=ROOT,
                       env=_env(HPSO_FAULT=f"1:3:{kind}"), capture_output=True, text=True,
                       timeout=TIMEOUT)
    assert time.monotonic() - t0 < TIMEOUT
    assert r.returncode != 0
    _assert_partial(_records(out), first_missing=3)
    if kind == "exit":
        # MPICH's launcher passes the rank's status on and prints nothing of its own; the
        # rank said nothing either (that is the fault).  The status is what the user gets.
        assert r.returncode == 3
    else:
        said = r.stdout + r.stderr  # MPICH's launcher prints its banner on stdout
        assert "BAD TERMINATION" in said and "signal 9" in said, said


# ---------------------------------------------------------------------------- disk full
def test_disk_full_at_the_first_write_is_one_line_naming_the_file(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    r = subprocess.run(_engine(WAVE, "/dev/full"), cwd=ROOT, env=_env(), capture_output=True,
                       text=True, timeout=TIMEOUT)
    assert r.returncode == 1
    line = _one_line(r.stderr)
    assert "/dev/full" in line and "no space left" in line.lower(), line


def _limit_file_size(limit: int):
    def preexec() -> None:  # runs in the child only; Python ignores SIGXFSZ -> EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_a_write_failing_mid_run_keeps_the_frames_before_it(long_seq, tmp_path):
    """A file-size limit stops the writes after a few frames (as a full disk does, with
    EFBIG instead of ENOSPC): one line, exit 1, every complete line valid."""
    out = tmp_path / "limited out.jsonl"
    r = subprocess.run(_engine(long_seq, out), cwd=ROOT, env=_env(), capture_output=True,
                       text=True, timeout=TIMEOUT, preexec_fn=_limit_file_size(12_000))
    assert r.returncode == 1
    line = _one_line(r.stderr)
    assert line == f"error: {out}: cannot write: File too large", line
    frames = _assert_partial(_records(out))
    assert 1 <= len(frames) < LONG
    assert out.stat().st_size == 12_000  # filled to the limit: the last line is torn


class FullDisk:
    """A buffered text file on a disk with room for ``k`` flushes: the next flush writes
    half of what is pending (a torn line, as a real partial write leaves) and fails with
    ENOSPC, and so does every later flush, including the one ``close`` retries."""

    def __init__(self, k: int):
        self.k, self.disk, self.pending, self.closed = k, "", "", False

    def write(self, s: str) -> int:
        self.pending += s
        return len(s)

    def flush(self) -> None:
        if self.k <= 0:
            self.disk += self.pending[: len(self.pending) // 2]
            self.pending = self.pending[len(self.pending) // 2:]
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.k -= 1
        self.disk, self.pending = self.disk + self.pending, ""

    def close(self) -> None:
        self.closed = True
        self.flush()


def test_the_writer_turns_enospc_after_k_lines_into_one_error(tmp_path):
    fake = FullDisk(k=3)
    out = common.OutputFile(fake, "take 1/out.jsonl")
    recs = [{"type": "log", "message": f"line {i}"} for i in range(10)]
    written = 0
    with pytest.raises(cli.InputError) as info:
        for rec in recs:
            wire.write(out, rec)
            written += 1
    assert written == 3
    assert str(info.value) == "take 1/out.jsonl: cannot write: No space left on device"
    out.close()  # the retried flush fails again: not a second error
    assert fake.closed
    path = tmp_path / "back.jsonl"
    path.write_text(fake.disk, encoding="utf-8")
    assert not fake.disk.endswith("\n")  # the 4th line is torn on "disk"
    assert _records(path) == recs[:3]


def test_an_interrupt_inside_a_kernel_is_still_an_interrupt(capsys):
    """A KeyboardInterrupt raised as a compiled kernel returns comes back as a SystemError
    caused by it: still the interrupt's line and status, not an internal error."""
    def body():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(<_depth_image>) returned a result with an "
                              "exception set") from exc

    assert common.run(body) == 130
    assert capsys.readouterr().err.strip() == "interrupted"
    common.PARENT_GONE.set()
    try:
        assert common.run(body) == 130
        assert "has gone" in capsys.readouterr().err
    finally:
        common.PARENT_GONE.clear()

    def deep():  # numba's unpickling helpers chain one SystemError per C frame
        try:
            body()
        except SystemError as exc:
            raise SystemError("CPUDispatcher(<_columns>) returned a result with an "
                              "exception set") from exc

    assert common.run(deep) == 130
    assert capsys.readouterr().err.strip() == "interrupted"

    def broken():
        raise SystemError("something else")

    assert common.run(broken) == 1
    assert capsys.readouterr().err.strip() == "internal error: SystemError: something else"


def test_an_interrupt_during_a_real_kernel_loop_is_an_interrupt(capsys):
    """``--parent-watch`` interrupts the main thread wherever it is; in a fit that is most
    often inside a compiled kernel, whichever way numba hands the interrupt back."""
    import _thread
    import threading

    import numpy as np

    from engine.fitting.frame_data import _columns

    pts = np.random.default_rng(0).random((20000, 3), dtype=np.float32)
    _columns(pts)  # compiled before the clock starts

    def body():
        threading.Timer(0.3, _thread.interrupt_main).start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            _columns(pts)
        return 0

    # A job started in the background by a non-interactive shell (CI) inherits SIGINT
    # ignored, and interrupt_main then does nothing: Python's handler, as --parent-watch
    # installs it.
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        for _ in range(5):
            assert common.run(body) == 130
            assert capsys.readouterr().err.strip() == "interrupted"
    finally:
        signal.signal(signal.SIGINT, old)


def test_the_error_record_after_a_full_disk_is_not_a_second_failure(monkeypatch, capsys):
    """``_fail`` tries to append an error record to the full output: it must not raise."""
    fake = FullDisk(k=0)
    holder = [common.OutputFile(fake, "out.jsonl"), 0.0]
    code = cli._fail(cli.SerialComm(), "error: out.jsonl: cannot write: No space left on device",
                     holder, 1)
    assert code == 1
    assert capsys.readouterr().err.strip().endswith("No space left on device")


# ---------------------------------------------------------------------------- parent gone
def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("sigint", ["handled", "ignored"])
def test_parent_watch_stops_the_engine_when_its_stdin_closes(long_seq, tmp_path, sigint):
    """Also when the launcher left SIGINT ignored, as a shell does for a job it starts in
    the background."""
    out = tmp_path / "orphan.jsonl"
    proc = subprocess.Popen(_engine(long_seq, out, "--parent-watch"), cwd=ROOT, env=_env(),
                            stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ignore_sigint if sigint == "ignored" else None)
    try:
        _wait_for_frames(proc, out, 2)
        proc.stdin.close()  # what the kernel does when the parent dies
        t0 = time.monotonic()
        proc.wait(timeout=15)
        stopped_in = time.monotonic() - t0
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == 130 and stopped_in < 5, (proc.returncode, stopped_in)
    assert "program that started the engine has gone" in _one_line(err)
    recs = _records(out)
    _assert_partial(recs)
    assert recs[-1]["type"] == "error"
    assert len([r for r in recs if r["type"] == "frame"]) < LONG


@needs_mpi
def test_parent_watch_under_mpi_ends_every_rank(long_seq, tmp_path):
    """mpiexec forwards its stdin to rank 0: when the parent goes, rank 0 stops and MPI
    aborts the others."""
    import psutil

    out = tmp_path / "orphan_mpi.jsonl"
    proc = subprocess.Popen([str(MPIEXEC), "-n", "2", *_engine(long_seq, out, "--parent-watch")],
                            cwd=ROOT, env=_env(), stdin=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait_for_frames(proc, out, 2)
        ranks = [p for p in psutil.Process(proc.pid).children(recursive=True)
                 if "engine" in p.cmdline()]
        assert len(ranks) == 2
        proc.stdin.close()
        proc.wait(timeout=20)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    assert proc.returncode != 0
    assert "program that started the engine has gone" in err
    gone, alive = psutil.wait_procs(ranks, timeout=5)
    assert not alive
    _assert_partial(_records(out))


# ---------------------------------------------------------------------------- subject
SUBJECT_CASES = {
    "missing limb": ({"lengths": {"clavicle": 0.2}}, "is missing limb(s)"),
    "zero length": ({"l_elbow": 0.0}, "lengths.l_elbow = 0.0 m is outside the plausible"),
    "negative length": ({"r_wrist": -0.25}, "lengths.r_wrist = -0.25 m is outside"),
    "huge length": ({"head": 40.0}, "lengths.head = 40.0 m is outside the plausible"),
    "not a number": ({"neck_top": "long"}, "lengths.neck_top = 'long' is not a finite number"),
}


def _subject_file(tmp_path: Path, change: dict) -> Path:
    from engine import skeleton as sk

    if "lengths" in change:
        data = change
    else:
        data = {"lengths": {**sk.DEFAULT_LENGTHS, **change}, "radii": dict(sk.DEFAULT_RADII)}
    path = tmp_path / "subjéct file.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


@pytest.mark.parametrize("case", sorted(SUBJECT_CASES))
def test_bad_subject_file_is_one_line_naming_it(tmp_path, case, capsys):
    """``cli.main`` in this process (what ``python -m engine fit`` runs, minus the start-up
    the next test pays for) stops before fitting anything."""
    change, problem = SUBJECT_CASES[case]
    subject = _subject_file(tmp_path, change)
    out = tmp_path / "out.jsonl"
    code = cli.main([str(WAVE), "--output", str(out), *FAST, "--subject", str(subject)])
    assert code == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"error: {subject}: ") and problem in line, line
    assert not out.exists() or not [r for r in _records(out) if r["type"] == "frame"]


def test_missing_or_broken_subject_file(tmp_path):
    out = tmp_path / "out.jsonl"
    for path, problem in ((tmp_path / "absent.json", "no such file"),
                          (tmp_path / "broken.json", "not valid JSON")):
        if path.name == "broken.json":
            path.write_text('{"lengths": {', encoding="utf-8")
        r = subprocess.run(_engine(WAVE, out, "--subject", str(path)), cwd=ROOT, env=_env(),
                           capture_output=True, text=True, timeout=TIMEOUT)
        assert r.returncode == 1
        assert _one_line(r.stderr).startswith(f"error: {path}: {problem}"), r.stderr


@needs_mpi
def test_the_addon_client_names_a_rank_that_died_under_mpi(long_seq, tmp_path):
    """What the add-on shows when a rank vanishes: MPICH prints nothing, so the client
    explains the launcher's status; the frames before it arrive as records."""
    from hpso_addon.core import client, commands

    out = tmp_path / "client_mpi.jsonl"
    cmd = commands.engine_command(sys.executable, long_seq, out,
                                  commands.FitOptions(particles=10, threads=1, parent_watch=True,
                                                      subject=FAST[-1], extra=FAST[2:8]),
                                  ranks=2, mpiexec=str(MPIEXEC))
    run = client.EngineRun(cmd, out, env=client.engine_env(_env(HPSO_FAULT="1:3:exit"))).start()
    try:
        assert run.wait(TIMEOUT), "the client never saw the run end"
    finally:
        run.cancel()
    recs = run.poll()
    assert [r["frame"] for r in recs if r["type"] == "frame"] == [0, 1, 2]
    msg = run.error_message()
    assert msg.startswith("engine exited with status 3 (under mpiexec:"), msg


@needs_mpi
@pytest.mark.parametrize("kind", ["kill", "raise"])
def test_the_addon_client_shows_what_mpiexec_and_the_rank_said(long_seq, tmp_path, kind):
    """Rank 1 SIGKILLed: MPICH's banner (on the launcher's stdout) reaches the user's error
    line.  Rank 1 raising: its own one-line error, not MPICH's MPI_Abort echo after it."""
    from hpso_addon.core import client, commands

    out = tmp_path / f"client_mpi_{kind}.jsonl"
    cmd = commands.engine_command(sys.executable, long_seq, out,
                                  commands.FitOptions(particles=10, threads=1, parent_watch=True,
                                                      subject=FAST[-1], extra=FAST[2:8]),
                                  ranks=2, mpiexec=str(MPIEXEC))
    fault = f"1:3:{kind}" if kind == "kill" else "1:3"
    run = client.EngineRun(cmd, out, env=client.engine_env(_env(HPSO_FAULT=fault))).start()
    try:
        assert run.wait(TIMEOUT), "the client never saw the run end"
    finally:
        run.cancel()
    assert [r["frame"] for r in run.poll() if r["type"] == "frame"] == [0, 1, 2]
    msg = run.error_message()
    if kind == "kill":
        assert "; mpiexec said: " in msg and "BAD TERMINATION" in msg, msg
        assert "Killed (signal 9)" in msg, msg
    else:
        assert msg.startswith("[rank 1] internal error: RuntimeError: injected fault"), msg
        assert "MPI_Abort" not in msg


def test_the_addon_client_does_not_mistake_a_progress_line_for_the_error(long_seq, tmp_path):
    """A serial engine vanishing after progress lines: the status, not the last progress."""
    from hpso_addon.core import client, commands

    out = tmp_path / "client.jsonl"
    opts = [a for a in FAST if a != "--quiet"]  # progress lines on stderr
    cmd = commands.engine_command(sys.executable, long_seq, out,
                                  commands.FitOptions(extra=opts, parent_watch=True))
    run = client.EngineRun(cmd, out, env=client.engine_env(_env(HPSO_FAULT="0:40:exit"))).start()
    try:
        assert run.wait(TIMEOUT)
    finally:
        run.cancel()
    assert "fit: " in run.stderr_text  # it did print progress
    assert run.error_message() == "engine exited with status 3"
    assert len([r for r in run.poll() if r["type"] == "frame"]) == 40


# ---------------------------------------------------------------------------- Ctrl-C
def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_while_the_calibration_runs_is_one_line_and_ends_every_part(tmp_path):
    """Ctrl-C in a terminal reaches the whole process group, the calibration's spawned
    parts too: each of them printed its own KeyboardInterrupt traceback.  Now the fit says
    "interrupted" alone (exit 130) and no part outlives it."""
    out = tmp_path / "nosubject.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "engine", "fit", str(WAVE), "--output",
                             str(out), "--threads", "1"], cwd=ROOT, env=_env(),
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)
    said = []
    try:
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline:  # both calibrations running, past their start
            line = proc.stderr.readline()
            said.append(line)
            if sum("candidate frames" in s for s in said) == 2 or not line:
                break
        assert sum("candidate frames" in s for s in said) == 2, "".join(said)
        os.killpg(proc.pid, signal.SIGINT)
        err = proc.stderr.read()
        proc.wait(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    assert proc.returncode == 130, (proc.returncode, err)
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "interrupted", err
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the parts end with their parent (their watch)
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        raise AssertionError("a calibration part outlived the interrupted fit")


def test_an_interrupt_a_ctypes_callback_swallowed_is_delivered_again(capsys):
    """numba's LLVM hooks are ctypes callbacks: an interrupt landing in one was printed as
    "Exception ignored ... Traceback" and lost, so calibrate --parent-watch ran on after its
    parent had gone (until the watch's hard exit) and said so with a traceback."""
    import ctypes

    @ctypes.CFUNCTYPE(None)
    def hook():
        raise KeyboardInterrupt

    def body() -> int:
        hook()  # swallowed inside the callback, as in llvmlite's object-cache notify
        for _ in range(200):  # the interrupt is due at the next bytecode boundary
            time.sleep(0.01)
        return 0

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = common.run(body)
    finally:
        signal.signal(signal.SIGINT, old)
    err = capsys.readouterr().err
    assert code == 130 and err.strip() == "interrupted" and "Traceback" not in err, err
    assert sys.unraisablehook is not common._redeliver_interrupts  # the caller's again
