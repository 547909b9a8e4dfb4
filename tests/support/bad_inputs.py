"""Writers of good and bad point-cloud files, used by the reader tests at test time.

Nothing here is a fixture on disk: every file is generated into a temporary folder, so the
catalogue documents itself in code.  ``CASES`` lists per-frame files that are bad; each entry
says what the user must see (substrings of the one-line message).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plyfile


def person(n: int = 200, seed: int = 0) -> np.ndarray:
    """A plausible cloud in metres: a 0.5 x 0.3 x 1.0 m box of points 2.5 m from the origin."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-0.25, 2.35, 0.6], [0.25, 2.65, 1.6], size=(n, 3))
    return pts.astype(np.float32)


# ----------------------------------------------------------------------------- writers


def write_ply(path: Path, pts: np.ndarray, *, text: bool = False, byte_order: str = "<",
              dtype: str = "f4", extra: bool = False) -> Path:
    fields = [("x", dtype), ("y", dtype), ("z", dtype)]
    if extra:
        fields.append(("intensity", "u1"))
    rec = np.empty(len(pts), dtype=fields)
    for k, a in enumerate("xyz"):
        rec[a] = pts[:, k]
    if extra:
        rec["intensity"] = 7
    el = plyfile.PlyElement.describe(rec, "vertex")
    plyfile.PlyData([el], text=text, byte_order=byte_order).write(str(path))
    return path


def write_pcd(path: Path, pts: np.ndarray, *, data: str = "ascii", points: int | None = None,
              with_rgb: bool = False) -> Path:
    n = len(pts)
    fields, sizes, types = ["x", "y", "z"], ["4", "4", "4"], ["F", "F", "F"]
    if with_rgb:
        fields.append("rgb")
        sizes.append("4")
        types.append("U")
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
        f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n if points is None else points}\nDATA {data}\n"
    )
    if data == "ascii":
        rows = "".join(
            " ".join(f"{v:.9g}" for v in p) + (" 255" if with_rgb else "") + "\n" for p in pts
        )
        path.write_bytes(head.encode() + rows.encode())
    elif data == "binary":
        dt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("rgb", "<u4")] if with_rgb else [])
        rec = np.zeros(n, dtype=dt)
        for k, a in enumerate("xyz"):
            rec[a] = pts[:, k]
        path.write_bytes(head.encode() + rec.tobytes())
    else:  # binary_compressed: each field's column in turn, LZF-compressed (as PCL does)
        cols = [np.ascontiguousarray(pts[:, k], dtype="<f4").tobytes() for k in range(3)]
        if with_rgb:
            cols.append(np.full(n, 0xFF8040, dtype="<u4").tobytes())
        raw = b"".join(cols)
        packed = lzf_compress(raw)
        path.write_bytes(head.encode() + struct.pack("<II", len(packed), len(raw)) + packed)
    return path


