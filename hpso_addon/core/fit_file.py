"""A fit file (the engine's JSON Lines) checked before anything of it is keyed (no bpy).

``read`` takes the whole file or nothing: a missing or unreadable file, text that is not
UTF-8, a malformed line (``engine.wire``'s rules: a torn last line is what a killed writer
leaves and is dropped), no header, or a frame record that cannot be keyed raises
``FitFileError`` with one line naming the file, the line and the problem.
``frame_problem`` is the check of one frame record (valid on the wire, so 24 finite
params) that a running fit applies too: params within the joint limits, a frame number
Blender can key, a cost a float32 holds.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from .engine_link import skeleton, wire

# Blender keys frames in [-MAXFRAME, MAXFRAME] (its MINAFRAME / MAXFRAME).
MAX_FRAME = 1048574
# float32 (F-curves, custom properties) holds no larger magnitude.
FLOAT32_MAX = 3.4028234e38
# The engine clips every param into its limits; a value past a limit by more than this
# (metres or degrees) was not written by it.
LIMIT_SLACK = 1e-6
_LO, _HI = skeleton.limits()


class FitFileError(ValueError):
    """A fit file that cannot be keyed; ``str()`` is one line naming file, line, problem."""


def frame_problem(rec: dict) -> str | None:
    """Why frame record ``rec`` (valid on the wire) cannot be keyed, or None."""
    for name, value, lo, hi in zip(skeleton.DOF_NAMES, rec["params"], _LO, _HI):
        if not lo - LIMIT_SLACK <= value <= hi + LIMIT_SLACK:
            return f"{name} = {value:g} is outside its limits [{lo:g}, {hi:g}]"
    if abs(rec["frame"]) > MAX_FRAME:
        return f"frame number {rec['frame']} is beyond Blender's ±{MAX_FRAME}"
    if not (math.isfinite(rec["cost"]) and abs(rec["cost"]) <= FLOAT32_MAX):
        return f"cost {rec['cost']:g} does not fit a float32"
    return None


def read(path: str | os.PathLike) -> list[dict]:
    """Every record of the fit file at ``path``, checked (see the module docstring)."""
    path = Path(path)
    src = str(path)
    if not src.strip():
        raise FitFileError("no fit file chosen")
    try:
        with open(path, encoding="utf-8") as fh:
            records = list(wire.read(fh))
    except FileNotFoundError:
        raise FitFileError(f"{src}: no such file") from None
    except IsADirectoryError:
        raise FitFileError(f"{src}: is a folder, expected a .jsonl file") from None
    except OSError as exc:
        raise FitFileError(f"{src}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise FitFileError(f"{src}: not UTF-8 text (byte {exc.start}): not a fit file") from None
    except wire.WireError as exc:
        raise FitFileError(f"{src}: {exc}") from None
    if not records or records[0]["type"] != "header":
        raise FitFileError(f"{src}: its first line is not the engine's header record: "
                           "not a fit file")
    for lineno, rec in enumerate(records, 1):
        if rec["type"] == "frame":
            problem = frame_problem(rec)
            if problem is not None:
                raise FitFileError(f"{src}: line {lineno} (frame {rec['frame']}): {problem}")
    return records
