"""Stand-ins for ``engine.calibration.online``'s two parts, for ``Background``'s schedule:
each calibration takes ``SECONDS`` and says when it ran; the comparison lists them.
Module-level, so a spawned process imports them by name."""

from __future__ import annotations

import time

SECONDS = 4.0  # well above the spread of two processes' start-up


def calibrate_one(opener, frames, viewpoints, seed, extra, report=None):
    from engine.calibration.online import calibrated_name

    report(f"calibration {extra} started")
    t0 = time.time()
    time.sleep(SECONDS)
    return calibrated_name(extra), None, f"{extra} {t0:.3f} {time.time():.3f};"


def compare(opener, todo, outcomes, seed, settings, report=None):
    report("comparing")
    return {"kept": "header", "note": " ".join(why for _, _, why in outcomes),
            "names": [name for name, _, _ in outcomes]}
