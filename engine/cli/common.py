"""What every command line shares: the one-line-error parser, the ``--frames`` and
``--viewpoint`` grammars, ``--threads``, ``--parent-watch``, the output file, whether the
kernels compile now (``compiling``), and ONE
mapping of errors to exit codes (``run``): a usage error 2, an ``EngineError`` 1
("error: ..."), an interrupt 130, anything else one "internal error: ..." line (a
traceback only with HPSO_DEBUG set).
"""

from __future__ import annotations

import _thread
import argparse
import contextlib
import math
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import IO

from ..errors import EngineError, InputError
from ..fitting.frames import FrameRange, parse_range

PARENT_GONE = threading.Event()  # set by the --parent-watch thread
PARENT_GONE_MESSAGE = ("stopped: the program that started the engine has gone (stdin "
                       "closed; --parent-watch)")


class UsageError(EngineError):
    """A bad option value (exit code 2)."""


# A value that starts with a minus sign and reads as numbers: ``-1,-2,0.5``, ``-5:10``.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)[\d.eE+\-,:]*$")


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one ``UsageError`` line, not usage + message + exit, and
    which takes ``--viewpoint -1,-2,0.5`` as a value (argparse alone reads a word that
    starts with "-" and is not one plain number as an option)."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see --help)")

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        takes_value = {opt for action in self._actions if action.nargs is None
                       and action.option_strings for opt in action.option_strings}
        joined, i = [], 0
        while i < len(args):
            if args[i] in takes_value and i + 1 < len(args) \
                    and _NEGATIVE_VALUE.match(args[i + 1]):
                joined.append(f"{args[i]}={args[i + 1]}")
                i += 2
            else:
                joined.append(args[i])
                i += 1
        return super().parse_known_args(joined, namespace)


