"""MR.CLAM in SE(2) with a sliding window: the replay scenario, the in-process run, the
multi-process emulator against it, ``swarm mrclam`` (outputs, errors) and, marked slow,
the full dataset 6 (paper Table II's settings)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.gbp.settings import GBPSettings
from agent.lie import SE2
from coordinator import cli
from coordinator.baselines.batch_map import run_map
from coordinator.outputs.mrclam import write_outputs
from coordinator.outputs.tum import as_se3, quaternions
from coordinator.runs.mrclam import run_inproc
from coordinator.runs.result import RunResult
from coordinator.runtime.launcher import run_mrclam
from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load
from tests.test_mrclam import _corrupt, _make


def short(path: Path, **kw) -> MrclamConfig:
    """20 s of data, window 10, 10 iterations per step (dropout on: it must be
    reproducible across backends too)."""
    gbp = GBPSettings(iters_per_step=kw.pop("iters", 10))
    return MrclamConfig(dataset=path, duration=20.0, window=10, gbp=gbp, **kw)


# ----------------------------------------------------------------------------- scenario
def test_scenario_on_synthetic_data(tmp_path: Path) -> None:
    folder = _make(tmp_path / "d")
    cfg = MrclamConfig(dataset=folder, window=3, calib_noise=True, seed=5)
    ds = load(cfg)
    sc = MrclamScenario(ds, cfg)
    assert (sc.n, sc.steps, sc.subjects) == (2, 10, [1, 2])
    # the given sensor calibration is the identity perturbed per robot, from the seed
    given = np.stack([s.sensor_calib for s in sc.priors])
    again = np.stack([s.sensor_calib for s in MrclamScenario(ds, cfg).priors])
    np.testing.assert_array_equal(given, again)
    off = SE2.log(given)
    assert np.all(np.abs(off) > 0) and np.all(np.abs(off[:, :2]) < 0.3)
    clean = MrclamScenario(ds, MrclamConfig(dataset=folder, seed=5))
    np.testing.assert_array_equal(clean.priors[0].sensor_calib, np.eye(3))
    np.testing.assert_allclose(sc.priors[0].sensor_sigma, [0.05, 0.05, np.radians(10)])
    np.testing.assert_array_equal(sc.priors[1].start_pose, sc.gt[1, 0])
    steps = [sc.advance() for _ in range(sc.steps)]
    s1 = steps[0]  # grid time 1: robot 1 sees robot 2 and landmark 6
    assert [o.target for o in s1[0].observations] == [1]
    np.testing.assert_allclose(s1[0].observations[0].z, [1.40, 0.20])
    assert s1[1].observed_by == [0]
    assert [(lm.landmark, lm.xy.tolist()) for lm in s1[0].landmarks] == [(6, [1.0, 2.0])]
    assert [lm.landmark for lm in steps[2][0].landmarks] == [7]
    assert [o.target for o in steps[4][1].observations] == [0]  # robot 2 sees robot 1 at 105
    np.testing.assert_allclose(steps[0][0].odometry.T, SE2.from_xytheta(*ds.robots[0].odometry[0]))
    np.testing.assert_allclose(np.asarray(steps[0][0].odometry.sigma), [0.05, 0.01, np.radians(5)])
    T, S, M = sc.truth()
    assert T.shape == (2, 11, 3, 3) and S.shape == (2, 3, 3) and M.shape == (2, 2)
    init = sc.initial(steps)[0]
    assert init.shape == (2, 11, 3, 3)


def test_range_sigma_grows_with_range(tmp_path: Path) -> None:
    """``range_sigma_per_m``: each reading's range sigma is max(rb_sigma[0], k * range); the
    bearing sigma is unchanged; 0 keeps the constant."""
    folder = _make(tmp_path / "d")
    for k in (0.0, 0.1):
        cfg = MrclamConfig(dataset=folder, range_sigma_per_m=k)
        sc = MrclamScenario(load(cfg), cfg)
        seen = 0
        for _ in range(sc.steps):
            for s in sc.advance():
                for o in [*s.observations, *s.landmarks]:
                    want = max(0.08, k * o.z[0])
                    np.testing.assert_allclose(o.sigma, [want, np.radians(2.0)])
                    seen += want > 0.08
        assert (seen > 0) == (k > 0)  # the synthetic readings reach past 0.8 m


def test_range_sigma_per_m_is_checked(tmp_path: Path, capsys) -> None:
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="range-sigma-per-m"):
            MrclamConfig(dataset=tmp_path, range_sigma_per_m=bad)
    folder = _make(tmp_path / "d")
    assert cli.main(["mrclam", "--dataset", str(folder), "--range-sigma-per-m", "-1"]) == 2
    assert "--range-sigma-per-m: invalid value -1.0" in capsys.readouterr().err


def test_window_must_be_at_least_two(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="window"):
        MrclamConfig(dataset=tmp_path, window=1)


# ---------------------------------------------------------------------------- real runs
def test_short_run_in_process(real_path: Path) -> None:
    """20 s: a sane estimate, and the window keeps the graph bounded (window 10: at most
    5 x 10 x 3 + 10 variables). Over 20 s dead reckoning from the true start is still
    better than the landmark-bound estimate (it has not drifted yet); over the whole
    dataset it is ten times worse (see the slow test).

    Measured: ATE 0.148 m (dead reckoning 0.097 m); at most 112 variables."""
    res = run_inproc(short(real_path))
    assert res.final["T_WB"]["ate_m"] < 0.25
    assert res.traffic["max_graph_vars"] <= 5 * 10 * 3 + 10
    assert res.traffic["inter_robot_messages_delivered"] > 0
    assert len(res.history) == 20
    assert res.estimates[0].shape == (5, 21, 3, 3)


def test_no_calib_keeps_the_given_calibration(real_path: Path) -> None:
    cfg = short(real_path, calib=False, calib_noise=True, seed=2)
    res = run_inproc(cfg)
    given = np.stack([s.sensor_calib for s in MrclamScenario(load(cfg), cfg).priors])
    np.testing.assert_array_equal(res.estimates[1], given)
    np.testing.assert_array_equal(res.estimates[2], np.zeros((5, 2)))
    assert res.final["T_BS"] == res.initial["T_BS"]


@pytest.mark.parametrize("window_prior", ["messages", "joint"])
def test_zenoh_equals_in_process(real_path: Path, tmp_path: Path, window_prior: str) -> None:
    """Five swarm-agent processes in lockstep give the in-process estimates (to 1e-9),
    with dropout, calibration noise and the window sliding (20 steps, window 10), with
    either kind of window prior (the joint one reads the peers' messages, which in process
    live in the shared graph: the robots slide together there).

    Measured: max difference 0 (bit-identical) for both; about 35 s each with the agents'
    start-up."""
    cfg = short(real_path, calib_noise=True, iters=6, window_prior=window_prior)
    ref = run_inproc(cfg)
    res = run_mrclam(cfg, tmp_path)
    diff = 0.0
    for a, b in zip(ref.estimates, res.estimates, strict=True):
        assert a.shape == b.shape
        diff = max(diff, float(np.max(np.abs(a - b))))
    print(f"max difference {diff:.2g}")
    assert diff < 1e-9
    assert res.extra["left"] == [] and res.extra["agent_exit_codes"] == [0] * 5
    for var, m in ref.final.items():
        assert res.final[var] == pytest.approx(m, abs=1e-9)
    logs = sorted((tmp_path / "logs").glob("agent-*.jsonl"))
    assert len(logs) == 5


# -------------------------------------------------------------------------- swarm mrclam
def test_cli_writes_results_plot_and_tum(tmp_path: Path) -> None:
    folder = _make(tmp_path / "d")
    out = tmp_path / "out"
    code = cli.main(
        [
            "mrclam",
            "--dataset",
            str(folder),
            "--window",
            "3",
            "--iters",
            "5",
            "--calib-noise",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= {"config", "initial", "final", "history", "wall_s", "traffic"}
    assert res["config"]["window"] == 3 and res["config"]["calib_noise"] is True
    assert set(res["final"]) == {"T_WB", "T_BS", "t_BM"}
    assert len(res["calibration"]["estimated_T_BS_xy_deg"]) == 2
    png = (out / "trajectories.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    for subject in (1, 2):
        for kind in ("est", "gt"):
            rows = np.loadtxt(out / "tum" / f"robot{subject}_{kind}.tum")
            assert rows.shape == (11, 8)
            np.testing.assert_allclose(np.diff(rows[:, 0]), 1.0)
            np.testing.assert_array_equal(rows[:, 3], 0.0)  # z
            np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    gt = np.loadtxt(out / "tum" / "robot1_gt.tum")
    ds = load(MrclamConfig(dataset=folder))
    np.testing.assert_allclose(gt[:, 1:3], ds.robots[0].gt[:, :2], atol=1e-8)
    yaw = 2.0 * np.arctan2(gt[:, 6], gt[:, 7])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - ds.robots[0].gt[:, 2]))), 0, atol=1e-8)


def test_tum_files_read_by_evo(tmp_path: Path) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    folder = _make(tmp_path / "d")
    cfg = MrclamConfig(dataset=folder, window=3, gbp=GBPSettings(iters_per_step=3))
    ds = load(cfg)
    res = run_inproc(cfg, ds)
    write_outputs(tmp_path / "out", res, ds)
    traj = file_interface.read_tum_trajectory_file(tmp_path / "out" / "tum" / "robot2_gt.tum")
    assert traj.num_poses == 11
    np.testing.assert_allclose(traj.positions_xyz[:, :2], ds.robots[1].gt[:, :2], atol=1e-8)


def test_yaw_quaternion() -> None:
    yaws = SE2.exp(np.array([[0, 0, 0], [0, 0, np.pi / 2], [0, 0, -np.pi]]))
    q = quaternions(as_se3(yaws)[:, :3, :3])
    np.testing.assert_allclose(q[1], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(np.abs(q[2]), [0, 0, 1, 0], atol=1e-15)


@pytest.mark.parametrize(
    ("name", "line", "text"),
    [
        ("Robot2_Odometry.dat", 57, "105.400 0.2"),
        ("Robot1_Measurement.dat", 5, "101.100 x63 2.00 -0.30"),
        ("Landmark_Groundtruth.dat", 3, "3 0 0 0 0"),
    ],
)
def test_cli_malformed_file_exits_2(
    tmp_path: Path, capsys, name: str, line: int, text: str
) -> None:
    folder = _make(tmp_path / "d")
    _corrupt(folder, name, line, text)
    code = cli.main(["mrclam", "--dataset", str(folder), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert f"{name} line {line}: " in err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_cli_missing_file_exits_2(tmp_path: Path, capsys) -> None:
    folder = _make(tmp_path / "d")
    (folder / "Robot1_Groundtruth.dat").unlink()
    assert cli.main(["mrclam", "--dataset", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "Robot1_Groundtruth.dat: missing file" in err
    assert cli.main(["mrclam", "--dataset", str(tmp_path / "nope")]) == 2
    assert "dataset folder not found" in capsys.readouterr().err


def test_cli_bad_settings_exit_2(tmp_path: Path, capsys) -> None:
    folder = _make(tmp_path / "d")
    assert cli.main(["mrclam", "--dataset", str(folder), "--window", "1"]) == 2
    assert "--window" in capsys.readouterr().err
    assert cli.main(["mrclam", "--dataset", str(folder), "--duration", "1e4"]) == 2
    assert "grid end" in capsys.readouterr().err
    assert (
        cli.main(["mrclam", "--dataset", str(folder), "--solver", "map", "--backend", "zenoh"]) == 2
    )
    assert "--solver map" in capsys.readouterr().err


def test_map_with_a_lag_reports_each_pose_as_the_solve_after_k_plus_lag_had_it(
    real_path: Path,
) -> None:
    """``run_map(lag=L, every=1)``: pose ``k`` is the estimate the graph had after step
    ``k + L``, i.e. the final estimate of the same run stopped there; the last ``L`` poses
    and the extrinsics are the final ones."""
    lag = 4
    cfg = MrclamConfig(dataset=real_path, duration=16.0)
    full = run_map(cfg, every=1, lag=lag)
    T, K = full.estimates[0], full.config["steps"]
    assert full.config["map_lag"] == lag
    plain = run_map(cfg, every=1).estimates
    np.testing.assert_array_equal(T[:, K - lag + 1 :], plain[0][:, K - lag + 1 :])
    np.testing.assert_array_equal(full.estimates[1], plain[1])
    stopped = run_map(MrclamConfig(dataset=real_path, duration=10.0), every=1)
    k = stopped.config["steps"] - lag
    np.testing.assert_allclose(T[:, k], stopped.estimates[0][:, k], atol=1e-12)
    assert np.abs(T[:, k] - plain[0][:, k]).max() > 1e-6  # later data did move it
    with pytest.raises(ValueError, match="lag"):
        run_map(cfg, lag=0)


def test_cli_solver_map_writes_the_same_outputs(tmp_path: Path) -> None:
    """``swarm mrclam --solver map``: the centralised MAP in the results schema, with its
    plot and TUM files; with a window longer than the run, GBP converges to the same
    estimate (measured on this synthetic set, whose readings contradict its ground truth:
    ATE 1.4315 m MAP, 1.4313 m GBP)."""
    folder = _make(tmp_path / "d")
    base = ["mrclam", "--dataset", str(folder), "--window", "20"]
    assert cli.main([*base, "--solver", "map", "--out", str(tmp_path / "map")]) == 0
    assert cli.main([*base, "--out", str(tmp_path / "gbp")]) == 0
    m = json.loads((tmp_path / "map" / "results.json").read_text())
    g = json.loads((tmp_path / "gbp" / "results.json").read_text())
    assert m["config"]["solver"] == "map" and {s["stop"] for s in m["map"]} == {"rel_tol"}
    assert (tmp_path / "map" / "trajectories.png").exists()
    assert np.loadtxt(tmp_path / "map" / "tum" / "robot1_est.tum").shape == (11, 8)
    assert m["final"]["T_WB"]["ate_m"] == pytest.approx(g["final"]["T_WB"]["ate_m"], rel=0.01)


# --------------------------------------------------------------------------- full data
@pytest.fixture(scope="module")
def full_noisy(real_path: Path) -> dict[str, RunResult]:
    """Dataset 6 at the paper's settings with artificial calibration noise (seed 0),
    auto-calibration off and on (about 4 + 4 minutes on one core)."""
    ds = load(MrclamConfig(dataset=real_path))
    return {
        k: run_inproc(MrclamConfig(dataset=real_path, calib=k == "on", calib_noise=True), ds)
        for k in ("off", "on")
    }


@pytest.mark.slow
def test_full_dataset_runs(full_noisy: dict[str, RunResult]) -> None:
    """Both runs localise (dead reckoning drifts to 2.7 m) and auto-calibration brings
    robots 1 and 2's extrinsics back near the identity.

    Measured (experiments/results/table2.md): ATE 0.2184 m (off), 0.2223 m (on); robots
    1 and 2 given 6.4 and 3.6 deg off, estimated -1.68 and +0.60 deg, within 0.08 m."""
    for res in full_noisy.values():
        assert res.final["T_WB"]["ate_m"] < 0.3
        assert res.final["T_WB"]["ate_m"] < 0.15 * res.initial["T_WB"]["ate_m"]
    est = np.array(full_noisy["on"].extra["calibration"]["estimated_T_BS_xy_deg"])
    assert np.all(np.abs(est[:2, 2]) < 2.0) and np.all(np.abs(est[:2, :2]) < 0.1)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=False,
    reason="not reproduced on dataset 6 with the paper's constant range sigma, by any estimator "
    "that reports a pose when it leaves a 30-step window: ATE 0.2223 m with auto-calibration "
    "against 0.2184 m without (GBP), 0.2287 against 0.2248 m (the centralised MAP reported at "
    "the same lag); only the whole-run MAP lowers it, 0.2055 -> 0.2017 m (see "
    "experiments/results/table2.md); with the range-proportional sigma it holds (next tests)",
)
def test_full_dataset_autocalibration_lowers_the_ate(full_noisy: dict[str, RunResult]) -> None:
    """The paper's Table II claim: with calibration noise, auto-calibration lowers the ATE
    and returns the extrinsics near the identity."""
    off, on = full_noisy["off"], full_noisy["on"]
    assert on.final["T_WB"]["ate_m"] < off.final["T_WB"]["ate_m"]
    cal = on.extra["calibration"]
    got, given = cal["estimated_offset"], cal["given_offset"]
    assert got["r_rmse_deg"] < 0.5 * given["r_rmse_deg"]
    assert got["t_rmse_m"] < given["t_rmse_m"]


@pytest.mark.slow
def test_full_dataset_window_calibration_is_the_maps(
    real_path: Path, full_noisy: dict[str, RunResult]
) -> None:
    """At the paper's sigmas too, the window's joint prior leaves each sensor rotation
    where the centralised MAP of the whole run puts it (within a degree per robot; the
    constant-message prior left robot 4 at -16.8 deg against the MAP's -8.3).

    Measured (experiments/results/table2.md): largest difference 0.52 deg (robot 4, -8.85
    against -8.33 deg)."""
    m = run_map(MrclamConfig(dataset=real_path, calib_noise=True))
    est = np.array(m.extra["calibration"]["estimated_T_BS_xy_deg"])
    got = np.array(full_noisy["on"].extra["calibration"]["estimated_T_BS_xy_deg"])
    assert np.all(np.abs(got[:, 2] - est[:, 2]) < 1.0), (got[:, 2], est[:, 2])


@pytest.fixture(scope="module")
def full_noisy_range(real_path: Path) -> dict[str, RunResult]:
    """As ``full_noisy`` with the range sigma max(0.08 m, 0.045 x range), the spread of
    dataset 6's range errors against its ground truth (about 3 + 3 minutes)."""
    ds = load(MrclamConfig(dataset=real_path))

    def cfg(on: bool) -> MrclamConfig:
        return MrclamConfig(dataset=real_path, calib=on, calib_noise=True, range_sigma_per_m=0.045)

    return {k: run_inproc(cfg(k == "on"), ds) for k in ("off", "on")}


@pytest.mark.slow
def test_full_dataset_autocalibration_with_range_sigma(
    full_noisy_range: dict[str, RunResult],
) -> None:
    """With the range-proportional sigma, auto-calibration lowers the ATE and cuts the
    extrinsics' rotation error to under a third; four of the five sensors come back within
    1.5 deg.

    Measured (experiments/results/table2-range0.045.md): ATE 0.1517 m (off), 0.1347 m (on);
    rotation RMSE over robots 7.20 -> 2.18 deg; robots 1, 2, 3, 5 at -0.95, +1.32, +0.10,
    +0.47 deg, robot 4 at -4.57 deg (given +0.41)."""
    off, on = full_noisy_range["off"], full_noisy_range["on"]
    assert on.final["T_WB"]["ate_m"] < 0.9 * off.final["T_WB"]["ate_m"]
    cal = on.extra["calibration"]
    got, given = cal["estimated_offset"], cal["given_offset"]
    assert got["r_rmse_deg"] < 0.35 * given["r_rmse_deg"]
    est = np.array(on.extra["calibration"]["estimated_T_BS_xy_deg"])
    assert np.all(np.abs(est[[0, 1, 2, 4], 2]) < 1.5), est[:, 2]


@pytest.mark.slow
def test_full_dataset_gbp_beside_its_centralised_map(
    real_path: Path, full_noisy_range: dict[str, RunResult]
) -> None:
    """Windowed GBP against the centralised MAP of the same factors (no window, nothing
    marginalised): reported at the window's lag, the MAP's ATE is GBP's (the window and the
    distribution lose almost nothing); over the whole run at once it is lower (a pose's
    estimate there uses every later reading). GBP's sensor rotations are the MAP's within
    a degree per robot: the MAP too puts robot 4's sensor 4 deg off the identity (the
    readings fit the identity on the true poses, see the README), so that offset is the
    model's.

    Measured (experiments/results/table2-range0.045.md): ATE GBP 0.1347 m, MAP at lag
    30-34 0.1360 m, whole-run MAP 0.1246 m; sensor rotations at most 0.41 deg from the
    MAP's (robot 4: -4.57 against -4.16 deg)."""
    cfg = MrclamConfig(dataset=real_path, calib_noise=True, range_sigma_per_m=0.045)
    m = run_map(cfg)
    lagged = run_map(cfg, every=5, lag=cfg.window)
    gbp = full_noisy_range["on"]
    g_ate, l_ate = gbp.final["T_WB"]["ate_m"], lagged.final["T_WB"]["ate_m"]
    assert {s["stop"] for s in m.extra["map"]} == {"rel_tol"}
    assert abs(g_ate - l_ate) < 0.03 * l_ate
    assert m.final["T_WB"]["ate_m"] < min(g_ate, l_ate)
    est = np.array(m.extra["calibration"]["estimated_T_BS_xy_deg"])
    got = np.array(gbp.extra["calibration"]["estimated_T_BS_xy_deg"])
    assert np.all(np.abs(got[:, 2] - est[:, 2]) < 1.0), (got[:, 2], est[:, 2])
    assert np.all(np.abs(est[[0, 1, 2, 4], 2]) < 1.6), est[:, 2]
    assert -5.0 < est[3, 2] < -3.0


def test_table2_with_a_range_model_writes_its_own_files(tmp_path: Path) -> None:
    """``experiments.table2 --range-sigma-per-m K`` writes ``table2-rangeK.md/.json`` (the
    paper-settings ``table2.*`` untouched), records K and says which noise model it used."""
    from experiments import table2

    folder = _make(tmp_path / "d")
    args = ["--dataset", str(folder), "--out", str(tmp_path), "--iters", "2", "--window", "3"]
    assert table2.main([*args, "--range-sigma-per-m", "0.1"]) == 0
    assert not (tmp_path / "table2.md").exists()
    d = json.loads((tmp_path / "table2-range0.1.json").read_text())
    assert d["meta"]["range_sigma_per_m"] == 0.1
    assert [(r["noise"], r["autocalib"]) for r in d["rows"]] == table2.ROWS
    md = (tmp_path / "table2-range0.1.md").read_text()
    assert "max(0.08 m, 0.1 x range)" in md
    # each row beside the centralised MAP of the same factors, converged
    assert "centralised MAP" in md
    for r in d["rows"]:
        assert np.isfinite(r["map"]["ate_m"]) and r["map"]["stops"] == ["rel_tol"]
    assert table2.main([*args, "--no-map"]) == 0
    assert all("map" not in r for r in json.loads((tmp_path / "table2.json").read_text())["rows"])
    assert "centralised MAP" not in (tmp_path / "table2.md").read_text()
    with pytest.raises(SystemExit):
        table2.main([*args, "--range-sigma-per-m", "-0.5"])
    assert not (tmp_path / "table2-range-0.5.md").exists()
