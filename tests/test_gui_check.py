"""gui/check.py (the judge of `make gui-test`) passes a good run and fails each kind of bad one.

The GUI run itself needs root and a Debian root with Blender (`make gui-test`); this only checks
that the judge's verdicts follow the observations, on a small made-up result folder.
"""

from __future__ import annotations

import copy
import json
import struct
import sys
import zlib
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "gui"))
import check  # noqa: E402

TOTAL = 10
STOPPED = "stopped: 5 of 10 frames keyed; 2 more are in /r/fit.jsonl: Key Fit File to add them"
JOINTS = ("root", "clavicle", "l_wrist")


def _png(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr
            + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)))


def _sample(t, keys, running=True, status=None):
    return {"t": t, "gap": 0.3, "keys": keys, "engines": int(running),
            "modal": ["HPSO_OT_fit_sequence"] if running else [],
            "settings": {"status": status or f"HPSO fit: {keys}/{TOTAL} frames",
                         "progress_done": keys}}


def _frame(f):
    return {"type": "frame", "frame": f, "joints": {j: [0.1 * f, 0.01 * k, 1.0]
                                                   for k, j in enumerate(JOINTS)}}


def _good() -> tuple[dict, dict]:
    fit1 = [_sample(0.2, 0), _sample(0.4, 1), _sample(0.6, 2), _sample(0.8, 4),
            _sample(1.0, 5, running=False, status=STOPPED)]
    fit2 = [_sample(0.2, 0), _sample(0.4, 3), _sample(0.6, 7), _sample(0.8, 10),
            _sample(1.0, 10, running=False, status="done: 10 frames")]
    shots = ["01_ready", "02_fit1_before_esc", "03_cancelled", "04a_fit2_running", "05_done"]
    res = {
        "driver_ok": True, "blender": "4.3.2",
        "steps": [{"step": "sidebar", "category": "Mocap", "panel_registered": True},
                  {"step": "import", "result": ["FINISHED"], "objects": ["cloud"],
                   "frame_range": [0, 9]},
                  {"step": "add_armature", "bones": [str(i) for i in range(9)]}],
        "fit1": {"samples": fit1, "total_frames": TOTAL,
                 "esc": {"t": 0.8, "keys": 4, "xdotool": [{"cmd": ["xdotool", "key", "Escape"],
                                                           "rc": 0}],
                         "xdotool_seconds": 0.01, "last_key_change_after_press": 0.05,
                         "after": [[0.02, 4], [0.05, 5], [0.3, 5]],
                         "operator": {"stopped_after_press": 0.06, "keyed_at_stop": 5,
                                      "last_key_after_press": 0.04, "keyed_when_ended": 5,
                                      "unkeyed_in_file": 2}}},
        "after_cancel": {"keys_right_after": 5, "keys_2s_later": 5,
                         "keyed_frames": list(range(5)), "engine_processes": [],
                         "modal_operators": [],
                         "settings": {"status": STOPPED}},
        "fit2": {"samples": fit2, "total_frames": TOTAL, "esc": None},
        "after_fit2": {"engine_processes": [], "modal_operators": [],
                       "settings": {"status": "done: 10 frames"}},
        "joints": {str(f): _frame(f)["joints"] for f in range(TOTAL)},
        "replay": {"result": ["RUNNING_MODAL"], "frames": 600, "keyed": 600, "seconds": 4.0,
                   "frames_per_second": 150.0, "key_seconds": 1.0, "status": "done: 600 frames"},
        "calibrate": {"result": ["RUNNING_MODAL"], "seconds": 70.0, "ticks": 300,
                      "max_gap": 0.4, "engines_seen": 1,
                      "status": "Calibration not applied: see Info log",
                      "before": {"lengths": {"clavicle": 0.5}, "keys": 600, "subject_path": ""},
                      "after": {"lengths": {"clavicle": 0.5}, "keys": 600, "subject_path": ""},
                      "engine_processes": [], "modal_operators": []},
        "screenshots": [f"/x/{n}.png" for n in shots],
        "screenshot_state": {n: {"keys": 4 if "fit1" in n else 7} for n in shots},
    }
    files = {
        "fit1_engine.jsonl": [_frame(f) for f in range(7)],
        "fit2_engine.jsonl": [{"type": "header"}] + [_frame(f) for f in range(TOTAL)]
        + [{"type": "end"}],
        "02_fit1_before_esc.sidebar.ocr.txt": "Cancel Fit\n3/10 frames\n",
        "02_fit1_before_esc.statusbar.ocr.txt": "HPSO fit: 3/10 frames, 1.0 frames/s\n",
        "04a_fit2_running.sidebar.ocr.txt": "7/10 frames\n",
        "04a_fit2_running.statusbar.ocr.txt": "HPSO fit: 6/10 frames\n",
        "03_cancelled.sidebar.ocr.txt": "Fit Sequence\nstopped: 5 of 10 frames keyed; 2 more\n",
        "07b_calibrated.sidebar.ocr.txt": "Calibrate Subject\nCalibration not applied: see Info l\n",
    }
    for n in shots:
        files[f"{n}.png"] = _png(1920, 1200)
        files[f"{n}.stddev"] = "0.09"
    files["blender_rc"] = "0\n"
    files["leftover_after_quit.txt"] = ""
    # blender --command hpso_fit on the sample (the installed extension's headless pipeline)
    files["cli_rc"] = "0\n"
    files["cli.log"] = "hpso_fit: fitted 10 frames in 2.0 s -> /r/out/cli.jsonl\n"
    files["cli.jsonl"] = [{"type": "header"}] + [_frame(f) for f in range(TOTAL)] \
        + [{"type": "end"}]
    files["cli.bvh"] = "HIERARCHY\nROOT root\n"
    return res, files


