"""The fitting cost: how badly a pose explains one frame's point cloud (lower is better).

``E(pose) = mean_points min(min_limbs D(point, limb), tau)
            + model_weight * mean_samples penalty(model surface sample)``

* data -> model (the paper's robust term, ``engine.fitting.data_term``): every point is
  explained by its nearest limb, truncated at ``tau`` so an outlier costs at most ``tau``.
  Each forearm may carry a hand capsule (``hands``) and the trunk an elliptic
  cross-section (``trunk_aspect``): nuisance geometry without dofs.  The head's capsule
  ends at the head-top joint (``model.surface_lengths``, ``skeleton.CAPPED_LIMBS``), is
  deeper than wide (``head_aspect``) and sits forward of the neck's axis (``head_forward``).
* model -> data (ours, ``engine.fitting.model_term``): surface samples facing a sensor pay
  for lying in free space in front of the frame's depth buffers (``engine.fitting.frame_data``);
  the mean over limbs x samples x views, in ``[0, tau]`` like the data term.

Both terms are in metres; a perfect fit of clean data costs ~0.  Twists about the axis of
the neck and head (clavicle_ry, neck_ry) are invisible to both (axially symmetric limbs
with a coaxial child).  ``evaluate`` is one numba call, parallel over particles (FK, both
terms), linear in the number of points (``prepare_frame``'s ``max_points`` is the knob).
The frame and term modules' public names are re-exported here.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .. import skeleton as sk
from . import model
from .data_term import KINDS, d2m_one, kernel_data_to_model
from .fk_kernel import TABLES, pose_one
from .frame_data import FrameData, check_frame, prepare_frame, virtual_viewpoint
from .jit import JIT
from .model import Subject
from .model_term import kernel_model_to_data, limb_samples, m2d_one

__all__ = [
    "KINDS", "CostSettings", "FrameData", "ellipse_semi_axes", "evaluate", "evaluate_limbs",
    "hand_geometry",
    "kernel_data_to_model", "kernel_model_to_data", "limb_ellipses", "limb_samples",
    "phase_limb_weights", "prepare_frame", "virtual_viewpoint",
]

LIMBS = sk.LIMBS


@dataclass(frozen=True)
class CostSettings:
    """How the cost is computed; see the module docstring.

    kind: "cylinder" (distance to the limb's surface) or "endpoints" (the paper's D).
    tau: truncation in metres of every per-point and per-sample term (recommended 0.05-0.10;
    smaller is more robust to outliers but gives a flatter landscape far from the pose).
    model_weight: weight of the model->data term (0 disables it: the paper's cost).
    samples_per_limb: surface samples per limb for the model->data term.
    limb_weights: None (all 1) or 9 weights >= 0, in ``skeleton.LIMBS`` order, multiplying
    each limb's model->data term (on top of model_weight).
    hands: each forearm continues past the wrist by a hand capsule (:func:`hand_geometry`)
    in the data->model term, so hand points are explained by the hand instead of dragging
    the forearm (and, with hanging arms, the whole body) towards them.
    trunk_aspect: the trunk's depth / width (0.8, the default; 1: a circular cylinder);
    below 1 its cross-section is an ellipse whose semi-axes average the subject's trunk
    radius (:func:`limb_ellipses`), in both terms, for ``kind`` "cylinder" only.  A
    circular trunk shows nothing of the trunk's turn about its own axis, which the collars
    then make up for (docs/benchmarks.md).
    head_aspect: the head's depth / width (1.25: a head is deeper, glabella to back of the
    skull, than it is broad; 1: round), semi-axes averaging the head's radius as for the
    trunk; cylinder kind only.
    head_forward: how far, in head radii, the head's surface sits forward of the bone from
    the skull base to the head top (0.25): the face and most of the skull lie in front of
    the neck.  A round head centred on its bone is nearly a sphere a few centimetres above
    its pivot, so the cost tipped it forward until its middle met the face, 20-35 deg off
    (docs/benchmarks.md, "The head's shape").  For hierarchical fitting, give
    weight only to limbs whose dofs are being fitted (:func:`phase_limb_weights`): a limb
    left at its canonical pose hangs in free space, and its penalty (much the same for
    every candidate of the active dofs, or lower where the idle limb happens to overlap
    data) drowns the active limbs' signal.
    """

    kind: str = "cylinder"
    tau: float = 0.10
    model_weight: float = 1.0
    samples_per_limb: int = 24
    limb_weights: tuple[float, ...] | None = None
    hands: bool = True
    trunk_aspect: float = 0.8
    head_aspect: float = 1.25
    head_forward: float = 0.25

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"cost kind must be one of {sorted(KINDS)}; got {self.kind!r}")
        def real(v: object) -> bool:
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        if not (real(self.tau) and self.tau > 0):
            raise ValueError(f"tau must be a positive number of metres; got {self.tau!r}")
        if not (real(self.model_weight) and self.model_weight >= 0):
            raise ValueError(f"model_weight must be >= 0; got {self.model_weight!r}")
        if not (isinstance(self.samples_per_limb, numbers.Integral)
                and not isinstance(self.samples_per_limb, bool) and self.samples_per_limb >= 1):
            raise ValueError(f"samples_per_limb must be a positive integer; got {self.samples_per_limb!r}")
        if not isinstance(self.hands, bool):
            raise ValueError(f"hands must be True or False; got {self.hands!r}")
        if not (real(self.trunk_aspect) and 0.3 <= self.trunk_aspect <= 1.0):
            raise ValueError(f"trunk_aspect must be in [0.3, 1]; got {self.trunk_aspect!r}")
        if not (real(self.head_aspect) and 0.5 <= self.head_aspect <= 2.0):
            raise ValueError(f"head_aspect must be in [0.5, 2]; got {self.head_aspect!r}")
        if not (real(self.head_forward) and -1.0 <= self.head_forward <= 1.0):
            raise ValueError(f"head_forward must be in [-1, 1] head radii; got "
                             f"{self.head_forward!r}")
        if self.limb_weights is not None:
            w = self.limb_weights
            if (not isinstance(w, (tuple, list, np.ndarray)) or len(w) != model.N_LIMB
                    or not all(real(v) and v >= 0 for v in w)):
                raise ValueError(f"limb_weights must be None or {model.N_LIMB} numbers >= 0 "
                                 f"(limbs {list(LIMBS)}); got {w!r}")
            object.__setattr__(self, "limb_weights", tuple(float(v) for v in w))

    def m2d_weights(self) -> np.ndarray:
        """Per-limb weight of the model->data term: model_weight * limb_weights, (9,)."""
        w = np.ones(model.N_LIMB) if self.limb_weights is None else np.array(self.limb_weights)
        return np.ascontiguousarray(self.model_weight * w, dtype=np.float64)


def hand_geometry(subject: Subject, settings: CostSettings) -> tuple[np.ndarray, np.ndarray]:
    """Per-limb hand segment length and radius, (9,) float64 each (0 where no hand).

    A hand is a capsule from the forearm's tail (the wrist) along the forearm whose tip
    reaches ``skeleton.HAND_LENGTH`` past the wrist (segment HAND_LENGTH - HAND_RADIUS),
    both scaled by the arm's length (upper arm + forearm) relative to the default arm
    (hand length is proportional to stature, and so is the arm; the forearm alone varies
    more with where a motion-capture rig puts its elbow and wrist).
    """
    hlen = np.zeros(model.N_LIMB)
    hrad = np.zeros(model.N_LIMB)
    if settings.hands:
        for name in sk.HAND_LIMBS:
            li = LIMBS.index(name)
            upper = LIMBS.index(sk.bone(name)["parent"])
            k = (float(subject.lengths[li] + subject.lengths[upper])
                 / (sk.DEFAULT_LENGTHS[name] + sk.DEFAULT_LENGTHS[LIMBS[upper]]))
            hrad[li] = sk.HAND_RADIUS * k
            hlen[li] = (sk.HAND_LENGTH - sk.HAND_RADIUS) * k
    return hlen, hrad


HEAD = LIMBS.index("head")


def limb_ellipses(subject: Subject, settings: CostSettings) -> np.ndarray:
    """Per-limb surface shape, (9,4) float64: semi-axes (X left-right, Z front-back, Y on the
    end caps), 0 for a circular limb, and the surface's offset along the bone's local Z
    (forward, metres), 0 for a limb centred on its bone.

    For ``kind`` "cylinder" only.  The trunk (``trunk_aspect`` < 1): half-width
    a = 2 r / (1 + k), half-depth k a (so (a + b) / 2 is the subject's trunk radius r, which
    subject files give as the mean of the torso's half-width and half-depth), caps r.
    Anthropometry: adult chest depth / chest breadth ~0.7 (ANSUR II: chest breadth ~33 cm,
    chest depth ~24 cm for men, ~30 / ~23 cm for women).  The head likewise with
    ``head_aspect`` (head length / head breadth ~1.25: ~19.5 / ~15.5 cm, ANSUR II), moved
    ``head_forward`` of its radius forward.
    """
    ell = np.zeros((model.N_LIMB, 4))
    if settings.kind != "cylinder":
        return ell
    k = float(settings.trunk_aspect)
    if k < 1.0:
        r = float(subject.radii[0])
        ell[0, :3] = (*ellipse_semi_axes(r, k), r)
    r = float(subject.radii[HEAD])
    if settings.head_aspect != 1.0:
        ell[HEAD, :3] = (*ellipse_semi_axes(r, float(settings.head_aspect)), r)
    ell[HEAD, 3] = float(settings.head_forward) * r
    return ell


def ellipse_semi_axes(r, k):
    """(half-width, half-depth) of the ellipse of aspect ``k`` (depth / width) whose
    semi-axes average ``r``: 2 r / (1 + k) and k times that (numbers or arrays)."""
    a = 2.0 * r / (1.0 + k)
    return a, k * a


def phase_limb_weights(phase: int) -> tuple[float, ...]:
    """limb_weights for hierarchical phase ``phase`` (1-5): 1 for a limb that has a dof
    active in that phase (trunk from phase 1, neck and head from 3, collars and upper arms
    from 4, forearms from 5), else 0."""
    if isinstance(phase, bool) or phase not in range(1, sk.N_PHASES + 1):
        raise ValueError(f"phase must be 1..{sk.N_PHASES}; got {phase!r}")
    active = {d["bone"] for d in sk.DOFS if d["phase"] <= phase}
    return tuple(1.0 if name in active else 0.0 for name in LIMBS)


# ------------------------------------------------------------------ the whole cost
def _check_params(params: object) -> np.ndarray:
    arr = np.asarray(params)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"params must be numeric; got {arr.dtype}")
    arr = np.atleast_2d(arr.astype(np.float64, copy=False))
    if arr.ndim != 2 or arr.shape[1] != model.N_DOF:
        raise ValueError(f"params must have shape (P, {model.N_DOF}); got {np.shape(params)}")
    if not np.isfinite(arr).all():
        raise ValueError("params has NaN or infinite values")
    return np.ascontiguousarray(arr)


def _args(params, subject, frame, settings):
    params = _check_params(params)
    subject = model.check_subject(subject)
    frame = check_frame(frame)
    if not isinstance(settings, CostSettings):
        raise ValueError(f"settings must be a CostSettings; got {type(settings).__name__}")
    st, sc, ss = limb_samples(settings.samples_per_limb)
    hlen, hrad = hand_geometry(subject, settings)
    ell = limb_ellipses(subject, settings)
    return (
        params,
        np.ascontiguousarray(model.surface_lengths(subject), dtype=np.float64),
        np.ascontiguousarray(subject.radii, dtype=np.float64),
        *TABLES,
        frame.px, frame.py, frame.pz,
        KINDS[settings.kind],
        float(settings.tau),
        settings.m2d_weights(),
        st, sc, ss,
        frame.cams,
        frame.depth,
        hlen.astype(np.float32),
        hrad.astype(np.float32),
        ell,
    )


@njit(parallel=True, **JIT)
def _evaluate_batch(params, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                    px, py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad, ell, out):
    """out[p] = data->model mean + model->data mean (limb li weighted by m2d_w[li])."""
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    norm = nl * st.shape[0] * cams.shape[0]
    use_m2d = norm > 0 and np.any(m2d_w != 0.0)
    noarg = np.empty(0, np.int64)
    nolimb = np.empty(0)
    for p in prange(params.shape[0]):
        rot, head, a, b, rot32 = pose_one(params[p], lengths, rest_rel, parent, axis_dof,
                                          order, trans_dof, ell)
        best = np.empty(n, np.float32)
        cost = d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, kind, tau32, best, noarg)
        if use_m2d:
            cost += m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, m2d_w,
                            nolimb, ell) / norm
        out[p] = cost


@njit(parallel=True, **JIT)
def _evaluate_limbs_batch(params, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                          px, py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad,
                          ell, out):
    """out[p, li] = limb li's share: its points' truncated D / N + m2d_w[li] * its m2d / norm.

    Each point belongs to the limb attaining its min (the first such limb on ties); the
    rows sum to ``_evaluate_batch``'s costs.
    """
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    norm = nl * st.shape[0] * cams.shape[0]
    use_m2d = norm > 0 and np.any(m2d_w != 0.0)
    for p in prange(params.shape[0]):
        rot, head, a, b, rot32 = pose_one(params[p], lengths, rest_rel, parent, axis_dof,
                                          order, trans_dof, ell)
        best = np.empty(n, np.float32)
        arg = np.zeros(n, np.int64)
        d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, kind, tau32, best, arg)
        for li in range(nl):
            out[p, li] = 0.0
        for i in range(n):
            out[p, arg[i]] += min(best[i], tau32)
        for li in range(nl):
            out[p, li] /= n
        if use_m2d:
            per = np.zeros(nl)
            m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, m2d_w, per,
                    ell)
            for li in range(nl):
                out[p, li] += per[li] / norm


def evaluate(
    params: np.ndarray,
    subject: Subject,
    frame: FrameData,
    settings: CostSettings = CostSettings(),
) -> np.ndarray:
    """Cost of every pose: params (P,24) or (24,) metres/degrees -> (P,) float64."""
    args = _args(params, subject, frame, settings)
    out = np.empty(args[0].shape[0])
    _evaluate_batch(*args, out)
    return out


def evaluate_limbs(
    params: np.ndarray,
    subject: Subject,
    frame: FrameData,
    settings: CostSettings = CostSettings(),
) -> np.ndarray:
    """Each limb's share of the cost, (P,9) float64; rows sum to ``evaluate``.

    A limb's share is the truncated distances of the points whose nearest limb it is
    (divided by N) plus ``model_weight`` times its own model->data penalties (divided by
    the same L*S*C as the total).  Compare a limb with its own recent values to detect a
    lost limb: a limb hanging in free space has a large model->data share, a limb whose
    data went unexplained shows up in the data share of whatever limb took its points.
    """
    args = _args(params, subject, frame, settings)
    out = np.empty((args[0].shape[0], model.N_LIMB))
    _evaluate_limbs_batch(*args, out)
    return out

