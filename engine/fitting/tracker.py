"""Frame-by-frame fitting: bootstrap or warm start, the phases, recovery of lost limbs.

Per frame:

1. ``prepare_frame`` (engine.fitting.cost) turns the points into the kernels' arrays; a frame with
   fewer than ``min_points`` points is a skip (the track carries over it).
2. Bootstrap (first frame, or when the track is lost): the root translation's limits are
   narrowed to the cloud's bounding box (plus a margin), the yaw is given a
   sensor-facing prior (the subject faces the sensor: yaw limited to the prior +- a
   window, which is what tells front from back on a one-sided cloud), and ``starts``
   independent hierarchical runs are made, keeping the best; then each arm is re-explored
   alone, from the best of a coarse grid over its shoulder and elbow where that is better.
3. Otherwise a warm start: particle 0 is the last best, particle 1 its constant-velocity
   prediction, particles 2-5 (in a phase that moves those dofs) the last best with
   ``collar_swap`` degrees moved between an arm's collar and shoulder x turns (which swing
   the upper arm about nearly one axis, so a track can settle on the wrong share of them
   and stay there), a ``warm_fraction`` of the swarm is spread tightly around the last
   best and the rest explores with a wider spread; the previous frame's personal bests are
   re-evaluated on the new frame and kept where they still beat the new positions.
4. The phases in order (``engine.fitting.hierarchy``), each ending on the error-derivative test or
   its cap.  Inactive dofs keep the canonical pose (bootstrap) or the last estimate.
5. Optional compass local search on the best (the paper's memetic suggestion).
6. Lost-limb detection: a limb whose cost is far above its recent median has its dofs
   re-explored (an arm's collar/shoulder/elbow, or the neck); a trunk or a whole-body
   cost far above its recent level re-bootstraps.  Short of that, a trunk cost above
   ``arm_check`` times its median (an arm gone astray leaves its points to the trunk)
   tries each arm against the arm grid and re-explores one the grid beats.  A recovery
   is kept only if it lowers the cost.

Everything that decides the control flow (global bests, phase ends, lost flags) is the
same number on every MPI rank, so the ranks walk the same path; particle randomness is
keyed to global particle indices (``engine.fitting.streams``).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType

import numba
import numpy as np

from .. import skeleton as sk
from . import fk_kernel, model
from .comm import SerialComm, split
from .hierarchy import Phase, PhaseMonitor, StopRule, phases
from .jit import threads_allowed, threads_for
from .refine import refine
from .residuals import Problem
from .settings import FitSettings, FrameFit, FrameSkip
from .streams import ParticleStreams
from .swarm import Bounds, SwarmState, ring_best, update, update_bests

D = sk.N_DOF
YAW = sk.dof_index("root_ry")


def _spread() -> np.ndarray:
    """Per-dof spread (m / deg) of a warm start around the last pose."""
    s = np.empty(D)
    for i, d in enumerate(sk.DOFS):
        if d["kind"] == "t":
            s[i] = 0.03
        elif d["bone"] == "clavicle":
            s[i] = 4.0
        elif d["bone"] in ("neck_top", "head"):
            s[i] = 5.0
        elif d["name"].endswith("elbow_rx"):
            s[i] = 12.0
        else:
            s[i] = 9.0
    return s


SPREAD = _spread()

# Dofs re-explored when a limb is lost (None: the trunk -> both arms and the neck).
_ARM = {side: np.array([i for i, d in enumerate(sk.DOFS)
                        if d["bone"] in (f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist")])
        for side in "lr"}
_NECK = np.array([i for i, d in enumerate(sk.DOFS) if d["bone"] in ("neck_top", "head")])
LIMB_GROUP: dict[str, np.ndarray | None] = {
    "clavicle": None, "neck_top": _NECK, "head": _NECK,
    "l_shoulder": _ARM["l"], "l_elbow": _ARM["l"], "l_wrist": _ARM["l"],
    "r_shoulder": _ARM["r"], "r_elbow": _ARM["r"], "r_wrist": _ARM["r"],
}
# (collar dof, shoulder dof) turning an upper arm about nearly the same axis, and the
# direction a tracked frame's swap particle moves the share: FitSettings.collar_swap.
SWAPS = [((sk.dof_index(f"{side}_collar_rx"), sk.dof_index(f"{side}_shoulder_rx")), sign)
         for side in "lr" for sign in (1.0, -1.0)]
# The swaps only in a swarm that keeps this many particles to chance besides them, the
# centre and the prediction.
SWAP_FREE = 4
_TRUNK_LIMB = sk.LIMBS.index("clavicle")
GROUP_NAME = {sk.DOF_NAMES[_ARM["l"][0]]: "left arm", sk.DOF_NAMES[_ARM["r"][0]]: "right arm",
              sk.DOF_NAMES[_NECK[0]]: "neck"}


def _median(rows) -> np.ndarray:
    """``np.median(rows, axis=0)``, the same numbers, without its overhead (a few rows)."""
    a = np.sort(np.asarray(rows, np.float64), axis=0)
    n = a.shape[0]
    return (a[(n - 1) // 2] + a[n // 2]) / 2.0


class _Calls:
    """A stand-in phase-end hook: records its calls to replay them in order."""

    def __init__(self):
        self.calls: list[tuple[int, list[float]]] = []

    def __call__(self, number: int, history: list[float]) -> None:
        self.calls.append((number, history))


def _n_points(fd: object) -> int:
    """A prepared frame's point count (a stand-in cost's frame may not say: then small)."""
    px = getattr(fd, "px", None)
    return 0 if px is None else int(px.shape[0])


def yaw_facing(direction: np.ndarray) -> float:
    """The root yaw (degrees) that turns the subject's front towards ``direction``.

    At yaw 0 the subject faces -Y; the trunk's local Y is world up and its local Z the
    facing direction, so yaw theta faces (sin theta, -cos theta, 0).
    """
    return math.degrees(math.atan2(float(direction[0]), -float(direction[1])))


def facing(params: np.ndarray) -> np.ndarray:
    """World facing direction(s) of the trunk, (P, 3): its local +Z axis."""
    rot, _ = model.bone_frames(params, model.Subject())
    return rot[:, 0, :, 2]


class Tracker:
    """Fits frames in order, keeping the track between them (one per process)."""

    def __init__(self, subject: model.Subject, settings: FitSettings,
                 comm: SerialComm | None = None, cost: ModuleType | None = None,
                 viewpoints: np.ndarray | None = None,
                 on_phase_end: Callable[[int, list[float]], None] | None = None):
        """``on_phase_end(phase number, best cost per iteration)`` is called as every
        swarm phase ends (convergence plots); ``trace`` below records every iteration."""
        self.subject = subject
        self.s = settings
        self.comm = comm or SerialComm()
        self.cost = cost or importlib.import_module("engine.fitting.cost")
        self.cost_settings = settings.cost if settings.cost is not None \
            else self.cost.CostSettings()
        if settings.viewpoint is not None:
            viewpoints = np.asarray([settings.viewpoint], dtype=np.float64)
        self.viewpoints = None if viewpoints is None else np.asarray(viewpoints, np.float64)
        n = settings.particles
        if self.comm.size > n:
            raise ValueError(f"{self.comm.size} ranks for {n} particles: need one each")
        self.start, self.stop = split(n, self.comm.size, self.comm.rank)
        self.pid = np.arange(self.start, self.stop, dtype=np.int64)
        self.streams = ParticleStreams(settings.seed, self.pid, D)
        n_warm = int(round(settings.warm_fraction * n))
        self.is_warm = self.pid < max(n_warm, 2)
        # Local rows of the particles with a role (global index 0: the centre, 1: the
        # prediction, 2 + k: swap k), empty where another rank holds them.
        self._row = {g: np.flatnonzero(self.pid == g) for g in range(2 + len(SWAPS))}
        self._scale = settings.track_spread * np.where(self.is_warm, 1.0,
                                                       settings.explore_scale)[:, None]
        self.phase_list = phases(settings.flat)
        self._flat_phases = phases(flat=True)  # a tracked frame's (FitSettings.track_flat)
        self.last: np.ndarray | None = None
        self.prev: np.ndarray | None = None
        self.state: SwarmState | None = None
        self.limb_hist: deque = deque(maxlen=settings.lost_window)
        self.cost_hist: deque = deque(maxlen=settings.lost_window)
        self._medians: tuple | None = None  # (limb_hist's, cost_hist's) median, or None
        self.evaluations = 0  # cost evaluations by this process (particles x calls)
        self.swarm_iterations = 0  # PSO iterations (each one global-best collective)
        # When a list: one (phase number, best cost, best pose) per PSO iteration, for
        # convergence plots (bench/bench_fit.py); None in normal runs.
        self.trace: list | None = None
        self.on_phase_end = on_phase_end
        self._fd = self._fd_thin = None
        # (cost settings, thinned) -> residuals.Problem, rebound to each new frame (Problem.on)
        self._problems: dict = {}
        # The engine's own cost: its kernels are called with arguments built once per frame
        # (the same numbers as cost.evaluate, without its per-call checks).
        self._fast = self.cost.__name__ == "engine.fitting.cost" if isinstance(
            self.cost, ModuleType) else False
        self._index = 0

    # -- the track --------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the track: the next frame bootstraps."""
        self.last = self.prev = None
        self.state = None
        self.limb_hist.clear()
        self.cost_hist.clear()
        self._medians = None

    def set_pose(self, params: np.ndarray) -> None:
        """Warm-start the next frame from ``params`` (24,) instead of bootstrapping."""
        self.reset()
        self.last = model.clip(np.asarray(params, dtype=np.float64).reshape(D))

    def skip(self) -> None:
        """A frame was skipped: keep the pose, drop the velocity prediction."""
        self.prev = None

    # -- one frame --------------------------------------------------------------------
    def fit(self, points: np.ndarray, index: int) -> FrameFit | FrameSkip:
        """Fit one frame's points (N,3) float32; ``index`` keys the random streams."""
        t0 = time.perf_counter()
        with threads_for(0):  # one thread, but for the swarm's large batches (_eval)
            return self._fit(points, index, t0)

    def _fit(self, points: np.ndarray, index: int, t0: float) -> FrameFit | FrameSkip:
        n_points = int(points.shape[0])
        if n_points < self.s.min_points:
            self.skip()
            return FrameSkip(f"{n_points} point(s); need at least {self.s.min_points}")
        self._fd = self.cost.prepare_frame(points, self.viewpoints,
                                           max_points=self.s.max_points,
                                           seed=self.s.seed + index)
        thin = getattr(self._fd, "thinned", None)
        self._fd_thin = thin(self.s.swarm_points) if thin is not None else self._fd
        self._index = index
        bounds = self._bounds()
        if self.last is None:
            x, f, log = self._bootstrap(bounds, attempt0=0)
            if self.s.arm_refine:
                x, f, log2 = self._reexplore(x, f, bounds, [_ARM["l"], _ARM["r"]], 24)
                log += [dict(p, refine=p.pop("recover")) for p in log2]
            mode = "bootstrap"
        else:
            x = None
            if self.s.track_gate > 0 and len(self.cost_hist) >= 3:
                x, f, log, limb = self._gated(bounds)
            if x is not None:
                mode = "refine"
            else:
                x, f, log = self._track(bounds)
                mode = "track"
        if self.s.local_search > 0:
            # From scratch the swarm may end several degrees off: a longer search with
            # bigger first steps; when tracking a short, fine one.
            boot = mode == "bootstrap"
            x, f, n = self._local_search(x, f, bounds, self.s.local_search * (4 if boot else 1),
                                         first_step=1.0 if boot else 0.25)
            log.append({"phase": "local", "iterations": n, "cost": f})
        if mode != "refine":
            limb = self._limb_cost(x)
        if mode == "track":
            x2, f2, limb2, log2 = self._recover(x, f, limb, bounds)
            if not log2:
                x2, f2, limb2, log2 = self._arm_check(x, f, limb, bounds)
            if log2:
                log += log2
                if f2 < f:
                    x, f, limb, mode = x2, f2, limb2, "recover"
        self.limb_hist.append(limb)
        self.cost_hist.append(f)
        self._medians = None
        self.prev, self.last = self.last, x.copy()
        joints = fk_kernel.joints_one(x, self.subject.lengths)
        iters = int(sum(p["iterations"] for p in log))
        return FrameFit(params=x, joints=joints, cost=float(f), iterations=iters,
                        seconds=time.perf_counter() - t0, mode=mode, phases=log,
                        limb_cost=limb)

    # -- pieces -----------------------------------------------------------------------
    def _bounds(self) -> Bounds:
        lo, hi = model.LO.copy(), model.HI.copy()
        m = self.s.root_margin
        lo[:3] = np.maximum(lo[:3], np.asarray(self._fd.lo, np.float64) - m)
        hi[:3] = np.minimum(hi[:3], np.asarray(self._fd.hi, np.float64) + m)
        if (lo[:3] > hi[:3]).any():  # not from a cloud's own box: let Bounds say so
            return Bounds(lo, hi, vmax_frac=self.s.pso.vmax_frac)
        return Bounds.checked(lo, hi, self.s.pso.vmax_frac)

    def _eval(self, x: np.ndarray, cs: object = None, thin: bool = False) -> np.ndarray:
        """Costs of poses ``x`` (P, 24) on this frame, or on its thinned points (the
        tracked swarm's, ``FitSettings.swarm_points``) when ``thin``."""
        if x.shape[0] == 0:
            return np.empty(0)
        self.evaluations += x.shape[0]
        cs = self.cost_settings if cs is None else cs
        fd = self._fd_thin if thin else self._fd
        with threads_for(x.shape[0], _n_points(fd)):
            if self._fast:
                return self._problem(cs, thin).evaluate(x)
            return np.asarray(self.cost.evaluate(x, self.subject, fd, cs), dtype=np.float64)

    def _problem(self, cs: object, thin: bool = False) -> Problem:
        """This frame's kernel arguments for cost settings ``cs`` (the engine's cost), on
        all its points or on the thinned ones."""
        fd = self._fd_thin if thin else self._fd
        prob = self._problems.get((cs, thin))
        if prob is None:
            prob = self._problems[(cs, thin)] = Problem(self.subject, fd, cs)
        elif prob.frame is not fd:
            prob = self._problems[(cs, thin)] = prob.on(fd)
        return prob

    def _phase_cost(self, phase: Phase, bootstrap: bool) -> object:
        """Cost settings for a phase: from scratch, limbs still at their canonical pose
        carry no model->data weight (engine.fitting.cost.phase_limb_weights), so an idle arm
        hanging in free space does not bend the trunk; otherwise the full cost."""
        cs = self.cost_settings
        if (bootstrap and self.s.phase_weights and 1 <= phase.number <= sk.N_PHASES
                and getattr(cs, "limb_weights", "n/a") is None
                and hasattr(self.cost, "phase_limb_weights")):
            return dataclasses.replace(cs, limb_weights=self.cost.phase_limb_weights(
                phase.number))
        return cs

    def _limb_cost(self, x: np.ndarray) -> np.ndarray:
        if self._fast:
            return self._problem(self.cost_settings).evaluate_limbs(x[None])[0]
        return np.asarray(self.cost.evaluate_limbs(
            x[None], self.subject, self._fd, self.cost_settings), np.float64)[0]

    def _hist_medians(self) -> tuple[np.ndarray, float]:
        """The recent frames' median limb costs (L,) and median cost, once per frame."""
        if self._medians is None:
            self._medians = (_median(self.limb_hist), float(_median(self.cost_hist)))
        return self._medians

    def _gbest(self, st: SwarmState) -> tuple[float, np.ndarray]:
        if st.n:
            i = int(np.argmin(st.pbest_f))
            f, pid, x = st.pbest_f[i], st.pid[i], st.pbest_x[i]
        else:
            f, pid, x = np.inf, self.s.particles, np.zeros(D)
        f, _, x = self.comm.global_best(f, pid, x, self.s.particles)
        return f, np.array(x, dtype=np.float64)

    def _yaw_prior(self) -> tuple[float | None, bool]:
        """(yaw facing the sensor, whether the sensor is known).

        Without known sensors, the cost's virtual viewpoint (engine.fitting.cost: the side the
        one-sided surface bulges towards) gives a guess, which may be the wrong side."""
        known = self.viewpoints is not None and len(self.viewpoints) > 0
        views = self.viewpoints if known else getattr(self._fd, "sensors", None)
        if views is None or len(views) == 0:
            return None, False
        d = np.asarray(views, np.float64).mean(axis=0) - np.asarray(self._fd.centroid,
                                                                    np.float64)
        if math.hypot(d[0], d[1]) < 1e-6:
            return None, False
        return yaw_facing(d), known

    def _bootstrap(self, bounds: Bounds, attempt0: int) -> tuple[np.ndarray, float, list]:
        prior, known = self._yaw_prior()
        c = np.asarray(self._fd.centroid, np.float64)
        starts = []
        for a in range(self.s.starts):
            b = Bounds(bounds.lo.copy(), bounds.hi.copy(), vmax_frac=self.s.pso.vmax_frac)
            centre = model.CANONICAL.copy()
            centre[:3] = np.clip([c[0], c[1], c[2] - 0.3], b.lo[:3], b.hi[:3])
            if known:
                # Faces the sensor: yaw kept within the window around the prior.
                yaw = prior + (0.0, 25.0, -25.0, 50.0, -50.0, 12.0, -12.0, 37.0)[a]
                b.lo[YAW] = max(model.LO[YAW], prior - self.s.yaw_window)
                b.hi[YAW] = min(model.HI[YAW], prior + self.s.yaw_window)
            else:
                # Unknown sensor: the guess, its back side, then the rest of the circle;
                # full yaw range, the cost picks (a one-sided cloud fits both ways).
                yaw = (0.0 if prior is None else prior) + \
                    (0.0, 180.0, 90.0, -90.0, 45.0, -135.0, 135.0, -45.0)[a]
                yaw = (yaw + 180.0) % 360.0 - 180.0
            b.vmax = self.s.pso.vmax_frac * (b.hi - b.lo)
            centre[YAW] = np.clip(yaw, b.lo[YAW], b.hi[YAW])
            starts.append((b, centre, attempt0 + a))
        runs = self._starts(starts)
        best_x, best_f, logs = None, np.inf, []
        for a, (x, f, log) in enumerate(runs):
            logs += [dict(p, start=a) for p in log]
            if f < best_f:
                best_x, best_f = x, f
        # The log keeps every start's phases: their iterations were all spent.
        return best_x, best_f, logs

    def _starts(self, starts: list[tuple[Bounds, np.ndarray, int]]) -> list[tuple]:
        """The bootstrap's independent starts, each (bounds, centre, stream attempt), run
        through every phase: [(best pose, its cost, phase log)] in the starts' order.

        One process's starts run side by side on its threads (the engine's cost kernels
        release the GIL), each on its own copy of the tracker with its own random streams, each kernel
        call on one thread; then their counters, traces and phase-end calls are taken in
        the starts' order, and the last start's swarm is the track's, as one after
        another.  So the numbers are those of the starts run in turn, which is how they
        run under MPI (every rank takes part in each start's collectives), on one thread,
        with a stand-in cost, or where numba's threading layer cannot be called from
        several threads at once.
        """
        workers = min(len(starts), threads_allowed())
        if workers < 2 or self.comm.size > 1 or not self._fast or not self._threads_safe():
            return [self._start_run(self, *start) for start in starts]
        for phase in self.phase_list:  # the phases' kernel arguments, built once
            self._problem(self._phase_cost(phase, True))
        views = [self._view() for _ in starts]

        def run(view: Tracker, start: tuple) -> tuple:
            numba.set_num_threads(1)  # this thread's own setting
            return self._start_run(view, *start)

        with ThreadPoolExecutor(workers, thread_name_prefix="hpso-start") as pool:
            runs = list(pool.map(run, views, starts))
        for view in views:
            self.evaluations += view.evaluations
            self.swarm_iterations += view.swarm_iterations
            if self.trace is not None:
                self.trace += view.trace
            if self.on_phase_end is not None:
                for number, history in view.on_phase_end.calls:
                    self.on_phase_end(number, history)
            self.state = view.state
        return runs

    def _start_run(self, view: Tracker, b: Bounds, centre: np.ndarray,
                   attempt: int) -> tuple:
        """One start's phases on ``view`` (this tracker or a copy of it)."""
        view.streams.start(self._index, attempt)
        return view._run(b, self.phase_list, centre, bootstrap=True,
                         rule=self.s.bootstrap_stop, yaw_centre=centre[YAW])

    def _view(self) -> Tracker:
        """A copy sharing this frame's data but with its own random streams, counters,
        trace and phase-end record (one bootstrap start in a thread of its own)."""
        view = copy.copy(self)
        view.streams = ParticleStreams(self.s.seed, self.pid, D)
        view.evaluations = view.swarm_iterations = 0
        view.trace = None if self.trace is None else []
        view.on_phase_end = None if self.on_phase_end is None else _Calls()
        return view

    def _threads_safe(self) -> bool:
        """Whether numba's threading layer takes parallel kernels called from several
        threads at once (tbb and omp do; workqueue ends the process).  The layer starts
        with the first parallel call: before it, one pose is scored to start it."""
        try:
            layer = numba.threading_layer()
        except ValueError:
            self._eval(model.CANONICAL[None])
            try:
                layer = numba.threading_layer()
            except ValueError:  # a stand-in cost with no parallel kernel
                return False
        return layer in ("tbb", "omp")

    def _track(self, bounds: Bounds) -> tuple[np.ndarray, float, list]:
        self.streams.start(self._index, 0)
        phase_list = self._flat_phases if self.s.track_flat else self.phase_list
        rule = self.s.track_flat_stop if self.s.track_flat else self.s.track_stop
        return self._run(bounds, phase_list, self.last, bootstrap=False, rule=rule)

    def _gated(self, bounds: Bounds) -> tuple:
        """The refined prediction if it passes the gate (FitSettings.track_gate), else
        (None, ...): (pose, cost, log, limb costs)."""
        pred = self.last if self.prev is None else self.last + (self.last - self.prev)
        pred = np.clip(pred, bounds.lo, bounds.hi)
        f0 = float(self._eval(pred[None])[0])
        res = refine(pred, f0, bounds.lo, bounds.hi, np.ones(D, bool), self.subject,
                     self._fd, self.cost_settings, self.s.gate_refine,
                     method=self.s.refine_method,
                     evaluate=None if self._fast else self.cost.evaluate, trunk_first=False,
                     problem=self._problem(self.cost_settings) if self._fast else None)
        self.evaluations += res.evaluations
        limb = self._limb_cost(res.x)
        g = self.s.track_gate
        limb_med, med = self._hist_medians()
        floor = self.s.lost_floor * med
        ok = res.f <= g * med and bool((limb <= g * limb_med + floor).all())
        if not ok:
            return None, None, None, None
        log = [{"phase": 0, "iterations": 0, "cost": res.f, "lm": res.iterations}]
        return res.x, res.f, log, limb

    def _init_positions(self, centre: np.ndarray, phase: Phase, bounds: Bounds,
                        bootstrap: bool, first: bool) -> np.ndarray:
        """Particle positions (P_local, D) at the start of a phase."""
        u = self.streams.uniform()
        z = self.streams.normal()
        x = np.tile(centre, (self.pid.size, 1))
        act = phase.active
        if bootstrap:
            # New dofs: the exploring part of the swarm uniform over the range, the rest
            # around the centre (canonical pose / sensor-facing yaw); dofs of earlier
            # phases jitter around their estimate so they can still be corrected.
            new = phase.new
            span = bounds.hi - bounds.lo
            uni = bounds.lo + u * span
            near = centre + SPREAD * z
            x[:, new] = np.where(self.is_warm[:, None], near, uni)[:, new]
            old = act & ~new
            x[:, old] += (0.3 * SPREAD * z)[:, old]
        else:
            step = self._scale * SPREAD * z
            if act.all():  # a flat phase: the same numbers without the masks
                x += step
            else:
                x[:, act] += step[:, act]
            if first and self.prev is not None:
                x[self._row[1]] = self.last + (self.last - self.prev)
            if first and self.s.collar_swap > 0 and \
                    self.s.particles >= 2 + len(SWAPS) + SWAP_FREE:
                # The collar and the shoulder turn the upper arm about nearly one axis;
                # these particles try the centre with a share moved between them.
                swap = self.s.collar_swap
                for k, ((c, sh), sign) in enumerate(SWAPS):
                    if act[c] and act[sh]:
                        for r in self._row[2 + k]:
                            x[r] = centre
                            x[r, c] += sign * swap
                            x[r, sh] -= sign * swap
        x[self._row[0]] = centre  # elitism: the phase never starts worse than its centre
        return np.clip(x, bounds.lo, bounds.hi)

    def _run(self, bounds: Bounds, phase_list: list[Phase], centre: np.ndarray,
             bootstrap: bool, rule: StopRule, yaw_centre: float | None = None,
             ) -> tuple[np.ndarray, float, list]:
        """The given phases in order from ``centre``: (best pose, its cost, phase log)."""
        centre = np.clip(centre, bounds.lo, bounds.hi)
        log = []
        best_x, best_f = centre, np.inf
        for k, phase in enumerate(phase_list):
            x = self._init_positions(best_x if k else centre, phase, bounds, bootstrap,
                                     first=(k == 0))
            st = SwarmState.create(x, self.pid)
            cs = self._phase_cost(phase, bootstrap)
            thin = not bootstrap and self._fd_thin is not self._fd
            st.f = self._eval(st.x, cs, thin)
            st.pbest_f = st.f.copy()
            if k == 0 and not bootstrap and self.state is not None \
                    and self.state.pbest_x.shape == st.x.shape:
                # Last frame's personal bests, re-evaluated on this frame, where better.
                old = np.clip(self.state.pbest_x, bounds.lo, bounds.hi)
                old_f = self._eval(old, cs, thin)
                keep = old_f < st.pbest_f
                st.pbest_x[keep] = old[keep]
                st.pbest_f[keep] = old_f[keep]
            best_f, best_x = self._gbest(st)
            mon = PhaseMonitor(rule)
            while True:
                if self.s.topology == "ring":
                    allx = self.comm.allgather_rows(st.pbest_x)
                    allf = self.comm.allgather_rows(st.pbest_f)
                    nbest = ring_best(allx, allf)[self.start:self.stop]
                else:
                    nbest = best_x
                r1, r2 = self.streams.pso()
                update(st, nbest, r1, r2, phase.active, bounds, self.s.pso,
                       progress=mon.iterations / rule.cap)
                st.f = self._eval(st.x, cs, thin)
                update_bests(st)
                best_f, best_x = self._gbest(st)
                self.swarm_iterations += 1
                if self.trace is not None:
                    self.trace.append((phase.number, best_f, best_x.copy()))
                if self.comm.decide(mon.record(best_f)):
                    break
            if self.on_phase_end is not None:
                self.on_phase_end(phase.number, list(mon.history))
            if thin:  # the frame's cost from here on: on all its points
                best_f = float(self._eval(best_x[None], cs)[0])
            entry = {"phase": phase.number, "iterations": mon.iterations,
                     "cost": float(best_f)}
            n_ref = self.s.refine_bootstrap if bootstrap else self.s.refine
            if n_ref > 0:
                # The same global best on every rank, no randomness: the same result.  The
                # root-first stage only from scratch (a tracked frame starts close).
                res = refine(best_x, best_f, bounds.lo, bounds.hi, phase.active, self.subject,
                             self._fd, cs, n_ref, method=self.s.refine_method,
                             evaluate=None if self._fast else self.cost.evaluate,
                             trunk_first=bootstrap,
                             problem=self._problem(cs) if self._fast else None,
                             chord=self.s.refine_chord and not bootstrap)
                self.evaluations += res.evaluations
                best_x, best_f = res.x, res.f
                entry.update(lm=res.iterations, cost=float(best_f))
            log.append(entry)
        self.state = st
        return best_x, float(best_f), log

    def _local_search(self, x: np.ndarray, f: float, bounds: Bounds, iters: int,
                      first_step: float = 0.25) -> tuple[np.ndarray, float, int]:
        """Batched compass search: try +-step on every dof at once, halve on failure.

        Every rank evaluates the same 48 candidates (no split), so the result is the
        same on any number of ranks.
        """
        step = first_step * SPREAD
        eye = np.eye(D)
        for _ in range(iters):
            cand = np.concatenate([x + eye * step, x - eye * step])
            cand = np.clip(cand, bounds.lo, bounds.hi)
            self.evaluations += cand.shape[0]
            fc = np.asarray(self.cost.evaluate(cand, self.subject, self._fd,
                                               self.cost_settings), np.float64)
            i = int(np.argmin(fc))
            if fc[i] < f:
                x, f = cand[i].copy(), float(fc[i])
            else:
                step = step * 0.5
        return x, f, iters

    def _recover(self, x: np.ndarray, f: float, limb: np.ndarray,
                 bounds: Bounds) -> tuple[np.ndarray, float, np.ndarray, list]:
        """Re-explore lost limbs (or re-bootstrap a lost trunk); empty log if none."""
        if len(self.limb_hist) < 3:
            return x, f, limb, []
        med, med_total = self._hist_medians()
        floor = self.s.lost_floor * med_total
        lost = limb > self.s.lost_factor * med + floor
        log: list[dict] = []
        # A lost limb's dofs are re-explored first (cheap).  Points a lost arm leaves
        # unexplained go to whatever limb is nearest, often the trunk, so a trunk far
        # above its level re-explores both arms and the neck.
        groups: list[np.ndarray] = []
        for j in np.flatnonzero(lost):
            g_j = LIMB_GROUP[sk.LIMBS[j]]
            for g in (_ARM["l"], _ARM["r"], _NECK) if g_j is None else (g_j,):
                if not any(np.array_equal(g, h) for h in groups):
                    groups.append(g)
        if groups:
            x, f, log = self._reexplore(x, f, bounds, groups, 8)
            limb = self._limb_cost(x)
        if f > self.s.lost_factor * med_total + floor:
            # Still far off: the trunk itself is lost; start from scratch.
            x2, f2, log2 = self._bootstrap(bounds, attempt0=16)
            log += [dict(p, recover="bootstrap") for p in log2]
            if f2 < f:
                x, f = x2, f2
                limb = self._limb_cost(x)
        return x, f, limb, log

    def _arm_grid(self, x: np.ndarray, g: np.ndarray, bounds: Bounds) -> np.ndarray:
        """``x`` with an arm's shoulder and elbow set to the best pose of a coarse grid over
        their limits where that beats ``x`` itself; else ``x`` (also for a group that is no
        arm).

        A small swarm spread over an arm's range rarely lands near an arm raised far from
        where the pose holds it (beyond the cost's truncation every pose of the arm costs
        the same), so the re-exploration starts from the grid's best instead.  The grid is
        scored on the tracked swarm's thinned points, ``x`` among it; every rank scores the
        whole grid, so every rank takes the same centre.
        """
        if self.s.arm_grid <= 1 or not any(np.array_equal(g, a) for a in _ARM.values()):
            return x
        dofs = g[-4:]  # the shoulder's three dofs and the elbow (the collar kept)
        lo, hi = bounds.lo[dofs], bounds.hi[dofs]
        inset = 0.1 * (hi - lo)
        axes = [np.linspace(a, b, self.s.arm_grid) for a, b in zip(lo + inset, hi - inset)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dofs.size)
        poses = np.tile(x, (grid.shape[0] + 1, 1))
        poses[1:, dofs] = grid
        costs = self._eval(poses, thin=self._fd_thin is not self._fd)
        best = int(np.argmin(costs))
        return x if best == 0 else poses[best]

    def _arm_check(self, x: np.ndarray, f: float, limb: np.ndarray,
                   bounds: Bounds) -> tuple[np.ndarray, float, np.ndarray, list]:
        """An arm gone astray by less than ``_recover`` notices leaves its points to the
        trunk, whose cost then rises above ``arm_check`` times its recent median: each arm
        the arm grid beats is re-explored from the grid's best.  Empty log if none."""
        if self.s.arm_check <= 0 or len(self.limb_hist) < 3:
            return x, f, limb, []
        trunk = _TRUNK_LIMB
        if limb[trunk] <= self.s.arm_check * self._hist_medians()[0][trunk]:
            return x, f, limb, []
        log: list[dict] = []
        for k, g in enumerate((_ARM["l"], _ARM["r"])):
            centre = self._arm_grid(x, g, bounds)
            if centre is x:
                continue  # the grid beats nothing: this arm is where the data is
            x, f, log2 = self._reexplore_group(x, f, bounds, g, 40 + k, centre)
            log += log2
        return x, f, self._limb_cost(x) if log else limb, log

    def _reexplore(self, x: np.ndarray, f: float, bounds: Bounds, groups: list[np.ndarray],
                   attempt0: int) -> tuple[np.ndarray, float, list]:
        """One phase per dof group, those dofs spread over their whole range; keep gains.

        An arm's six dofs alone are a small search the swarm solves reliably, where the
        10-dof shoulder phase (both arms at once) can settle on a twisted local minimum.
        """
        log: list[dict] = []
        for k, g in enumerate(groups):
            x, f, log2 = self._reexplore_group(x, f, bounds, g, attempt0 + k,
                                               self._arm_grid(x, g, bounds))
            log += log2
        return x, f, log

    def _reexplore_group(self, x: np.ndarray, f: float, bounds: Bounds, g: np.ndarray,
                         attempt: int, centre: np.ndarray) -> tuple[np.ndarray, float, list]:
        """One re-exploration phase of dof group ``g`` from ``centre``; ``x`` unless it
        gains."""
        active = np.zeros(D, dtype=bool)
        active[g] = True
        phase = Phase(-1, "re-explore", active, active.copy())
        self.streams.start(self._index, attempt)
        x2, f2, log = self._run(bounds, [phase], centre, bootstrap=True,
                                rule=self.s.bootstrap_stop)
        log = [dict(p, recover=GROUP_NAME[sk.DOF_NAMES[g[0]]]) for p in log]
        return (x2, f2, log) if f2 < f else (x, f, log)
