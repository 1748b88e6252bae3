"""Localisation and auto-calibration on UTIAS MR.CLAM (paper Section V-C-4, Table II).

The dataset (:mod:`coordinator.datasets.mrclam`) is synchronised onto a 1 s grid and
replayed step by step as a *scenario* (the interface of :class:`coordinator.world.World`:
``n, steps, seed, starts, advance(), positions(), truth(), initial(), robot_settings()``),
so the same replay drives the in-process runner here and the multi-process emulator
(:func:`coordinator.launcher.run_emulator`, one ``swarm-agent`` per robot).

Model (paper settings): SE(2) poses, SE(2) sensor extrinsic, R^2 marker; odometry between
grid times integrated from the velocity commands with sigma (0.05 m, 0.01 m, 5 deg) per
1 s step; range-bearing (r, bearing) with sigma (0.08 m, 2 deg), to peers (robot to
robot, across robots) and to landmarks (known positions, see :mod:`agent.robot_planar`);
sliding-window GBP with a window of 30 timesteps, each leaving timestep eliminated into one
dense prior per robot on its next pose and extrinsics (``window_prior="joint"``, see
:mod:`agent.gbp.local_marginal`; ``"messages"`` keeps per-variable constant messages).

What a robot is given: its start pose (the ground-truth pose at the first grid time, with
a prior of sigma (0.01 m, 0.01 m, 1 deg)); the factory calibration, ``T_BS = I`` (the
camera is aligned with the body) and ``t_BM = 0``. With ``calib_noise`` the sensor
calibration it is given is ``Exp(n)``, ``n ~ N(0, diag(0.05 m, 0.05 m, 10 deg))`` drawn per
robot from the seed (the paper's uncalibrated setting); the prior sigmas on ``T_BS`` equal
those of the noise in every run (the robot does not know whether it was perturbed), the
marker prior is (0.05 m, 0.05 m) at zero. Without ``calib`` the given calibration is held
fixed.

Metrics: RMSE ATE/ARE over all robots and all grid times, no alignment (the start priors
and the known landmarks fix the world frame). The estimate of each ``T_WB[k]`` is the one
it had when it left the window (or at the end, for the last ``window`` poses). The
extrinsic error is measured against the identity; ``t_BM`` against zero.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent.gbp.graph import FactorGraph
from agent.gbp.settings import GBPSettings
from agent.lie import se2
from agent.robot import Obs, StartInfo
from agent.robot_planar import WINDOW_PRIORS, LandmarkObs, PlanarRobot, slide_together
from coordinator.baselines.batch_map import MapSettings, solve_graph
from coordinator.channel import Channel, ChannelConfig
from coordinator.datasets.mrclam import PlanarDataset, build, load_raw
from coordinator.metrics import metrics
from coordinator.world import LandmarkObservation, Observation, Odometry, RobotStart, Sensing

DEG = np.pi / 180.0


@dataclass(frozen=True)
class MrclamConfig:
    """One MR.CLAM run. Sigmas are per axis: poses (x, y, theta), points (x, y)."""

    dataset: Path
    dt: float = 1.0
    duration: float | None = None  # seconds of data from t_start (None: all)
    t_start: float | None = None  # None: the first time every stream is defined
    window: int = 30
    window_prior: str = "joint"  # joint | messages (agent.robot_planar.WINDOW_PRIORS)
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
    return se2.from_xytheta(p[..., 0], p[..., 1], p[..., 2])


class MrclamScenario:
    """MR.CLAM replayed on its grid: robot ``i`` is subject ``ds.robots[i].subject``; step
    ``t`` (1..K-1) brings the odometry from grid time ``t-1`` to ``t`` and the observations
    assigned to grid time ``t`` (those at the first grid time are not used: step 0 only
    anchors the start poses)."""

    planar = True

    def __init__(self, ds: PlanarDataset, cfg: MrclamConfig) -> None:
        self.ds, self.cfg = ds, cfg
        self.n = len(ds.robots)
        self.steps = int(ds.times.shape[0]) - 1
        self.seed = cfg.seed
        self.window = cfg.window  # the robots' sliding window (the coordinator's neighbours)
        self.subjects = [r.subject for r in ds.robots]
        rid = {s: i for i, s in enumerate(self.subjects)}
        self.gt = np.stack([xytheta_to_se2(r.gt) for r in ds.robots])  # (N, K, 3, 3)
        rng = np.random.default_rng(cfg.seed)
        noise = rng.normal(size=(self.n, 3)) * np.asarray(cfg.calib_noise_sigma)
        given = se2.exp(noise) if cfg.calib_noise else se2.identity((self.n,))
        s_start = np.asarray(cfg.start_sigma, float)
        s_sensor = np.asarray(cfg.calib_noise_sigma, float)
        s_marker = np.asarray(cfg.marker_sigma, float)
        self.starts = [
            RobotStart(i, self.gt[i, 0].copy(), s_start, given[i], s_sensor, np.zeros(2), s_marker)
            for i in range(self.n)
        ]
        # per step: per robot (robot observations, landmark observations)
        s_rb = np.asarray(cfg.rb_sigma, float)

        def sigma(r: float) -> np.ndarray:
            """Range-bearing sigma of a reading at range ``r`` (see ``range_sigma_per_m``)."""
            return np.array([max(s_rb[0], cfg.range_sigma_per_m * r), s_rb[1]])

        self._obs: list[list[list[Observation]]] = [
            [[] for _ in range(self.n)] for _ in range(self.steps + 1)
        ]
        self._lms: list[list[list[LandmarkObservation]]] = [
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
                    self._obs[o.k][i].append(Observation(rid[o.subject], z, sigma(o.range)))
                else:
                    if o.subject not in ds.landmarks:
                        self.unknown_subjects += 1
                        continue
                    xy = ds.landmarks[o.subject][0]
                    self._lms[o.k][i].append(
                        LandmarkObservation(o.subject, xy.copy(), z, sigma(o.range))
                    )
        self.odom_sigma = np.asarray(cfg.odom_sigma, float)
        self._Z = np.stack([xytheta_to_se2(r.odometry) for r in ds.robots])  # (N, K-1, 3, 3)
        self.step_index = 0

    # --------------------------------------------------------------- scenario interface
    def robot_settings(self) -> dict[str, Any]:
        return {"planar": {"window": self.cfg.window, "window_prior": self.cfg.window_prior}}

    def advance(self) -> list[Sensing]:
        self.step_index += 1
        t = self.step_index
        if t > self.steps:
            raise IndexError(f"step {t} after the last step {self.steps}")
        observed_by: list[list[int]] = [[] for _ in range(self.n)]
        for a in range(self.n):
            for o in self._obs[t][a]:
                observed_by[o.target].append(a)
        return [
            Sensing(
                robot=i,
                step=t,
                odometry=Odometry(self._Z[i, t - 1], self.odom_sigma.copy()),
                observations=list(self._obs[t][i]),
                observed_by=sorted(observed_by[i]),
                landmarks=list(self._lms[t][i]),
            )
            for i in range(self.n)
        ]

    def positions(self) -> np.ndarray:
        return self.gt[:, self.step_index, :2, 2]

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self.step_index
        return self.gt[:, : t + 1], se2.identity((self.n,)), np.zeros((self.n, 2))

    def initial(self, sensing: list[list[Sensing]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dead reckoning from the start poses; the calibration as given."""
        T = np.stack([s.start_pose for s in self.starts])
        out = [T]
        for step in sensing:
            T = T @ np.stack([s.odometry.T for s in step])
            out.append(T)
        return (
            np.stack(out, 1),
            np.stack([s.sensor_calib for s in self.starts]),
            np.stack([s.marker_calib for s in self.starts]),
        )


