"""The TUM trajectories every run writes (coordinator/outputs/tum.py), read by evo: evo's APE
with no alignment, over every robot's poses, equals the run's own T_WB ATE and ARE."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.main_ape import ape
from evo.tools import file_interface

from agent.gbp.settings import GBPSettings
from coordinator import cli
from coordinator.outputs.mrclam import write_outputs
from coordinator.runs.mrclam import run_inproc
from coordinator.world.mrclam import MrclamConfig, load


def evo_ape(folder: Path, names: list[str]) -> tuple[float, float, int]:
    """evo's APE (translation [m], rotation angle [deg]; no alignment, no scale) of each
    robot's ``<name>_est.tum`` against ``<name>_gt.tum``: the RMSE over every robot's
    poses, and the number of poses."""
    errors: dict[str, list[np.ndarray]] = {"t": [], "r": []}
    relations = {
        "t": evo_metrics.PoseRelation.translation_part,
        "r": evo_metrics.PoseRelation.rotation_angle_deg,
    }
    for name in names:
        ref = file_interface.read_tum_trajectory_file(str(folder / f"{name}_gt.tum"))
        est = file_interface.read_tum_trajectory_file(str(folder / f"{name}_est.tum"))
        np.testing.assert_array_equal(ref.timestamps, est.timestamps)
        for k, rel in relations.items():
            res = ape(ref, est, rel, align=False, correct_scale=False)
            errors[k].append(res.np_arrays["error_array"])
    t, r = (np.concatenate(errors[k]) for k in ("t", "r"))
    return float(np.sqrt(np.mean(t**2))), float(np.sqrt(np.mean(r**2))), len(t)


@pytest.mark.parametrize("solver", ["gbp", "lm"])
def test_evo_ape_of_a_sim_run_is_its_ate(tmp_path: Path, solver: str) -> None:
    """``swarm sim`` (GBP, and GTSAM's LM): tum/robot<i>_{est,gt}.tum beside results.json,
    one pose per step (timestamps 0..steps); evo's APE is the final T_WB ATE and ARE."""
    out = tmp_path / "run"
    args = ["sim", "--robots", "4", "--steps", "5", "--iters", "5", "--seed", "2"]
    assert cli.main([*args, "--solver", solver, "--out", str(out)]) == 0
    final = json.loads((out / "results.json").read_text())["final"]["T_WB"]
    ate, are, poses = evo_ape(out / "tum", [f"robot{i}" for i in range(4)])
    assert poses == 4 * 6
    assert abs(ate - final["ate_m"]) < 1e-6
    assert abs(are - final["are_deg"]) < 1e-6
    assert final["ate_m"] > 1e-3  # not trivially zero
    rows = np.loadtxt(out / "tum" / "robot3_est.tum")
    np.testing.assert_array_equal(rows[:, 0], np.arange(6))


def test_evo_ape_of_mrclam_is_its_ate(tmp_path: Path, real_path: Path) -> None:
    """MR.CLAM (planar, 20 s of dataset 6): tum/robot<subject>_*.tum on the grid times;
    evo's APE is the final T_WB ATE and ARE."""
    cfg = MrclamConfig(
        dataset=real_path, duration=20.0, window=10, gbp=GBPSettings(iters_per_step=10)
    )
    ds = load(cfg)
    res = run_inproc(cfg, ds)
    write_outputs(tmp_path, res, ds)
    ate, are, poses = evo_ape(tmp_path / "tum", [f"robot{r.subject}" for r in ds.robots])
    assert poses == len(ds.robots) * len(ds.times)
    assert abs(ate - res.final["T_WB"]["ate_m"]) < 1e-6
    assert abs(are - res.final["T_WB"]["are_deg"]) < 1e-6
    rows = np.loadtxt(tmp_path / "tum" / "robot1_est.tum")
    np.testing.assert_allclose(rows[:, 0], ds.times, rtol=0, atol=1e-6)
