"""Run the engine as a separate process and stream its JSON Lines back (no bpy).

The engine needs numba; Blender's Python must never import it, so the add-on only ever
starts ``python -m engine ...`` (``commands``' argument lists) with the extension's own
folder on ``PYTHONPATH`` and as ``cwd``, so this copy of ``engine`` is the one that runs.
By default that Python is Blender's own (``default_python``); ``configure`` (called by the
bpy layer at register) names the folder where Blender installed the extension's wheels,
which ``engine_env`` puts on the path of Blender's Python only (never of a Python set in
the preferences), and the writable folder for numba's compiled-kernel cache.

A background thread follows the output file as the engine appends to it (the same reader
replays a file an earlier run wrote) and puts decoded records on a queue; other threads collect stderr, and stdout (which carries no records: under mpiexec
it is where the launcher says a rank died), for error messages.  The main thread (Blender's)
drains the queue whenever it likes: ``poll()`` never blocks.
"""

from __future__ import annotations

import errno
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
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


@dataclass
class EnginePaths:
    """Where the extension's own pieces are, set by ``configure`` (None: not known)."""

    site_packages: Path | None = None  # the wheels Blender installed for its own Python
    cache_dir: Path | None = None  # NUMBA_CACHE_DIR: numba's compiled kernels, kept


PATHS = EnginePaths()
COMPILING = "compiling"  # a status record's state while the engine compiles its kernels


def configure(site_packages: str | os.PathLike | None = None,
              cache_dir: str | os.PathLike | None = None) -> EnginePaths:
    """Name the folder of the extension's installed wheels and numba's cache folder."""
    PATHS.site_packages = Path(site_packages) if site_packages else None
    PATHS.cache_dir = Path(cache_dir) if cache_dir else None
    return PATHS


def is_own_python(python: str | os.PathLike | None) -> bool:
    """Whether ``python`` is the interpreter this process runs (Blender's own, in Blender)."""
    if python is None:
        return True
    own = default_python()
    return os.path.normcase(os.path.abspath(python)) == os.path.normcase(os.path.abspath(own))


def carried_mpi(site_packages: Path | None = None) -> tuple[Path | None, Path | None]:
    """The ``mpiexec`` and MPI library of the carried ``mpich`` wheel, if installed.

    Blender unpacks a wheel's ``.data/data/`` files in place (not into ``bin``/``lib``) and
    without their execute bits: they are set here."""
    site = site_packages or PATHS.site_packages
    if site is None or os.name != "posix":
        return None, None
    data = sorted(Path(site).glob("mpich-*.data/data"))
    if not data:
        return None, None
    data = data[-1]
    mpiexec = data / "bin" / "mpiexec"
    libs = [p for p in (data / "lib" / "libmpi.so.12", data / "lib" / "libmpi.12.dylib")
            if p.is_file()]
    if mpiexec.is_file() and not os.access(mpiexec, os.X_OK):
        for tool in (data / "bin").iterdir():
            try:
                tool.chmod(tool.stat().st_mode | 0o111)
            except OSError:
                pass  # a read-only install: no launcher from here
    return (mpiexec if mpiexec.is_file() and os.access(mpiexec, os.X_OK) else None,
            libs[0] if libs else None)


def default_mpiexec(python: str | os.PathLike | None = None) -> str | None:
    """The MPI launcher for ``python``: the one beside it, the carried mpich's (Blender's
    own Python), else one on PATH; None when there is none."""
    if python is not None:
        beside = Path(python).with_name("mpiexec")
        if beside.is_file():
            return str(beside)
    if is_own_python(python):
        carried, _ = carried_mpi()
        if carried is not None:
            return str(carried)
    return shutil.which("mpiexec")


def engine_env(base: dict | None = None, root: Path = ENGINE_ROOT,
               python: str | os.PathLike | None = None) -> dict[str, str]:
    """The environment for the engine run by ``python`` (None: Blender's own): this
    extension's folder first on PYTHONPATH; for Blender's own Python also the extension's
    installed wheels (and, as Blender itself does, no user site-packages); numba's cache
    in the extension's user folder unless NUMBA_CACHE_DIR is set already."""
    env = dict(os.environ if base is None else base)
    paths = [str(root)]
    if PATHS.site_packages is not None and is_own_python(python):
        paths.append(str(PATHS.site_packages))
        env["PYTHONNOUSERSITE"] = "1"
        _, libmpi = carried_mpi()
        if libmpi is not None:
            env.setdefault("MPI4PY_LIBMPI", str(libmpi))
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = os.pathsep.join(paths) + (os.pathsep + old if old else "")
    env["PYTHONUNBUFFERED"] = "1"
    if PATHS.cache_dir is not None and not env.get("NUMBA_CACHE_DIR"):
        env["NUMBA_CACHE_DIR"] = str(PATHS.cache_dir)
    return env


def python_of(argv: list[str] | None) -> str | None:
    """The Python of an engine argument list (``... PYTHON -m engine ...``), or None."""
    if argv and "-m" in argv and argv.index("-m") > 0:
        return argv[argv.index("-m") - 1]
    return argv[0] if argv else None


