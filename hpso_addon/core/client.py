"""Run the engine as a separate process and stream its JSON Lines back (no bpy).

The engine needs numba; Blender's Python may not have it and must never import it, so the
add-on only ever starts ``python -m engine ...`` (``commands``' argument lists) with
the extension's own folder on ``PYTHONPATH`` and as ``cwd``, so this copy of ``engine``
is the one that runs.  A background thread follows the output file as the engine appends
to it (the same reader replays a file an earlier run wrote) and puts decoded records on a
queue; other threads collect stderr, and stdout (which carries no records: under mpiexec
it is where the launcher says a rank died), for error messages.  The main thread (Blender's)
drains the queue whenever it likes: ``poll()`` never blocks.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

from . import requirements
from .engine_link import ENGINE_ROOT, wire

_PROGRESS = re.compile(r"fit: \d+/\d+ frames ")  # the engine's progress lines, not errors
# MPICH's echo of MPI_Abort after a rank's own one-line error: the rank's line says more.
_MPI_ABORT = re.compile(r"Abort\(\d+\) on node \d+ \(rank \d+ in comm \d+\): application called "
                        r"MPI_Abort")
# MPICH's "BAD TERMINATION" banner: its borders and the advice lines say nothing about why.
_LAUNCHER_NOISE = ("CLEANING UP REMAINING PROCESSES", "YOU CAN IGNORE THE BELOW CLEANUP",
                   "This typically refers to a problem with your application",
                   "Please see the FAQ page")


def engine_env(base: dict | None = None, root: Path = ENGINE_ROOT) -> dict[str, str]:
    """The environment for the engine: this extension's folder first on PYTHONPATH."""
    env = dict(os.environ if base is None else base)
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = str(root) + (os.pathsep + old if old else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def check_python(python: str, timeout: float = 60.0) -> str | None:
    """None if ``python`` can run the engine (numba imports), else a one-line fix."""
    try:
        result = subprocess.run(
            [python, "-c", "import numba, numpy, scipy"],
            capture_output=True, text=True, timeout=timeout, check=False,
        )
    except FileNotFoundError:
        return f"engine Python {python!r} not found; set it in the add-on's preferences"
    except subprocess.TimeoutExpired:
        return f"engine Python {python!r} did not answer within {timeout:.0f} s"
    except OSError as exc:
        return f"engine Python {python!r} cannot start: {exc}"
    if result.returncode == 0:
        return None
    last = (result.stderr.strip().splitlines() or ["(no message)"])[-1]
    return (
        f"the engine needs numba in {python!r} ({last}); fix: "
        f'"{python}" -m pip install {requirements.install_args()}'
    )


def run_to_end(argv: list[str], timeout: float | None = None) -> str | None:
    """Run a short engine command (``argv``, no shell) to its end: None when it succeeded,
    else its one-line message (the last line it wrote on stderr)."""
    try:
        result = subprocess.run(argv, cwd=ENGINE_ROOT, env=engine_env(), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                timeout=timeout, check=False)
    except FileNotFoundError:
        return f"engine Python {argv[0]!r} not found; set it in the add-on's preferences"
    except subprocess.TimeoutExpired:
        return f"the engine did not finish within {timeout:.0f} s"
    except OSError as exc:
        return f"cannot start the engine: {exc}"
    if result.returncode == 0:
        return None
    lines = [ln.strip() for ln in result.stderr.splitlines() if ln.strip()]
    return lines[-1] if lines else f"the engine stopped with status {result.returncode}"


class JsonlFollower:
    """Reads complete lines of a JSON Lines file as another process appends to it.

    A partial last line is held back until its newline arrives; at the end of the stream
    (``final=True``) a torn last line is dropped, as ``engine.wire.read`` does.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fh = None
        self._buffer = ""
        self.lineno = 0

    def poll(self, final: bool = False) -> list[dict]:
        if self._fh is None:
            if not self.path.exists():
                return []
            self._fh = open(self.path, encoding="utf-8", newline="")  # noqa: SIM115
        chunk = self._fh.read()
        self._buffer += chunk
        lines = self._buffer.split("\n")
        self._buffer = lines.pop()  # text after the last newline (maybe empty)
        records = []
        for line in lines:
            self.lineno += 1
            if not line.strip():
                continue
            try:
                records.append(wire.decode(line))
            except wire.WireError as exc:
                records.append({"type": "error", "message": f"{self.path.name} line {self.lineno}: {exc}"})
        if final and self._buffer.strip():
            try:
                records.append(wire.decode(self._buffer))  # complete JSON without newline
            except wire.WireError:
                pass  # a writer killed mid-line: everything before it stands
            self._buffer = ""
        return records

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Every record of a finished JSONL file (a torn last line tolerated)."""
    follower = JsonlFollower(path)
    try:
        return follower.poll(final=True)
    finally:
        follower.close()


class EngineRun:
    """One engine process: start, ``poll()`` records, ``cancel()``; or replay a file.

    ``argv`` None replays ``output_path`` (an earlier run's JSONL) through the same queue.
    """

    POLL_SECONDS = 0.05

    def __init__(
        self,
        argv: list[str] | None,
        output_path: str | os.PathLike,
        *,
        cwd: str | os.PathLike = ENGINE_ROOT,
        env: dict | None = None,
    ):
        self.argv = argv
        self.output_path = Path(output_path)
        self.cwd = Path(cwd)
        self.env = engine_env() if env is None else env
        self.process: subprocess.Popen | None = None
        self._queue: queue.Queue[dict] = queue.Queue()
        self._stderr: deque[str] = deque(maxlen=200)
        # The engine writes its records to output_path, never to stdout; what does arrive
        # there is mpiexec's own report of a rank that died (or stray prints): keep a tail.
        self._stdout: deque[str] = deque(maxlen=40)
        self._drains: list[threading.Thread] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._done = threading.Event()
        self.cancelled = False
        self.started_at = 0.0

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> EngineRun:
        self.started_at = time.monotonic()
        if self.argv is not None:
            if self.output_path.exists():
                self.output_path.unlink()  # never mistake an old run's lines for this one's
            self.output_path.parent.mkdir(parents=True, exist_ok=True)
            kwargs: dict = {}
            if os.name == "posix":
                kwargs["start_new_session"] = True  # its own group: cancel reaches mpi ranks
            else:
                kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
            self.process = subprocess.Popen(
                # stdin: a pipe we never write to; it closes when this process ends, however
                # it ends, so an engine started with --parent-watch never outlives Blender.
                self.argv, cwd=self.cwd, env=self.env, stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                encoding="utf-8", errors="replace", **kwargs,
            )
            for stream, tail, name in ((self.process.stderr, self._stderr, "hpso-stderr"),
                                       (self.process.stdout, self._stdout, "hpso-stdout")):
                t = threading.Thread(target=self._drain, args=(stream, tail), name=name,
                                     daemon=True)
                t.start()
                self._threads.append(t)
                self._drains.append(t)
        t = threading.Thread(target=self._follow, name="hpso-jsonl", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    @staticmethod
    def _drain(stream, tail: deque) -> None:
        try:
            for line in stream:
                tail.append(line.rstrip("\n"))
        except (OSError, ValueError):
            pass  # the pipe went away with the process

    def _follow(self) -> None:
        follower = JsonlFollower(self.output_path)
        try:
            while not self._stop.is_set():
                exited = self.process is None or self.process.poll() is not None
                for rec in follower.poll(final=False):
                    self._queue.put(rec)
                if exited:
                    break
                time.sleep(self.POLL_SECONDS)
            for rec in follower.poll(final=True):
                self._queue.put(rec)
        finally:
            follower.close()
            if self.process is not None and self.process.stdin is not None:
                self.process.stdin.close()  # the engine has exited: free the pipe
            for t in self._drains:  # its last words (a launcher's banner) before "done"
                t.join(timeout=2.0)
            self._done.set()

    # -- state ---------------------------------------------------------------------------
    @property
    def is_running(self) -> bool:
        """True until the process has exited and every line it wrote is on the queue."""
        return not self._done.is_set()

    @property
    def returncode(self) -> int | None:
        if self.process is None:
            return 0 if self._done.is_set() else None
        return self.process.poll()

    @property
    def stderr_text(self) -> str:
        return "\n".join(self._stderr)

    @property
    def stdout_text(self) -> str:
        """The tail of the process's stdout (under mpiexec: the launcher's own messages)."""
        return "\n".join(self._stdout)

    @property
    def _under_mpiexec(self) -> bool:
        return bool(self.argv) and "mpiexec" in Path(self.argv[0]).name

    def _launcher_said(self, limit: int = 8) -> str:
        """The last lines of stdout, borders and boilerplate dropped, as one line."""
        lines = []
        for line in self._stdout:
            text = line.strip().strip("=").strip()
            if text and not text.startswith(_LAUNCHER_NOISE):
                lines.append(text)
        return " | ".join(lines[-limit:])

    def error_message(self) -> str:
        """The most useful one line about a failed run: the engine's own last stderr line,
        and what the launcher (mpiexec) printed on stdout, if anything."""
        message = self._engine_said()
        said = self._launcher_said()
        if said:
            message += f"; {'mpiexec said' if self._under_mpiexec else 'its stdout'}: {said}"
        return message

    def _engine_said(self) -> str:
        code = self.returncode
        if code is not None and code < 0:  # a signal: what it printed last was not about that
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return f"the engine was killed by {name} (exit status {code})"
        lines = [ln for ln in self._stderr
                 if ln.strip() and not _PROGRESS.match(ln) and not _MPI_ABORT.match(ln)]
        if lines:
            return lines[-1].strip()
        if self._under_mpiexec:
            return (f"engine exited with status {code} (under mpiexec: the status of the rank "
                    "that ended, or the number of the signal that killed it)")
        return f"engine exited with status {code}"

    def poll(self, limit: int | None = None) -> list[dict]:
        """Records that arrived since the last call (never blocks)."""
        out = []
        while limit is None or len(out) < limit:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return out

    def pending(self) -> int:
        """Records queued and not yet polled."""
        return self._queue.qsize()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the run has finished and its lines are queued; False on timeout."""
        return self._done.wait(timeout)

    def cancel(self, grace: float = 3.0) -> None:
        """Stop the engine: terminate, then kill after ``grace`` seconds; keeps the lines
        already written (they are still delivered by ``poll``)."""
        self.cancelled = True
        if self.process is not None:
            # Its own process group (start): the signals reach mpiexec's ranks too.
            stop_process(self.process, grace, group=True)
        self._done.wait(grace)


def stop_process(proc: subprocess.Popen, grace: float = 3.0, group: bool = False) -> None:
    """End ``proc`` if it still runs: SIGTERM, then SIGKILL after ``grace`` seconds; with
    ``group`` (POSIX) to its whole process group, which it must lead (start_new_session)."""
    if proc.poll() is not None:
        return
    _signal(proc, signal.SIGTERM, group)
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        _signal(proc, signal.SIGKILL if os.name == "posix" else signal.SIGTERM, group)
        proc.wait(timeout=grace)


def _signal(proc: subprocess.Popen, sig: int, group: bool) -> None:
    try:
        if group and os.name == "posix":
            os.killpg(proc.pid, sig)
        elif sig == signal.SIGTERM:
            proc.terminate()
        else:
            proc.kill()
    except (ProcessLookupError, PermissionError):
        pass  # already gone


def default_python() -> str:
    """The Python this process runs (Blender's own, inside Blender)."""
    return sys.executable
