"""Readers round-trip what writers wrote (hypothesis), and the Sequence API's promises."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import plyfile
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from engine import io as eio
from engine.errors import InputError
from tests.support.bad_inputs import lzf_compress, person, write_pcd, write_ply, write_xyz

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def clouds(draw, max_n: int = 300) -> np.ndarray:
    """Float32 (N,3) metres, any values a float32 holds in ±5 m, with duplicates and zeros."""
    n = draw(st.integers(0, max_n))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-5, 5, size=(n, 3)).astype(np.float32)
    if n and draw(st.booleans()):
        pts[rng.integers(0, n, size=max(1, n // 5))] = 0.0  # exact zeros and repeated rows
    if n and draw(st.booleans()):
        pts = pts.round(draw(st.integers(0, 3))).astype(np.float32)
    return pts


@SETTINGS
@given(pts=clouds(), text=st.booleans(), order=st.sampled_from("<>"),
       dtype=st.sampled_from(["f4", "f8"]), extra=st.booleans())
def test_ply_round_trip(tmp_path, pts, text, order, dtype, extra):
    path = write_ply(tmp_path / "c.ply", pts, text=text, byte_order=order, dtype=dtype, extra=extra)
    got = eio.read_points(path)
    assert got.dtype == np.float32 and got.flags.c_contiguous and got.shape == (len(pts), 3)
    np.testing.assert_array_equal(got, pts)


@SETTINGS
@given(n=st.integers(1, 200), seed=st.integers(0, 1000), order=st.sampled_from("<>"),
       dtype=st.sampled_from(["i1", "i2", "i4", "u1", "u2", "u4"]))
def test_ply_integer_properties(tmp_path, n, seed, order, dtype):
    vals = np.random.default_rng(seed).integers(0, 100, size=(n, 3))
    path = write_ply(tmp_path / "c.ply", vals, byte_order=order, dtype=dtype)
    np.testing.assert_array_equal(eio.read_points(path), vals.astype(np.float32))


def test_ply_mesh_with_faces_uses_vertices(tmp_path):
    vert = np.array([(0, 2, 1), (0.5, 2, 1), (0, 2.5, 1.5)], dtype=[("x", "f4"), ("y", "f4"),
                                                                     ("z", "f4")])
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "mesh.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vert, "vertex"),
                     plyfile.PlyElement.describe(face, "face")]).write(str(path))
    np.testing.assert_array_equal(eio.read_points(path), [[0, 2, 1], [0.5, 2, 1], [0, 2.5, 1.5]])


@SETTINGS
@given(pts=clouds(), data=st.sampled_from(["ascii", "binary", "binary_compressed"]),
       rgb=st.booleans())
def test_pcd_round_trip(tmp_path, pts, data, rgb):
    path = write_pcd(tmp_path / "c.pcd", pts, data=data, with_rgb=rgb)
    got = eio.read_points(path)
    assert got.shape == (len(pts), 3)
    np.testing.assert_array_equal(got, pts)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(data=st.binary(max_size=600) | st.lists(st.sampled_from([b"ab", b"\0" * 7, b"xyz1"]),
                                                max_size=200).map(b"".join))
def test_lzf_round_trip(data):
    """Random and highly repetitive bytes (long and overlapping back references)."""
    assert eio.lzf_decompress(lzf_compress(data), len(data)) == data


def test_lzf_known_stream():
    # 'abc' literal, then a back reference of length 6 at distance 3 (overlapping): abcabcabc
    stream = bytes([2]) + b"abc" + bytes([(4 << 5) | 0, 2])
    assert eio.lzf_decompress(stream, 9) == b"abcabcabc"
    with pytest.raises(ValueError, match="more than the declared 8"):
        eio.lzf_decompress(stream, 8)
    with pytest.raises(ValueError, match="decompresses to 9 bytes, header declares 10"):
        eio.lzf_decompress(stream, 10)
    with pytest.raises(ValueError, match="before the start"):
        eio.lzf_decompress(bytes([(4 << 5) | 0, 2]), 6)


def test_pcd_compressed_skips_padding_fields(tmp_path):
    """PCL does not store '_' padding fields in binary_compressed data."""
    pts = person(20)
    raw = b"".join(np.ascontiguousarray(pts[:, k]).tobytes() for k in range(3))
    head = (b"VERSION .7\nFIELDS x y z _\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 4\n"
            b"WIDTH 20\nHEIGHT 1\nPOINTS 20\nDATA binary_compressed\n")
    packed = lzf_compress(raw)
    path = tmp_path / "pad.pcd"
    path.write_bytes(head + struct.pack("<II", len(packed), len(raw)) + packed)
    np.testing.assert_array_equal(eio.read_points(path), pts)


def test_pcd_organised_with_nan_and_multi_count_fields(tmp_path):
    """PCL writes organised clouds (WIDTH x HEIGHT, NaN for no return) and padding fields."""
    head = (b"VERSION .7\nFIELDS x y z _ normal\nSIZE 4 4 4 1 4\nTYPE F F F U F\n"
            b"COUNT 1 1 1 4 3\nWIDTH 2\nHEIGHT 2\nDATA binary\n")
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "u1", (4,)),
                   ("n", "<f4", (3,))])
    rec = np.zeros(4, dtype=dt)
    rec["x"] = [0.1, np.nan, 0.3, 0.4]
    rec["y"] = 2.0
    rec["z"] = 1.0
    path = tmp_path / "org.pcd"
    path.write_bytes(head + rec.tobytes())
    got = eio.read_points(path)
    assert got.shape == (4, 3) and np.isnan(got[1, 0])
    frame = eio.open_sequence(path).read(0)
    assert len(frame.points) == 3 and frame.notes == ["dropped 1 non-finite points"]


@SETTINGS
@given(pts=clouds(), sep=st.sampled_from([" ", "\t", ",", ", ", "  "]),
       extra=st.integers(0, 3), comment=st.booleans())
def test_xyz_round_trip(tmp_path, pts, sep, extra, comment):
    path = write_xyz(tmp_path / "c.xyz", pts, sep=sep, extra_cols=extra, comment=comment)
    got = eio.read_points(path)
    assert got.shape == (len(pts), 3)
    np.testing.assert_array_equal(got, pts)


def test_xyz_comments_blank_lines_and_crlf(tmp_path):
    path = tmp_path / "c.xyz"
    path.write_bytes(b"# header\r\n0.1 2.0 1.0 # trailing\r\n\r\n   \r\n0.2,2.1,1.1,9,9\r\n")
    np.testing.assert_allclose(eio.read_points(path), [[0.1, 2, 1], [0.2, 2.1, 1.1]], rtol=1e-6)


@SETTINGS
@given(pts=clouds(), dtype=st.sampled_from(["<f4", ">f4", "<f8", "<i4", ">i2"]),
       cols=st.integers(3, 6), fortran=st.booleans())
def test_npy_round_trip(tmp_path, pts, dtype, cols, fortran):
    arr = np.zeros((len(pts), cols), dtype=dtype)
    arr[:, :3] = pts if np.dtype(dtype).kind == "f" else np.round(pts)
    if fortran:
        arr = np.asfortranarray(arr)
    path = tmp_path / "c.npy"
    np.save(path, arr)
    np.testing.assert_array_equal(eio.read_points(path), arr[:, :3].astype(np.float32))


def test_npy_structured_xyz(tmp_path):
    rec = np.zeros(3, dtype=[("x", "f8"), ("i", "u1"), ("y", "f8"), ("z", "f4")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    np.save(tmp_path / "s.npy", rec)
    np.testing.assert_array_equal(eio.read_points(tmp_path / "s.npy"),
                                  [[1, 4, 7], [2, 5, 8], [3, 6, 9]])


@st.composite
def sequences(draw):
    """Clouds a person could make (span 0.2..2 m) plus NaN rows, with optional metadata."""
    f = draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    out = []
    for _ in range(f):
        n = int(rng.integers(1, 120))
        out.append((rng.normal(size=(n, 3)) * rng.uniform(0.05, 0.5) + [0, 2.5, 1])
                   .astype(np.float32))
    frames = np.cumsum(rng.integers(1, 4, size=f)) if draw(st.booleans()) else None
    fps = draw(st.one_of(st.none(), st.floats(1, 240)))
    vps = rng.uniform(-3, 3, size=(int(rng.integers(1, 4)), 3)) if draw(st.booleans()) else None
    return out, frames, fps, vps


@SETTINGS
@given(seq=sequences(), generator=st.booleans(), scale=st.sampled_from([1.0, 0.5, 2.0]))
def test_npz_round_trip(tmp_path, seq, generator, scale):
    clouds_, frames, fps, vps = seq
    path = tmp_path / "s q.npz"
    eio.save_npz(path, (c for c in clouds_) if generator else clouds_,
                 frames=frames, fps=fps, viewpoints=vps)
    s = eio.open_sequence(path, scale=scale)
    assert len(s) == len(clouds_)
    assert s.fps == fps
    np.testing.assert_array_equal(s.frames, frames if frames is not None else np.arange(len(s)))
    if vps is None:
        assert s.viewpoints is None
    else:
        np.testing.assert_allclose(s.viewpoints, vps * scale)
    items = list(s)
    for k, (cloud, fr) in enumerate(zip(clouds_, items)):
        assert isinstance(fr, eio.Frame), fr
        assert fr.index == k and fr.number == s.frames[k]
        assert fr.points.dtype == np.float32 and fr.points.flags.c_contiguous
        np.testing.assert_array_equal(fr.points, (cloud.astype(np.float64) * scale)
                                      .astype(np.float32))
    np.testing.assert_array_equal(s.read(-1).points, items[-1].points)


def test_npz_written_by_numpy_savez_and_savez_compressed(tmp_path):
    clouds_ = [person(30, seed=k) for k in range(4)]
    pts = np.concatenate(clouds_).astype(np.float64)  # any float dtype is accepted
    offsets = np.cumsum([0] + [len(c) for c in clouds_])
    for save in (np.savez, np.savez_compressed):
        path = tmp_path / f"{save.__name__}.npz"
        save(path, points=pts, offsets=offsets, fps=np.float32(30), extra=np.arange(3))
        s = eio.open_sequence(path)
        assert s.fps == 30.0
        for c, fr in zip(clouds_, s):
            np.testing.assert_array_equal(fr.points, c)


def test_lazy_npz_reads_one_frame_at_a_time(tmp_path):
    """Iterating 2,000 frames of 1,000 points (24 MB) allocates about one frame at a time."""
    rng = np.random.default_rng(1)
    path = tmp_path / "long.npz"
    eio.save_npz(path, ((rng.normal(size=(1000, 3)) * 0.3 + [0, 2.5, 1]).astype(np.float32)
                        for _ in range(2000)))
    assert path.stat().st_size > 24_000_000
    tracemalloc.start()
    try:
        s = eio.open_sequence(path)
        total = 0
        for fr in s:
            total += len(fr.points)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert total == 2_000_000
    assert peak < 2_000_000, f"peak traced allocation {peak} bytes while iterating"


def test_save_npz_is_atomic_and_validates(tmp_path):
    path = tmp_path / "x.npz"
    eio.save_npz(path, [person(5)])
    before = path.read_bytes()
    with pytest.raises(ValueError, match="cloud 1"):
        eio.save_npz(path, [person(5), np.zeros((4, 2))])
    with pytest.raises(ValueError, match="at least one cloud"):
        eio.save_npz(path, [])
    with pytest.raises(ValueError, match="frames"):
        eio.save_npz(path, [person(5)], frames=[1, 2])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz"]  # no temp files left


def test_single_file_sequence(tmp_path):
    path = write_ply(tmp_path / "scan 0042.ply", person(20))
    s = eio.open_sequence(path)
    assert len(s) == 1 and list(s.frames) == [42] and s.kind == "file"
    assert s.fps is None and s.viewpoints is None
    fr = s.read(0)
    assert fr.index == 0 and fr.number == 42
    with pytest.raises(IndexError):
        s.read(1)
    nameless = write_ply(tmp_path / "scan.ply", person(20))
    assert list(eio.open_sequence(nameless).frames) == [0]


def test_iteration_yields_errors_as_values(tmp_path):
    path = tmp_path / "s.npz"
    eio.save_npz(path, [person(10), np.empty((0, 3)), person(10)])
    kinds = [type(x).__name__ for x in eio.open_sequence(path)]
    assert kinds == ["Frame", "InputError", "Frame"]
    assert issubclass(eio.UnitError, InputError)


def test_fps_counts_frame_numbers_not_records():
    """A take of every third source frame keeps its source rate: its first second is the
    records numbered below 30, and so are the calibration's stretch and window."""
    from types import SimpleNamespace

    from engine.calibration import online
    from engine.calibration.frames import stretch
    from engine.cli.fit import calibration_stretch
    from engine.io.sequence import leading_count

    strided = np.arange(60) * 3                       # 6 s of source frames at 30 fps
    assert leading_count(strided, 1.0, 30.0) == 10
    assert leading_count(np.arange(60), 1.0, 30.0) == 30
    assert leading_count(strided, 1.0, None) == 10    # 30 frame numbers/s where unknown
    assert leading_count(strided, 100.0, 30.0) == 60
    assert leading_count(strided, 0.001, 30.0) == 1
    assert leading_count(np.array([], np.int64), 1.0, 30.0) == 0
    seq = SimpleNamespace(frames=strided, fps=30.0, source="t.npz")
    assert stretch(seq, None, 3.0) == list(range(30))
    assert online.window(seq, list(range(60)), 3.0) == list(range(40))
    assert calibration_stretch(seq, list(range(60))) == (0, 88)