def check_python(python: str, timeout: float = 60.0) -> str | None:
    """None if ``python`` can run the engine (numba imports), else a one-line fix."""
    try:
        result = subprocess.run(
            [python, "-c", "import numba, numpy, scipy"], env=engine_env(python=python),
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
    if PATHS.site_packages is not None and is_own_python(python):
        return (f"the extension's packages do not load in Blender's Python {python!r} "
                f"({last}); fix: reinstall the extension, or set Engine Python")
    return (
        f"the engine needs numba in {python!r} ({last}); fix: "
        f'"{python}" -m pip install {requirements.install_args()}'
    )


def run_to_end(argv: list[str], timeout: float | None = None) -> str | None:
    """Run a short engine command (``argv``, no shell) to its end: None when it succeeded,
    else its one-line message (the last line it wrote on stderr)."""
    try:
        result = subprocess.run(argv, cwd=ENGINE_ROOT, env=engine_env(python=python_of(argv)),
                                stdin=subprocess.DEVNULL,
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
    An earlier file at ``output_path`` is moved aside (``previous_path``) while the engine
    starts, so no line of it is taken for this run's; it is put back if the engine ends
    without writing a file of its own (it refused its options or input), else removed.
    """

    POLL_SECONDS = 0.05
    # After the process exits, how long its stderr/stdout readers may take to reach the end
    # of the pipes (a launcher's last lines; a busy machine).  Normally the pipes close with
    # the process; only a child it left running holds them open this long.
    DRAIN_SECONDS = 10.0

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
        self.previous_path = self.output_path.with_name(self.output_path.name + ".previous")
        self._moved_aside = False
        self.cwd = Path(cwd)
        self.env = engine_env(python=python_of(argv)) if env is None else env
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
        # The engine's latest status record's message ("compiling the engine, first run
        # only"), until its first frame record arrives; None otherwise.
        self.status: str | None = None

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> EngineRun:
        self.started_at = time.monotonic()
        if self.argv is not None:
            if self.output_path.is_dir():
                raise IsADirectoryError(errno.EISDIR, "is a folder, expected a .jsonl file",
                                        str(self.output_path))
            self.output_path.parent.mkdir(parents=True, exist_ok=True)
            if self.output_path.is_file():  # never mistake an old run's lines for this one's
                os.replace(self.output_path, self.previous_path)
                self._moved_aside = True
            kwargs: dict = {}
            if os.name == "posix":
                kwargs["start_new_session"] = True  # its own group: cancel reaches mpi ranks
            else:
                kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
            try:
                self.process = subprocess.Popen(
                    # stdin: a pipe we never write to; it closes when this process ends,
                    # however it ends, so an engine started with --parent-watch never
                    # outlives Blender.
                    self.argv, cwd=self.cwd, env=self.env, stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                    encoding="utf-8", errors="replace", **kwargs,
                )
            except BaseException:
                self._settle_previous()
                raise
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
            self._settle_previous()
            for t in self._drains:  # its last words (a launcher's banner) before "done"
                t.join(timeout=self.DRAIN_SECONDS)
            self._done.set()

    def _settle_previous(self) -> None:
        """The earlier file back where it was if this run wrote none, else dropped."""
        if not self._moved_aside:
            return
        try:
            if self.output_path.exists():
                self.previous_path.unlink(missing_ok=True)
            else:
                os.replace(self.previous_path, self.output_path)
        except OSError:
            pass  # it stays at previous_path
        self._moved_aside = False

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
                rec = self._queue.get_nowait()
            except queue.Empty:
                break
            kind = rec.get("type")
            if kind == "status":
                self.status = rec.get("message") or rec.get("state")
            elif kind in ("frame", "skip", "end", "error"):
                self.status = None
            out.append(rec)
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
    ``group`` (POSIX) to its whole process group, which it must lead (start_new_session),
    and until the group is gone: mpiexec can exit before its ranks do.  A leader already
    gone is left alone (its group id may since name another group)."""
    if proc.poll() is not None:
        return
    _signal(proc, signal.SIGTERM, group)
    deadline = time.monotonic() + grace
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        pass
    while group and _group_alive(proc) and time.monotonic() < deadline:
        time.sleep(0.02)
    if proc.poll() is None or (group and _group_alive(proc)):
        _signal(proc, signal.SIGKILL if os.name == "posix" else signal.SIGTERM, group)
        proc.wait(timeout=grace)


def _group_alive(proc: subprocess.Popen) -> bool:
    """Whether a process of the group ``proc`` leads still runs (POSIX; a zombie counts
    until its parent reaps it)."""
    if os.name != "posix":
        return False
    try:
        os.killpg(proc.pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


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
    """The Python this process runs (Blender's own, inside Blender).

    A Blender built on the system's Python may report its own binary there: then the
    ``pythonX.Y`` on PATH, the Python it was built against."""
    exe = sys.executable
    if exe and not Path(exe).name.lower().startswith("blender"):
        return exe
    return shutil.which(f"python{sys.version_info[0]}.{sys.version_info[1]}") or exe
