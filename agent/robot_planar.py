"""One planar robot's estimator (SE(2), real data such as UTIAS MR.CLAM), with a sliding
window.

It mirrors :class:`agent.robot.Robot` in the plane, with the same keys
(:mod:`agent.gbp.keys`). Variables it owns: ``T_WB[t]`` in SE(2) (base poses), ``T_BS`` in
SE(2) (sensor extrinsic) and ``t_BM`` in R^2 (marker position on the body) when
calibrating, ``T_WS[t]`` at steps where it observes anything (a peer or a landmark),
``t_WM[t]`` at steps where a peer observes it.

Factors it owns: the start-pose and factory-calibration priors, odometry (relative SE(2)
motion between consecutive samples, from the velocity commands), the calibration factors
``T_WS[t] = T_WB[t] T_BS`` and ``t_WM[t] = T_WB[t] t_BM``, one 2-D range-bearing factor
(R x SO(2)) per observed peer, whose second slot is that peer's ``t_WM[t]`` (the only
variable that crosses robots), and one per observed landmark.

Landmarks are known constants (``LANDMARK_RB_2D``, the landmark's world position a
constant of the factor), not variables: the paper localises the robots and calibrates
their sensors, it does not map; and MR.CLAM's landmark positions come from the Vicon
survey with standard deviations of a millimetre or less (``Landmark_Groundtruth.dat``),
two orders of magnitude below the 0.08 m range noise, so treating them as exact changes
nothing measurable while keeping the graph of each robot local.

Extrinsics on MR.CLAM: the camera is aligned with the body frame (dataset README), so the
true ``T_BS`` is the identity, and the barcode marker is a cylinder centred on the robot,
so the true ``t_BM`` is taken as zero (ranges and bearings are logged from the body
centre to the subject's centre). The factory calibration a robot is given may carry
artificial noise (the paper's uncalibrated setting); its prior sigmas say how much.

Sliding window (``window = W``, paper: 30 timesteps): after step ``t``'s measurements are
added, the variables of timestep ``t - W`` (``T_WB``, and ``T_WS``/``t_WM`` where they
exist) are marginalised. With ``window_prior="joint"`` (the default) the robot eliminates
them from its own factors into one dense prior on ``T_WB[t-W+1]``, ``T_BS`` and ``t_BM``
(:mod:`agent.gbp.local_marginal`), which keeps what the past says about the heading and
the sensor's rotation together; with ``"messages"`` the messages they sent into the window
become constant priors on each of those variables alone
(:meth:`agent.gbp.graph.FactorGraph.marginalise`). On MR.CLAM the joint prior puts the
sensor extrinsics where the centralised MAP does and the constant messages do not
(``experiments/results/table2.md``). Robots sharing one graph (in process) slide together
(:func:`slide_together`, ``defer_slide=True``): a robot's joint prior reads messages on its
peers' factors, which its peers' sliding removes.

The estimate of each ``T_WB[k]`` is taken when it leaves the window (its last value, after
the iterations of step ``k + W - 1``) and never changes afterwards; poses still in the
window report their current estimate. ``W >= 2`` so that a factor across the window's edge
has sent its message at least once before it is marginalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent import factors as F
from agent.factors.marginal_prior import marginal_prior_key
from agent.gbp import keys as K
from agent.gbp.graph import FactorGraph, IterStats, MarginaliseStats
from agent.gbp.local_marginal import LocalMarginal, add_marginal_prior, local_marginal
from agent.gbp.settings import GBPSettings
from agent.gbp.spaces import R2, SE2
from agent.robot import Obs, StartInfo, info

WINDOW_PRIORS = ("messages", "joint")
"""What a timestep leaving the window leaves behind: ``messages``, each factor's last
message to a staying variable as a constant prior on it (:meth:`FactorGraph.marginalise`);
``joint``, one dense prior on the robot's blanket from eliminating the timestep from the
robot's own factors (:mod:`agent.gbp.local_marginal`)."""


@dataclass(frozen=True)
class LandmarkObs:
    """Range-bearing ``z`` (r, bearing) of landmark ``landmark`` at known position ``xy``."""

    landmark: int
    xy: np.ndarray
    z: np.ndarray
    sigma: np.ndarray


