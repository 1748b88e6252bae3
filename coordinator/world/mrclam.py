"""UTIAS MR.CLAM replayed as a :class:`~coordinator.world.scenario.Scenario` (paper Section
V-C-4, Table II): the dataset (:mod:`coordinator.world.datasets.mrclam`) on a 1 s grid,
planar robots (SE(2) poses and sensor, R^2 marker) with a sliding window, range-bearing to
peers and to landmarks at their surveyed positions, the paper's sigmas. What the robots are
given and how the estimates are scored: ``docs/design/mrclam.md``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import protocol as P
from agent.gbp.settings import GBPSettings
from agent.lie import SE2
from agent.window import WINDOW_PRIORS
from coordinator.world.datasets.mrclam import PlanarDataset, build, load_raw
from coordinator.world.scenario import Estimates, dead_reckoning

DEG = np.pi / 180.0


@dataclass(frozen=True)
class MrclamConfig:
    """One MR.CLAM run. Sigmas are per axis: poses (x, y, theta), points (x, y)."""

    dataset: Path
    dt: float = 1.0
    duration: float | None = None  # seconds of data from t_start (None: all)
    t_start: float | None = None  # None: the first time every stream is defined
    window: int = 30
    window_prior: str = "joint"  # joint | messages (agent.window.WINDOW_PRIORS)
    calib: bool = True  # auto-calibration on (T_BS, t_BM are variables)
    calib_noise: bool = False  # perturb the sensor calibration the robots are given
    seed: int = 0
    odom_sigma: tuple[float, float, float] = (0.05, 0.01, 5.0 * DEG)
    rb_sigma: tuple[float, float] = (0.08, 2.0 * DEG)
    range_sigma_per_m: float = 0.0  # > 0: range sigma max(rb_sigma[0], this * range)
    calib_noise_sigma: tuple[float, float, float] = (0.05, 0.05, 10.0 * DEG)
    marker_sigma: tuple[float, float] = (0.05, 0.05)
    start_sigma: tuple[float, float, float] = (0.01, 0.01, 1.0 * DEG)
    gbp: GBPSettings = field(default_factory=GBPSettings)
    backend: str = "inproc"  # inproc | zenoh
    compensate: bool = False  # readings re-expressed at the grid time by the observer's odometry

    def __post_init__(self) -> None:
        if self.window < 2:
            raise ValueError(f"--window: must be >= 2, got {self.window}")
        if self.window_prior not in WINDOW_PRIORS:
            raise ValueError(
                f"--window-prior: must be one of {', '.join(WINDOW_PRIORS)}, "
                f"got {self.window_prior!r}"
            )
        if not (np.isfinite(self.range_sigma_per_m) and self.range_sigma_per_m >= 0):
            raise ValueError(
                f"--range-sigma-per-m: must be finite and >= 0, got {self.range_sigma_per_m!r}"
            )
        if self.backend not in ("inproc", "zenoh"):
            raise ValueError(f"--backend: must be inproc or zenoh, got {self.backend!r}")

    @property
    def settings(self) -> GBPSettings:
        """The robots' GBP settings: ``gbp`` with this run's ``calib`` and ``seed``."""
        return self.gbp.model_copy(update={"calib": self.calib, "seed": self.seed})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["dataset"] = str(self.dataset)
        d["gbp"] = self.settings.model_dump()
        return d


def xytheta_to_se2(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return SE2.from_xytheta(p[..., 0], p[..., 1], p[..., 2])


class MrclamScenario:
    """MR.CLAM replayed on its grid: robot ``i`` is subject ``ds.robots[i].subject``; step
    ``t`` (1..K-1) brings the odometry from grid time ``t-1`` to ``t`` and the observations
    assigned to grid time ``t`` (those at the first grid time are not used: step 0 only
    anchors the start poses)."""

    def __init__(self, ds: PlanarDataset, cfg: MrclamConfig) -> None:
        self.ds, self.cfg = ds, cfg
        self.n = len(ds.robots)
        self.steps = int(ds.times.shape[0]) - 1
        self.seed = cfg.seed
        self.window: int | None = cfg.window
        self.window_prior = cfg.window_prior
        self.subjects = [r.subject for r in ds.robots]
        rid = {s: i for i, s in enumerate(self.subjects)}
        self.gt = np.stack([xytheta_to_se2(r.gt) for r in ds.robots])  # (N, K, 3, 3)
        rng = np.random.default_rng(cfg.seed)
        noise = rng.normal(size=(self.n, 3)) * np.asarray(cfg.calib_noise_sigma)
        given = SE2.exp(noise) if cfg.calib_noise else SE2.identity((self.n,))
        s_start = np.asarray(cfg.start_sigma, float)
        s_sensor = np.asarray(cfg.calib_noise_sigma, float)
        s_marker = np.asarray(cfg.marker_sigma, float)
        self.priors = [
            P.Prior(
                start_pose=self.gt[i, 0].copy(),
                start_sigma=s_start,
                sensor_calib=given[i],
                sensor_sigma=s_sensor,
                marker_calib=np.zeros(2),
                marker_sigma=s_marker,
            )
            for i in range(self.n)
        ]
        # per step: per robot (robot observations, landmark observations)
        s_rb = np.asarray(cfg.rb_sigma, float)

        def sigma(r: float) -> np.ndarray:
            """Range-bearing sigma of a reading at range ``r`` (see ``range_sigma_per_m``)."""
            return np.array([max(s_rb[0], cfg.range_sigma_per_m * r), s_rb[1]])

        self._obs: list[list[list[P.Observation]]] = [
            [[] for _ in range(self.n)] for _ in range(self.steps + 1)
        ]
        self._lms: list[list[list[P.LandmarkObservation]]] = [
            [[] for _ in range(self.n)] for _ in range(self.steps + 1)
        ]
        self.unused_first_step = 0
        self.unknown_subjects = 0
        for i, r in enumerate(ds.robots):
            for o in r.observations:
                if o.k == 0:
                    self.unused_first_step += 1
                    continue
                z = np.array([o.range, o.bearing])
                if o.is_robot:
                    if o.subject not in rid:
                        self.unknown_subjects += 1
                        continue
                    self._obs[o.k][i].append(
                        P.Observation(target=rid[o.subject], z=z, sigma=sigma(o.range))
                    )
                else:
                    if o.subject not in ds.landmarks:
                        self.unknown_subjects += 1
                        continue
                    xy = ds.landmarks[o.subject][0]
                    self._lms[o.k][i].append(
                        P.LandmarkObservation(
                            landmark=o.subject, xy=xy.copy(), z=z, sigma=sigma(o.range)
                        )
                    )
        self.odom_sigma = np.asarray(cfg.odom_sigma, float)
        self._Z = np.stack([xytheta_to_se2(r.odometry) for r in ds.robots])  # (N, K-1, 3, 3)
        self.step_index = 0

    # --------------------------------------------------------------- scenario interface
    def advance(self) -> list[P.Sense]:
        self.step_index += 1
        t = self.step_index
        if t > self.steps:
            raise IndexError(f"step {t} after the last step {self.steps}")
        observed_by: list[list[int]] = [[] for _ in range(self.n)]
        for a in range(self.n):
            for o in self._obs[t][a]:
                observed_by[o.target].append(a)
        return [
            P.Sense(
                robot=i,
                step=t,
                odometry=P.Odometry(T=self._Z[i, t - 1], sigma=self.odom_sigma),
                observations=list(self._obs[t][i]),
                observed_by=sorted(observed_by[i]),
                landmarks=list(self._lms[t][i]),
            )
            for i in range(self.n)
        ]

    def positions(self) -> np.ndarray:
        return self.gt[:, self.step_index, :2, 2]

    def truth(self) -> Estimates:
        t = self.step_index
        return Estimates(self.gt[:, : t + 1], SE2.identity((self.n,)), np.zeros((self.n, 2)))

    def initial(self, sensing: list[list[P.Sense]]) -> Estimates:
        """Dead reckoning from the start poses; the calibration as given."""
        return dead_reckoning(self.priors, sensing)


def default_dataset_path(name: str = "MRCLAM_Dataset6") -> Path:
    """``GBP_SWARM_DATA`` (a data root holding ``mrclam/``, or the dataset folder itself),
    else the shared data folder next to the checkout (as the tests find it)."""
    import os

    env = os.environ.get("GBP_SWARM_DATA")
    if env:
        p = Path(env)
        return p if (p / "Barcodes.dat").exists() else p / "mrclam" / name
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "mrclam" / name


def load(cfg: MrclamConfig) -> PlanarDataset:
    """Load and synchronise the dataset (raises DatasetError naming the file and line)."""
    return build(
        load_raw(cfg.dataset),
        dt=cfg.dt,
        t_start=cfg.t_start,
        duration=cfg.duration,
        compensate=cfg.compensate,
    )
