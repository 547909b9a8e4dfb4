"""``python -m engine COMMAND ...``: fit, evaluate, calibrate, scene, smooth.

Each command lives in its own module, imported only when asked for, so ``--help`` and
errors are fast and a command's dependencies never load for another.

Standard output whose reader has gone (``... | head -1``) ends the program quietly with
status 141, as SIGPIPE ends a C tool -- not with a traceback, nor with the commands' own
"internal error: BrokenPipeError".  SIGPIPE itself stays ignored (Python's default): the
engine talks to MPI peers over sockets, and the default action would kill a rank on any
socket error (the Python docs' note on SIGPIPE).
"""

from __future__ import annotations

import importlib
import os
import sys

READER_GONE_STATUS = 141  # 128 + SIGPIPE: what the shell reports for `yes | head -1`


class ReaderGone(SystemExit):
    """Standard output's reader closed the pipe.  A SystemExit, so the commands' ``except
    Exception`` (one-line internal errors) lets it through and ``finally`` blocks still
    run on the way out."""

    def __init__(self) -> None:
        super().__init__(READER_GONE_STATUS)


class _StdoutGuard:
    """sys.stdout as the commands see it: the real stream, except that a broken pipe
    points file descriptor 1 at /dev/null (so the interpreter's own flush at exit, and any
    later write, cannot fail again) and raises ReaderGone."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def _gone(self) -> ReaderGone:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        except (OSError, ValueError):
            pass
        return ReaderGone()

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            raise self._gone() from None

    def writelines(self, lines) -> None:
        try:
            self._stream.writelines(lines)
        except BrokenPipeError:
            raise self._gone() from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise self._gone() from None

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _abort_mpi_peers(code: int) -> None:
    """Rank 0 lost its stdout under mpiexec: end every rank now (they would wait for it
    in the next collective), as a SIGPIPE would have."""
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is None:
        return
    try:
        if mpi.Is_initialized() and not mpi.Is_finalized() and mpi.COMM_WORLD.Get_size() > 1:
            mpi.COMM_WORLD.Abort(code)
    except Exception:  # noqa: BLE001 - best effort on the way out
        pass

COMMANDS = {
    "fit": ("engine.cli.fit", "fit the model to a point-cloud sequence, writing JSON Lines"),
    "evaluate": ("engine.cli.evaluate", "synthesise clouds from BVH, score fits, write reports"),
    "calibrate": ("engine.cli.calibrate", "estimate limb lengths and radii from a recording"),
    "scene": ("engine.cli.scene", "find a sensor take's floor and world, write them as JSON"),
    "smooth": ("engine.cli.smooth", "smooth a fitted JSON Lines run within the joint limits"),
}


def main(argv: list[str] | None = None) -> int:
    saved = sys.stdout
    if saved is not None and not isinstance(saved, _StdoutGuard):
        sys.stdout = _StdoutGuard(saved)
    try:
        code = _dispatch(argv)
        sys.stdout.flush()  # inside the try: a reader gone before the last bytes is caught
    except ReaderGone:
        _abort_mpi_peers(READER_GONE_STATUS)
        return READER_GONE_STATUS
    finally:
        sys.stdout = saved  # called in-process (tests): leave the caller's stream as it was
    return code


def _dispatch(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = ["usage: python -m engine COMMAND [options]", "", "commands:"]
        lines += [f"  {name:<10} {text}" for name, (_, text) in COMMANDS.items()]
        out = "\n".join(lines)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"engine: unknown command {argv[0]!r}\n\n{out}", file=sys.stderr)
            return 2
        print(out)
        return 0
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
