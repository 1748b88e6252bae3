"""The centralised batch MAP solver (coordinator.baselines.batch_map).

- On the simulated 3-D swarm it finds the solution of GTSAM's Levenberg-Marquardt on the same
  factors (coordinator.baselines.lm hands them to GTSAM, priors and odometry as GTSAM's own
  prior and between factors, and solves with GTSAM's elimination), with and without the DCS
  kernel.
- It refuses what it cannot solve (a graph with window priors, bad settings).
- On MR.CLAM (real data, skipped without it) it finds GTSAM's solution of the planar graph,
  and equals GBP run on the whole graph without a window, i.e. GBP converges to the MAP of
  its factors there.

Measured values the bounds come from are in the comments next to them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agent.gbp.settings import GBPSettings
from agent.window.messages import marginalise
from coordinator.baselines.batch_map import GraphProblem, MapSettings, solve_graph
from coordinator.runs.inproc import Swarm
from coordinator.world.simulated import World, WorldConfig


def swarm_graph(robots: int, steps: int, seed: int, calib: bool = True) -> Swarm:
    """The whole graph of a simulated swarm, every step sensed, no iteration."""
    world = World(WorldConfig(robots=robots, steps=steps, seed=seed))
    return Swarm.of(world, GBPSettings(calib=calib)).sense_all()


def assert_equals_gtsam_lm(make_swarm: Callable[[], Swarm], robust: bool) -> None:
    """Our solver on one swarm's whole graph, GTSAM's LM on another built the same: both run
    to a relative tolerance of 1e-14 and end at the same estimates."""
    lm = pytest.importorskip("coordinator.baselines.lm")
    swarm, gtsam_swarm = make_swarm(), make_swarm()
    res = solve_graph(swarm.graph, MapSettings(robust=robust, rel_tol=1e-14))
    assert res.stop in ("rel_tol", "mu_max")
    assert res.cost < res.cost_initial
    tight = lm.LMSettings(relative_error_tol=1e-14, absolute_error_tol=0.0)
    ref = lm.solve_lm(gtsam_swarm.graph, robust=robust, settings=tight)
    for a, b in zip(swarm.estimates(), gtsam_swarm.estimates(), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # GTSAM's error is half our cost without the kernel (its DCS scales differently)
    if not robust:
        assert ref["error_final"] == pytest.approx(0.5 * res.cost, rel=1e-6)


@pytest.mark.parametrize("calib, robust", [(True, False), (False, False), (True, True)])
def test_equals_gtsam_lm_on_the_swarm(calib: bool, robust: bool) -> None:
    """Measured (N = 6, T = 8, seed 3): largest difference of any estimate entry 5.0e-8
    (calibrating), 0 (T_BS, t_BM held) and 1.0e-8 (DCS on)."""
    assert_equals_gtsam_lm(lambda: swarm_graph(6, 8, 3, calib), robust)


def test_solution_is_a_stationary_point() -> None:
    """At the solution the gradient is small against where it started; the cost never rises
    from the initial guess. Measured: |g| / |g0| = 6.9e-8 (8 linear solves)."""
    graph = swarm_graph(5, 6, 1).graph
    prob = GraphProblem(graph)
    _, g0, c0 = prob.normal_equations(prob.points())
    res = solve_graph(graph, MapSettings(rel_tol=1e-12))
    _, g1, c1 = GraphProblem(graph).normal_equations(GraphProblem(graph).points())
    assert c1 == pytest.approx(res.cost, rel=1e-12)
    assert c1 < c0
    assert np.linalg.norm(g1) < 1e-4 * np.linalg.norm(g0)


def test_refuses_window_priors_and_bad_settings() -> None:
    graph = swarm_graph(3, 3, 0).graph
    vs = graph.vars["SE3"]
    for k in range(5):
        graph.iterate(3, k)
    ms = marginalise(graph, [int(vs.t["key"][0])])
    assert ms.priors_new > 0
    with pytest.raises(ValueError, match="window prior"):
        GraphProblem(graph)
    with pytest.raises(ValueError, match="dcs_phi"):
        MapSettings(dcs_phi=0.0)
    with pytest.raises(ValueError, match="mu_init"):
        MapSettings(mu_init=0.0)
    with pytest.raises(ValueError, match="max_iterations"):
        MapSettings(max_iterations=-1)


# ----------------------------------------------------------------------------- MR.CLAM
def test_equals_gtsam_lm_on_mrclam(real_path: Path) -> None:
    """The planar graph of the first 40 s of dataset 6 (landmarks, calibration noise,
    auto-calibration, no window): GTSAM's LM on SE(2) finds the same solution. Measured:
    largest difference 9.7e-8 (T_WB), 9.1e-8 (T_BS), 2.5e-8 (t_BM)."""
    from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load

    cfg = MrclamConfig(dataset=real_path, duration=40.0, calib_noise=True)
    ds = load(cfg)
    make = lambda: Swarm.of(MrclamScenario(ds, cfg), cfg.settings, windowed=False).sense_all()  # noqa: E731
    assert_equals_gtsam_lm(make, robust=False)


@pytest.mark.slow
def test_mrclam_map_equals_gbp_without_a_window(real_path: Path) -> None:
    """The first 200 s, calibration noise and auto-calibration on, range sigma 0.045 per
    metre: GBP with a window longer than the run (nothing marginalised) against the batch
    MAP of the same factors. Measured: ATE 0.1414 m (GBP) and 0.1407 m (MAP), sensor
    rotations differing by at most 0.43 deg (about 90 s)."""
    from coordinator.baselines.batch_map import run_map
    from coordinator.runs.mrclam import run_inproc
    from coordinator.world.mrclam import MrclamConfig

    cfg = MrclamConfig(
        dataset=real_path, duration=200.0, window=300, calib_noise=True, range_sigma_per_m=0.045
    )
    g = run_inproc(cfg)
    m = run_map(cfg)
    assert all(s["stop"] == "rel_tol" for s in m.extra["map"])
    assert m.final["T_WB"]["ate_m"] == pytest.approx(g.final["T_WB"]["ate_m"], rel=0.01)
    rot = lambda r: np.array([x[2] for x in r.extra["calibration"]["estimated_T_BS_xy_deg"]])  # noqa: E731
    assert np.abs(rot(m) - rot(g)).max() < 0.6
