"""The JSON Lines protocol between the engine and everything that reads its output.

Standard library only: the Blender add-on imports this module to parse the stream.

One JSON object per line, each with a ``"type"``:

``header`` (first line, exactly one)
    ``version`` (int, this module's ``VERSION``), ``engine`` (str), ``dofs`` (24 names),
    ``limits`` ({"lo": [24], "hi": [24]}, metres/degrees), ``joints`` (10 names),
    ``limbs`` (9 names), ``lengths`` / ``radii`` (limb -> metres, the subject used),
    ``input`` (str), ``frames_total`` (int, frames this run will attempt), ``fps`` (float
    or null), ``settings`` (dict of the fit's options), ``subject_source`` (str).
``frame`` (one per fitted frame, flushed as soon as it is fitted)
    ``frame`` (int, the sequence's frame number), ``index`` (int, 0-based position in the
    input), ``joints`` (joint -> [x, y, z] metres), ``params`` (24 floats, metres and
    degrees), ``cost`` (float, the fit's cost per point), ``iterations`` (int),
    ``seconds`` (float, that frame's fitting time), ``mode`` ("bootstrap" | "track" |
    "recover" | "refine": the refined prediction kept without the swarm), optional ``phases`` (list of {"phase", "iterations", "cost"}),
    optional ``limb_cost`` (limb -> float).
``skip`` (a bad frame inside a good sequence; the track carries over)
    ``frame``, ``index``, ``reason`` (str).
``log`` (progress or a notice)
    ``message`` (str).
``status`` (what the engine is doing before its first frame; after the header)
    ``state`` (str: "compiling" = numba compiles the kernels, the first run of an install
    only), ``message`` (str, for a status bar).
``error`` (the run failed; lines written before it stay valid)
    ``message`` (str).
``subject`` (the lengths chosen while the run went on; a run without a subject file)
    ``lengths`` / ``radii`` (limb -> metres), ``source`` (str), ``kept`` ("header": the
    header's lengths stay; else the kept candidate's name), ``costs`` (candidate -> mean
    cost on held-out frames; only candidates that fitted one), ``refit`` (bool).  With
    ``refit`` true the frames are fitted again from the first with these lengths: a later
    frame or skip record for a frame number supersedes an earlier one (``load`` applies
    this, and gives the header these lengths).
``end`` (last line of a run that finished)
    ``frames`` (int fitted), ``skipped`` (int), ``seconds`` (float, wall time).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import IO

VERSION = 1
N_PARAMS = 24  # a pose's parameters (engine.skeleton.DOF_NAMES), in every frame record
TYPES = ("header", "frame", "skip", "log", "status", "error", "end", "subject")


class WireError(ValueError):
    """A line that is not a valid record of this protocol."""


def _finite(x: object) -> bool:
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:  # an integer beyond any float
        return False


def encode(record: dict) -> str:
    """One record as one line (no trailing newline); rejects NaN/inf, which JSON lacks."""
    if record.get("type") not in TYPES:
        raise WireError(f"unknown record type {record.get('type')!r}")
    try:
        return json.dumps(record, separators=(",", ":"), allow_nan=False)
    except ValueError as exc:  # NaN/inf somewhere in the record
        raise WireError(f"{record['type']} record: {exc}") from None


def write(stream: IO[str], record: dict) -> None:
    """Write one record and flush, so a reader sees each frame as soon as it is done."""
    stream.write(encode(record) + "\n")
    stream.flush()


def _check_frame(rec: dict) -> None:
    for key in ("frame", "index", "iterations"):
        if not isinstance(rec.get(key), int) or isinstance(rec.get(key), bool):
            raise WireError(f"frame record: '{key}' must be an integer")
        if not -(2**63) <= rec[key] < 2**63:
            raise WireError(f"frame record: '{key}' is out of range (a 64-bit integer)")
    joints = rec.get("joints")
    if not isinstance(joints, dict) or not joints:
        raise WireError("frame record: 'joints' must be an object of name -> [x, y, z]")
    for name, xyz in joints.items():
        if not (isinstance(xyz, list) and len(xyz) == 3 and all(map(_finite, xyz))):
            raise WireError(f"frame record: joint {name!r} must be 3 finite numbers")
    params = rec.get("params")
    if not (isinstance(params, list) and all(map(_finite, params))):
        raise WireError("frame record: 'params' must be a list of finite numbers")
    if len(params) != N_PARAMS:
        raise WireError(f"frame record: 'params' must be {N_PARAMS} numbers; got "
                        f"{len(params)}")
    for key in ("cost", "seconds"):
        if not _finite(rec.get(key)):
            raise WireError(f"frame record: '{key}' must be a finite number")


def _refuse_constant(token: str) -> float:
    # Python's json reads NaN/Infinity, which JSON lacks; the protocol refuses them.
    raise WireError(f"non-JSON number {token!r} (NaN/inf are not allowed)")


def decode(line: str) -> dict:
    """Parse and validate one line; raises ``WireError`` naming what is wrong."""
    try:
        rec = json.loads(line, parse_constant=_refuse_constant)
    except WireError:
        raise
    except ValueError as exc:  # JSONDecodeError, or an integer past Python's digit limit
        raise WireError(f"not JSON: {exc}") from None
    if not isinstance(rec, dict):
        raise WireError("a record must be a JSON object")
    kind = rec.get("type")
    if kind not in TYPES:
        raise WireError(f"unknown record type {kind!r}")
    if kind == "header":
        if rec.get("version") != VERSION:
            raise WireError(
                f"protocol version {rec.get('version')!r}; this reader speaks {VERSION}"
            )
        for key in ("dofs", "joints", "limbs", "lengths", "radii"):
            if key not in rec:
                raise WireError(f"header: missing '{key}'")
    elif kind == "frame":
        _check_frame(rec)
    elif kind == "skip":
        if not isinstance(rec.get("reason"), str):
            raise WireError("skip record: 'reason' must be a string")
    elif kind in ("log", "error", "status"):
        if not isinstance(rec.get("message"), str):
            raise WireError(f"{kind} record: 'message' must be a string")
        if kind == "status" and not isinstance(rec.get("state"), str):
            raise WireError("status record: 'state' must be a string")
    elif kind == "subject":
        for key in ("lengths", "radii"):
            if not isinstance(rec.get(key), dict):
                raise WireError(f"subject record: '{key}' must be an object of limb -> metres")
        if not isinstance(rec.get("refit"), bool):
            raise WireError("subject record: 'refit' must be true or false")
    return rec


def read(stream: IO[str]) -> Iterator[dict]:
    """Records of a stream or file, in order; a torn last line (a killed writer) ends it.

    A malformed line anywhere else raises ``WireError`` with its line number.
    """
    pending: str | None = None
    lineno = 0
    for raw in stream:
        if pending is not None:
            yield _decode_at(pending, lineno)
        lineno += 1
        pending = raw
    if pending is not None:
        if not pending.endswith("\n"):
            # The writer died mid-line: everything before it is still good.
            try:
                yield decode(pending)
            except WireError:
                return
        else:
            yield _decode_at(pending, lineno)


def _decode_at(line: str, lineno: int) -> dict:
    try:
        return decode(line)
    except WireError as exc:
        raise WireError(f"line {lineno}: {exc}") from None


def load(path: str) -> tuple[dict | None, list[dict]]:
    """Header and frame records of a JSONL file (skips and logs dropped), the latest
    record of each frame number in the order frames first appeared; after a ``subject``
    record with ``refit``, the header carries its lengths, radii and source."""
    with open(path, encoding="utf-8") as fh:
        return latest(read(fh))


def latest(records) -> tuple[dict | None, list[dict]]:
    """``load``'s rule over records already read."""
    header = None
    frames: dict[int, dict] = {}
    refit = False
    for rec in records:
        if rec["type"] == "header":
            header = rec
        elif rec["type"] == "frame":
            frames[rec["frame"]] = rec  # a re-fit replaces, in place
        elif rec["type"] == "skip" and refit:
            frames.pop(rec["frame"], None)  # the re-fit could not fit it: no fit of it stays
        elif rec["type"] == "subject" and rec["refit"] and header is not None:
            refit = True
            header = {**header, "lengths": rec["lengths"], "radii": rec["radii"],
                      "subject_source": rec.get("source", "")}
    return header, list(frames.values())