def lzf_compress(data: bytes) -> bytes:
    """A plain greedy LZF compressor (liblzf's format), independent of the reader's decoder.

    Finds the nearest earlier occurrence of the next 3 bytes within 8 KiB (overlapping
    matches included) and extends it up to 264 bytes; everything else goes out as literal
    runs of at most 32 bytes.
    """
    out = bytearray()
    lit = bytearray()

    def flush():
        for k in range(0, len(lit), 32):
            chunk = lit[k:k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    i, n = 0, len(data)
    while i < n:
        best_len = best_dist = 0
        if i + 3 <= n:
            j = data.rfind(data[i:i + 3], max(0, i - 8192), i + 2)
            if 0 <= j < i:
                length = 3
                while i + length < n and length < 264 and data[j + length] == data[i + length]:
                    length += 1
                best_len, best_dist = length, i - j
        if best_len >= 3:
            flush()
            off = best_dist - 1
            if best_len - 2 < 7:
                out.append(((best_len - 2) << 5) | (off >> 8))
            else:
                out.append((7 << 5) | (off >> 8))
                out.append(best_len - 2 - 7)
            out.append(off & 0xFF)
            i += best_len
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def write_xyz(path: Path, pts: np.ndarray, *, sep: str = " ", extra_cols: int = 0,
              comment: bool = False) -> Path:
    lines = ["# x y z" + " extra" * extra_cols] if comment else []
    for p in pts:
        lines.append(sep.join([f"{v:.9g}" for v in p] + ["1"] * extra_cols))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_npy(path: Path, pts: np.ndarray) -> Path:
    np.save(path, pts)
    return path


# ----------------------------------------------------------------------------- bad files


class Trap:
    """Unpickling this touches ``marker``: proof that an object array was never unpickled."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path(self.marker).touch, ())


def _truncated(path: Path, keep: float) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def ply_truncated_binary(d: Path) -> Path:
    return _truncated(write_ply(d / "cut_binary.ply", person(100)), 0.6)


def ply_truncated_ascii(d: Path) -> Path:
    return _truncated(write_ply(d / "cut_ascii.ply", person(100), text=True), 0.6)


def ply_malformed_header(d: Path) -> Path:
    p = d / "bad_header.ply"
    p.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex lots\n"
                  b"property float x\nend_header\n" + b"\0" * 12)
    return p


def ply_not_ply(d: Path) -> Path:
    p = d / "not_a.ply"
    p.write_bytes(b"solid cube\nfacet normal 0 0 1\n")
    return p


def ply_malformed_ascii_value(d: Path) -> Path:
    p = write_ply(d / "bad_value.ply", person(5), text=True)
    lines = p.read_text().splitlines()
    lines[-2] = "0.1 oops 0.3"
    p.write_text("\n".join(lines) + "\n")
    return p


def ply_no_xyz(d: Path) -> Path:
    rec = np.zeros(4, dtype=[("u", "f4"), ("v", "f4")])
    p = d / "no_xyz.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")]).write(str(p))
    return p


def ply_no_vertex(d: Path) -> Path:
    rec = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    p = d / "no_vertex.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "point")]).write(str(p))
    return p


def ply_wrong_endianness(d: Path) -> Path:
    """Header says binary_little_endian, the data were written big-endian."""
    p = write_ply(d / "wrong_endian.ply", person(100), byte_order=">")
    data = p.read_bytes()
    p.write_bytes(data.replace(b"binary_big_endian", b"binary_little_endian", 1))
    return p


def ply_wrong_endianness_big(d: Path) -> Path:
    """Header says binary_big_endian, the data (float64) are little-endian."""
    p = write_ply(d / "wrong_endian_be.ply", person(100), byte_order="<", dtype="f8")
    data = p.read_bytes()
    p.write_bytes(data.replace(b"binary_little_endian", b"binary_big_endian", 1))
    return p


def ply_count_too_big(d: Path) -> Path:
    p = write_ply(d / "count_lies.ply", person(10))
    p.write_bytes(p.read_bytes().replace(b"element vertex 10", b"element vertex 1000000", 1))
    return p


def pcd_truncated_binary(d: Path) -> Path:
    return _truncated(write_pcd(d / "cut_binary.pcd", person(100), data="binary"), 0.7)


def pcd_truncated_ascii(d: Path) -> Path:
    p = write_pcd(d / "cut_ascii.pcd", person(100))
    lines = p.read_bytes().splitlines(keepends=True)
    p.write_bytes(b"".join(lines[:-40]))
    return p


def pcd_compressed_corrupt(d: Path) -> Path:
    """A back reference that points before the start of the data."""
    p = write_pcd(d / "compressed_bad.pcd", person(10), data="binary_compressed")
    data = bytearray(p.read_bytes())
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    data[at] = 0xFF  # first control byte: a long back reference into nothing
    p.write_bytes(bytes(data))
    return p


def pcd_compressed_truncated(d: Path) -> Path:
    return _truncated(write_pcd(d / "compressed_cut.pcd", person(100), data="binary_compressed"),
                      0.8)


def pcd_compressed_size_lies(d: Path) -> Path:
    p = write_pcd(d / "compressed_size.pcd", person(10), data="binary_compressed")
    data = bytearray(p.read_bytes())
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    data[at + 4:at + 8] = struct.pack("<I", 999)
    p.write_bytes(bytes(data))
    return p


def pcd_no_data_line(d: Path) -> Path:
    p = d / "no_data.pcd"
    p.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n")
    return p


def pcd_malformed_number(d: Path) -> Path:
    p = write_pcd(d / "bad_number.pcd", person(5))
    lines = p.read_text().splitlines()
    lines[-1] = "0.1 0.2 zz"
    p.write_text("\n".join(lines) + "\n")
    return p


def pcd_no_z(d: Path) -> Path:
    p = d / "no_z.pcd"
    p.write_bytes(b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\n"
                  b"POINTS 1\nDATA ascii\n1 2\n")
    return p


def pcd_big_endian(d: Path) -> Path:
    p = write_pcd(d / "big_endian.pcd", person(100), data="binary")
    data = p.read_bytes()
    at = data.index(b"DATA binary\n") + len(b"DATA binary\n")
    body = np.frombuffer(data[at:], dtype="<f4").astype(">f4").tobytes()
    p.write_bytes(data[:at] + body)
    return p


def xyz_truncated(d: Path) -> Path:
    p = write_xyz(d / "cut.xyz", person(10))
    text = p.read_text()
    p.write_text(text[: text.rstrip().rfind(" ")])  # cut inside the last line: 2 numbers left
    return p


def xyz_malformed(d: Path) -> Path:
    p = d / "bad.xyz"
    p.write_text("# comment\n0.1 2.5 1.0\n0.2 2.5 abc\n")
    return p


def xyz_binary(d: Path) -> Path:
    p = d / "binary.xyz"
    p.write_bytes(bytes(range(256)) * 4)
    return p


def npy_object(d: Path) -> Path:
    p = d / "object.npy"
    arr = np.empty(2, dtype=object)
    arr[0] = Trap(str(d / "UNPICKLED"))
    np.save(p, arr, allow_pickle=True)
    return p


def npy_truncated(d: Path) -> Path:
    return _truncated(write_npy(d / "cut.npy", person(100)), 0.5)


def npy_wrong_shape(d: Path) -> Path:
    return write_npy(d / "two_cols.npy", person(10)[:, :2])


def npy_not_npy(d: Path) -> Path:
    p = d / "text.npy"
    p.write_text("1 2 3\n")
    return p


@dataclass(frozen=True)
class Case:
    """A bad per-frame file and the words its one-line message must contain."""

    name: str
    make: Callable[[Path], Path]
    says: tuple[str, ...]


CASES = [
    Case("PLY truncated (binary)", ply_truncated_binary, ("truncated", "early end-of-file")),
    Case("PLY truncated (ascii)", ply_truncated_ascii, ("truncated", "row 59")),
    Case("PLY malformed header", ply_malformed_header, ("malformed",)),
    Case("PLY not a PLY file", ply_not_ply, ("malformed", "expected 'ply'")),
    Case("PLY malformed ascii value", ply_malformed_ascii_value, ("malformed",)),
    Case("PLY vertex without x/y/z", ply_no_xyz, ("lacks property",)),
    Case("PLY without vertex element", ply_no_vertex, ("no 'vertex' element",)),
    Case("PLY wrong endianness", ply_wrong_endianness,
         ("binary_little_endian", "byte-swapped", "other byte order")),
    Case("PLY wrong endianness (says big)", ply_wrong_endianness_big,
         ("binary_big_endian", "byte-swapped")),
    Case("PLY vertex count beyond the data", ply_count_too_big, ("truncated", "early end-of-file")),
    Case("PCD truncated (binary)", pcd_truncated_binary, ("truncated PCD", "bytes")),
    Case("PCD truncated (ascii)", pcd_truncated_ascii, ("truncated", "header says 100 points, found 60")),
    Case("PCD binary_compressed corrupt", pcd_compressed_corrupt,
         ("corrupt PCD binary_compressed data", "before the start")),
    Case("PCD binary_compressed truncated", pcd_compressed_truncated,
         ("truncated PCD", "bytes of compressed data declared")),
    Case("PCD binary_compressed size mismatch", pcd_compressed_size_lies,
         ("says 999 bytes uncompressed", "need 120")),
    Case("PCD without DATA line", pcd_no_data_line, ("no DATA line",)),
    Case("PCD malformed number", pcd_malformed_number, ("'zz' is not a number",)),
    Case("PCD without z field", pcd_no_z, ("no field ['z']",)),
    Case("PCD binary in big-endian", pcd_big_endian, ("byte-swapped", "big-endian")),
    Case("XYZ truncated last line", xyz_truncated, ("line 10", "expected 3 columns, found 2")),
    Case("XYZ malformed number", xyz_malformed, ("line 3", "'abc' is not a number")),
    Case("XYZ binary garbage", xyz_binary, ("not a text XYZ file",)),
    Case("NPY object array", npy_object, ("object array", "refusing to unpickle")),
    Case("NPY truncated", npy_truncated, ("truncated .npy",)),
    Case("NPY wrong shape", npy_wrong_shape, ("shape (10, 2)", "expected (N, 3)")),
    Case("NPY not an npy file", npy_not_npy, ("not a valid .npy",)),
]
