"""The calibration's settings (every knob, validated) and its result (subject, sds, flags).

``CalibrationResult.to_json`` is the subject file ``model.Subject.from_mapping`` reads back;
``table`` its readable form; ``warning`` says when the estimate is not to be used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import skeleton as sk
from ..fitting import model
from .layout import DEF_LEN


@dataclass(frozen=True)
class CalibrationSettings:
    """Every knob of the calibration (defaults aim at ~10-30 s on one core)."""

    count: int = 6              # frames in the joint fit
    candidates: int = 18        # frames tracked to choose them from
    seconds: float = 3.0        # default stretch: the first seconds of the recording
    particles: int = 60         # swarm size of the pose fits
    rounds: int = 1             # pose re-fits + joint fits after the first joint fit
    points: int = 400           # points per frame in the joint fit
    samples: int = 64           # model->data samples per limb (a long limb's end needs some)
    noise: float = 0.01         # residual unit (metres)
    robust: float = 0.015       # Cauchy scale of the distance residuals (metres)
    softmin: float = 0.002      # temperature of the soft minimum over limbs (metres)
    hands: bool = True          # hands in the data term (False: clouds of the bare model)
    # The hands' length and radius fitted as two nuisance numbers; False: the fitter's
    # hands (``engine.fitting.cost.hand_geometry``, from the arm's lengths).
    free_hands: bool = False
    n_eff: float = 60.0         # independent points a frame is worth
    model_weight: float = 1.0   # weight of model->data against data->model
    occlusion_margin: float = 0.03  # a sample this far behind the data is occluded (m)
    hand_sd: float = 0.15       # prior sd of log(hand / (HAND_RATIO forearm))
    length_sd: float = 0.15     # prior sd of log length about the scaled default
    radius_sd: float = 0.15     # prior sd of log radius about the scaled default
    scale_sd: float = 0.25      # prior sd of the log global scale about 1
    symmetry_sd: float = 0.02   # prior sd of log(left / right)
    column_sd: float = 0.1      # prior sd of log(trunk + neck + head) about the scaled default
    collar_sd: float = 10.0     # prior sd of the collar dofs about canonical (degrees)
    scales: tuple[float, ...] = (0.85, 1.0, 1.15)  # global scales tried on the first frame
    max_iter: int = 30          # solver iterations per joint fit
    # Restarts of the final joint fit: (limb indices, metres added) -- trunk, upper arms,
    # forearms each moved both ways.
    restarts: tuple[tuple[tuple[int, ...], float], ...] = (
        ((0,), -0.05), ((0,), -0.025), ((0,), 0.025), ((0,), 0.05),
        ((4, 7), -0.02), ((4, 7), 0.02),
        ((5, 8), -0.02), ((5, 8), 0.02))
    min_points: int = 30
    fresh: bool = True          # each candidate also fitted from scratch (cheaper kept)
    track_all: bool = True      # the fitter tracks every frame of the stretch first
    cost_outlier: float = 1.5   # candidates above this x the median cost are not chosen
    # Limbs whose start (lo) or end (hi) is rounded in the data term, like a body's
    # joints: a sphere of the limb's radius about the joint (see data_distances).
    round_lo: tuple[str, ...] = ("head", "l_elbow", "l_wrist", "r_elbow", "r_wrist")
    round_hi: tuple[str, ...] = ("l_elbow", "r_elbow")
    # Limbs whose radius comes from the silhouette width (see silhouette.py): the big ones,
    # whose points are many and their own (an arm against the trunk spoils the arms').
    silhouette: tuple[str, ...] = ("clavicle", "head")
    # depth / width of the cross-section where a limb is not round: chest depth ~0.65 of
    # its breadth, head length ~1.25 of its breadth; the model's radius is their mean
    # ("a trunk cylinder between the torso's half-width and half-depth", skeleton.py).
    section: tuple[tuple[str, float], ...] = (("clavicle", 0.65), ("head", 1.25))
    max_points: int = 1500
    silhouette_reach: float = 1.6  # silhouette points: within this x the current radius
    min_bend: float = 20.0      # degrees of elbow flexion needed to split the arm
    min_share: float = 0.01     # fewer points than this share per frame: "not seen"
    prior_ratio: float = 0.7    # posterior sd / prior sd above this: "mostly prior"
    jackknife: bool = True      # sd also from leave-one-frame-out re-fits (larger kept)
    jackknife_iter: int = 10    # joint-fit steps of each leave-one-out re-fit
    seed: int = 0

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError("count must be at least 1")
        if self.candidates < self.count:
            raise ValueError("candidates must be at least count")
        if self.particles < 2:
            raise ValueError("particles must be at least 2")
        if self.rounds < 0:
            raise ValueError("rounds must be >= 0")
        if not (self.seconds > 0 and math.isfinite(self.seconds)):
            raise ValueError("seconds must be > 0")


@dataclass
class CalibrationResult:
    """The estimate: the subject, its uncertainties (1 sd, metres) and what is doubtful."""

    subject: model.Subject
    length_sd: np.ndarray          # (9,)
    radius_sd: np.ndarray          # (9,)
    flags: dict[str, list[str]]    # limb -> reasons it is poorly determined
    frames: list[int]              # frame numbers of the chosen frames
    poses: np.ndarray              # (K,24) their fitted poses, metres and degrees
    scale: float                   # global scale of the proportion prior
    cost_initial: float            # mean engine cost of the chosen frames, default x scale
    cost_calibrated: float         # the same with the calibrated subject
    seconds: float
    source: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def warning(self) -> str | None:
        """What the user must know before using the subject, or None: a calibration that
        fits its own frames worse than the default proportions it started from has lost a
        limb in a pose fit (or the stretch shows too little), and its lengths are not to be
        trusted."""
        if not self.cost_calibrated > self.cost_initial:
            return None
        return (f"warning: the calibrated subject fits its own frames worse than the default "
                f"proportions (mean cost {self.cost_calibrated:.4f} against "
                f"{self.cost_initial:.4f}), so its lengths are not to be trusted (a pose fit "
                "may have lost a limb, or the frames show too little). Try another seed or "
                "stretch of frames, or fit without a subject file, which keeps a calibration "
                "only where it fits frames it did not use better")

    def to_json(self) -> dict:
        """The subject file: ``model.Subject.from_mapping`` reads it back."""
        out = self.subject.to_json()
        out["uncertainty"] = {
            "lengths": {n: float(v) for n, v in zip(sk.LIMBS, self.length_sd)},
            "radii": {n: float(v) for n, v in zip(sk.LIMBS, self.radius_sd)},
            "poorly_determined": {n: r for n, r in self.flags.items() if r},
            "frames": [int(f) for f in self.frames],
        }
        out["source"] = self.source
        out["notes"] = list(self.notes) + ([self.warning] if self.warning else [])
        return out

    def table(self) -> str:
        """A readable table: estimate +- sd (mm), default, flags."""
        lines = [f"{'limb':<16}{'length mm':>16}{'default':>9}{'radius mm':>15}  flags"]
        for j, n in enumerate(sk.LIMBS):
            flag = "; ".join(self.flags.get(n, [])) or "ok"
            lines.append(
                f"{sk.bone(n)['label'] + ' (' + n + ')':<28}"[:16].ljust(16)
                + f"{1e3 * self.subject.lengths[j]:>8.1f} ±{1e3 * self.length_sd[j]:>5.1f}"
                + f"{1e3 * DEF_LEN[j]:>9.0f}"
                + f"{1e3 * self.subject.radii[j]:>8.1f} ±{1e3 * self.radius_sd[j]:>4.1f}"
                + f"  {flag}")
        lines.append(f"frames {self.frames}; global scale {self.scale:.3f}; mean cost "
                     f"{self.cost_initial:.4f} (default proportions) -> "
                     f"{self.cost_calibrated:.4f} (calibrated); {self.seconds:.1f} s")
        lines += [f"note: {n}" for n in self.notes if n.startswith(("column", "hands"))]
        if self.warning:
            lines.append(self.warning)
        return "\n".join(lines)
