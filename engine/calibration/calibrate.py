"""Subject calibration: the nine limb lengths and radii estimated from the recording itself.

``calibrate(sequence, ...)`` -> ``CalibrationResult``: candidate frames of the stretch are
tracked by the fitter at the default proportions, varied well-fitted ones are chosen, and
the shape and their poses are fitted jointly (``problem``, ``solve``), with pose re-fits
between rounds, silhouette radii and a few restarts; then the uncertainties and flags
(``uncertainty``).  The method and its measurements are in docs/calibration.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict

import numpy as np

from .. import skeleton as sk
from ..errors import InputError
from ..fitting import cost, model
from ..fitting.tracker import FitSettings, Tracker
from .frames import Frame, farthest_frames, load_frames, read_usable, spread_pick, stretch
from .layout import COLUMN, DEF_LEN, DEF_RAD, PAIRS, POSE_FEATURES, L
from .problem import JointProblem
from .settings import CalibrationResult, CalibrationSettings
from .silhouette import silhouette
from .solve import solve
from .uncertainty import assess, bend_flags

__all__ = ["PAIRS", "CalibrationResult", "CalibrationSettings", "bend_flags", "calibrate",
           "farthest_frames"]

PROG = "python -m engine calibrate"


def _scaled(scale: float) -> model.Subject:
    return model.Subject(lengths=DEF_LEN * scale, radii=DEF_RAD * scale)


def _tracker(subject: model.Subject, s: CalibrationSettings, viewpoints, seed_offset: int = 0):
    # Hierarchical tracking (not the fitter's flat default): calibration is offline, and
    # flat tracking misses the clean-cloud length test.
    fs = FitSettings(particles=s.particles, seed=s.seed + seed_offset, starts=2, track_flat=False)
    return Tracker(subject, fs, viewpoints=viewpoints)


def _track_stretch(sequence, positions: list[int], cand: list[Frame], scale: float,
                   s: CalibrationSettings, viewpoints) -> dict:
    """The fitter's ordinary tracking (its defaults) over every frame from the first
    candidate to the last: consecutive frames keep a fast arm in its basin.  Returns
    {position: FrameFit} of the candidates."""
    known = {c.index: c.points for c in cand}  # read already
    span = [i for i in positions if cand[0].index <= i <= cand[-1].index]
    tr = Tracker(_scaled(scale), FitSettings(seed=s.seed), viewpoints=viewpoints)
    out = {}
    for i in span:
        points = known.get(i)
        if points is None:
            # Skips between candidates are not reported: the candidates' own were.
            fr = read_usable(sequence, i, s, report=lambda line: None)
            if fr is None:
                continue
            points = fr.points
        fit = tr.fit(points, i)
        if i in known and hasattr(fit, "params"):
            out[i] = fit
    return out


def _pose_candidates(sequence, positions: list[int], cand: list[Frame],
                     s: CalibrationSettings, viewpoints, report):
    """Step 1: the global scale that fits the first candidate best, and every candidate's
    pose and cost at the default proportions x that scale."""
    best = (np.inf, 1.0)
    for sc in s.scales:
        fit = _tracker(_scaled(sc), s, viewpoints).fit(cand[0].points, cand[0].index)
        if fit.cost < best[0]:
            best = (fit.cost, sc)
    scale = best[1]
    tr = _tracker(_scaled(scale), s, viewpoints)
    tracked = _track_stretch(sequence, positions, cand, scale, s, viewpoints) if s.track_all else {}
    poses, costs = [], []
    fresh_won = 0
    for c in cand:
        # The candidates are frames apart, and a fast arm can leave the warm start's basin:
        # the fitter's own track over every frame of the stretch where there is one, and a
        # fit from scratch beside it, the cheaper kept.
        fit = tracked.get(c.index) or tr.fit(c.points, c.index)
        if s.fresh:
            alt = _tracker(_scaled(scale), s, viewpoints, seed_offset=1 + c.index).fit(
                c.points, c.index)
            if hasattr(alt, "params") and (not hasattr(fit, "params") or alt.cost < fit.cost):
                fit = alt
                fresh_won += 1
                tr.set_pose(fit.params)
        poses.append(fit.params if hasattr(fit, "params") else
                     (poses[-1] if poses else model.CANONICAL.copy()))
        costs.append(float(getattr(fit, "cost", np.nan)))
    report(f"calibrate: default proportions x {scale:.2f} fit best; candidates tracked "
           f"(a fresh fit beat the tracked one on {fresh_won} of {len(cand)})")
    return scale, np.array(poses), np.array(costs)


def _choose(poses: np.ndarray, costs: np.ndarray, count: int, outlier: float) -> list[int]:
    """Step 2: varied poses among the frames that fit about as well as most (a frame whose
    fit is much worse than the median has likely lost a limb, and a lost limb's pose is
    "varied" too -- farthest-point choice would pick it first)."""
    ok = np.flatnonzero(np.isfinite(costs) & (costs <= outlier * np.nanmedian(costs)))
    if len(ok) < count:
        ok = np.sort(np.argsort(np.where(np.isfinite(costs), costs, np.inf))[:count])
    return [int(ok[i]) for i in farthest_frames(poses[ok][:, POSE_FEATURES], count)]


def _joint_fits(prob: JointProblem, x: np.ndarray, s: CalibrationSettings, viewpoints,
                report) -> tuple[np.ndarray, dict, np.ndarray]:
    """Steps 3-4: joint fits with pose re-fits between them, then the restarts.  Returns
    the optimum, its solve record and the silhouette's radius sds (NaN where unused)."""
    res: dict = {}
    rad_sd = np.full(L, np.nan)
    lengths, radii, _, poses = prob.unpack(x)
    for r in range(s.rounds + 1):
        if r:
            # Each pose again under the new shape: a warm start from the joint fit's pose
            # and a fit from scratch (which can leave a wrong basin); the cheaper wins.
            subj = model.Subject(lengths=lengths, radii=radii)
            for k, c in enumerate(prob.frames):
                fits = []
                for warm in (True, False):
                    tr = _tracker(subj, s, viewpoints, seed_offset=101 * r)
                    if warm:
                        tr.set_pose(poses[k])
                    fits.append(tr.fit(c.points, c.index))
                fits = [f for f in fits if hasattr(f, "params")]
                if fits:
                    poses[k] = min(fits, key=lambda f: f.cost).params
            x = prob.pack(lengths, radii, float(np.exp(x[2 * L])), poses, prob.hand(x))
        x, res = solve(prob, x, s.max_iter)
        if s.silhouette:  # every round: the widths are only as good as the poses
            radii_new, rad_sd = silhouette(prob, x, s)
            sil = np.array([n in s.silhouette for n in sk.LIMBS])
            x[L:2 * L][sil] = np.log(np.clip(radii_new[sil], *sk.RADIUS_BOUNDS))
            rad_sd = np.where(sil, rad_sd, np.nan)
            prob.fixed[L:2 * L] = sil
            x, res = solve(prob, x, s.max_iter)
        lengths, radii, _, poses = prob.unpack(x)
        report(f"calibrate: joint fit {r + 1}/{s.rounds + 1}: cost {res['cost']:.1f}, "
               f"{res['iterations']} steps; lengths (mm) "
               + " ".join(f"{1e3 * v:.0f}" for v in lengths))
    # Multi-start polish: the joint fit is local, and a few lengths sit in shallow valleys
    # (the trunk against the collars' elevation, an upper arm against its collar): restart
    # from the optimum with each moved by a couple of centimetres, keep the lowest.
    for idx, delta in s.restarts:
        x2 = x.copy()
        x2[list(idx)] = np.log(np.maximum(np.exp(x[list(idx)]) + delta, 0.02))
        x2, res2 = solve(prob, x2, s.max_iter)
        if res2["cost"] < res["cost"]:
            x, res = x2, res2
    if s.restarts:
        report(f"calibrate: after {len(s.restarts)} restarts: cost {res['cost']:.1f}; "
               "lengths (mm) " + " ".join(f"{1e3 * v:.0f}" for v in np.exp(x[:L])))
    return x, res, rad_sd


