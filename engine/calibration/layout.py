"""The joint fit's variable layout and the body constants it uses.

x = [log lengths (L), log radii (L), log global scale, log hand length, log hand radius,
K poses (D each, metres and radians)]; the first ``N_SHAPE`` are the shape variables.
The hands are nuisance segments (the model has none, real clouds do).
"""

from __future__ import annotations

import math

import numpy as np

from .. import skeleton as sk
from ..fitting import model

L = model.N_LIMB
D = model.N_DOF
N_SHAPE = 2 * L + 3
HAND_LEN, HAND_RAD = 2 * L + 1, 2 * L + 2
FOREARMS = (sk.LIMBS.index("l_wrist"), sk.LIMBS.index("r_wrist"))
HAND_RATIO = 0.74   # hand / forearm length (Winter: 0.108 H / 0.146 H)
HAND_RADIUS = 0.03  # a flat hand's covering radius at scale 1 (m)
N_SEG = L + 2       # limbs + hands in the residuals
SEGMENTS = tuple(sk.LIMBS) + ("l_hand", "r_hand")
# Upper bound of each length, as a factor of 2x the default: the head's is 1.35x (skull
# base to vertex is ~0.13 of stature), since a head with no child grows into a raised arm.
HI_FACTOR = np.array([1.35 / 2.0 if n == "head" else 1.0 for n in sk.LIMBS])
COLLAR_DOFS = np.array([sk.dof_index(n) for n in ("l_collar_rx", "l_collar_rz",
                                                  "r_collar_rx", "r_collar_rz")])
COLUMN = [sk.LIMBS.index(n) for n in ("clavicle", "neck_top", "head")]
COLLAR_CANON = np.deg2rad(model.CANONICAL[COLLAR_DOFS])
PAIRS = tuple((sk.LIMBS.index(f"l_{n}"), sk.LIMBS.index(f"r_{n}"))
              for n in ("shoulder", "elbow", "wrist"))
DEF_LEN = np.array([sk.DEFAULT_LENGTHS[n] for n in sk.LIMBS])
DEF_RAD = np.array([sk.DEFAULT_RADII[n] for n in sk.LIMBS])
ELBOWS = {"l": sk.dof_index("l_elbow_rx"), "r": sk.dof_index("r_elbow_rx")}
# Dofs that describe a pose for frame choice (not where or which way the subject stands).
POSE_FEATURES = np.array([i for i, d in enumerate(sk.DOFS)
                          if d["kind"] == "r" and d["name"] != "root_ry"])
GOLDEN = math.pi * (3.0 - math.sqrt(5.0))
