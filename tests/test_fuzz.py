"""A short fuzz run of the readers with a fixed budget (derandomized, so CI sees the same run).

Mutations of valid files (truncate, flip, insert, delete, overwrite) and random bytes: every
outcome must be points / a ``Frame`` or an ``InputError`` — never another exception.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from engine import io as eio
from engine.errors import InputError
from tests.support.bad_inputs import person, write_npy, write_pcd, write_ply, write_xyz

# HPSO_FUZZ_EXAMPLES=5000 HPSO_FUZZ_RANDOM=1 runs a longer, fresh fuzz locally.
EXAMPLES = int(os.environ.get("HPSO_FUZZ_EXAMPLES", "200"))
FIXED = not os.environ.get("HPSO_FUZZ_RANDOM")
BUDGET = settings(max_examples=EXAMPLES, deadline=None, derandomize=FIXED, database=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture,
                                         HealthCheck.too_slow])


def _seed_files(d: Path) -> dict[str, bytes]:
    pts = person(12)
    pts[2] = np.nan
    makers = {
        "ply_ascii.ply": lambda p: write_ply(p, pts, text=True),
        "ply_le.ply": lambda p: write_ply(p, pts, extra=True),
        "ply_be.ply": lambda p: write_ply(p, pts, byte_order=">", dtype="f8"),
        "pcd_ascii.pcd": lambda p: write_pcd(p, pts, with_rgb=True),
        "pcd_binary.pcd": lambda p: write_pcd(p, pts, data="binary"),
        "pcd_compressed.pcd": lambda p: write_pcd(p, pts, data="binary_compressed"),
        "cloud.xyz": lambda p: write_xyz(p, pts, sep=",", extra_cols=1, comment=True),
        "cloud.npy": lambda p: write_npy(p, pts),
        "seq.npz": lambda p: eio.save_npz(p, [pts, pts[:5], pts[:1]], frames=[3, 4, 9], fps=30,
                                          viewpoints=[0, 0, 1]),
    }
    out = {}
    for name, make in makers.items():
        make(d / name)
        out[name] = (d / name).read_bytes()
    return out


SEEDS = _seed_files(Path(__import__("tempfile").mkdtemp(prefix="hpso-fuzz-seeds-")))


@st.composite
def mutated(draw, data: bytes) -> bytes:
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "overwrite", "digit"]))
        at = draw(st.integers(0, max(0, len(buf) - 1)))
        if op == "truncate":
            del buf[at:]
        elif op == "flip" and buf:
            buf[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            buf[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del buf[at:at + draw(st.integers(1, 32))]
        elif op == "overwrite":
            chunk = draw(st.binary(min_size=1, max_size=16))
            buf[at:at + len(chunk)] = chunk
        elif op == "digit" and buf:  # header counts and sizes are where parsers get hurt
            buf[at:at + 1] = draw(st.sampled_from([b"9", b"0", b"-", b"99999999", b".", b" "]))
    return bytes(buf)


def check_outcome(path: Path) -> None:
    if path.suffix != ".npz":
        try:
            pts = eio.read_points(path)
        except InputError as exc:
            assert "\n" not in str(exc) and str(exc).startswith(str(path))
        else:
            assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3
    try:
        seq = eio.open_sequence(path)
    except InputError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(path))
        return
    assert len(seq) >= 1
    for item in seq:
        if isinstance(item, InputError):
            assert item.frame is not None and "\n" not in str(item)
            continue
        assert isinstance(item, eio.Frame)
        p = item.points
        assert p.dtype == np.float32 and p.flags.c_contiguous and p.shape[1] == 3 and len(p) >= 1
        assert np.isfinite(p).all()


@pytest.mark.parametrize("seed", sorted(SEEDS))
@BUDGET
@given(data=st.data())
def test_fuzz_mutations(tmp_path, seed, data):
    blob = data.draw(mutated(SEEDS[seed]))
    path = tmp_path / seed
    path.write_bytes(blob)
    check_outcome(path)


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".npy", ".npz"])
@settings(max_examples=50, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=512), prefix=st.sampled_from([b"", b"ply\n", b"VERSION .7\n",
                                                             b"\x93NUMPY", b"PK\x03\x04"]))
def test_fuzz_random_bytes(tmp_path, ext, blob, prefix):
    path = tmp_path / f"random{ext}"
    path.write_bytes(prefix + blob)
    check_outcome(path)
