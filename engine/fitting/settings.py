"""The fit's settings and results: ``FitSettings`` (every knob, written into the output
header), built from command-line style option values by ``from_options``; ``FrameFit`` and
``FrameSkip``, what ``Tracker.fit`` returns for one frame.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .hierarchy import StopRule
from .swarm import PSOParams


class OptionError(ValueError):
    """A bad option value; the message names the option (``--particles must be ...``)."""


@dataclass(frozen=True)
class FitSettings:
    """Every knob of the fit (written into the output header)."""

    # 20 particles and two refinement iterations: as accurate as 100 particles of pure
    # swarm and ~6x fewer evaluations per tracked frame (docs/benchmarks.md).
    particles: int = 20
    seed: int = 0
    topology: str = "global"
    flat: bool = False  # all 24 dofs at once, bootstrap and tracking (the comparison mode)
    # hierarchical bootstrap, then one 24-dof phase per tracked frame (False: the paper's
    # phases on every frame)
    track_flat: bool = True
    pso: PSOParams = field(default_factory=PSOParams)
    bootstrap_stop: StopRule = field(
        default_factory=lambda: StopRule(window=10, rel_slope=1e-3, min_iter=10, cap=40))
    track_stop: StopRule = field(  # per phase of a hierarchical tracked frame
        default_factory=lambda: StopRule(window=3, rel_slope=2e-4, min_iter=4, cap=6))
    # The one 24-dof phase of a flat tracked frame: with the refinement after it, min 4 /
    # cap 8 is as accurate as the pure swarm's min 8 / cap 16 (docs/method.md).
    track_flat_stop: StopRule = field(
        default_factory=lambda: StopRule(window=3, rel_slope=2e-4, min_iter=4, cap=8))
    starts: int = 3
    warm_fraction: float = 0.6
    track_spread: float = 0.4
    explore_scale: float = 3.0
    # Off by default: on clouds from real mocap it lowers the cost but raises the joint
    # error (bench/bench_fit.py).
    local_search: int = 0
    # Levenberg-Marquardt iterations on the swarm's best (engine.fitting.refine): after the
    # phase of a tracked frame, and after each bootstrap (or re-explore) phase; 0: pure swarm.
    refine: int = 2
    refine_bootstrap: int = 4
    # A tracked frame's later refinement iterations reuse its first Jacobian (the chord
    # method): a Jacobian fewer per frame, but 1 mm worse over the report's takes.
    refine_chord: bool = False
    refine_method: str = "lm"  # or "scipy" (scipy.optimize.least_squares, for comparison)
    # A tracked frame first refines the constant-velocity prediction (``gate_refine``
    # iterations) and keeps it, with no swarm, when its cost is at most ``track_gate``
    # times the median of the recent frames' costs and no limb is above its own recent
    # median by that factor; otherwise the swarm runs as usual.  0: the swarm every frame.
    track_gate: float = 0.0
    gate_refine: int = 3
    # Degrees a tracked frame's swap particles move between an arm's collar and shoulder
    # x turns (engine.fitting.tracker.SWAPS); 0: none.
    collar_swap: float = 15.0
    arm_refine: bool = True
    # Values per dof of the coarse grid over an arm's shoulder and elbow that an arm's
    # re-exploration starts from when the grid beats the pose (engine.fitting.tracker
    # ``_arm_grid``); 0 or 1: no grid.
    arm_grid: int = 5
    # A tracked frame whose trunk cost is above this times its recent median (the points of
    # an arm gone astray are nearest the trunk) has each arm tried against the arm grid and
    # re-explored where the grid beats it (engine.fitting.tracker ``_arm_check``); 0: never.
    arm_check: float = 1.3
    phase_weights: bool = True  # bootstrap phases weigh only fitted limbs' model->data term
    min_points: int = 30
    max_points: int = 1500
    # The swarm of a tracked frame scores at most this many of the frame's points (every
    # k-th, FrameData.thinned); its refinement, the lost-limb checks and the frame's cost
    # use them all.  0: all points.
    swarm_points: int = 200
    lost_factor: float = 3.0
    lost_floor: float = 0.1
    lost_window: int = 10
    root_margin: float = 0.35
    yaw_window: float = 75.0
    viewpoint: tuple[float, float, float] | None = None
    cost: object = None  # engine.fitting.cost.CostSettings; None = its defaults

    def __post_init__(self) -> None:
        if self.particles < 2:
            raise ValueError("need at least 2 particles")
        if self.topology not in ("global", "ring"):
            raise ValueError(f"topology must be 'global' or 'ring', not {self.topology!r}")
        if self.starts < 1 or self.starts > 8:
            raise ValueError("starts must be 1..8")
        if not 0.0 <= self.warm_fraction <= 1.0:
            raise ValueError("warm_fraction must be in [0, 1]")
        if not (self.track_gate == 0 or self.track_gate >= 1):
            raise ValueError(f"track_gate must be 0 (off) or >= 1; got {self.track_gate!r}")
        if self.gate_refine < 1:
            raise ValueError("gate_refine must be >= 1")
        if not (math.isfinite(self.collar_swap) and self.collar_swap >= 0):
            raise ValueError(f"collar_swap must be >= 0 degrees; got {self.collar_swap!r}")
        if self.swarm_points < 0:
            raise ValueError("swarm_points must be >= 0 (0: all points)")
        if not (math.isfinite(self.arm_check) and (self.arm_check == 0 or self.arm_check >= 1)):
            raise ValueError(f"arm_check must be 0 (off) or >= 1; got {self.arm_check}")
        if not 0 <= self.arm_grid <= 12:
            raise ValueError(f"arm_grid must be 0..12 values per dof; got {self.arm_grid}")
        if self.refine < 0 or self.refine_bootstrap < 0:
            raise ValueError("refine iterations must be >= 0")
        if self.refine_method not in ("lm", "scipy"):
            raise ValueError(f"refine_method must be 'lm' or 'scipy', not {self.refine_method!r}")

    def to_json(self) -> dict:
        """Plain JSON-able settings (the cost's own settings included)."""
        out = asdict(self)
        out["cost"] = asdict(self.cost) if _is_dc(self.cost) else None
        if self.viewpoint is not None:
            out["viewpoint"] = list(self.viewpoint)
        return out


def _is_dc(obj: object) -> bool:
    return hasattr(obj, "__dataclass_fields__")


@dataclass
class FrameFit:
    """One fitted frame (what the ``frame`` record carries)."""

    params: np.ndarray  # (24,)
    joints: np.ndarray  # (10, 3)
    cost: float
    iterations: int
    seconds: float
    mode: str
    phases: list[dict]
    limb_cost: np.ndarray  # (9,)


@dataclass
class FrameSkip:
    reason: str


def _at_least(name: str, value, lo: float) -> None:
    if value is not None and not (math.isfinite(value) and value >= lo):
        raise OptionError(f"{name} must be >= {lo:g}; got {value}")


# Upper bounds of the fit's counts: far beyond any useful setting (the defaults are 20
# particles, a few refinement iterations), short of a swarm that cannot be allocated or a
# frame that never ends.
MAX_PARTICLES = 100_000
MAX_ITERATIONS = 100_000  # --max-iter (a phase's cap)
MAX_STEPS = 1_000  # --refine, --local-search


def _at_most(name: str, value, hi: int) -> None:
    if value is not None and value > hi:
        raise OptionError(f"{name} must be at most {hi}; got {value}")


def from_options(*, particles: int = FitSettings.particles, seed: int = 0,
                 cost: str = "cylinder",
                 flat: bool = False, track_hierarchical: bool = False,
                 topology: str = "global", pso: str = "constriction",
                 max_iter: int | None = None, starts: int = FitSettings.starts,
                 local_search: int = FitSettings.local_search,
                 max_points: int = FitSettings.max_points,
                 swarm_points: int = FitSettings.swarm_points,
                 refine: int | None = None,
                 track_gate: float | None = None,
                 model_weight: float | None = None, tau: float | None = None,
                 viewpoint: tuple[float, float, float] | None = None,
                 ) -> tuple[FitSettings, dict]:
    """FitSettings for the fit command's option values (``OptionError`` on a bad one) and
    the cost's keyword arguments: ``with_cost`` joins them once the inputs are checked
    (engine.fitting.cost compiles its kernels on import).  ``refine`` None keeps the
    default refinement; N sets it after tracked and bootstrap phases alike."""
    _at_least("--particles", particles, 2)
    _at_least("--starts", starts, 1)
    _at_least("--max-points", max_points, 10)
    _at_least("--swarm-points", swarm_points, 0)
    _at_least("--local-search", local_search, 0)
    _at_least("--max-iter", max_iter, 2)
    _at_least("--refine", refine, 0)
    _at_most("--particles", particles, MAX_PARTICLES)
    _at_most("--max-iter", max_iter, MAX_ITERATIONS)
    _at_most("--refine", refine, MAX_STEPS)
    _at_most("--local-search", local_search, MAX_STEPS)
    if track_gate is not None and not (track_gate == 0 or (math.isfinite(track_gate)
                                                           and track_gate >= 1)):
        raise OptionError(f"--track-gate must be 0 (off) or a finite number >= 1; "
                          f"got {track_gate}")
    if not 0 <= seed < 2**64:
        raise OptionError(f"--seed must be 0..2**64-1; got {seed}")
    if starts > 8:
        raise OptionError(f"--starts must be at most 8; got {starts}")
    cost_kw: dict = {"kind": cost}
    if model_weight is not None:
        _at_least("--model-weight", model_weight, 0)
        cost_kw["model_weight"] = model_weight
    if tau is not None:
        if not (math.isfinite(tau) and tau > 0):
            raise OptionError(f"--tau must be > 0; got {tau}")
        cost_kw["tau"] = tau
    base = FitSettings()
    if refine is not None:  # the same iterations after tracked and bootstrap phases
        base = dataclasses.replace(base, refine=int(refine), refine_bootstrap=int(refine))
    boot, track, track_flat = base.bootstrap_stop, base.track_stop, base.track_flat_stop
    if max_iter is not None:
        def capped(rule: StopRule) -> StopRule:
            return StopRule(rule.window, rule.rel_slope, min(rule.min_iter, max_iter), max_iter)

        boot, track, track_flat = capped(boot), capped(track), capped(track_flat)
    return dataclasses.replace(
        base, particles=particles, seed=seed, topology=topology, flat=flat,
        track_flat=not track_hierarchical, pso=PSOParams(kind=pso),
        bootstrap_stop=boot, track_stop=track, track_flat_stop=track_flat, starts=starts,
        local_search=local_search, max_points=max_points, swarm_points=int(swarm_points),
        viewpoint=viewpoint,
        track_gate=base.track_gate if track_gate is None else float(track_gate),
    ), cost_kw


def with_cost(settings: FitSettings, cost_kw: dict) -> FitSettings:
    """``settings`` with ``engine.fitting.cost.CostSettings(**cost_kw)``."""
    from .cost import CostSettings  # imported late: it compiles the cost kernels

    return dataclasses.replace(settings, cost=CostSettings(**cost_kw))
