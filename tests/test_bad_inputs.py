"""The bad-input catalogue for the readers (issue 7): each bad input and what the user sees.

Every check asserts the one-line message names the file (and frame where there is one) and
says the problem, and that a sequence goes on past a bad frame.  The table in docs/robustness.md
"bad input -> what the user sees" is this file in prose.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from engine import io as eio
from engine.errors import InputError
from tests.support.bad_inputs import (
    CASES,
    Trap,
    person,
    write_npy,
    write_pcd,
    write_ply,
    write_xyz,
)

GOOD = {".ply": write_ply, ".pcd": write_pcd, ".xyz": write_xyz, ".npy": write_npy}


def one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert "\n" not in msg and "Traceback" not in msg, msg
    return msg


def assert_says(exc: InputError, path: Path | str, *words: str, frame: int | None = None):
    msg = one_line(exc)
    assert msg.startswith(str(path)), msg  # names the file first
    assert exc.source == str(path)
    if frame is not None:
        assert exc.frame == frame and f"frame {frame}:" in msg, msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"


# ----------------------------------------------------------------------------- per-frame files


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_file_read_points(tmp_path, case):
    path = case.make(tmp_path)
    with pytest.raises(InputError) as ei:
        eio.read_points(path)
    assert_says(ei.value, path, *case.says)
    assert not (tmp_path / "UNPICKLED").exists()


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_file_inside_folder_is_one_skipped_frame(tmp_path, case):
    """The bad file is frame 20 of 10/20/30: frames 10 and 30 still read."""
    bad = case.make(tmp_path)
    ext = bad.suffix
    seq_dir = tmp_path / "seq"
    seq_dir.mkdir()
    GOOD[ext](seq_dir / f"take_010{ext}", person(50, seed=1))
    shutil.copy(bad, seq_dir / f"take_020{ext}")
    GOOD[ext](seq_dir / f"take_030{ext}", person(50, seed=3))
    seq = eio.open_sequence(seq_dir)
    assert list(seq.frames) == [10, 20, 30]
    out = list(seq)
    assert isinstance(out[0], eio.Frame) and isinstance(out[2], eio.Frame)
    assert isinstance(out[1], InputError)
    assert_says(out[1], seq_dir / f"take_020{ext}", *case.says, frame=20)
    with pytest.raises(InputError):
        seq.read(1)
    assert not (tmp_path / "UNPICKLED").exists()


# ----------------------------------------------------------------------------- values


def npz_of(tmp_path: Path, clouds, name="seq.npz", **kw) -> Path:
    path = tmp_path / name
    eio.save_npz(path, clouds, **kw)
    return path


def test_nan_and_inf_rows_dropped_with_note(tmp_path):
    pts = person(100)
    pts[3, 0] = np.nan
    pts[7, 2] = np.inf
    pts[9, 1] = -np.inf
    seq = eio.open_sequence(npz_of(tmp_path, [pts]))
    frame = seq.read(0)
    assert frame.points.shape == (97, 3)
    assert np.isfinite(frame.points).all()
    assert frame.notes == ["dropped 3 non-finite points"]
    np.testing.assert_array_equal(frame.points, np.delete(pts, [3, 7, 9], axis=0))


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".npy"])
def test_nan_rows_dropped_in_every_format(tmp_path, ext):
    pts = person(30)
    pts[0] = np.nan
    path = GOOD[ext](tmp_path / f"f_1{ext}", pts)
    frame = eio.open_sequence(path).read(0)
    assert len(frame.points) == 29 and frame.notes == ["dropped 1 non-finite points"]


def test_all_nan_frame_is_a_frame_error_and_sequence_goes_on(tmp_path):
    clouds = [person(50), np.full((40, 3), np.nan, np.float32), person(50, seed=2)]
    path = npz_of(tmp_path, clouds, frames=[100, 101, 102])
    out = list(eio.open_sequence(path))
    assert isinstance(out[0], eio.Frame) and isinstance(out[2], eio.Frame)
    assert_says(out[1], path, "all 40 points are non-finite", frame=101)


def test_empty_frame_raises_one_point_frame_returns(tmp_path):
    path = npz_of(tmp_path, [person(50), np.empty((0, 3)), person(1)])
    seq = eio.open_sequence(path)
    with pytest.raises(InputError) as ei:
        seq.read(1)
    assert_says(ei.value, path, "no points", frame=1)
    one = seq.read(2)
    assert one.points.shape == (1, 3) and one.points.dtype == np.float32


def test_empty_ply_file_is_no_points(tmp_path):
    path = write_ply(tmp_path / "empty_7.ply", np.empty((0, 3), np.float32))
    seq = eio.open_sequence(path)
    assert list(seq.frames) == [7]
    with pytest.raises(InputError) as ei:
        seq.read(0)
    assert_says(ei.value, path, "no points", frame=7)


def test_millimetres_as_metres_fails_at_open(tmp_path):
    path = npz_of(tmp_path, [person(200) * 1000] * 3)
    with pytest.raises(eio.UnitError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "coordinates span", "is this in millimetres? pass --scale 0.001",
                frame=0)
    # ... and the suggested scale fixes it.
    frame = eio.open_sequence(path, scale=0.001).read(0)
    np.testing.assert_allclose(frame.points, person(200), rtol=1e-6, atol=1e-6)


def test_kilometres_from_origin(tmp_path):
    path = npz_of(tmp_path, [person(200) + np.float32(5000.0)])
    with pytest.raises(eio.UnitError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "from the origin", frame=0)


def test_cloud_in_kilometres_too_small(tmp_path):
    path = npz_of(tmp_path, [person(200) / 1000])
    with pytest.raises(eio.UnitError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "too small for a person", "--scale", frame=0)


def test_all_points_at_one_position(tmp_path):
    """No unit advice for a frame of zeros: no scale turns it into a person."""
    path = npz_of(tmp_path, [np.zeros((50, 3), np.float32)])
    with pytest.raises(eio.UnitError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "all 50 points are at one position (0, 0, 0)", frame=0)
    assert "--scale" not in str(ei.value)


def test_depth_image_npy_is_not_a_cloud(tmp_path):
    """A depth frame saved as .npy (ITOP's are 240 x 320 uint16 millimetres) read as a cloud
    would be 240 points from its first three columns; it says where depth frames go."""
    depth = np.zeros((240, 320), np.uint16)
    depth[60:200, 120:200] = 2156
    path = tmp_path / "ITOP_train_000000000053.npy"
    np.save(path, depth)
    with pytest.raises(InputError) as ei:
        eio.read_points(path)
    assert_says(ei.value, path, "(240, 320)", "depth image", "intrinsics.json")
    # a cloud with extra columns (colour, normals) is still one
    wide = np.hstack([person(100), np.ones((100, 6), np.float32)])
    np.save(tmp_path / "wide.npy", wide)
    np.testing.assert_array_equal(eio.read_points(tmp_path / "wide.npy"), person(100))


def test_one_absurd_frame_mid_sequence_is_skipped(tmp_path):
    clouds = [person(100, seed=k) for k in range(5)]
    clouds[3] = clouds[3] * 1000
    path = npz_of(tmp_path, clouds)
    out = list(eio.open_sequence(path))
    assert [isinstance(o, eio.Frame) for o in out] == [True, True, True, False, True]
    assert_says(out[3], path, "millimetres", frame=3)


def test_stray_points_do_not_trip_the_unit_check(tmp_path):
    pts = person(1000)
    pts[:3] = [[400.0, 0, 0], [-300, 5, 1], [0, 0, 900]]  # glitches, 0.3 % of the frame
    frame = eio.open_sequence(npz_of(tmp_path, [pts])).read(0)
    assert len(frame.points) == 1000


def test_float64_beyond_float32_range(tmp_path):
    path = tmp_path / "huge_1.npy"
    pts = person(20).astype(np.float64)
    pts[:] = 1e300
    np.save(path, pts)
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path).read(0)
    assert ei.value.frame == 1 and "huge_1.npy" in str(ei.value)


# ----------------------------------------------------------------------------- npz structure


def raw_npz(tmp_path: Path, name="raw.npz", **arrays) -> Path:
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def test_npz_object_array_never_unpickled(tmp_path):
    marker = tmp_path / "UNPICKLED"
    obj = np.empty(3, dtype=object)
    obj[:] = [Trap(str(marker))] * 3
    for key in ("points", "offsets", "frames", "viewpoints"):
        arrays = {"points": person(4), "offsets": np.array([0, 4])}
        arrays[key] = obj
        path = raw_npz(tmp_path, f"obj_{key}.npz", **arrays)
        with pytest.raises(InputError) as ei:
            eio.open_sequence(path)
        assert_says(ei.value, path, f"'{key}'", "object array", "refusing to unpickle")
    assert not marker.exists()


@pytest.mark.parametrize(
    "offsets, says",
    [
        ([0, 3, 2, 6], "'offsets' decrease at frame 1"),
        ([1, 3, 6], "'offsets' must start at 0"),
        ([0, 3, 5], "'offsets' ends at 5 but 'points' has 6 rows"),
        ([0, 3, 9], "'offsets' ends at 9 but 'points' has 6 rows"),
        ([0], "needs F+1 ≥ 2"),
        ([0.0, 6.0], "must be a 1-D integer array"),
        ([[0, 6]], "must be a 1-D integer array"),
    ],
)
def test_npz_inconsistent_offsets(tmp_path, offsets, says):
    path = raw_npz(tmp_path, points=person(6), offsets=np.array(offsets))
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, says)


@pytest.mark.parametrize(
    "extra, says",
    [
        ({"frames": np.array([1, 2, 3])}, "'frames' must be 2 integers"),
        ({"frames": np.array([5, 5])}, "strictly increasing"),
        ({"frames": np.array([1.0, 2.0])}, "'frames' must be 2 integers"),
        ({"fps": np.array(-30.0)}, "fps -30.0 must be a positive finite number"),
        ({"fps": np.array([30.0, 25.0])}, "'fps' must be one number"),
        ({"viewpoints": np.array([[0, np.nan, 1.0]])}, "viewpoints contain NaN/inf"),
        ({"viewpoints": np.zeros((2, 2))}, "viewpoints have shape (2, 2)"),
        ({"points": person(6)[:, :2]}, "'points' has shape (6, 2)"),
        ({"points": person(6).astype(np.complex64)}, "'points' has dtype complex64"),
    ],
)
def test_npz_bad_members(tmp_path, extra, says):
    arrays = {"points": person(6), "offsets": np.array([0, 3, 6])} | extra
    path = raw_npz(tmp_path, **arrays)
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, says)


def test_npz_missing_member(tmp_path):
    path = raw_npz(tmp_path, points=person(6))
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "npz lacks 'offsets'")


@pytest.mark.parametrize("keep", [0.3, 0.9, 0.999])
def test_npz_truncated(tmp_path, keep):
    path = npz_of(tmp_path, [person(100)] * 5)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "not a valid npz (zip) archive")


def test_npz_shrunk_after_open_is_a_frame_error(tmp_path):
    """The file changed under us: the frames past the cut say so, earlier ones still read."""
    path = npz_of(tmp_path, [person(100, seed=k) for k in range(10)])
    seq = eio.open_sequence(path)
    data = path.read_bytes()
    start = data.index(b"points.npy") + 200
    path.write_bytes(data[: start + 5 * 100 * 12])
    assert isinstance(seq.read(0), eio.Frame)
    with pytest.raises(InputError) as ei:
        seq.read(9)
    assert_says(ei.value, path, "truncated", frame=9)


def test_not_an_npz(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("hello")
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "not a valid npz")


# ----------------------------------------------------------------------------- folders


def test_folder_with_gaps(tmp_path):
    for n in (1, 2, 5, 11):
        write_ply(tmp_path / f"cam0_take3_{n:04d}.ply", person(20, seed=n))
    seq = eio.open_sequence(tmp_path)
    assert list(seq.frames) == [1, 2, 5, 11]
    frames = list(seq)
    assert [f.number for f in frames] == [1, 2, 5, 11]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    np.testing.assert_array_equal(frames[2].points, person(20, seed=5))
    assert seq.index_of(5) == 2
    with pytest.raises(KeyError):
        seq.index_of(3)


def test_folder_orders_by_last_number_not_text(tmp_path):
    for n in (9, 10, 100):
        write_xyz(tmp_path / f"s2_f{n}.xyz", person(15, seed=n))
    seq = eio.open_sequence(tmp_path)
    assert list(seq.frames) == [9, 10, 100]
    assert seq.source_of(1) == str(tmp_path / "s2_f10.xyz")


def test_folder_mixed_extensions(tmp_path):
    write_ply(tmp_path / "f_1.ply", person(10))
    write_pcd(tmp_path / "f_2.pcd", person(10))
    write_pcd(tmp_path / "f_3.PCD", person(10))
    with pytest.raises(InputError) as ei:
        eio.open_sequence(tmp_path)
    assert_says(ei.value, tmp_path, "mixes file types", "2 .pcd", "1 .ply")


def test_folder_duplicate_numbers(tmp_path):
    write_ply(tmp_path / "a_7.ply", person(10))
    write_ply(tmp_path / "b_007.ply", person(10))
    with pytest.raises(InputError) as ei:
        eio.open_sequence(tmp_path)
    assert_says(ei.value, tmp_path, "two files have frame number 7", "a_7.ply", "b_007.ply")


def test_folder_file_without_number(tmp_path):
    write_ply(tmp_path / "f_1.ply", person(10))
    write_ply(tmp_path / "final.ply", person(10))
    with pytest.raises(InputError) as ei:
        eio.open_sequence(tmp_path)
    assert_says(ei.value, tmp_path / "final.ply", "no frame number in the file name")


def test_folder_empty_or_without_clouds(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError) as ei:
        eio.open_sequence(tmp_path)
    assert_says(ei.value, tmp_path, "folder holds no .ply/.pcd/.xyz/.npy files")


def test_folder_ignores_hidden_and_other_files(tmp_path):
    write_ply(tmp_path / "f_1.ply", person(10))
    (tmp_path / "._f_1.ply").write_bytes(b"\0\5\26\7junk")  # macOS resource fork
    (tmp_path / "README.md").write_text("x")
    (tmp_path / "sub_2.ply").mkdir()
    seq = eio.open_sequence(tmp_path)
    assert list(seq.frames) == [1]


def test_folder_sidecar(tmp_path):
    for n in (1, 2):
        write_npy(tmp_path / f"f_{n}.npy", person(10, seed=n) * 1000)
    (tmp_path / "sequence.json").write_text(json.dumps({"fps": 25, "viewpoints": [0, 0, 1200]}))
    seq = eio.open_sequence(tmp_path, scale=0.001)
    assert seq.fps == 25.0
    np.testing.assert_allclose(seq.viewpoints, [[0, 0, 1.2]])


@pytest.mark.parametrize(
    "text, says",
    [
        ('{"fps": 30, "viewpoint": [0, 0, 1]}', "unknown key(s) ['viewpoint']"),
        ('{"fps": 0}', "fps 0 must be a positive finite number"),
        ('{"fps": "fast"}', "fps 'fast' is not a number"),
        ('{"viewpoints": [[0, 0]]}', "viewpoints have shape (1, 2)"),
        ('{"fps": 30,', "not valid JSON"),
        ("[1, 2]", "expected a JSON object"),
    ],
)
def test_folder_bad_sidecar(tmp_path, text, says):
    write_ply(tmp_path / "f_1.ply", person(10))
    (tmp_path / "sequence.json").write_text(text)
    with pytest.raises(InputError) as ei:
        eio.open_sequence(tmp_path)
    assert_says(ei.value, tmp_path / "sequence.json", says)


# ----------------------------------------------------------------------------- paths


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".npy", ".npz"])
def test_spaces_and_non_ascii_paths(tmp_path, ext):
    d = tmp_path / "Prise de vue é ü 中文 – copy (2)"
    d.mkdir()
    name = f"nuage n° 3 ø{ext}"
    pts = person(40)
    if ext == ".npz":
        eio.save_npz(d / name, [pts, pts])
    else:
        GOOD[ext](d / name, pts)
    seq = eio.open_sequence(d / name)
    np.testing.assert_array_equal(seq.read(0).points, pts)
    if ext != ".npz":  # the folder too
        assert list(eio.open_sequence(d).frames) == [3]


def test_missing_path(tmp_path):
    path = tmp_path / "nope.npz"
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "no such file or folder")
    with pytest.raises(InputError) as ei:
        eio.read_points(tmp_path / "nope.ply")
    assert_says(ei.value, tmp_path / "nope.ply", "no such file")


def test_unsupported_extension(tmp_path):
    path = tmp_path / "cloud.las"
    path.write_bytes(b"LASF")
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "unsupported input '.las'")
    assert "intrinsics.json" not in str(ei.value)


def test_a_matlab_depth_frame_says_how_to_convert_it(tmp_path):
    path = tmp_path / "depth_02_000000005014.mat"
    path.write_bytes(b"MATLAB 5.0 MAT-file")
    with pytest.raises(InputError) as ei:
        eio.open_sequence(path)
    assert_says(ei.value, path, "unsupported input '.mat'", "2-D .npy", "intrinsics.json")


def test_bad_scale_is_a_value_error(tmp_path):
    path = npz_of(tmp_path, [person(10)])
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="scale must be a positive finite number"):
            eio.open_sequence(path, scale=bad)


# ----------------------------------------------------------------------------- through the CLI


def _bad_inputs_for_cli(tmp_path: Path) -> list[tuple[Path, str]]:
    obj = np.empty(2, dtype=object)
    obj[:] = [Trap(str(tmp_path / "UNPICKLED"))] * 2
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    write_ply(mixed / "f_1.ply", person(10))
    write_xyz(mixed / "f_2.xyz", person(10))
    return [
        (raw_npz(tmp_path, "obj.npz", points=person(4), offsets=obj), "refusing to unpickle"),
        (npz_of(tmp_path, [person(200) * 1000], name="mm.npz"), "pass --scale 0.001"),
        (tmp_path / "missing é.npz", "no such file or folder"),
        (mixed, "folder mixes file types"),
    ]


def test_cli_file_level_errors_are_one_line(tmp_path, capsys):
    from engine.cli import fit as cli

    for path, says in _bad_inputs_for_cli(tmp_path):
        code = cli.main([str(path), "--output", str(tmp_path / "out.jsonl"), "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 1, err
        assert err == f"error: {err[len('error: '):]}" and "\n" not in err, err
        assert err.startswith(f"error: {path}") and says in err, err
    assert not (tmp_path / "UNPICKLED").exists()


def test_cli_object_npz_no_traceback_in_a_real_process(tmp_path):
    import subprocess
    import sys

    path, _ = _bad_inputs_for_cli(tmp_path)[0]
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-m", "engine", "fit", str(path), "--output",
                          str(tmp_path / "o.jsonl")], cwd=root, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 1
    assert run.stderr.strip().splitlines() == [
        f"error: {path}: 'offsets': holds an object array; refusing to unpickle it (save numbers)"]
    assert not (tmp_path / "UNPICKLED").exists()


def test_cli_no_fittable_frame_without_subject_is_one_line(tmp_path, capsys):
    """Without --subject (the subject calibrated beside the fit) as with --no-calibrate, a
    one-frame take whose frame cannot be fitted ends with one line naming the file and the
    frame's problem, and records that read back (no calibration waited for)."""
    from engine import wire
    from engine.cli import fit as cli

    path = tmp_path / "nan.npy"
    np.save(path, np.full((100, 3), np.nan, np.float32))
    for extra in ([], ["--no-calibrate"]):
        out = tmp_path / "out.jsonl"
        code = cli.main([str(path), "--output", str(out), "--quiet", *extra])
        err = capsys.readouterr().err.strip()
        assert code == 1, err
        assert err == f"error: {path}: all 100 points are non-finite (NaN/inf)", err
        records = [wire.decode(line) for line in out.read_text().splitlines()]
        kinds = [r["type"] for r in records if r["type"] != "status"]  # "compiling"
        assert kinds == ["header", "skip", "end", "error"]


def test_online_decision_leaves_out_candidates_that_fitted_nothing(monkeypatch):
    """The background decision on a take whose held-out frames no candidate fits: the
    header's lengths stay, and the costs (a JSON record's) hold no inf."""
    from engine.calibration import online
    from engine.errors import InputError
    from engine.fitting.settings import FitSettings

    class Seq:
        frames = np.arange(3)
        fps = 30.0

    def no_calibration(*args, **kwargs):
        raise InputError("take", "no usable frame to calibrate from")

    monkeypatch.setattr("engine.calibration.calibrate.calibrate", no_calibration)
    monkeypatch.setattr(online, "mean_cost", lambda *args: (float("inf"), 0))
    out = online.decide(lambda: (Seq(), {}), [0, 1, 2], (0, 3), None, 0, FitSettings())
    assert out["kept"] == "header" and out["costs"] == {}
    assert "no held-out frame fitted" in out["note"]


def test_garbage_truth_and_depth_npy_name_what_they_are_not(tmp_path):
    """np.load reads a file with no npz/npy magic as a pickle and says "pickled data";
    the readers say what the file is not, and never unpickle."""
    from engine.errors import InputError
    from engine.evaluation import score
    from engine.io.depth import read_depth

    truth = tmp_path / "truth.npz"
    truth.write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a valid npz \\(zip\\) archive"):
        score.load_truth(truth)
    depth = tmp_path / "depth.npy"
    depth.write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a valid .npy array") as info:
        read_depth(depth)
    assert "pickle" not in str(info.value)
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="refusing to unpickle"):
        read_depth(obj)
