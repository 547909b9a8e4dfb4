"""The JSON Lines protocol: round trips (hypothesis), torn and malformed lines, NaN refused."""

from __future__ import annotations

import io
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine import skeleton as sk
from engine import wire

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(-(2**53), 2**53)
text = st.text(max_size=40)


@st.composite
def frame_records(draw) -> dict:
    rec = {
        "type": "frame",
        "frame": draw(ints),
        "index": draw(st.integers(0, 10**6)),
        "joints": {j: draw(st.lists(finite, min_size=3, max_size=3)) for j in sk.JOINTS},
        "params": draw(st.lists(finite, min_size=24, max_size=24)),
        "cost": draw(finite),
        "iterations": draw(st.integers(0, 10**6)),
        "seconds": draw(finite),
        "mode": draw(st.sampled_from(["bootstrap", "track", "recover"])),
    }
    if draw(st.booleans()):
        rec["phases"] = [{"phase": k, "iterations": draw(st.integers(0, 99)), "cost": draw(finite)}
                         for k in range(draw(st.integers(0, 5)))]
    if draw(st.booleans()):
        rec["limb_cost"] = {n: draw(finite) for n in sk.LIMBS}
    return rec


def header() -> dict:
    return {
        "type": "header", "version": wire.VERSION, "engine": "hpso-mocap test",
        "dofs": [d["name"] for d in sk.DOFS], "joints": list(sk.JOINTS), "limbs": list(sk.LIMBS),
        "lengths": dict(sk.DEFAULT_LENGTHS), "radii": dict(sk.DEFAULT_RADII),
        "input": "in put é.npz", "frames_total": 3, "fps": None, "settings": {}, "subject_source": "",
    }


records = st.one_of(
    frame_records(),
    st.builds(lambda f, i, r: {"type": "skip", "frame": f, "index": i, "reason": r},
              ints, st.integers(0, 10**6), text),
    st.builds(lambda m: {"type": "log", "message": m}, text),
    st.builds(lambda m: {"type": "error", "message": m}, text),
    st.builds(lambda n, s, t: {"type": "end", "frames": n, "skipped": s, "seconds": t},
              st.integers(0, 10**6), st.integers(0, 10**6), finite),
)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(rec=records)
def test_record_round_trip(rec):
    line = wire.encode(rec)
    assert "\n" not in line
    assert wire.decode(line) == rec


@settings(max_examples=40, deadline=None, derandomize=True)
@given(recs=st.lists(records, max_size=8))
def test_stream_round_trip(recs):
    buf = io.StringIO()
    wire.write(buf, header())
    for r in recs:
        wire.write(buf, r)
    got = list(wire.read(io.StringIO(buf.getvalue())))
    assert got == [header(), *recs]


@settings(max_examples=40, deadline=None, derandomize=True)
@given(recs=st.lists(frame_records(), min_size=2, max_size=4), cut=st.floats(0.0, 0.999))
def test_torn_last_line_tolerated(recs, cut):
    """A killed writer leaves a partial last line: everything before it still reads."""
    lines = [wire.encode(r) + "\n" for r in recs]
    last = lines[-1]
    torn = "".join(lines[:-1]) + last[: int(len(last.rstrip("\n")) * cut)]
    got = list(wire.read(io.StringIO(torn)))
    assert got == recs[:-1]


def test_complete_last_line_without_newline_is_kept():
    recs = [{"type": "log", "message": "a"}, {"type": "log", "message": "b"}]
    stream = io.StringIO(wire.encode(recs[0]) + "\n" + wire.encode(recs[1]))
    assert list(wire.read(stream)) == recs


@pytest.mark.parametrize(
    "bad, says",
    [
        ('{"type": "log", "message": "x"', "not JSON"),
        ("[1, 2]", "a record must be a JSON object"),
        ('{"type": "pose"}', "unknown record type 'pose'"),
        ('{"type": "log"}', "'message' must be a string"),
        ('{"type": "skip", "frame": 1, "index": 0}', "'reason' must be a string"),
        ('{"type": "header", "version": 99}', "protocol version 99"),
    ],
)
def test_malformed_middle_line_reported_with_line_number(bad, says):
    good = wire.encode({"type": "log", "message": "ok"})
    stream = io.StringIO("\n".join([wire.encode(header()), good, bad, good]) + "\n")
    it = wire.read(stream)
    assert next(it)["type"] == "header"
    assert next(it)["type"] == "log"
    with pytest.raises(wire.WireError) as ei:
        next(it)
    assert str(ei.value).startswith("line 3: ") and says in str(ei.value)


def test_malformed_frame_fields_named():
    rec = next(iter([{"type": "frame", "frame": 1, "index": 0, "iterations": 3, "cost": 0.1,
                      "seconds": 0.01, "params": [0.0] * 24,
                      "joints": {j: [0.0, 0.0, 0.0] for j in sk.JOINTS}}]))
    assert wire.decode(json.dumps(rec)) == rec
    for key, value, says in [
        ("frame", 1.5, "'frame' must be an integer"),
        ("iterations", True, "'iterations' must be an integer"),
        ("joints", {"head": [0, 0]}, "joint 'head' must be 3 finite numbers"),
        ("params", [0, "x"], "'params' must be a list of finite numbers"),
        ("cost", None, "'cost' must be a finite number"),
    ]:
        bad = dict(rec, **{key: value})
        with pytest.raises(wire.WireError, match=says.replace("[", r"\[")):
            wire.decode(json.dumps(bad))


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_nan_refused_when_writing(value):
    rec = {"type": "frame", "frame": 1, "index": 0, "iterations": 3, "cost": value,
           "seconds": 0.01, "params": [0.0] * 24, "joints": {"root": [0.0, 0.0, 0.0]}}
    with pytest.raises(wire.WireError):
        wire.encode(rec)
    with pytest.raises(wire.WireError):
        wire.encode({"type": "log", "message": "x", "extra": [value]})
    buf = io.StringIO()
    with pytest.raises(wire.WireError):
        wire.write(buf, rec)
    assert buf.getvalue() == ""  # nothing half-written


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_refused_when_reading(token):
    """Python's json accepts these non-JSON tokens; the protocol does not, in any record."""
    frame = ('{"type":"frame","frame":1,"index":0,"iterations":1,"cost":TOKEN,"seconds":0,'
             '"params":[],"joints":{"root":[0,0,0]}}').replace("TOKEN", token)
    with pytest.raises(wire.WireError):
        wire.decode(frame)
    with pytest.raises(wire.WireError):
        wire.decode('{"type":"log","message":"m","value":TOKEN}'.replace("TOKEN", token))


def test_load_returns_header_and_frames(tmp_path):
    path = tmp_path / "o ut é.jsonl"
    rec = {"type": "frame", "frame": 7, "index": 0, "iterations": 3, "cost": 0.1,
           "seconds": 0.01, "params": [0.0] * 24, "joints": {"root": [0.0, 0.0, 1.0]}}
    with open(path, "w", encoding="utf-8") as fh:
        for r in (header(), {"type": "log", "message": "x"}, rec,
                  {"type": "skip", "frame": 8, "index": 1, "reason": "no points"}):
            wire.write(fh, r)
        fh.write('{"type":"frame","fra')  # killed mid-line
    hdr, frames = wire.load(str(path))
    assert hdr == header() and frames == [rec]
