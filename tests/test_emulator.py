"""The multi-process emulator against the in-process runner, logs, faults and bad input.

Each test starts a coordinator and N ``swarm-agent`` processes on loopback.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

import protocol as P
from agent.gbp.settings import GBPSettings
from agent.session import zenoh_config
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import run_gbp
from coordinator.runs.observe import Observer
from coordinator.runtime.launcher import run_emulator
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import WorldConfig


def config(
    n=6, steps=4, iters=6, dropout=0.0, loss=0.0, comm_range=None, seed=3, sensor="range-bearing",
    window=None, window_prior="joint",
) -> RunConfig:  # fmt: skip
    world = WorldConfig(
        robots=n, steps=steps, seed=seed, sensor=sensor, window=window, window_prior=window_prior
    )
    return RunConfig(
        world=world,
        gbp=GBPSettings(
            seed=seed, dropout_internal=dropout, dropout_external=dropout, iters_per_step=iters
        ),
        channel=ChannelConfig(comm_range=comm_range, loss=loss, seed=seed),
    )


def assert_same_estimates(ref, out: Path) -> None:
    """The emulator's ``estimates.npz`` in ``out`` equals the in-process run's estimates."""
    z = np.load(out / "estimates.npz")
    n = len(ref.T_WB)
    est = [np.stack([z[f"{k}_{r}"] for r in range(n)]) for k in ("T_WB", "T_BS", "t_BM")]
    for a, b in zip(ref, est, strict=True):
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) < 1e-9


CASES = {  # id: (sensor, dropout, loss, comm_range, spawn, window (prior))
    "plain": ("range-bearing", 0.0, 0.0, None, "fork", None),
    "dropout30": ("range-bearing", 0.3, 0.0, None, "fork", None),
    "loss50": ("range-bearing", 0.0, 0.5, None, "fork", None),
    "dropout30-loss50-range12": ("range-bearing", 0.3, 0.5, 12.0, "fork", None),
    "exec-agents": ("range-bearing", 0.3, 0.5, 12.0, "exec", None),
    "range-only": ("range-only", 0.0, 0.0, None, "fork", None),
    "range-only-dropout30-loss50-range12": ("range-only", 0.3, 0.5, 12.0, "fork", None),
    "window3-joint-dropout30": ("range-bearing", 0.3, 0.0, None, "fork", (3, "joint")),
    "window3-messages-range12": ("range-bearing", 0.0, 0.0, 12.0, "fork", (3, "messages")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_emulator_equals_in_process(tmp_path, case):
    """Forked agents (the default) and agents started as ``swarm-agent`` commands both
    reproduce the in-process run, with either measurement model, and with the 3-D robots
    sliding a window (6 steps, a window of 3: three slides; the robots stop being
    neighbours once their last observation of each other has left the window)."""
    sensor, dropout, loss, comm_range, spawn, window = CASES[case]
    w, prior = window or (None, "joint")
    steps = 6 if window else 4
    cfg = config(
        steps=steps, dropout=dropout, loss=loss, comm_range=comm_range, sensor=sensor,
        window=w, window_prior=prior,
    )  # fmt: skip
    ref = run_gbp(cfg)
    res = run_emulator(cfg, tmp_path, spawn=spawn)
    assert_same_estimates(ref.estimates, tmp_path)
    for a, b in zip(ref.estimates, res.estimates, strict=True):
        np.testing.assert_array_equal(a, b)  # the result's estimates are the file's
    assert res.extra["left"] == []
    assert res.extra["iterates"] == steps  # one control per step: the agents go on alone
    assert res.config["sensor"] == sensor
    if comm_range is not None:
        # the range really cuts links: fewer pairs than all
        assert ref.traffic["pairs_ever_in_range"] < 1.0


#: Every log line's keys (agent.jsonlog's schema).
LOG_KEYS = {"time", "source", "pid", "level", "event", "fields"}


def test_logs_are_complete_json_lines(tmp_path):
    cfg = config(n=4, steps=3, iters=5)
    res = run_emulator(cfg, tmp_path)
    logs = sorted((tmp_path / "logs").glob("agent-*.jsonl"))
    assert len(logs) == cfg.world.robots
    for path in logs:
        lines = path.read_text().splitlines()
        recs = [json.loads(line) for line in lines]  # every line valid JSON
        assert all(set(r) == LOG_KEYS for r in recs)  # the one schema
        rid = recs[0]["fields"]["robot"]
        assert {r["source"] for r in recs} == {f"agent-{rid}"}
        iters = [r["fields"] for r in recs if r["event"] == "iteration"]
        assert len(iters) == cfg.world.steps * cfg.gbp.iters_per_step
        sent = sum(r["sent"] for r in iters)
        assert sent == res.traffic["per_robot"][str(rid)]["sent_msgs"]
        assert recs[-1]["event"] == "bye"
    coord = [json.loads(x) for x in (tmp_path / "coordinator.jsonl").read_text().splitlines()]
    assert all(set(r) == LOG_KEYS and r["source"] == "coordinator" for r in coord)
    assert coord[-1]["event"] == "done"


def after_step(out: Path, step: int, action):
    """An ``on_started`` callback: once the coordinator's log in ``out`` says step ``step`` is
    done, ``action(procs)`` runs (in a thread of its own)."""

    def on_started(procs):
        def go():
            log = out / "coordinator.jsonl"
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if log.exists() and f'"step_done", "fields": {{"step": {step},' in log.read_text():
                    break
                time.sleep(0.02)
            action(procs)

        threading.Thread(target=go, daemon=True).start()

    return on_started


def test_killed_agent_is_noticed_and_run_finishes(tmp_path):
    cfg = config(n=5, steps=6, iters=8)
    killed: dict[str, float] = {}

    def kill(procs):  # once step 2 is under way
        os.kill(procs[1].pid, signal.SIGKILL)
        killed["t"] = time.time()

    res = run_emulator(cfg, tmp_path, on_started=after_step(tmp_path, 2, kill))
    assert len(res.extra["left"]) == 1
    left = res.extra["left"][0]
    assert left["step"] >= 2
    assert left["t"] - killed["t"] < 1.0  # noticed within a second
    assert len(res.history) == cfg.world.steps
    assert res.final["T_WB"]["ate_m"] < res.initial["T_WB"]["ate_m"] * 2
    # the rest of its step was planned again without it: nobody waited for its batches
    waits = [
        r for p in (tmp_path / "logs").glob("agent-*.jsonl")
        for r in map(json.loads, p.read_text().splitlines()) if r["event"] == "batch_timeout"
    ]  # fmt: skip
    assert waits == []


def test_malformed_input_is_logged_and_dropped(tmp_path):
    """Garbage on every key an agent or the coordinator listens to: logged, counted, and
    the run still finishes with the same estimates. On a bench without authentication
    (``secure=False``), so that the garbage reaches every decoder (with it, the router
    lets no anonymous session in: tests/test_security.py)."""
    cfg = config(n=3, steps=3, iters=5)
    ref = run_gbp(cfg)
    run = "fuzzrun"

    def attack(procs):  # once step 1 is done
        # the launcher's router listens on loopback; find its port in the agent command
        port = procs[0].args[procs[0].args.index("--connect") + 1]
        s = zenoh.open(zenoh_config("client", (port,), ()))
        try:
            good = P.encode(P.Step(step=1))
            bad = [
                b"\x00\x01garbage",
                good[:-1],
                P.encode(P.Stop(reason="x")).replace(b"\x01", b"\x07", 1),
            ]
            keys = [P.ctl_key(run, "iterate"), P.ctl_key(run, "links")]
            for r in range(cfg.world.robots):
                keys += [
                    P.sense_key(run, r),
                    P.gbp_key(run, r, (r + 1) % 3),
                    P.state_key(run, r),
                ]
            for k in keys:
                for b in bad:
                    s.put(k, b)
            # a batch that claims another sender than its key
            fake = P.GbpBatch(sender=2, receiver=0, step=1, iteration=0)
            s.put(P.gbp_key(run, 0, 1), P.encode(fake))
            time.sleep(0.5)
        finally:
            s.close()

    cfg = RunConfig(world=WorldConfig(robots=3, steps=3, seed=3), gbp=cfg.gbp, channel=cfg.channel)
    res = run_emulator(
        cfg, tmp_path, run=run, on_started=after_step(tmp_path, 1, attack), secure=False
    )
    assert res.extra["bad_inputs"] > 0
    bad = 0
    for path in (tmp_path / "logs").glob("agent-*.jsonl"):
        recs = [json.loads(x) for x in path.read_text().splitlines()]
        bad += sum(1 for r in recs if r["event"] == "bad_input")
        for r in recs:
            if r["event"] == "bad_input":
                assert r["level"] == "warning"
                assert r["fields"]["reason"] and "key" in r["fields"]
    assert bad >= 3 * 4  # every agent logged each malformed sample on its keys
    assert_same_estimates(ref.estimates, tmp_path)


class Recorder(Observer):
    """Keeps what a run shows: the config, every iteration's keys, every step's view."""

    def __init__(self) -> None:
        self.config, self.iterations, self.steps, self.closed = None, [], [], None

    def start(self, config, n):  # noqa: ANN001
        self.config = (config, n)

    def iteration(self, view):  # noqa: ANN001
        self.iterations.append((view.step, view.iteration))

    def step(self, view):  # noqa: ANN001
        self.steps.append(view)

    def close(self, result, truth):  # noqa: ANN001
        self.closed = (result, truth)


def test_an_observer_sees_the_same_run_in_process_and_in_the_emulator(tmp_path):
    """The observer hook (coordinator/runs/observe.py) is called at the same events with the
    same estimates whichever way the robots run."""
    cfg = config(steps=3, iters=4)
    seen = {"sim": Recorder(), "run": Recorder()}
    run_gbp(cfg, observer=seen["sim"])
    run_emulator(cfg, tmp_path, observer=seen["run"])
    a, b = seen["sim"], seen["run"]
    assert a.iterations == b.iterations == [(t, k) for t in (1, 2, 3) for k in range(4)]
    assert [v.step for v in a.steps] == [v.step for v in b.steps] == [1, 2, 3]
    for va, vb in zip(a.steps, b.steps, strict=True):
        assert va.robots == vb.robots == list(range(6))
        for x, y in zip(va.estimates, vb.estimates, strict=True):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(va.truth.T_WB, vb.truth.T_WB)
        assert va.metrics == vb.metrics
        assert va.info is not None and va.info.shape == (6, 6, 6)
        np.testing.assert_array_equal(va.info, vb.info)  # the agents report their belief
    assert a.config[1] == b.config[1] == 6
    assert a.closed[0].final == b.closed[0].final