def _write(tmp: Path, res: dict, files: dict) -> Path:
    (tmp / "result.json").write_text(json.dumps(res))
    for name, content in files.items():
        path = tmp / name
        if isinstance(content, list):
            path.write_text("".join(json.dumps(r) + "\n" for r in content))
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return tmp


def test_a_good_run_passes(tmp_path, capsys):
    res, files = _good()
    assert check.main(_write(tmp_path, res, files)) == 0
    assert "FAIL" not in capsys.readouterr().out


def test_an_applied_calibration_passes(tmp_path, capsys):
    res, files = _good()
    res["calibrate"].update(status="Subject calibrated, rig rebuilt",
                            after={"lengths": {"clavicle": 0.47}, "keys": 600,
                                   "subject_path": "/r/cloud_subject.json"})
    files["07b_calibrated.sidebar.ocr.txt"] = "Subject calibrated, rig rebuilt\n"
    assert check.main(_write(tmp_path, res, files)) == 0, capsys.readouterr().out


def _bad_all_keys_at_once(res, files):
    for s in res["fit1"]["samples"][1:-1]:
        s["keys"] = 0
    res["fit1"]["samples"][-2]["keys"] = 4


def _bad_joint_off(res, files):
    res["joints"]["9"]["l_wrist"][0] += 0.002


def _bad_engine_left(res, files):
    res["after_cancel"]["engine_processes"] = [{"pid": 1, "argv": ["python", "-m", "engine"]}]


def _bad_keys_lost(res, files):
    res["after_cancel"]["keys_2s_later"] = 0


def _bad_fit_finished_before_esc(res, files):
    res["after_cancel"]["keys_right_after"] = res["after_cancel"]["keys_2s_later"] = TOTAL


def _bad_progress_not_drawn(res, files):
    files["04a_fit2_running.sidebar.ocr.txt"] = "Cancel Fit\n"


def _bad_progress_ahead_of_keys(res, files):
    files["04a_fit2_running.statusbar.ocr.txt"] = "HPSO fit: 9/10 frames\n"


def _bad_blank_screenshot(res, files):
    files["05_done.stddev"] = "0.0"


def _bad_leftover_after_quit(res, files):
    files["leftover_after_quit.txt"] = "1234 python -m engine fit x.npz"


def _bad_engine_crashed_at_exit(res, files):
    res["after_fit2"]["settings"]["status"] = "failed after 10 frames: killed by SIGABRT"


