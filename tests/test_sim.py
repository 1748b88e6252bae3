"""End-to-end in-process runs (coordinator.runs.inproc.run_gbp): accuracy, the results schema,
determinism, and a channel that delivers nothing.

Measured for the run below (N = 8, T = 10, seed 0, robust off, paper defaults otherwise):
initial T_WB ATE 0.0818 m, final 0.0472 m (0.0474 m with the unary-factor fix of
tests/test_gbp.py::UNARY_BUG); T_BS 0.101 m / 10.3 deg initially, 0.055 m / 2.8 deg at the
end; 23,110 inter-robot messages delivered. About 4-7 s per run on this machine.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.gbp.settings import GBPSettings
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import run_gbp
from coordinator.runs.result import RunResult
from coordinator.world.channel import ChannelConfig
from coordinator.world.scenario import dead_reckoning
from coordinator.world.simulated import World, WorldConfig

CFG = RunConfig(world=WorldConfig(robots=8, steps=10, seed=0), gbp=GBPSettings(robust=False))
ATE_BOUND = 0.062  # 1.3x the measured 0.0474 m (0.0472 m as the engine is today)
METRIC_KEYS = {"T_WB": {"ate_m", "are_deg"}, "T_BS": {"ate_m", "are_deg"}, "t_BM": {"ate_m"}}


@pytest.fixture(scope="module")
def run() -> RunResult:
    return run_gbp(CFG)


@pytest.fixture(scope="module")
def isolated() -> RunResult:
    return run_gbp(RunConfig(world=CFG.world, gbp=CFG.gbp, channel=ChannelConfig(comm_range=0.0)))


def _public(res: RunResult) -> dict:
    return {k: v for k, v in res.to_json().items() if k != "wall_s"}


def _check_metrics(m: dict) -> None:
    assert set(m) == set(METRIC_KEYS)
    for k, fields in METRIC_KEYS.items():
        assert set(m[k]) == fields
        for v in m[k].values():
            assert isinstance(v, float) and math.isfinite(v) and v >= 0.0


def test_accuracy(run: RunResult) -> None:
    ini, fin = run.initial, run.final
    assert fin["T_WB"]["ate_m"] < ATE_BOUND
    assert fin["T_WB"]["ate_m"] < 0.75 * ini["T_WB"]["ate_m"]  # measured 0.58x
    assert fin["T_WB"]["are_deg"] < ini["T_WB"]["are_deg"]  # 2.18 vs 2.88 deg
    # calibration improves: 0.101 m -> 0.055 m, 10.3 deg -> 2.8 deg, marker 0.090 -> 0.049 m
    assert fin["T_BS"]["ate_m"] < 0.75 * ini["T_BS"]["ate_m"]
    assert fin["T_BS"]["are_deg"] < 0.5 * ini["T_BS"]["are_deg"]
    assert fin["t_BM"]["ate_m"] < 0.75 * ini["t_BM"]["ate_m"]


def test_results_schema(run: RunResult) -> None:
    res = run.to_json()
    assert {"config", "initial", "final", "history", "wall_s", "traffic"} <= set(res)
    assert res["config"] == CFG.to_dict()
    assert res["config"]["robots"] == 8 and res["config"]["steps"] == 10
    assert res["config"]["sensor"] == "range-bearing"
    assert res["config"]["gbp"]["robust"] is False
    _check_metrics(res["initial"])
    _check_metrics(res["final"])
    hist = res["history"]
    assert [h["step"] for h in hist] == list(range(1, 11))
    for h in hist:
        _check_metrics(h["metrics"])
    assert hist[-1]["metrics"] == res["final"]
    assert isinstance(res["wall_s"], float) and res["wall_s"] > 0.0
    tr = res["traffic"]
    assert isinstance(tr["inter_robot_messages_delivered"], int)
    assert tr["inter_robot_messages_delivered"] > 1000  # measured 23,110
    assert 0.0 < tr["max_lambda"] <= CFG.gbp.lambda_max  # capped regulariser: 10.0
    assert tr["pairs_ever_in_range"] == 1.0  # no comm range: every pair linked
    json.dumps(res)  # the schema is plain JSON
    T_WB, T_BS, t_BM = run.estimates
    assert T_WB.shape == (8, 11, 4, 4) and T_BS.shape == (8, 4, 4) and t_BM.shape == (8, 3)


def test_deterministic(run: RunResult) -> None:
    again = run_gbp(CFG)
    assert _public(again) == _public(run)
    for a, b in zip(again.estimates, run.estimates, strict=True):
        np.testing.assert_array_equal(a, b)


def test_no_links_no_messages_no_calibration(run: RunResult, isolated: RunResult) -> None:
    """comm_range = 0: no inter-robot message is delivered; the range-bearing factors never
    get their marker's message, so nothing constrains the extrinsics: they stay at the
    factory values (measured max deviation 5.6e-17 for T_BS, 0.0 for t_BM; the error
    metrics equal the initial ones exactly) and the poses stay at dead reckoning (measured
    max deviation 1.1e-14, ATE difference 7e-16)."""
    tr = isolated.traffic
    assert tr["inter_robot_messages_delivered"] == 0
    assert tr["pairs_ever_in_range"] == 0.0
    ini, fin = isolated.initial, isolated.final
    assert ini == run.initial  # same world, same dead reckoning
    for k in ("T_BS", "t_BM"):
        for f, v in ini[k].items():
            assert fin[k][f] == pytest.approx(v, abs=1e-9), (k, f)
    T_WB, T_BS, t_BM = isolated.estimates
    world = World(CFG.world)
    factory_S = np.stack([s.sensor_calib for s in world.priors])
    factory_M = np.stack([s.marker_calib for s in world.priors])
    assert np.abs(T_BS - factory_S).max() < 1e-9, np.abs(T_BS - factory_S).max()
    assert np.abs(t_BM - factory_M).max() < 1e-9, np.abs(t_BM - factory_M).max()
    sensing = [world.advance() for _ in range(CFG.world.steps)]
    assert np.abs(T_WB - dead_reckoning(world.priors, sensing).T_WB).max() < 1e-9
    T_BS_run = run.estimates.T_BS
    assert np.abs(T_BS - T_BS_run).max() > 1e-3  # the connected run did calibrate
    assert fin["T_WB"]["ate_m"] == pytest.approx(ini["T_WB"]["ate_m"], rel=1e-6)
