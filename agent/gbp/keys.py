"""Global identities of variables, factors and edges, and counter-based random decisions.

Every variable, factor and edge has an int64 key that every robot computes the same way,
so that a robot's own graph and the in-process graph of all robots agree on identities,
on the order of sums, and on every random dropout decision.

Key layout (bits): kind (4) | robot (16) | t (20) | aux (16) | slot (3) | spare.
"""

from __future__ import annotations

import numpy as np

# variable kinds
V_T_WB, V_T_BS, V_T_BM, V_T_WS, V_T_WM = 0, 1, 2, 3, 4
VAR_KIND_NAMES = {V_T_WB: "T_WB", V_T_BS: "T_BS", V_T_BM: "t_BM", V_T_WS: "T_WS", V_T_WM: "t_WM"}

# factor kinds (their order is the order of summation at a variable); an inter-robot
# observation has one kind whatever its measurement model, so that the observed robot knows
# the key of the edge into its marker from the observer's id alone
F_PRIOR_POSE, F_PRIOR_SENSOR, F_PRIOR_MARKER, F_ODOMETRY = 0, 1, 2, 3
F_SENSOR_CALIB, F_MARKER_CALIB, F_OBSERVATION, F_LANDMARK = 4, 5, 6, 7
F_WINDOW_PRIOR = 8


def var_key(kind: int, robot: int, t: int = 0) -> int:
    return ((kind << 16 | robot) << 20 | t) << 19


def factor_key(kind: int, robot: int, t: int = 0, aux: int = 0) -> int:
    return (((kind << 16 | robot) << 20 | t) << 16 | aux) << 3


def edge_key(fkey: int, slot: int) -> int:
    return fkey | slot


def factor_owner(fkey: int | np.ndarray) -> int | np.ndarray:
    return (fkey >> 39) & 0xFFFF


def var_owner(vkey: int | np.ndarray) -> int | np.ndarray:
    return (vkey >> 39) & 0xFFFF


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x ^ (x >> np.uint64(30))
        x = x * _M1
        x = x ^ (x >> np.uint64(27))
        x = x * _M2
        return x ^ (x >> np.uint64(31))


def uniform(*parts: int | np.ndarray) -> np.ndarray:
    """A uniform number in [0, 1) that is a pure function of the integer parts."""
    with np.errstate(over="ignore"):
        h = np.uint64(0x243F6A8885A308D3)
        for p in parts:
            h = _mix(np.asarray(h, dtype=np.uint64) ^ (np.asarray(p).astype(np.uint64) + _G))
    return (np.asarray(h) >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)
