"""Option values and inputs a QA pass found slipping through ``fit``, ``calibrate`` and
``smooth``: each is now one line naming the option or file (exit 2 for an option, 1 for a
file), never an internal error, a destroyed input or a silently different run."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from engine import wire

ROOT = Path(__file__).resolve().parents[1]
WAVE = ROOT / "sample_scenes" / "wave"
FIT = ["--subject", str(WAVE / "subject.json"), "--threads", "1", "--frames", "0:2",
       "--quiet"]


def _fit(argv, capsys) -> tuple[int, str]:
    from engine.cli import fit

    code = fit.main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    return code, err


def test_an_output_that_is_an_input_is_refused_untouched(tmp_path, capsys):
    from engine.cli import calibrate, smooth

    cloud = tmp_path / "take.npz"
    shutil.copy(WAVE / "cloud.npz", cloud)
    subject = tmp_path / "subject.json"
    shutil.copy(WAVE / "subject.json", subject)
    before = cloud.read_bytes(), subject.read_bytes()
    for output in (cloud, subject, tmp_path / "." / "take.npz"):
        code, err = _fit([cloud, "--output", output, "--subject", subject, "--threads", "1",
                          "--quiet"], capsys)
        assert code == 2 and "refusing to overwrite it" in err and "\n" not in err, err
    assert calibrate.main([str(cloud), "--output", str(cloud), "--quiet"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    fit_file = tmp_path / "fit.jsonl"
    fit_file.write_text("x\n")
    assert smooth.main([str(fit_file), "--output", str(fit_file)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (cloud.read_bytes(), subject.read_bytes()) == before
    assert fit_file.read_text() == "x\n"


@pytest.mark.parametrize("option, value, says", [
    ("--track-gate", "inf", "--track-gate must be 0 (off) or a finite number >= 1"),
    ("--seed", str(2**64), "--seed must be 0..2**64-1"),
    ("--seed", "-1", "--seed must be 0..2**64-1"),
    ("--viewpoint", "1e30,0,0", "m from the origin — wrong unit?"),
    ("--particles", str(10**21), "--particles must be at most 100000"),  # was ValueError
    ("--local-search", "100000", "--local-search must be at most 1000"),  # never ended
    ("--refine", "5000", "--refine must be at most 1000"),
])
def test_bad_option_values_are_usage_errors(tmp_path, capsys, option, value, says):
    code, err = _fit([WAVE / "cloud.npz", "--output", tmp_path / "o.jsonl", *FIT,
                      option, value], capsys)
    assert code == 2 and says in err and "internal error" not in err, err


def test_a_negative_first_coordinate_is_a_value_not_an_option():
    from engine.cli import fit

    args = fit.build_parser().parse_args(["in.npz", "-o", "o.jsonl", "--viewpoint",
                                          "-1,-2,0.5", "--volume", "-2,-2,0,2,2,2"])
    assert args.viewpoint == "-1,-2,0.5" and args.volume == "-2,-2,0,2,2,2"


def test_init_with_a_huge_integer_names_the_file(tmp_path, capsys):
    params = [0.0] * 24
    text = json.dumps({"params": params}).replace("0.0]", "1" + "0" * 400 + "]", 1)
    init = tmp_path / "init.json"
    init.write_text(text)
    code, err = _fit([WAVE / "cloud.npz", "--output", tmp_path / "o.jsonl", *FIT,
                      "--init", init], capsys)
    assert code == 1 and err.startswith(f"error: {init}: params[23]"), err
    assert "outside its limits" in err


def test_wire_refuses_frame_numbers_and_params_numpy_cannot_hold():
    good = {"type": "frame", "frame": 1, "index": 0, "iterations": 1, "cost": 0.1,
            "seconds": 0.1, "params": [0.0] * 24, "joints": {"root": [0, 0, 0]}}
    wire.decode(json.dumps(good))
    for bad, says in ((dict(good, frame=10**30), "'frame' is out of range"),
                      (dict(good, params=[0.0] * 10), "'params' must be 24 numbers"),
                      (dict(good, cost=10**400), "'cost' must be a finite number")):
        with pytest.raises(wire.WireError, match=says):
            wire.decode(json.dumps(bad))
    assert wire.N_PARAMS == len(__import__("engine.skeleton").skeleton.DOF_NAMES)


def test_a_broken_link_in_a_folder_is_a_skipped_frame(tmp_path, capsys):
    rng = np.random.default_rng(0)
    folder = tmp_path / "clouds"
    folder.mkdir()
    for i in (1, 2):
        np.save(folder / f"f_{i}.npy", (rng.normal(0, 0.3, (400, 3)) + [0, 0, 1.2])
                .astype(np.float32))
    os.symlink(tmp_path / "nowhere.npy", folder / "f_3.npy")
    out = tmp_path / "o.jsonl"
    _fit([folder, "--output", out, "--subject", WAVE / "subject.json", "--threads", "1",
          "--quiet"], capsys)
    records = [wire.decode(line) for line in out.read_text().splitlines()]
    skips = [r for r in records if r["type"] == "skip"]
    assert [r["frame"] for r in skips] == [3]
    assert skips[0]["reason"].startswith("f_3.npy: ") and "no such file" in skips[0]["reason"]


@pytest.mark.parametrize("key, value", [("fx", 1e-9), ("width", 10**6)])
def test_implausible_intrinsics_name_the_file(tmp_path, capsys, key, value):
    from PIL import Image

    folder = tmp_path / "depth"
    folder.mkdir()
    intr = {"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24,
            "depth_scale": 0.001, key: value}
    (folder / "intrinsics.json").write_text(json.dumps(intr))
    Image.fromarray(np.full((48, 64), 2000, np.uint16)).save(folder / "0001.png")
    code, err = _fit([folder, "--output", tmp_path / "o.jsonl", *FIT], capsys)
    assert code == 1 and err.startswith(f"error: {folder / 'intrinsics.json'}: key "
                                        f"'{key}'") and "implausible" in err, err


def test_calibrate_checks_its_output_before_the_work(tmp_path, capsys):
    from engine.cli import calibrate

    t0 = time.perf_counter()
    code = calibrate.main([str(WAVE / "cloud.npz"), "--output",
                           str(tmp_path / "missing" / "s.json"), "--quiet", "--threads", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "folder" in err and "does not exist" in err, err
    assert time.perf_counter() - t0 < 10  # refused before calibrating (~40 s)


def test_fit_checks_its_output_before_reading(tmp_path, capsys):
    code, err = _fit([WAVE / "cloud.npz", "--output", "", *FIT], capsys)
    assert code == 2 and err == ("python -m engine fit: --output is empty: give a file name "
                                 "('-' for standard output)"), err
    code, err = _fit([WAVE / "cloud.npz", "--output", tmp_path, *FIT], capsys)
    assert code == 1 and err == f"error: {tmp_path}: cannot write: is a folder, expected a " \
                                "file name", err


@pytest.mark.parametrize("text", [False, True])
def test_a_ply_header_that_undercounts_its_vertices_is_refused(tmp_path, text):
    """plyfile reads the count the header gives: the rest of the cloud was dropped."""
    from engine.errors import InputError
    from engine.io.ply import read_ply
    from tests.support.bad_inputs import write_ply

    pts = np.random.default_rng(1).normal(0, 0.3, (40, 3)).astype(np.float32)
    path = write_ply(tmp_path / "c.ply", pts, text=text)
    body = path.read_bytes()
    path.write_bytes(body.replace(b"element vertex 40", b"element vertex 25", 1))
    with pytest.raises(InputError, match="declares 25 vertices but the file holds"):
        read_ply(path)
    path.write_bytes(body)
    assert read_ply(path).shape == (40, 3)


def test_depth_frames_without_intrinsics_say_so(tmp_path, capsys):
    from PIL import Image

    Image.fromarray(np.full((48, 64), 2000, np.uint16)).save(tmp_path / "0001.png")
    code, err = _fit([tmp_path, "--output", tmp_path / "o.jsonl", *FIT], capsys)
    assert code == 1 and "no intrinsics.json beside them" in err, err


@pytest.mark.parametrize("options, says", [
    (["--count", "8", "--candidates", "5"], "--candidates (5) must be at least --count (8)"),
    (["--count", "40"], "--count must be 1..30; got 40"),
    (["--particles", "1000000"], "--particles must be 2..100000"),
])
def test_calibrate_refuses_counts_it_would_bend_or_never_finish(tmp_path, capsys, options,
                                                                says):
    """--count above --candidates was used silently (the candidates raised to it)."""
    from engine.cli import calibrate

    code = calibrate.main([str(WAVE / "cloud.npz"), "-o", str(tmp_path / "s.json"), *options])
    err = capsys.readouterr().err
    assert code == 2 and says in err and not (tmp_path / "s.json").exists(), err


def test_calibrate_raises_the_default_candidates_to_a_larger_count():
    from engine.cli import calibrate

    args = calibrate.build_parser().parse_args(["x.npz", "-o", "s.json", "--count", "20"])
    assert calibrate.settings_from(args).candidates == 20


@pytest.mark.parametrize("cold, quiet", [(True, False), (True, True), (False, False)])
def test_calibrate_says_when_its_first_run_compiles(tmp_path, capsys, monkeypatch, cold, quiet):
    """The first calibration of an install sat silent for ~20 s after its first line while
    numba compiled; it now says why, as fit does (never with --quiet)."""
    from engine.cli import calibrate
    from engine.errors import InputError

    asked = []

    def compiling(*more):
        asked.append(more)
        return cold

    def stop(seq, **_):  # the calibration itself is not what is tested here
        raise InputError(str(WAVE / "cloud.npz"), "stopped by the test")

    monkeypatch.setattr(calibrate, "compiling", compiling)
    monkeypatch.setattr(calibrate, "calibrate", stop)
    argv = [str(WAVE / "cloud.npz"), "-o", str(tmp_path / "s.json"), "--threads", "1"]
    code = calibrate.main(argv + (["--quiet"] if quiet else []))
    err = capsys.readouterr().err
    assert code == 1 and "stopped by the test" in err, err
    said = "calibrate: compiling the engine's kernels, first run only" in err
    assert said == (cold and not quiet), err
    if not quiet:  # the calibration's own kernel is asked about beside the fit's
        assert [k.__name__ for k in asked[0]] == ["_kernel"]