def parse_args(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace | int:
    """The options, or the exit status of ``--help``."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)


# ---------------------------------------------------------------------------- options
def parse_frames(text: str | None, prog: str) -> FrameRange | None:
    """``--frames`` (engine.fitting.frames' grammar); None when not given."""
    if text is None:
        return None
    try:
        return parse_range(text)
    except ValueError as exc:
        raise UsageError(f"{prog}: --frames {exc}") from None


def parse_viewpoint(text: str | None, prog: str) -> tuple[float, float, float] | None:
    """``--viewpoint X,Y,Z`` (metres); None when not given."""
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(map(math.isfinite, vals)):
        raise UsageError(f"{prog}: --viewpoint {text!r}: expected three finite numbers X,Y,Z")
    from ..io.checks import MAX_CENTRE  # what a viewpoint read from a file may be

    if max(map(abs, vals)) > MAX_CENTRE:
        raise UsageError(f"{prog}: --viewpoint {text!r} is {max(map(abs, vals)):.3g} m from "
                         "the origin — wrong unit? (metres)")
    return vals  # type: ignore[return-value]


def check_writable(prog: str, path: str | None, option: str = "--output") -> None:
    """InputError now, before any work, if ``path`` (an output; ``-`` is stdout) cannot be
    created: its folder missing, or it is a folder itself; UsageError if it is empty."""
    if path is not None and not path.strip():
        raise UsageError(f"{prog}: {option} is empty: give a file name ('-' for standard "
                         "output)")
    if not path or path == "-":
        return
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise InputError(path, "cannot write: is a folder, expected a file name")
    if not os.path.isdir(folder):
        raise InputError(path, f"cannot write: folder {folder} does not exist")


def refuse_overwrite(prog: str, output: str | None, **inputs: str | None) -> None:
    """UsageError if ``output`` names one of the files ``inputs`` (option -> path) reads:
    writing it would destroy the recording (or subject) before it is read."""
    if not output or output == "-":
        return
    for option, path in inputs.items():
        if not path:
            continue
        try:
            same = os.path.samefile(output, path)
        except OSError:  # one of them does not exist (yet): compare the names
            same = os.path.realpath(output) == os.path.realpath(path)
        if same:
            raise UsageError(f"{prog}: --output {output!r} is the {option} file; refusing to "
                             "overwrite it")


def parse_volume(text: str | None, prog: str) -> list[float] | None:
    """``--volume XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX`` (metres) or None."""
    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(math.isfinite(x) for x in v) or \
            not all(a < b for a, b in zip(v[:3], v[3:])):
        raise UsageError(f"{prog}: --volume must be XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX with each "
                         f"min < max; got {text!r}")
    return v


def at_least(prog: str, name: str, value: int | float | None, lo: float = 1) -> None:
    """UsageError unless ``value`` (when given) is finite and >= ``lo``."""
    if value is not None and not (math.isfinite(value) and value >= lo):
        raise UsageError(f"{prog}: {name} must be >= {lo:g}; got {value}")


def check_scale(prog: str, scale: float) -> None:
    if not (math.isfinite(scale) and scale > 0):
        raise UsageError(f"{prog}: --scale must be > 0; got {scale}")


def set_threads(n: int | None, prog: str, ranks: int = 1) -> None:
    """numba threads for this process: ``--threads``, or with several MPI ranks the cores
    shared out among the ranks on this host (so 2 ranks on 2 cores do not run 4 threads)."""
    if n is None and ranks <= 1:
        return
    import numba

    if n is None:
        local = next((int(os.environ[v]) for v in ("MPI_LOCALNRANKS",
                      "OMPI_COMM_WORLD_LOCAL_SIZE") if os.environ.get(v, "").isdigit()),
                     ranks)
        n = max(1, min(numba.config.NUMBA_NUM_THREADS, (os.cpu_count() or 1) // local))
    top = numba.config.NUMBA_NUM_THREADS
    if not 1 <= n <= top:
        raise UsageError(f"{prog}: --threads must be 1..{top}; got {n}")
    numba.set_num_threads(n)


# ---------------------------------------------------------------------------- parent
def watch_parent() -> None:
    """``--parent-watch``: whoever started us holds our stdin open (a pipe it never writes
    to); end of file means it has gone -- Blender quit or was killed -- so stop the way
    Ctrl-C does (one line, an error record, every MPI rank ends) instead of running on as
    an orphan.  Under mpiexec only rank 0 has the launcher's stdin.  The stop goes through
    SIGINT's handler, so one is installed when the launcher left SIGINT ignored (a job
    started in the background by a non-interactive shell inherits it ignored, and
    ``_thread.interrupt_main`` then does nothing)."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, signal.SIG_DFL):
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def watch() -> None:
        try:
            # os.read on the descriptor, not sys.stdin: a daemon thread blocked inside a
            # buffered reader's lock aborts the interpreter at exit ("could not acquire
            # lock ... at interpreter shutdown").  What arrives is ignored; only EOF counts.
            while os.read(0, 65536):
                pass
        except OSError:
            pass
        PARENT_GONE.set()
        _thread.interrupt_main()
        time.sleep(10.0)  # still here: the main thread is stuck (a long kernel, a dead peer)
        os._exit(130)

    threading.Thread(target=watch, name="hpso-parent-watch", daemon=True).start()


# ---------------------------------------------------------------------------- output
class OutputFile:
    """The output file: a failed write (disk full, quota, file-size limit) becomes one
    ``InputError`` naming the file (one line, exit 1), and closing after it -- which retries
    the flush -- is not a second error.  The lines written before it stay valid."""

    def __init__(self, fh: IO[str], name: str):
        self._fh, self.name = fh, str(name)

    def _failed(self, exc: OSError) -> InputError:
        return InputError(self.name, f"cannot write: {exc.strerror or exc}")

    def write(self, text: str) -> int:
        try:
            return self._fh.write(text)
        except OSError as exc:
            raise self._failed(exc) from None

    def flush(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            raise self._failed(exc) from None

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError:
            pass  # the write that failed has said so


@contextlib.contextmanager
def writing(name: str) -> Iterator[None]:
    """While ``name`` (a user's output: a file, a folder, ``--option path``) is written, an
    OSError is one InputError naming it -- not the temporary file it is written through."""
    try:
        yield
    except OSError as exc:
        raise InputError(name, f"cannot write ({exc.strerror or exc})") from None


def open_output(path: str) -> IO[str]:
    """``path`` for writing (``-``: standard output, which is never closed)."""
    if path == "-":
        return sys.stdout
    try:
        return OutputFile(open(path, "w", encoding="utf-8"), path)  # noqa: SIM115
    except OSError as exc:
        raise InputError(path, f"cannot write: {exc.strerror or exc}") from None


def close_output(out: IO[str] | None) -> None:
    if out is not None and out is not sys.stdout:
        out.close()


# ---------------------------------------------------------------------------- exit codes
def say(message: str) -> None:
    """One line on stderr (a stderr gone with its reader is not a second failure)."""
    try:
        print(" ".join(str(message).split()), file=sys.stderr, flush=True)
    except OSError:
        pass


def command(argv: list[str] | None, build_parser: Callable[[], argparse.ArgumentParser],
            fit: Callable[[argparse.Namespace], int],
            fail: Callable[[str, int], int] | None = None) -> int:
    """A command's ``main``: ``argv`` (default ``sys.argv[1:]``) parsed by
    ``build_parser()``, then ``fit(args)``'s exit status through ``run``."""
    argv = list(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        args = parse_args(build_parser(), argv)
        return args if isinstance(args, int) else fit(args)

    return run(body, fail)


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` is an interrupt in disguise: one landing while a compiled kernel
    returns comes back as "SystemError: ... returned a result with an exception set",
    chained once per C frame it crossed (numba's own helpers add several)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _redeliver_interrupts(unraisable) -> None:
    """``sys.unraisablehook``: an interrupt (Ctrl-C, or ``--parent-watch``'s) that landed in
    a ctypes callback -- numba's LLVM hooks while it compiles or loads a kernel -- is
    swallowed there with an "Exception ignored ... Traceback" on stderr; deliver it to the
    main thread again instead, so it stops the command as any other does."""
    if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
        # a moment later, from another thread: now it would be raised inside this hook
        timer = threading.Timer(0.05, _thread.interrupt_main)
        timer.daemon = True
        timer.start()
        return
    sys.__unraisablehook__(unraisable)


def run(body: Callable[[], int],
        fail: Callable[[str, int], int] | None = None) -> int:
    """``body()``'s exit status, every error mapped to one line and a status; ``fail``
    (default: print the line) reports it and returns the status."""
    def report(message: str, code: int) -> int:
        if fail is not None:
            return fail(message, code)
        say(message)
        return code

    hook, sys.unraisablehook = sys.unraisablehook, _redeliver_interrupts
    try:
        return _run(body, report)
    finally:
        sys.unraisablehook = hook


def _run(body: Callable[[], int], report: Callable[[str, int], int]) -> int:
    try:
        return body()
    except UsageError as exc:
        return report(str(exc), 2)
    except EngineError as exc:
        return report(f"error: {exc}", 1)
    except KeyboardInterrupt:
        return report(PARENT_GONE_MESSAGE if PARENT_GONE.is_set() else "interrupted", 130)
    except MemoryError:
        return report("error: out of memory", 1)
    except Exception as exc:  # never a traceback; HPSO_DEBUG=1 shows one
        if _interrupted(exc):
            return report(PARENT_GONE_MESSAGE if PARENT_GONE.is_set() else "interrupted", 130)
        if os.environ.get("HPSO_DEBUG"):
            raise
        return report(f"internal error: {type(exc).__name__}: {exc}", 1)


COMPILING_NOTE = "compiling the engine's kernels, first run only (half a minute to a minute)"


def compiling(*more) -> bool:
    """Whether the fit's kernels (and the numba dispatchers ``more``) compile now: numba's
    cache is cold for one of them."""
    from ..fitting import cost, data_term, fk_kernel, model_term
    from ..fitting.jit import cache_is_cold

    return cache_is_cold((fk_kernel.fk_one, data_term.d2m_one, model_term.m2d_one,
                          cost._evaluate_batch, *more))