def default_dataset_path(name: str = "MRCLAM_Dataset6") -> Path:
    """``GBP_SWARM_DATA`` (a data root holding ``mrclam/``, or the dataset folder itself),
    else the shared data folder next to the checkout (as the tests find it)."""
    import os

    env = os.environ.get("GBP_SWARM_DATA")
    if env:
        p = Path(env)
        return p if (p / "Barcodes.dat").exists() else p / "mrclam" / name
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "mrclam" / name


def load(cfg: MrclamConfig) -> PlanarDataset:
    """Load and synchronise the dataset (raises DatasetError naming the file and line)."""
    return build(
        load_raw(cfg.dataset),
        dt=cfg.dt,
        t_start=cfg.t_start,
        duration=cfg.duration,
        compensate=cfg.compensate,
    )


def start_info(s: RobotStart) -> StartInfo:
    return StartInfo(
        s.start_pose, s.start_sigma, s.sensor_calib, s.sensor_sigma, s.marker_calib, s.marker_sigma
    )


def feed(robot: PlanarRobot, s: Sensing) -> None:
    robot.sense(
        s.step,
        (s.odometry.T, s.odometry.sigma),
        [Obs(o.target, o.z, o.sigma) for o in s.observations],
        s.observed_by,
        landmarks=[LandmarkObs(o.landmark, o.xy, o.z, o.sigma) for o in s.landmarks],
    )


