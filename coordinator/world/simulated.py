"""The simulated world of the paper's Section V, reproducible from a seed.

Ground truth, motion, odometry, inter-robot range-bearing sensing and outliers. The world
knows the truth; robots only ever see the noisy quantities it hands out:

- start pose ``T_WB[0] (+) n``, ``n ~ N(0, diag(0.01 m, 1 deg))`` (the prior robots get);
- factory calibration ``T_BS (+) n_S`` (0.05 m, 5 deg) and ``t_BM + n_M`` (0.05 m);
- odometry ``Z = (T_WB[t-1]^-1 T_WB[t]) Exp(n)`` with per-axis sigma 0.01 m per metre
  travelled and ``1 deg / 90 deg`` of the step's rotation angle split over three axes;
- observations of the marker of up to three closest robots whose marker lies within
  +-60 deg azimuth and elevation of the observer's sensor, decided on the noise-free
  geometry, with the run's measurement model (``sensor``, :mod:`agent.measurements`:
  range-bearing (r, azimuth, elevation) by default, noise (0.05 m, 5 deg, 5 deg); range-only
  (r), 0.05 m); a fraction may be replaced by uniform outliers over the model's measurement
  space.

Motion per step: translation U(0, 1) m per axis and rotation U(-pi, pi) rad per axis
(read as radians, see DESIGN.md), both in the body frame: ``T[t] = T[t-1] [R_inc, t_inc]``
with ``R_inc = Rz(c) Ry(b) Rx(a)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import protocol as P
from agent import window
from agent.lie import SE3, SO3
from agent.measurements import RANGE_BEARING, model
from coordinator.world.scenario import Estimates, dead_reckoning

DEG = np.pi / 180.0


@dataclass(frozen=True)
class NoiseConfig:
    """Standard deviations of everything the world corrupts (paper, Section V)."""

    start_t: float = 0.01
    start_r: float = 1.0 * DEG
    odom_t_per_m: float = 0.01
    odom_r_per_rad: float = 1.0 / 90.0  # 1 degree per 90 degrees
    odom_floor: float = 1e-4  # keeps the information of a near-zero step finite
    sensor_t: float = 0.05
    sensor_r: float = 5.0 * DEG
    marker_t: float = 0.05
    range_m: float = 0.05
    bearing: float = 5.0 * DEG


@dataclass(frozen=True)
class WorldConfig:
    robots: int = 16
    steps: int = 20
    seed: int = 0
    box_m: float = 20.0
    fov_deg: float = 60.0
    max_observed: int = 3
    outliers: float = 0.0
    extrinsic_t_m: float = 0.2  # ground-truth extrinsic translations ~ U(-x, x) per axis
    same_extrinsics: bool = False  # all robots share one ground-truth extrinsic (Fig. 2)
    sensor: str = "range-bearing"  # the measurement model of inter-robot observations
    window: int | None = None  # the robots' sliding window, in timesteps (None: none)
    window_prior: str = "joint"  # what a timestep leaving it leaves (agent.window)
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    def __post_init__(self) -> None:
        if self.robots < 1:
            raise ValueError(f"robots must be >= 1, got {self.robots}")
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if not 0.0 <= self.outliers <= 1.0:
            raise ValueError(f"outliers must be in [0, 1], got {self.outliers}")
        if self.max_observed < 0:
            raise ValueError(f"max_observed must be >= 0, got {self.max_observed}")
        model(self.sensor)  # ValueError naming the model and the known ones
        window.check(self.window, self.window_prior)


def euler_zyx(a: np.ndarray) -> np.ndarray:
    """``Rz(a[2]) Ry(a[1]) Rx(a[0])`` for (..., 3) angles."""
    ex = np.zeros(a.shape)
    ex[..., 0] = a[..., 0]
    ey = np.zeros(a.shape)
    ey[..., 1] = a[..., 1]
    ez = np.zeros(a.shape)
    ez[..., 2] = a[..., 2]
    return SO3.exp(ez) @ SO3.exp(ey) @ SO3.exp(ex)


class World:
    """Ground truth and the sensing of every robot, generated step by step from a seed.

    All random draws come from one generator in a fixed order, so a world is a pure
    function of its config. It implements :class:`coordinator.world.scenario.Scenario`.
    """

    def __init__(self, cfg: WorldConfig) -> None:
        self.cfg = cfg
        self.window, self.window_prior = cfg.window, cfg.window_prior
        n = cfg.robots
        nz = cfg.noise
        rng = np.random.default_rng(cfg.seed)
        self._rng = rng
        T0 = SE3.random(rng, (n,))
        T0[:, :3, 3] = rng.uniform(0.0, cfg.box_m, size=(n, 3))
        self.T_WB: list[np.ndarray] = [T0]  # per step, (N, 4, 4)
        if cfg.same_extrinsics:
            T_BS = np.repeat(SE3.random(rng, (1,)), n, axis=0)
            T_BS[:, :3, 3] = rng.uniform(-cfg.extrinsic_t_m, cfg.extrinsic_t_m, size=(1, 3))
            t_BM = np.repeat(rng.uniform(-cfg.extrinsic_t_m, cfg.extrinsic_t_m, (1, 3)), n, 0)
        else:
            T_BS = SE3.random(rng, (n,))
            T_BS[:, :3, 3] = rng.uniform(-cfg.extrinsic_t_m, cfg.extrinsic_t_m, size=(n, 3))
            t_BM = rng.uniform(-cfg.extrinsic_t_m, cfg.extrinsic_t_m, size=(n, 3))
        self.T_BS = T_BS
        self.t_BM = t_BM
        s_start = np.array([nz.start_t] * 3 + [nz.start_r] * 3)
        s_sensor = np.array([nz.sensor_t] * 3 + [nz.sensor_r] * 3)
        s_marker = np.full(3, nz.marker_t)
        start = SE3.plus(T0, rng.normal(size=(n, 6)) * s_start)
        sensor = SE3.plus(T_BS, rng.normal(size=(n, 6)) * s_sensor)
        marker = t_BM + rng.normal(size=(n, 3)) * s_marker
        self.priors = [
            P.Prior(
                start_pose=start[i],
                start_sigma=s_start,
                sensor_calib=sensor[i],
                sensor_sigma=s_sensor,
                marker_calib=marker[i],
                marker_sigma=s_marker,
            )
            for i in range(n)
        ]
        self.model = model(cfg.sensor)
        self.step_index = 0

    @property
    def n(self) -> int:
        return self.cfg.robots

    @property
    def steps(self) -> int:
        return self.cfg.steps

    @property
    def seed(self) -> int:
        return self.cfg.seed

    def positions(self) -> np.ndarray:
        """True base positions (N, 3) at the current step (the channel's range gating)."""
        return self.T_WB[-1][:, :3, 3]

    def initial(self, sensing: list[list[P.Sense]]) -> Estimates:
        """Dead reckoning of the noisy odometry from the noisy start, factory calibration."""
        return dead_reckoning(self.priors, sensing)

    def truth(self) -> Estimates:
        """Ground truth so far: T_WB (N, t+1, 4, 4), T_BS (N, 4, 4), t_BM (N, 3)."""
        return Estimates(np.stack(self.T_WB, axis=1), self.T_BS, self.t_BM)

    def advance(self) -> list[P.Sense]:
        """Move every robot once, then sense; returns each robot's sensing for the new step."""
        nz, rng, n = self.cfg.noise, self._rng, self.cfg.robots
        self.step_index += 1
        t = self.step_index
        d_t = rng.uniform(0.0, 1.0, size=(n, 3))
        d_r = rng.uniform(-np.pi, np.pi, size=(n, 3))
        inc = SE3.from_rt(euler_zyx(d_r), d_t)
        T_prev = self.T_WB[-1]
        T_new = T_prev @ inc
        self.T_WB.append(T_new)
        dist = np.linalg.norm(d_t, axis=-1)
        ang = SO3.angle(inc[:, :3, :3])
        s_t = np.maximum(nz.odom_t_per_m * dist, nz.odom_floor)
        s_r = np.maximum(nz.odom_r_per_rad * ang / np.sqrt(3.0), nz.odom_floor)
        sig = np.concatenate([np.repeat(s_t[:, None], 3, 1), np.repeat(s_r[:, None], 3, 1)], 1)
        z_odo = SE3.plus(inc, rng.normal(size=(n, 6)) * sig)
        obs = self._observe(T_new, rng)
        observed_by: list[list[int]] = [[] for _ in range(n)]
        for a in range(n):
            for o in obs[a]:
                observed_by[o.target].append(a)
        return [
            P.Sense(
                robot=i,
                step=t,
                odometry=P.Odometry(T=z_odo[i], sigma=sig[i]),
                observations=obs[i],
                observed_by=sorted(observed_by[i]),
            )
            for i in range(n)
        ]

    def _observe(self, T_WB: np.ndarray, rng: np.random.Generator) -> list[list[P.Observation]]:
        cfg, nz, n = self.cfg, self.cfg.noise, self.cfg.robots
        T_WS = T_WB @ self.T_BS
        m_W = np.einsum("nij,nj->ni", T_WB[:, :3, :3], self.t_BM) + T_WB[:, :3, 3]
        # p[a, b]: marker of b in the sensor frame of a
        R_WS = T_WS[:, :3, :3]
        p = np.einsum("aji,abj->abi", R_WS, m_W[None, :, :] - T_WS[:, None, :3, 3])
        zt = RANGE_BEARING.measure(p)  # the geometry that decides who sees whom
        fov = cfg.fov_deg * DEG
        vis = (np.abs(zt[..., 1]) < fov) & (np.abs(zt[..., 2]) < fov)
        np.fill_diagonal(vis, False)
        m = self.model
        zm = zt if m is RANGE_BEARING else m.measure(p)
        sigma = m.sigma(3, nz.range_m, nz.bearing)
        bounds = m.bounds(3, cfg.box_m * np.sqrt(3.0), fov)
        out: list[list[P.Observation]] = []
        for a in range(n):
            cand = np.flatnonzero(vis[a])
            cand = cand[np.argsort(zt[a, cand, 0], kind="stable")][: cfg.max_observed]
            row = []
            for b in cand:
                z = zm[a, b] + rng.normal(size=len(sigma)) * sigma
                if cfg.outliers > 0.0 and rng.uniform() < cfg.outliers:
                    z = np.array([rng.uniform(lo, hi) for lo, hi in bounds])
                row.append(
                    P.Observation(target=int(b), z=m.normalise(z), sigma=sigma, model=m.name)
                )
            out.append(row)
        return out
