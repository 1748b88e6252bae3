"""One robot's estimator: its part of the factor graph, grown from what it senses.

The same class runs in an agent process (its own graph) and in process (a graph shared by
every robot); the engine (:mod:`agent.gbp.graph`) makes the arithmetic the same. A robot is
spatial (SE(3) poses, R^3 marker) or planar (SE(2), R^2) as its :class:`protocol.Prior` says,
with or without a sliding window (:mod:`agent.window`).

Variables it owns (keys in :mod:`agent.gbp.keys`): ``T_WB[t]`` (base poses), ``T_BS`` (sensor
extrinsic) and ``t_BM`` (marker position) when calibrating, ``T_WS[t]`` at steps where it
observes something, ``t_WM[t]`` at steps where a peer observes it. Factors it owns: the
start-pose and factory-calibration priors, odometry (eq. 9), the calibration factors
(eq. 10), one observation factor per observed peer (eq. 8 for range-bearing), whose second
slot is that peer's ``t_WM[t]`` (the only variable that crosses robots), and one per
observed landmark (a known point).
"""

from __future__ import annotations

import numpy as np

import protocol as P
from agent import factors
from agent import window as W
from agent.gbp import keys as K
from agent.gbp.factor import information
from agent.gbp.graph import FactorGraph, IterStats
from agent.gbp.settings import GBPSettings
from agent.lie import SE2, SE3, LieGroup
from agent.window import MarginaliseStats