def calibrate(
    sequence,
    frames: tuple[int | None, int | None] | None = None,
    viewpoints: np.ndarray | None = None,
    seed: int | None = None,
    settings: CalibrationSettings | None = None,
    report: Callable[[str], None] = print,
) -> CalibrationResult:
    """Estimate lengths and radii from ``sequence`` (an ``engine.io.Sequence``).

    ``frames`` (A, B) frame numbers, B exclusive (None: the first ``settings.seconds``);
    ``viewpoints`` (C,3) sensor positions (default: the sequence's own, else virtual);
    ``report`` receives progress lines.  Raises ``InputError`` if the stretch holds no
    usable frame.
    """
    t0 = time.perf_counter()
    s = settings or CalibrationSettings()
    if seed is not None:
        s = CalibrationSettings(**{**asdict(s), "seed": int(seed)})
    if viewpoints is None and getattr(sequence, "viewpoints", None) is not None:
        viewpoints = np.asarray(sequence.viewpoints, dtype=np.float64)
    if viewpoints is not None:
        viewpoints = np.atleast_2d(np.asarray(viewpoints, dtype=np.float64))

    positions = stretch(sequence, frames, s.seconds)
    cand = load_frames(sequence, spread_pick(positions, s.candidates), s, viewpoints, report)
    if not cand:
        raise InputError(sequence.source, "no usable frame to calibrate from in the chosen "
                         "stretch")
    if viewpoints is None:  # one fixed virtual sensor for the whole stretch
        viewpoints = np.asarray(cand[0].fd.sensors, dtype=np.float64)
        cand = load_frames(sequence, [c.index for c in cand], s, viewpoints, report)
    report(f"calibrate: {len(cand)} candidate frames {cand[0].number}..{cand[-1].number}")

    scale, poses, costs = _pose_candidates(sequence, positions, cand, s, viewpoints, report)
    pick = _choose(poses, costs, s.count, s.cost_outlier)
    chosen = [cand[i] for i in pick]
    prob = JointProblem(chosen, s)
    x = prob.pack(DEF_LEN * scale, DEF_RAD * scale, scale, poses[pick])
    x, res, rad_sd = _joint_fits(prob, x, s, viewpoints, report)

    length_sd, radius_sd, flags = assess(prob, x, res["jac"], s, rad_sd)
    lengths, radii, sc_now, poses = prob.unpack(x)
    subject = model.Subject(lengths=np.clip(lengths, *sk.LENGTH_BOUNDS),
                            radii=np.clip(radii, *sk.RADIUS_BOUNDS))
    settings_c = cost.CostSettings()
    cal_cost = [float(cost.evaluate(poses[k], subject, c.fd, settings_c)[0])
                for k, c in enumerate(chosen)]
    hand_len, hand_rad = prob.hand(x)
    notes = [f"{n}: {'; '.join(r)}" for n, r in flags.items() if r]
    col = float(lengths[COLUMN].sum())
    notes.append(f"column: trunk + neck + head {1e3 * col:.0f} mm is what the surface fixes; "
                 "its split is where a skeleton puts its neck-base and skull-base joints, a "
                 "convention the cloud cannot show, and the printed sds do not include it")
    if s.hands:
        how = "fitted" if s.free_hands else "the fitter's, from the arm's lengths"
        notes.append(f"hands (not in the model, {how}, so the forearms do not absorb them): "
                     f"length {1e3 * hand_len:.0f} mm, radius {1e3 * hand_rad:.0f} mm")
    return CalibrationResult(
        subject=subject, length_sd=length_sd, radius_sd=radius_sd,
        flags=flags, frames=[c.number for c in chosen], poses=poses, scale=sc_now,
        cost_initial=float(np.mean(costs[pick])), cost_calibrated=float(np.mean(cal_cost)),
        seconds=time.perf_counter() - t0, notes=notes,
        source=f"calibrated from {getattr(sequence, 'source', '?')} frames "
               f"{[c.number for c in chosen]} ({PROG})")