# ------------------------------------------------------------------------------- results
def calibration_report(T_BS: np.ndarray, t_BM: np.ndarray, given: np.ndarray) -> dict[str, Any]:
    """Per robot: the given and the estimated sensor extrinsic as (x [m], y [m], theta
    [deg]) offsets from the identity, and the estimated marker position."""

    def xyt(T: np.ndarray) -> list[list[float]]:
        p = se2.to_xytheta(T)
        p[..., 2] = np.degrees(p[..., 2])
        return p.tolist()

    def norms(T: np.ndarray) -> dict[str, float]:
        p = se2.to_xytheta(T)
        return {
            "t_rmse_m": float(np.sqrt(np.mean(np.sum(p[:, :2] ** 2, -1)))),
            "r_rmse_deg": float(np.degrees(np.sqrt(np.mean(p[:, 2] ** 2)))),
        }

    return {
        "given_T_BS_xy_deg": xyt(given),
        "estimated_T_BS_xy_deg": xyt(T_BS),
        "estimated_t_BM": np.asarray(t_BM).tolist(),
        "given_offset": norms(given),
        "estimated_offset": norms(T_BS),
    }


def results_from_estimates(
    cfg: MrclamConfig,
    sc: MrclamScenario,
    est: tuple[np.ndarray, np.ndarray, np.ndarray],
    init: tuple[np.ndarray, np.ndarray, np.ndarray],
    history: list[dict[str, Any]],
    wall_s: float,
    traffic: dict[str, Any],
) -> dict[str, Any]:
    gt = sc.truth()
    given = np.stack([s.sensor_calib for s in sc.starts])
    return {
        "config": cfg.to_dict()
        | {
            "robots": sc.n,
            "steps": sc.steps,
            "subjects": sc.subjects,
            "t0": float(sc.ds.times[0]),
            "estimate_taken": "each T_WB[k] when it leaves the window; the last window at the end",
        },
        "initial": metrics(*init, *gt),
        "final": metrics(*est, *gt),
        "history": history,
        "wall_s": wall_s,
        "traffic": traffic,
        "calibration": calibration_report(est[1], est[2], given),
        "data": {
            "grid_times": int(sc.ds.times.shape[0]),
            "robot_observations": int(sum(len(x) for s in sc._obs for x in s)),
            "landmark_observations": int(sum(len(x) for s in sc._lms for x in s)),
            "unused_first_step_observations": sc.unused_first_step,
            "dropped_unknown_barcodes": sc.ds.dropped_unknown_barcodes,
        },
        "_estimates": est,
    }