class PlanarRobot:
    def __init__(
        self,
        rid: int,
        start: StartInfo,
        settings: GBPSettings,
        graph: FactorGraph | None = None,
        window: int | None = None,
        window_prior: str = "joint",
        defer_slide: bool = False,
    ) -> None:
        if window is not None and window < 2:
            raise ValueError(f"window must be >= 2 timesteps (or None: no window), got {window}")
        if window_prior not in WINDOW_PRIORS:
            raise ValueError(f"window_prior must be one of {WINDOW_PRIORS}, got {window_prior!r}")
        self.id = rid
        self.s = settings
        self.window = window
        self.window_prior = window_prior
        # robots sharing one graph slide together (:func:`slide_together`): a robot's
        # joint prior reads its peers' messages on factors that its peers' sliding removes
        self.defer_slide = defer_slide
        self.graph = graph if graph is not None else FactorGraph(settings)
        self.start = start
        self.t = 0
        self._exits: dict[int, np.ndarray] = {}  # T_WB[k] when it left the window
        self.last_marginalise: MarginaliseStats | None = None
        g = self.graph
        k0 = K.var_key(K.V_T_WB, rid, 0)
        g.add_variable(SE2, k0, start.start_pose)
        g.add_factor(
            F.POSE_PRIOR_2D,
            K.factor_key(K.F_PRIOR_POSE, rid),
            [k0],
            info(start.start_sigma),
            Z=start.start_pose,
        )
        self.k_bs = K.var_key(K.V_T_BS, rid)
        self.k_bm = K.var_key(K.V_T_BM, rid)
        if settings.calib:
            g.add_variable(SE2, self.k_bs, start.sensor_calib)
            g.add_variable(R2, self.k_bm, start.marker_calib)
            g.add_factor(
                F.SENSOR_PRIOR_2D,
                K.factor_key(K.F_PRIOR_SENSOR, rid),
                [self.k_bs],
                info(start.sensor_sigma),
                Z=start.sensor_calib,
            )
            g.add_factor(
                F.MARKER_PRIOR_2D,
                K.factor_key(K.F_PRIOR_MARKER, rid),
                [self.k_bm],
                info(start.marker_sigma),
                z=start.marker_calib,
            )
        self.L_calib3 = info(np.full(3, settings.calib_sigma))
        self.L_calib2 = info(np.full(2, settings.calib_sigma))

    # ---------------------------------------------------------------- estimates
    def T_BS(self) -> np.ndarray:
        if self.s.calib:
            return self.graph.point(SE2, self.k_bs)
        return self.start.sensor_calib.copy()

    def t_BM(self) -> np.ndarray:
        if self.s.calib:
            return self.graph.point(R2, self.k_bm)
        return self.start.marker_calib.copy()

    def T_WB(self) -> np.ndarray:
        """(t+1, 3, 3): each pose's estimate when it left the window, else its current one."""
        out = []
        for k in range(self.t + 1):
            e = self._exits.get(k)
            out.append(
                e if e is not None else self.graph.point(SE2, K.var_key(K.V_T_WB, self.id, k))
            )
        return np.stack(out)

    # ---------------------------------------------------------------- sensing
    def sense(
        self,
        step: int,
        odometry: tuple[np.ndarray, np.ndarray] | None,
        observations: list[Obs],
        observed_by: list[int],
        landmarks: list[LandmarkObs] = (),
    ) -> None:
        """Grow the graph with one step's measurements (odometry ``(Z (3, 3), sigma (3,))``),
        then slide the window."""
        g, rid, t = self.graph, self.id, step
        if t != self.t + 1:
            raise ValueError(f"robot {rid}: step {t} after step {self.t}")
        if odometry is None:
            raise ValueError(f"robot {rid}: step {t} has no odometry")
        k_prev, k_wb = K.var_key(K.V_T_WB, rid, t - 1), K.var_key(K.V_T_WB, rid, t)
        Z, sig = odometry
        X = g.point(SE2, k_prev) @ Z
        g.add_variable(SE2, k_wb, X)
        g.add_factor(
            F.ODOMETRY_2D, K.factor_key(K.F_ODOMETRY, rid, t), [k_prev, k_wb], info(sig), Z=Z
        )
        self.t = t
        if observations or landmarks:
            k_ws = K.var_key(K.V_T_WS, rid, t)
            g.add_variable(SE2, k_ws, X @ self.T_BS())
            fk = K.factor_key(K.F_SENSOR_CALIB, rid, t)
            if self.s.calib:
                g.add_factor(F.SENSOR_CALIB_2D, fk, [k_ws, k_wb, self.k_bs], self.L_calib3)
            else:
                g.add_factor(
                    F.SENSOR_CALIB_FIXED_2D, fk, [k_ws, k_wb], self.L_calib3, T_BS=self.T_BS()
                )
            for o in sorted(observations, key=lambda o: o.target):
                g.add_factor(
                    F.RANGE_BEARING_2D,
                    K.factor_key(K.F_RANGE_BEARING, rid, t, o.target),
                    [k_ws, K.var_key(K.V_T_WM, o.target, t)],
                    info(o.sigma),
                    z=o.z,
                )
            for lm in sorted(landmarks, key=lambda o: o.landmark):
                g.add_factor(
                    F.LANDMARK_RB_2D,
                    K.factor_key(K.F_LANDMARK, rid, t, lm.landmark),
                    [k_ws],
                    info(lm.sigma),
                    z=lm.z,
                    m=lm.xy,
                )
        if observed_by:
            k_wm = K.var_key(K.V_T_WM, rid, t)
            t_bm = self.t_BM()
            g.add_variable(R2, k_wm, X[:2, :2] @ t_bm + X[:2, 2])
            fk = K.factor_key(K.F_MARKER_CALIB, rid, t)
            if self.s.calib:
                g.add_factor(F.MARKER_CALIB_2D, fk, [k_wm, k_wb, self.k_bm], self.L_calib2)
            else:
                g.add_factor(F.MARKER_CALIB_FIXED_2D, fk, [k_wm, k_wb], self.L_calib2, t_BM=t_bm)
            for a in sorted(observed_by):
                ek = K.edge_key(K.factor_key(K.F_RANGE_BEARING, a, t, rid), 1)
                g.add_remote_factor_edge(R2, ek, k_wm)
        k = self.slide_due()
        if k is not None and not self.defer_slide:
            self.slide(k)

    def slide_due(self) -> int | None:
        """The timestep that leaves the window after this step's measurements, if any."""
        if self.window is not None and self.t - self.window >= 0:
            return self.t - self.window
        return None

    def leaving_keys(self, k: int) -> list[int]:
        """This robot's variables of timestep ``k`` that are in the graph."""
        g, rid = self.graph, self.id
        out = [K.var_key(K.V_T_WB, rid, k)]
        if g.has_variable(SE2, K.var_key(K.V_T_WS, rid, k)):
            out.append(K.var_key(K.V_T_WS, rid, k))
        if g.has_variable(R2, K.var_key(K.V_T_WM, rid, k)):
            out.append(K.var_key(K.V_T_WM, rid, k))
        return out

    def slide(self, k: int) -> MarginaliseStats:
        """Record ``T_WB[k]``'s estimate and marginalise timestep ``k``."""
        joint = self.summarise(k)
        self._exits[k] = self.graph.point(SE2, K.var_key(K.V_T_WB, self.id, k))
        ms = self.graph.marginalise(self.leaving_keys(k), keep_messages=joint is None)
        self.last_marginalise = self.keep_prior(k, joint, ms)
        return self.last_marginalise

    def summarise(self, k: int) -> LocalMarginal | None:
        """The joint prior timestep ``k`` leaves (``window_prior="joint"``), else None."""
        if self.window_prior != "joint":
            return None
        return local_marginal(self.graph, self.id, self.leaving_keys(k))

    def keep_prior(self, k: int, m: LocalMarginal | None, ms: MarginaliseStats) -> MarginaliseStats:
        """Add the joint prior ``m`` left by timestep ``k`` (None: nothing to add)."""
        if m is None:
            return ms
        add_marginal_prior(self.graph, marginal_prior_key(self.id, k + 1), m)
        ms.priors_new += 1
        return ms

    def iterate(self, step: int, iteration: int) -> IterStats:
        """One GBP iteration on this robot's own graph (agent process)."""
        return self.graph.iterate(step, iteration)


def slide_together(robots: list[PlanarRobot], k: int) -> MarginaliseStats:
    """Slide robots that share one graph: every robot's prior is summarised before any
    timestep is removed, so each reads the same messages as in its own agent process."""
    graph = robots[0].graph
    joint = [r.summarise(k) for r in robots]
    for r in robots:
        r._exits[k] = graph.point(SE2, K.var_key(K.V_T_WB, r.id, k))
    leaving = [key for r in robots for key in r.leaving_keys(k)]
    ms = graph.marginalise(leaving, keep_messages=all(m is None for m in joint))
    for r, m in zip(robots, joint, strict=True):
        r.last_marginalise = r.keep_prior(k, m, ms)
    return ms
