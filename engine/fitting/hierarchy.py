"""The hierarchical schedule: which dofs each phase moves, and when a phase is done.

The paper (Robertson & Trucco 2006) fits the body top-down in five phases -- root
position, root orientation, trunk/neck/head, shoulders, elbows -- each phase's active set
a superset of the last (``skeleton.phase_dofs``).  A phase ends when the best error has
stopped falling: its first derivative over a window of iterations is below a threshold,
or at an iteration cap.  ``flat`` is the single-phase comparison: all 24 dofs at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import skeleton as sk


@dataclass(frozen=True)
class Phase:
    """One phase: its number (1-5, or 0 for flat), the dofs it moves, and those it adds."""

    number: int
    name: str
    active: np.ndarray  # (24,) bool
    new: np.ndarray  # (24,) bool: active here and not in the phase before


def phases(flat: bool = False) -> list[Phase]:
    """The paper's five phases in order, or one flat phase of all 24 dofs."""
    if flat:
        every = np.ones(sk.N_DOF, dtype=bool)
        return [Phase(0, "all dofs (flat)", every, every.copy())]
    out = []
    prev = np.zeros(sk.N_DOF, dtype=bool)
    for k in range(1, sk.N_PHASES + 1):
        active = np.zeros(sk.N_DOF, dtype=bool)
        active[list(sk.phase_dofs(k))] = True
        out.append(Phase(k, sk.PHASE_NAMES[k - 1], active, active & ~prev))
        prev = active
    return out


@dataclass(frozen=True)
class StopRule:
    """When a phase ends.

    After at least ``min_iter`` iterations, the phase ends when the best cost fell by less
    than ``rel_slope`` of itself per iteration, averaged over the last ``window``
    iterations: ``(f[t-window] - f[t]) / window <= rel_slope * f[t]``.  A relative slope
    makes the test independent of the cost's scale (points, units, robust norm).  It
    always ends at ``cap`` iterations.
    """

    window: int = 6
    rel_slope: float = 2e-3
    min_iter: int = 6
    cap: int = 60

    def __post_init__(self) -> None:
        if self.window < 1 or self.cap < 1 or self.min_iter < 0 or self.rel_slope < 0:
            raise ValueError("stop rule: window, cap >= 1; min_iter, rel_slope >= 0")


@dataclass
class PhaseMonitor:
    """The best-cost history of one phase and the stopping decision on it."""

    rule: StopRule
    history: list[float] = field(default_factory=list)

    def record(self, best: float) -> bool:
        """Add this iteration's best cost; True when the phase should end."""
        self.history.append(float(best))
        t = len(self.history)
        if t >= self.rule.cap:
            return True
        if t < max(self.rule.min_iter, self.rule.window + 1):
            return False
        drop = self.history[-1 - self.rule.window] - self.history[-1]
        return drop / self.rule.window <= self.rule.rel_slope * abs(self.history[-1])

    @property
    def iterations(self) -> int:
        return len(self.history)