def swarm(
    cfg: MrclamConfig, ds: PlanarDataset | None, window: int | None
) -> tuple[MrclamScenario, FactorGraph, list[PlanarRobot]]:
    """The scenario and every robot on one shared graph (``window=None``: no window); the
    robots slide together (:func:`agent.robot_planar.slide_together`)."""
    sc = MrclamScenario(load(cfg) if ds is None else ds, cfg)
    graph = FactorGraph(cfg.settings)
    robots = [
        PlanarRobot(
            i,
            start_info(sc.starts[i]),
            cfg.settings,
            graph,
            window=window,
            window_prior=cfg.window_prior,
            defer_slide=True,
        )
        for i in range(sc.n)
    ]
    return sc, graph, robots


def run_inproc(
    cfg: MrclamConfig,
    ds: PlanarDataset | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """All robots in this process, one shared graph, remote edges through the channel."""
    t0 = time.perf_counter()
    sc, graph, robots = swarm(cfg, ds, cfg.window)
    gbp = cfg.settings
    channel = Channel(ChannelConfig(seed=cfg.seed))
    sensing_log: list[list[Sensing]] = []
    history = []
    delivered = 0
    max_lambda = 0.0
    max_size = {"vars": 0, "factors": 0, "edges": 0}
    iters = gbp.iters_per_step
    total = sc.steps * iters
    for t in range(1, sc.steps + 1):
        step = sc.advance()
        sensing_log.append(step)
        for r in robots:
            feed(r, step[r.id])
        k_out = robots[0].slide_due()
        if k_out is not None:
            slide_together(robots, k_out)
        if t > 1:
            # as in the agents: a step's last batch is taken in at the next step's first
            # iteration, after that step's sensing (and sliding)
            delivered += graph.deliver_local(t - 1, iters - 1, channel.delivered)
        channel.update(sc.positions())
        for k in range(iters):
            st = graph.iterate(t, k)
            max_lambda = max(max_lambda, st.max_lambda)
            if k < iters - 1:
                delivered += graph.deliver_local(t, k, channel.delivered)
            if progress is not None:
                progress((t - 1) * iters + k + 1, total)
        size = graph.size()
        max_size = {k: max(v, size[k]) for k, v in max_size.items()}
        est = estimates(robots)
        history.append({"step": t, "metrics": metrics(*est, *sc.truth())})
    traffic = {
        "inter_robot_messages_delivered": delivered,
        "max_lambda": max_lambda,
        "max_graph_vars": max_size["vars"],
        "max_graph_factors": max_size["factors"],
        "max_graph_edges": max_size["edges"],
    }
    res = results_from_estimates(
        cfg,
        sc,
        estimates(robots),
        sc.initial(sensing_log),
        history,
        time.perf_counter() - t0,
        traffic,
    )
    res["config"]["backend"] = "inproc"
    return res


def run_map(
    cfg: MrclamConfig,
    ds: PlanarDataset | None = None,
    every: int = 10,
    progress: Callable[[int, int], None] | None = None,
    settings: MapSettings | None = None,
    lag: int | None = None,
) -> dict[str, Any]:
    """The centralised reference: batch MAP (:mod:`coordinator.baselines.batch_map`) of the
    same factors, over the whole run at once (no window, nothing marginalised).

    The graph grows as in :func:`run_inproc` (each new pose dead-reckoned from the latest
    estimate of the previous one) and is solved from its current estimates every ``every``
    steps and after the last, so that each solve starts near its minimum: from dead
    reckoning over the whole run (2.7 m ATE on dataset 6) the DCS cost's local minima stop it
    at a higher cost. On dataset 6 (calibration noise, range sigma 0.045 per metre) solving
    every 10 steps ends at cost 8242.8 (68 s), every 25 at 8271.3 (ATE 0.1246 against
    0.1245 m, sensor rotations within 0.02 deg).
    ``settings`` default to the run's DCS kernel (``gbp.robust``, ``gbp.dcs_phi``) and
    :class:`MapSettings`' tolerances. The results schema of :func:`run_inproc`; ``map``
    lists each solve's counters.

    ``lag = W`` makes it the centralised reference of a window of ``W`` timesteps: each
    ``T_WB[k]`` is reported as the solve after step ``k + W`` had it (the first solve at or
    after that step), as the window reports each pose when it leaves; nothing is
    marginalised, so the difference from windowed GBP is the window's approximation and
    GBP's, not the lag's."""

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every!r}")
    if lag is not None and lag < 1:
        raise ValueError(f"lag must be >= 1 (or None), got {lag!r}")
    t0 = time.perf_counter()
    lagged: dict[int, np.ndarray] = {}  # k -> (N, 3, 3): T_WB[k] at the first solve >= k + lag
    sc, graph, robots = swarm(cfg, ds, None)
    gbp = cfg.settings
    settings = settings or MapSettings(robust=gbp.robust, dcs_phi=gbp.dcs_phi)
    sensing_log: list[list[Sensing]] = []
    solves = []
    for t in range(1, sc.steps + 1):
        step = sc.advance()
        sensing_log.append(step)
        for r in robots:
            feed(r, step[r.id])
        if t % every == 0 or t == sc.steps:
            res = solve_graph(graph, settings)
            solves.append({"step": t} | asdict(res))
            if lag is not None:
                T_now = estimates(robots)[0]
                for k in range(max(0, t - lag - every + 1), t - lag + 1):
                    lagged.setdefault(k, T_now[:, k].copy())
        if progress is not None:
            progress(t, sc.steps)
    est = estimates(robots)
    if lagged:
        T_WB = est[0].copy()
        for k, T in lagged.items():
            T_WB[:, k] = T
        est = (T_WB, est[1], est[2])
    out = results_from_estimates(
        cfg, sc, est, sc.initial(sensing_log), [], time.perf_counter() - t0, {}
    )
    out["config"]["backend"] = "inproc"
    out["config"]["solver"] = "map"
    out["config"]["map_every"] = every
    out["config"]["map_lag"] = lag
    out["history"] = [{"step": sc.steps, "metrics": out["final"]}]
    out["map"] = solves
    return out