class Robot:
    def __init__(
        self,
        rid: int,
        prior: P.Prior,
        settings: GBPSettings,
        graph: FactorGraph | None = None,
        window: int | None = None,
        window_prior: str = "joint",
        defer_slide: bool = False,
    ) -> None:
        """``defer_slide``: robots sharing one graph slide together (the caller runs
        :func:`agent.window.slide` over all of them): a robot's joint prior reads its
        peers' messages on factors that its peers' sliding removes."""
        W.check(window, window_prior)
        self.id = rid
        self.s = settings
        self.prior = prior
        self.group: LieGroup = SE2 if prior.planar else SE3
        self.point: LieGroup = self.group.acts_on  # type: ignore[assignment]
        self.F = factors.for_group(self.group)
        self.window = window
        self.window_prior = window_prior
        self.defer_slide = defer_slide
        self.graph = graph if graph is not None else FactorGraph(settings)
        self.t = 0
        self.exits: dict[int, np.ndarray] = {}  # T_WB[k] when it left the window
        self.last_marginalise: MarginaliseStats | None = None
        g, F = self.graph, self.F
        k0 = K.var_key(K.V_T_WB, rid, 0)
        g.add_variable(self.group, k0, prior.start_pose)
        L0 = information(prior.start_sigma)
        g.add_factor(F.pose_prior, K.factor_key(K.F_PRIOR_POSE, rid), [k0], L0, Z=prior.start_pose)
        self.k_bs = K.var_key(K.V_T_BS, rid)
        self.k_bm = K.var_key(K.V_T_BM, rid)
        if settings.calib:
            g.add_variable(self.group, self.k_bs, prior.sensor_calib)
            g.add_variable(self.point, self.k_bm, prior.marker_calib)
            p = prior
            for ft, kind, key, Z, sigma in (
                (F.sensor_prior, K.F_PRIOR_SENSOR, self.k_bs, p.sensor_calib, p.sensor_sigma),
                (F.marker_prior, K.F_PRIOR_MARKER, self.k_bm, p.marker_calib, p.marker_sigma),
            ):
                g.add_factor(ft, K.factor_key(kind, rid), [key], information(sigma), Z=Z)
        self.L_sensor = information(np.full(self.group.dim, settings.calib_sigma))
        self.L_marker = information(np.full(self.point.dim, settings.calib_sigma))

    # ---------------------------------------------------------------- estimates
    def T_BS(self) -> np.ndarray:
        if self.s.calib:
            return self.graph.point(self.group, self.k_bs)
        return self.prior.sensor_calib.copy()

    def t_BM(self) -> np.ndarray:
        if self.s.calib:
            return self.graph.point(self.point, self.k_bm)
        return self.prior.marker_calib.copy()

    def pose(self, k: int) -> np.ndarray:
        """The current estimate of ``T_WB[k]`` (in the graph)."""
        return self.graph.point(self.group, K.var_key(K.V_T_WB, self.id, k))

    def T_WB(self) -> np.ndarray:
        """(t+1, k, k): each pose's estimate when it left the window, else its current one."""
        ks = range(self.t + 1)
        return np.stack([self.exits[k] if k in self.exits else self.pose(k) for k in ks])

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.T_WB(), self.T_BS(), self.t_BM()

    def pose_info(self) -> np.ndarray:
        """The belief's information (d, d) of the current pose ``T_WB[t]``, in its tangent
        space (right perturbation, [translation, rotation])."""
        vs = self.graph.vars[self.group.name]
        return vs.t["b_lam"][vs.index[K.var_key(K.V_T_WB, self.id, self.t)]].copy()

    # ---------------------------------------------------------------- sensing
    def sense(self, msg: P.Sense) -> None:
        """Grow the graph with one step's measurements, then slide the window. Every part of
        the message is checked before the graph changes: a bad one raises ValueError naming
        the field and the value, and leaves the robot as it was."""
        g, F, rid, t = self.graph, self.F, self.id, msg.step
        obs, lms = self._check(msg)
        k_prev, k_wb = K.var_key(K.V_T_WB, rid, t - 1), K.var_key(K.V_T_WB, rid, t)
        Z = msg.odometry.T  # type: ignore[union-attr]
        X = g.point(self.group, k_prev) @ Z
        g.add_variable(self.group, k_wb, X)
        L = information(msg.odometry.sigma)  # type: ignore[union-attr]
        g.add_factor(F.odometry, K.factor_key(K.F_ODOMETRY, rid, t), [k_prev, k_wb], L, Z=Z)
        self.t = t
        if obs or lms:
            k_ws = K.var_key(K.V_T_WS, rid, t)
            g.add_variable(self.group, k_ws, X @ self.T_BS())
            fk = K.factor_key(K.F_SENSOR_CALIB, rid, t)
            if self.s.calib:
                g.add_factor(F.sensor_calib, fk, [k_ws, k_wb, self.k_bs], self.L_sensor)
            else:
                g.add_factor(
                    F.sensor_calib_fixed, fk, [k_ws, k_wb], self.L_sensor, T_BS=self.T_BS()
                )
            for ft, o in obs:
                fk = K.factor_key(K.F_OBSERVATION, rid, t, o.target)
                peer = K.var_key(K.V_T_WM, o.target, t)
                g.add_factor(ft, fk, [k_ws, peer], information(o.sigma), z=o.z)
            for ft, lm in lms:
                fk = K.factor_key(K.F_LANDMARK, rid, t, lm.landmark)
                g.add_factor(ft, fk, [k_ws], information(lm.sigma), z=lm.z, m=lm.xy)
        if msg.observed_by:
            k_wm = K.var_key(K.V_T_WM, rid, t)
            t_bm = self.t_BM()
            d = self.point.dim
            g.add_variable(self.point, k_wm, X[:d, :d] @ t_bm + X[:d, d])
            fk = K.factor_key(K.F_MARKER_CALIB, rid, t)
            if self.s.calib:
                g.add_factor(F.marker_calib, fk, [k_wm, k_wb, self.k_bm], self.L_marker)
            else:
                g.add_factor(F.marker_calib_fixed, fk, [k_wm, k_wb], self.L_marker, t_BM=t_bm)
            for a in sorted(msg.observed_by):
                ek = K.edge_key(K.factor_key(K.F_OBSERVATION, a, t, rid), 1)
                g.add_remote_factor_edge(self.point, ek, k_wm)
        k = self.slide_due()
        if k is not None and not self.defer_slide:
            W.slide([self], k)

    def _check(self, msg: P.Sense) -> tuple[list, list]:
        """The factor type of every observation and landmark of ``msg`` (sorted by target
        and by landmark, the order they are added in); ValueError naming the field and the
        value for a step out of order, a missing or mismatched odometry, an unknown model or
        a measurement of the wrong size."""
        rid, t = self.id, msg.step
        if t != self.t + 1:
            raise ValueError(f"step: robot {rid} expects step {self.t + 1}, got {t}")
        if msg.odometry is None:
            raise ValueError(f"odometry: robot {rid}: step {t} has none")
        if msg.odometry.T.shape != self.group.point_shape:
            shape = msg.odometry.T.shape
            raise ValueError(f"odometry.T: shape {shape}, robot {rid} is {self.group.name}")

        def factors(items, make, field: str, by) -> list:  # noqa: ANN001
            out = []
            for i, o in sorted(enumerate(items), key=lambda io: by(io[1])):
                try:
                    ft = make(o.model)
                except ValueError as e:
                    raise ValueError(f"{field}[{i}].model: {e}") from None
                if o.z.shape != (ft.res_dim,):
                    raise ValueError(
                        f"{field}[{i}].z: {o.model} measures {ft.res_dim} values here, "
                        f"got shape {o.z.shape}"
                    )
                out.append((ft, o))
            return out

        F = self.F
        return (
            factors(msg.observations, F.observes, "observations", lambda o: o.target),
            factors(msg.landmarks, F.landmark, "landmarks", lambda o: o.landmark),
        )

    # ---------------------------------------------------------------- window
    def slide_due(self) -> int | None:
        """The timestep that leaves the window after this step's measurements, if any."""
        if self.window is not None and self.t - self.window >= 0:
            return self.t - self.window
        return None

    def leaving_keys(self, k: int) -> list[int]:
        """This robot's variables of timestep ``k`` that are in the graph."""
        g, rid = self.graph, self.id
        out = [K.var_key(K.V_T_WB, rid, k)]
        if g.has_variable(self.group, K.var_key(K.V_T_WS, rid, k)):
            out.append(K.var_key(K.V_T_WS, rid, k))
        if g.has_variable(self.point, K.var_key(K.V_T_WM, rid, k)):
            out.append(K.var_key(K.V_T_WM, rid, k))
        return out

    def iterate(self, step: int, iteration: int) -> IterStats:
        """One GBP iteration on this robot's own graph (agent process)."""
        return self.graph.iterate(step, iteration)
