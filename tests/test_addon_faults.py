"""Faults of a fit inside Blender with the real engine: the engine killed mid-fit (keys
kept, the signal named, Resume Fit from the last keyed frame), Cancel pressed twice, and
Blender closed during a fit -- quit, or SIGKILLed alone or with an MPI run -- leaving no
engine process behind.

Blender (the bpy module) runs ``tests/blender/blender_faults_driver.py`` in a subprocess, which
measures and writes JSON; the assertions are here.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("bpy", reason="the Blender tests need the bpy module (make setup installs it)")
psutil = pytest.importorskip("psutil")

from engine import io as eio  # noqa: E402
from engine import wire  # noqa: E402

pytestmark = pytest.mark.blender
ROOT = Path(__file__).resolve().parents[1]
WAVE = ROOT / "sample_scenes" / "wave"
DRIVER = ROOT / "tests" / "blender" / "blender_faults_driver.py"
MPIEXEC = Path(sys.executable).with_name("mpiexec")
LONG = 3000  # frames of the take Blender leaves a fit running on (hundreds of frames/s)


@pytest.fixture(scope="module")
def clouds(tmp_path_factory) -> dict[str, Path]:
    if not (WAVE / "cloud.npz").exists():
        pytest.skip(f"{WAVE} missing (make samples)")
    seq = eio.open_sequence(WAVE / "cloud.npz")
    frames = [seq.read(i).points for i in range(len(seq))]
    long = tmp_path_factory.mktemp("clouds") / "long take.npz"
    eio.save_npz(long, (frames[k % len(frames)] for k in range(LONG)), fps=30.0,
                 viewpoints=seq.viewpoints)
    return {"cloud": WAVE / "cloud.npz", "long": long, "subject": WAVE / "subject.json"}


def _driver(clouds, work: Path, mode: str, *extra: str) -> list[str]:
    return [sys.executable, str(DRIVER), "--mode", mode, "--cloud", str(clouds["cloud"]),
            "--long-cloud", str(clouds["long"]), "--subject", str(clouds["subject"]),
            "--work", str(work), "--out", str(work / "result.json"), *extra]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.pop("HPSO_FAULT", None)
    return env


def _alive(tree: list[dict]) -> list[str]:
    out = []
    for p in tree:
        try:
            proc = psutil.Process(p["pid"])
            if proc.status() != psutil.STATUS_ZOMBIE and " ".join(proc.cmdline()[:8]) == p["cmd"]:
                out.append(p["cmd"])
        except psutil.NoSuchProcess:
            pass
    return out


def _wait_gone(tree: list[dict], seconds: float) -> tuple[list[str], float]:
    t0 = time.monotonic()
    while _alive(tree) and time.monotonic() - t0 < seconds:
        time.sleep(0.1)
    return _alive(tree), time.monotonic() - t0


def _kill_tree(tree: list[dict]) -> None:
    for p in tree:  # only the processes this test's Blender started
        try:
            psutil.Process(p["pid"]).kill()
        except psutil.Error:
            pass


@pytest.fixture(scope="module")
def faults(clouds, tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("blender_faults")
    proc = subprocess.run(_driver(clouds, work, "kill"), env=_env(), cwd=work,
                          capture_output=True, text=True, timeout=300)
    out = work / "result.json"
    assert out.exists(), f"driver wrote nothing:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    result = json.loads(out.read_text())
    assert result["ok"], result.get("traceback")
    tree = json.loads((work / "engine_tree.json").read_text())
    alive, waited = _wait_gone(tree, 15)
    _kill_tree(tree)
    quit_jsonl = [json.loads(line) for line in (work / "quit.jsonl").read_text().splitlines()
                  if line.endswith("}")]
    result.update(returncode=proc.returncode, quit_tree=tree, quit_alive=alive,
                  quit_waited=waited, quit_records=quit_jsonl)
    return result


def test_engine_killed_mid_fit_keeps_every_keyed_frame_and_says_so(faults):
    assert faults["killed_result"] == ["CANCELLED"]
    keyed, written = faults["killed_keyed"], faults["killed_written"]
    assert keyed == written and 3 <= len(keyed) < faults["total"]
    assert faults["killed_children"] == [] and faults["active_after_kill"] is None
    [(level, message)] = faults["killed_log"]
    assert level == ["ERROR"]
    assert "killed by SIGKILL" in message and f"{len(keyed)} frames kept" in message
    assert f"Resume Fit continues from frame {keyed[-1] + 1}" in message
    assert "SIGKILL" in faults["killed_status"]


def test_resume_is_offered_and_fits_only_the_frames_after_the_last_key(faults):
    start = faults["killed_keyed"][-1] + 1
    assert faults["resume_from"] == start and faults["resume_poll"]
    assert "hpso.resume_fit" in faults["killed_panel_ops"] and faults["killed_panel_missing"] == []
    assert faults["resume_result"] == ["FINISHED"]
    assert faults["resume_frames"] == list(range(start, faults["total"]))
    assert faults["resume_header_frames"] == f"{start}:{faults['total']}"
    assert faults["resume_init"], "the last keyed pose must warm-start the engine (--init)"
    assert not faults["resume_init_left"], "the warm-start file must go with its session"
    assert faults["resume_first_mode"] == "track"  # warm-started, not a bootstrap
    # A warm start from the right pose fits as well as the killed run's own tracking did.
    assert faults["resume_first_cost"] < 2 * max(faults["killed_costs"])
    assert faults["keyed_after_resume"] == list(range(faults["total"]))
    assert faults["old_keys_max_change"] == 0.0  # the frames keyed before are not touched
    assert faults["sequence_output_untouched"]
    assert faults["resume_from_after"] is None  # nothing left: the button goes away
    assert "hpso.resume_fit" not in faults["resume_panel_ops"]


def test_cancel_pressed_twice_is_harmless(faults):
    assert faults["cancel_errors"] == []
    assert faults["cancel_presses"][:2] == ["button", "button"]
    assert faults["cancel_result"] == ["CANCELLED"]
    keyed = faults["cancel_keyed"]
    written = faults["cancel_written"]  # keying stops at once; the rest stays in the file
    assert keyed == written[:len(keyed)] and len(keyed) >= 2
    assert not faults["cancel_pid_alive"] and faults["cancel_children"] == []
    assert faults["cancel_active"] and not faults["cancel_poll_after"]
    assert len(faults["cancel_log"]) == 1 and faults["cancel_log"][0][0] == ["WARNING"]
    assert faults["cancel_status"].startswith(f"stopped: {len(keyed)} of ")


def test_blender_quitting_during_a_fit_leaves_no_engine(faults):
    assert faults["steps"][-1] == "quitting" and faults["returncode"] == 0
    assert len(faults["quit_tree"]) == 1 and "engine fit" in faults["quit_tree"][0]["cmd"]
    assert faults["quit_alive"] == [], f"left running {faults['quit_waited']:.1f} s after quit"
    print(f"engine gone {faults['quit_waited']:.2f} s after Blender quit")
    recs = faults["quit_records"]
    frames = [r for r in recs if r["type"] == "frame"]
    assert 1 <= len(frames) < LONG  # stopped, not finished
    assert recs[-1]["type"] == "error" and "has gone" in recs[-1]["message"]


@pytest.mark.parametrize("ranks", [1, pytest.param(2, marks=[
    pytest.mark.mpi, pytest.mark.skipif(not MPIEXEC.exists(), reason="no mpiexec")])])
def test_blender_killed_during_a_fit_leaves_no_engine(clouds, tmp_path, ranks):
    """SIGKILL: no atexit, no handler runs in Blender; the engine sees its stdin close."""
    proc = subprocess.Popen(_driver(clouds, tmp_path, "hold", "--ranks", str(ranks)),
                            env=_env(), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    tree: list[dict] = []
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "ready").exists():
            assert proc.poll() is None, proc.stdout.read()[-3000:]
            assert time.monotonic() < deadline, "the fit never started"
            time.sleep(0.1)
        tree = json.loads((tmp_path / "engine_tree.json").read_text())
        engines = [p for p in tree if "engine fit" in p["cmd"]
                   and "mpiexec" not in Path(p["cmd"].split()[0]).name]  # the ranks
        assert len(engines) == ranks, tree
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        alive, waited = _wait_gone(tree, 15)
    finally:
        if proc.poll() is None:
            proc.kill()
        _kill_tree(tree)
        proc.stdout.close()
    assert alive == [], f"still running {waited:.1f} s after Blender was killed: {alive}"
    print(f"{ranks} rank(s): engine gone {waited:.2f} s after Blender was killed")
    with open(tmp_path / "hold.jsonl", encoding="utf-8") as fh:
        recs = list(wire.read(fh))  # valid, whichever way the engine ended
    assert recs[0]["type"] == "header" and recs[1]["type"] == "frame"
    if ranks == 1:
        assert recs[-1]["type"] == "error" and "has gone" in recs[-1]["message"]
    # Under mpiexec the launcher may go first (its stderr pipe broke with Blender), and it
    # kills the ranks before rank 0 writes its error record: no orphan either way.