def estimates(robots: list[PlanarRobot]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.stack([r.T_WB() for r in robots]),
        np.stack([r.T_BS() for r in robots]),
        np.stack([r.t_BM() for r in robots]),
    )


def run_zenoh(
    cfg: MrclamConfig,
    out_dir: Path,
    ds: PlanarDataset | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """One ``swarm-agent`` process per robot and this process as coordinator (lockstep)."""
    from coordinator.launcher import run_emulator
    from coordinator.sim import RunConfig
    from coordinator.world import WorldConfig

    t0 = time.perf_counter()
    ds = load(cfg) if ds is None else ds
    sc = MrclamScenario(ds, cfg)
    run_cfg = RunConfig(
        world=WorldConfig(robots=sc.n, steps=sc.steps, seed=cfg.seed),
        gbp=cfg.settings,
        channel=ChannelConfig(seed=cfg.seed),
    )
    res = run_emulator(run_cfg, out_dir, progress=progress, scenario=sc)
    z = np.load(out_dir / "estimates.npz")
    missing = [r for r in range(sc.n) if f"T_WB_{r}" not in z]
    if missing:
        raise RuntimeError(f"robots {missing} reported no estimates (see {out_dir / 'logs'})")
    est = tuple(np.stack([z[f"{k}_{r}"] for r in range(sc.n)]) for k in ("T_WB", "T_BS", "t_BM"))
    if est[0].shape[1] != sc.steps + 1:
        raise RuntimeError(f"estimates cover {est[0].shape[1]} of {sc.steps + 1} grid times")
    # The coordinator's dead reckoning: replay the same scenario's odometry.
    replay = MrclamScenario(ds, cfg)
    init = replay.initial([replay.advance() for _ in range(sc.steps)])
    traffic = dict(res.get("traffic", {}))
    out = results_from_estimates(
        cfg, sc, est, init, res.get("history", []), time.perf_counter() - t0, traffic
    )
    out["config"]["backend"] = "zenoh"
    for k in ("left", "join_s", "bad_inputs", "agent_exit_codes", "agent_max_rss_mb"):
        if k in res:
            out[k] = res[k]
    return out


def run(
    cfg: MrclamConfig,
    out_dir: Path | None = None,
    ds: PlanarDataset | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Run on the configured backend (``out_dir`` is needed for ``zenoh``: logs)."""
    if cfg.backend == "zenoh":
        if out_dir is None:
            raise ValueError("the zenoh backend needs an output folder")
        return run_zenoh(cfg, out_dir, ds, progress)
    cb = None if progress is None else (lambda k, n: progress("GBP iterations", k, n))
    return run_inproc(cfg, ds, cb)


# ------------------------------------------------------------------------------ outputs
def yaw_quaternion(theta: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of a rotation by ``theta`` about z."""
    h = 0.5 * np.asarray(theta)
    z = np.zeros_like(h)
    return np.stack([z, z, np.sin(h), np.cos(h)], -1)


def write_tum(path: Path, times: np.ndarray, T: np.ndarray) -> None:
    """TUM trajectory file (``timestamp x y z qx qy qz qw``, z = 0) of SE(2) poses."""
    p = se2.to_xytheta(T)
    q = yaw_quaternion(p[:, 2])
    rows = np.column_stack([times, p[:, 0], p[:, 1], np.zeros(len(p)), q])
    np.savetxt(path, rows, fmt="%.9f", delimiter=" ")


def write_outputs(out_dir: Path, res: dict[str, Any], ds: PlanarDataset) -> dict[str, Path]:
    """results.json, TUM files per robot (estimate and ground truth) and a PNG plot."""
    from coordinator.report import write_results

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"results": write_results(out_dir, res)}
    T_WB = res["_estimates"][0]
    tum = out_dir / "tum"
    tum.mkdir(exist_ok=True)
    times = ds.times
    for i, r in enumerate(ds.robots):
        write_tum(tum / f"robot{r.subject}_est.tum", times, T_WB[i])
        write_tum(tum / f"robot{r.subject}_gt.tum", times, xytheta_to_se2(r.gt))
    paths["tum"] = tum
    paths["plot"] = plot_trajectories(out_dir / "trajectories.png", res, ds)
    return paths


def plot_trajectories(path: Path, res: dict[str, Any], ds: PlanarDataset) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T_WB = res["_estimates"][0]
    n = len(ds.robots)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    lm = np.stack([xy for xy, _ in ds.landmarks.values()]) if ds.landmarks else np.zeros((0, 2))
    cfg = res["config"]
    for i, (ax, r) in enumerate(zip(axes[0], ds.robots, strict=True)):
        e = T_WB[i, :, :2, 2]
        ate = float(np.sqrt(np.mean(np.sum((e - r.gt[:, :2]) ** 2, -1))))
        ax.plot(r.gt[:, 0], r.gt[:, 1], "k-", lw=1.0, label="ground truth")
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:red", lw=1.0, label="GBP")
        if len(lm):
            ax.plot(lm[:, 0], lm[:, 1], "b^", ms=4, label="landmarks")
        ax.set_title(f"robot {r.subject}: ATE {ate:.3f} m")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        if i == 0:
            ax.set_ylabel("y [m]")
            ax.legend(loc="best", fontsize=7)
    fig.suptitle(
        f"MR.CLAM, window {cfg['window']}, calib {'on' if cfg['calib'] else 'off'}, "
        f"calib noise {'on' if cfg['calib_noise'] else 'off'}: "
        f"RMSE ATE {res['final']['T_WB']['ate_m']:.3f} m"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def with_settings(cfg: MrclamConfig, **kw: Any) -> MrclamConfig:
    return replace(cfg, **kw)
