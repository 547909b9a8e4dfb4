"""Errors the engine reports to users as one line, never as a traceback."""

from __future__ import annotations


class EngineError(Exception):
    """Base class: ``str(exc)`` is the one-line message the user sees."""


class InputError(EngineError):
    """A file (or one frame of it) cannot be used; names the file and the problem."""

    def __init__(self, source: str, problem: str, frame: int | None = None):
        self.source = str(source)
        self.problem = problem
        self.frame = frame
        where = self.source if frame is None else f"{self.source}, frame {frame}"
        super().__init__(f"{where}: {problem}")
