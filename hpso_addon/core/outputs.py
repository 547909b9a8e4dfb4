"""Whether an output file can be written, asked before the work that would fill it (no bpy).

``write_problem`` tries the path the way a writer will (open for appending, so nothing
there is changed) and removes what the try created: the folder missing, the path a folder,
no permission, a read-only place -- one phrase, or None when it can be written.
"""

from __future__ import annotations

from pathlib import Path


def write_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be written as a file, or None."""
    path = Path(path)
    if not path.absolute().parent.is_dir():
        return f"folder {path.absolute().parent} does not exist"
    if path.is_dir():
        return "is a folder, expected a file name"
    existed = path.exists()
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        return f"cannot write: {exc.strerror or exc}"
    if not existed:
        path.unlink(missing_ok=True)
    return None