def _bad_traceback_in_log(res, files):
    files["blender.log"] = "Traceback (most recent call last):\nAttributeError: 'AnimData'\n"


def _bad_cancel_not_drawn(res, files):
    files["03_cancelled.sidebar.ocr.txt"] = "Cancel Fit\nHPSO fit: 4/10 (Esc to stop)\n"


def _bad_keyed_after_esc(res, files):
    res["fit1"]["esc"]["operator"]["last_key_after_press"] = 0.5  # the operator kept keying


def _bad_keys_seen_growing_after_esc(res, files):
    res["fit1"]["esc"]["last_key_change_after_press"] = 0.45


def _bad_esc_seen_late(res, files):
    res["fit1"]["esc"]["operator"]["stopped_after_press"] = 6.0


def _bad_rest_not_said(res, files):
    res["after_cancel"]["settings"]["status"] = "stopped: 5 of 10 frames keyed"


def _bad_keys_not_the_first_frames(res, files):
    res["after_cancel"]["keyed_frames"] = [0, 1, 2, 3, 5]


def _bad_window_keys_slowly(res, files):
    res["replay"].update(seconds=30.0, frames_per_second=20.0)


def _bad_replay_incomplete(res, files):
    res["replay"].update(keyed=400, status="stopped: 400 of 600 frames keyed")


def _bad_cli_failed(res, files):
    files["cli_rc"] = "1\n"
    files["cli.log"] = "hpso_fit: the bpy module is not available\n"


def _bad_cli_fitted_part(res, files):
    files["cli.jsonl"] = files["cli.jsonl"][:6]


def _bad_cli_no_bvh(res, files):
    files["cli.bvh"] = ""


def _bad_driver_error(res, files):
    res["error"] = "Traceback ...\nAttributeError: 'Scene' object has no attribute 'hpso'"


def _bad_calibration_froze_the_window(res, files):
    res["calibrate"]["max_gap"] = 12.0


def _bad_calibration_status_cut(res, files):
    res["calibrate"]["status"] = ("Calibration not applied: the calibrated subject fits its "
                                  "own frames worse than the default proportions")


def _bad_warned_calibration_applied(res, files):
    res["calibrate"]["after"] = dict(res["calibrate"]["after"], lengths={"clavicle": 0.6})


def _bad_applied_calibration_lost_keys(res, files):
    res["calibrate"].update(status="Subject calibrated, rig rebuilt",
                            after={"lengths": {"clavicle": 0.6}, "keys": 0,
                                   "subject_path": "/r/cloud_subject.json"})


def _bad_calibration_never_ran(res, files):
    res["calibrate"].update(result=["CANCELLED"], engines_seen=0)


def _bad_calibration_outcome_not_drawn(res, files):
    files["07b_calibrated.sidebar.ocr.txt"] = "Calibrate Subject\nAdd HPSO Armature\n"


@pytest.mark.parametrize("spoil", [
    _bad_all_keys_at_once, _bad_joint_off, _bad_engine_left, _bad_keys_lost,
    _bad_fit_finished_before_esc, _bad_progress_not_drawn, _bad_progress_ahead_of_keys,
    _bad_blank_screenshot, _bad_leftover_after_quit, _bad_driver_error,
    _bad_engine_crashed_at_exit, _bad_traceback_in_log, _bad_cancel_not_drawn,
    _bad_keyed_after_esc, _bad_keys_seen_growing_after_esc, _bad_esc_seen_late,
    _bad_rest_not_said, _bad_keys_not_the_first_frames, _bad_window_keys_slowly,
    _bad_replay_incomplete, _bad_cli_failed, _bad_cli_fitted_part, _bad_cli_no_bvh,
    _bad_calibration_froze_the_window, _bad_calibration_status_cut,
    _bad_warned_calibration_applied, _bad_applied_calibration_lost_keys,
    _bad_calibration_never_ran, _bad_calibration_outcome_not_drawn,
])
def test_each_bad_run_fails(tmp_path, capsys, spoil):
    res, files = _good()
    res, files = copy.deepcopy(res), dict(files)
    spoil(res, files)
    assert check.main(_write(tmp_path, res, files)) == 1
    assert "FAIL" in capsys.readouterr().out
