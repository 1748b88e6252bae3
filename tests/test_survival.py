"""Runs that survive their router and their coordinator (issue 18, items 5 to 7).

The live tests run real processes over real Zenoh on loopback and kill them with SIGKILL:
the router under a running `swarm run` (restarted on the same port), the coordinator
(restarted with --resume, from its journal). Each must end with the estimates of an
uninterrupted run, bit for bit. The others check the pieces: results written after every
step, the coordinator's bounded queue, an agent answering an Iterate asked again, the
journal's file round trip.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import protocol as P
from agent.node import Agent, AgentConfig
from coordinator.runs.inproc import run_gbp
from coordinator.runs.observe import Observer
from coordinator.runs.result import RunResult, write_json
from coordinator.runtime import coordinator as C
from coordinator.runtime import journal as J
from coordinator.runtime.launcher import run_emulator
from tests.test_emulator import config


def estimates(out: Path, n: int) -> list[np.ndarray]:
    z = np.load(out / "estimates.npz")
    return [np.stack([z[f"{k}_{r}"] for r in range(n)]) for k in ("T_WB", "T_BS", "t_BM")]


def assert_bitwise(ref, out: Path) -> None:
    """The run's ``estimates.npz`` in ``out`` is the uninterrupted run's, bit for bit."""
    for a, b in zip(ref, estimates(out, len(ref.T_WB)), strict=True):
        np.testing.assert_array_equal(a, b)


def events(log: Path) -> list[dict]:
    return [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []


def wait_for(log: Path, pred, timeout: float = 90.0) -> dict:
    """The first record of the JSON-lines ``log`` that ``pred`` accepts (waits for it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            for rec in events(log):
                if pred(rec):
                    return rec
        except json.JSONDecodeError:  # a line being written
            pass
        time.sleep(0.003)
    raise AssertionError(f"{log}: nothing of the kind in {timeout} s")


def step_done(step: int):
    """A predicate of :func:`wait_for`: the coordinator's ``step_done`` of ``step``."""

    def pred(rec: dict) -> bool:
        return rec["event"] == "step_done" and rec["fields"]["step"] == step

    return pred


# ----------------------------------------------------------------------------- results


def test_results_are_written_after_every_step_atomically(tmp_path: Path) -> None:
    """`results.json` exists from the first step on, always whole (read in a loop while
    the run writes it), ``complete`` false with the steps so far, true at the end."""
    cfg = config(n=4, steps=4, iters=4)
    seen: list[tuple[bool, int]] = []
    stop = threading.Event()
    path = tmp_path / "results.json"

    def read() -> None:
        while not stop.is_set():
            if path.exists():
                doc = json.loads(path.read_text())  # never half a file
                seen.append((doc["complete"], len(doc["history"])))
            time.sleep(0.002)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        res = run_emulator(cfg, tmp_path)
    finally:
        stop.set()
        reader.join()
    doc = json.loads(path.read_text())
    assert doc["complete"] is True and res.complete
    assert [h["step"] for h in doc["history"]] == [1, 2, 3, 4]
    partial = sorted({n for done, n in seen if not done})
    assert partial and set(partial) <= {1, 2, 3}, partial
    assert all(done == (n == 4) for done, n in seen)
    lengths = [n for _, n in seen]
    assert lengths == sorted(lengths)  # a step's results never replace a later one's
    assert not list(tmp_path.glob(".results.json.*"))  # no temporary file left


def test_write_json_is_atomic(tmp_path: Path, monkeypatch) -> None:
    """A writer that fails half-way leaves the previous file and no temporary one."""
    p = write_json(tmp_path / "results.json", {"complete": False})
    assert oct(p.stat().st_mode & 0o777) == "0o644"

    def broken(*a, **k):  # noqa: ANN002, ANN003
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        write_json(p, {"complete": True})
    assert json.loads(p.read_text()) == {"complete": False}
    assert [x.name for x in tmp_path.iterdir()] == ["results.json"]
    assert RunResult({}, {}, {}, [], 0.0).to_json()["complete"] is True


# ----------------------------------------------------------------------------- the pieces


def test_the_coordinators_queue_is_bounded_and_counts_what_it_drops(tmp_path: Path) -> None:
    q = C.EventQueue(3)
    assert all(q.put(("state", i)) for i in range(3))
    assert not q.put(("state", 3)) and q.dropped == 1
    assert q.put(("alive", (0, True, False)), bounded=False)  # liveliness: never dropped
    assert [q.get(0.1)[1] for _ in range(4)] == [0, 1, 2, (0, True, False)]
    assert q.put(("state", 4))  # room again

    class Payload:
        def __len__(self) -> int:
            return P.MAX_MESSAGE_BYTES + 1

        def to_bytes(self) -> bytes:
            raise AssertionError("an oversized payload is never copied")

    class Sample:
        key_expr = "swarm/x/robot/0/state"
        payload = Payload()

    coord = C.Coordinator(config(n=2, steps=1, iters=1), None, "x", tmp_path)  # type: ignore[arg-type]
    try:
        coord._on_state(Sample())
        assert coord._next(0.1) is None
        assert coord.bad_inputs == 1 and coord.oversize == 1
        coord.q = C.EventQueue(1)
        coord.q.put(("state", ("k", b"")))
        coord.q.put(("state", ("k", b"")))
        coord._poll()
    finally:
        coord.close()
    recs = events(tmp_path / "coordinator.jsonl")
    assert any(
        r["event"] == "bad_input" and "larger than any" in r["fields"]["reason"] for r in recs
    )
    full = [r for r in recs if r["event"] == "queue_full"]
    assert full and full[0]["level"] == "warning" and full[0]["fields"]["dropped"] == 1


def test_an_agent_asked_again_sends_again_and_never_iterates_twice() -> None:
    """An Iterate this robot has run or is running: its batches from the iteration before
    that one on, and its reports from that one on, go out again (the very bytes); one older
    than what it keeps: nothing; a later one: run."""
    agent = Agent(AgentConfig(run="x"), session=None)  # type: ignore[arg-type]
    agent.id, agent.iters_per_step = 0, 3
    put: list = []
    agent._put_gbp = lambda key, data: put.append((key, data))  # type: ignore[method-assign]

    class Pub:
        def put(self, data: bytes) -> None:
            put.append(("state", data))

    agent.pub_state = Pub()
    assert not agent._repeated(1, 0)  # nothing done yet: a new iteration
    agent._sent = {(1, 0): [("gbp/1", b"a")], (1, 1): [("gbp/1", b"b")]}
    agent._reports = {(1, 0): b"report-1-0", (1, 1): b"report-1-1"}
    agent._done = (1, 1)
    assert agent._repeated(1, 1)
    assert put == [("gbp/1", b"a"), ("gbp/1", b"b"), ("state", b"report-1-1")]
    put.clear()
    assert agent._repeated(1, 0)  # its report lost too: everything since
    assert put == [("gbp/1", b"a"), ("gbp/1", b"b"), ("state", b"report-1-0"),
                   ("state", b"report-1-1")]  # fmt: skip
    put.clear()
    assert not agent._repeated(1, 2)  # the next one: run it
    agent._doing = (1, 2)
    assert agent._repeated(1, 2) and put == [("gbp/1", b"b")]  # under way: batches only
    agent._sent = {(1, 2): [("gbp/1", b"c")], (2, 0): [("gbp/1", b"d")]}
    agent._reports = {(1, 2): b"report-1-2", (2, 0): b"report-2-0"}
    agent._doing, agent._done = None, (2, 0)
    put.clear()
    assert agent._repeated(2, 0)  # a step's first: the batches of the last step's last
    assert put == [("gbp/1", b"c"), ("gbp/1", b"d"), ("state", b"report-2-0")]
    put.clear()
    assert agent._repeated(1, 1) and put == []  # older than what it keeps: ignored
    assert agent.resent == 4


def test_an_agent_keeps_one_step_and_one_iteration_of_what_it_sent() -> None:
    agent = Agent(AgentConfig(run="x"), session=None)  # type: ignore[arg-type]
    agent.iters_per_step = 3
    store = {(t, k): b"" for t in (1, 2, 3) for k in range(3)}
    agent._keep(store)
    assert sorted(store) == [(2, 2), (3, 0), (3, 1), (3, 2)]


def test_the_journal_reads_back_what_it_wrote(tmp_path: Path) -> None:
    j = J.CoordinatorJournal(tmp_path)
    assert j.load() is None
    j.reset()
    est = {0: {"T_WB": np.arange(32.0).reshape(2, 4, 4) / 7.0, "T_BS": np.eye(4)}}
    state = {"run": "r", "complete": False, "config": {"a": (1, 2)}, "scenario": {"kind": "W"}}
    state |= {"mode": "lockstep", "events_done": 5}
    j.append("sensing", "d1")
    j.save(state, est, 1)
    j.append("history", {"step": 1})
    j.save(state | {"events_done": 6}, est, 1)  # estimates unchanged: not rewritten
    j.append("sensing", "d2")
    j.save(state | {"events_done": 7}, est, 2)
    j.append("history", {"step": 2})  # after the last save: not the journal's
    assert sorted(p.name for p in (tmp_path / J.DIR).iterdir()) == [
        "estimates-000002.npz",
        "history.jsonl",
        "journal.jsonl",
        "sensing.txt",
    ]
    res = J.CoordinatorJournal(tmp_path).load()
    assert res is not None and res.events_done == 7
    assert res.state["sensing"] == ["d1", "d2"] and res.state["history"] == [{"step": 1}]
    assert (tmp_path / J.DIR / "history.jsonl").read_text() == '{"step": 1}\n'  # cut
    np.testing.assert_array_equal(res.estimates[0]["T_WB"], est[0]["T_WB"])  # bit for bit
    assert J.check(res, "r", {"a": (1, 2)}, {"kind": "W"}) is None
    assert "run 'r'" in J.check(res, "s", {"a": (1, 2)}, {"kind": "W"})
    assert "another config" in J.check(res, "r", {"a": (1, 3)}, {"kind": "W"})
    assert len((tmp_path / J.DIR / "journal.jsonl").read_text().splitlines()) == 1  # cut
    with open(tmp_path / J.DIR / "journal.jsonl", "a") as f:
        f.write('{"torn": ')  # a kill in the middle of a save: the line before counts
    res = J.CoordinatorJournal(tmp_path).load()
    assert res is not None and res.events_done == 7
    (tmp_path / J.DIR / "journal.jsonl").write_text("{not json\n")
    with pytest.raises(J.JournalError, match="no whole state"):
        J.CoordinatorJournal(tmp_path).load()


# ----------------------------------------------------------------------------- live runs


def test_controls_asked_again_change_nothing(tmp_path: Path, monkeypatch) -> None:
    """A coordinator that asks again for every iteration many times over (every 3 ms):
    the agents send their reports and batches again and again, and the estimates are
    those of the run that asked once, bit for bit (with GBP dropout and channel loss)."""
    cfg = config(n=4, steps=4, iters=6, dropout=0.3, loss=0.3)
    ref = run_gbp(cfg)
    monkeypatch.setattr(C.Coordinator, "_retry_interval", lambda self: 0.003)
    res = run_emulator(cfg, tmp_path)
    assert res.extra["retries"] > cfg.world.steps * cfg.gbp.iters_per_step
    resent = sum(
        1
        for p in (tmp_path / "logs").glob("agent-*.jsonl")
        for r in events(p)
        if r["event"] == "resend" and r["fields"]["batches"] > 0
    )
    assert resent > 0
    assert_bitwise(ref.estimates, tmp_path)
    assert res.extra["left"] == [] and res.extra["rejoined"] == []


def test_router_killed_and_restarted_mid_run(tmp_path: Path) -> None:
    """`swarm run` with the router as a process of its own: SIGKILL to the router in step
    3, a new router on the same port 1.5 s later. Agents and coordinator reconnect and
    re-declare by themselves; nobody is dropped (a token that vanished with the router is
    waited for); lost controls, reports and batches are asked for again; the run ends with
    the estimates of the uninterrupted run, bit for bit."""
    cfg = config(n=4, steps=5, iters=8, dropout=0.3, loss=0.3)
    ref = run_gbp(cfg)
    log = tmp_path / "coordinator.jsonl"
    done: dict[str, float] = {}
    router: list = []

    class KillRouter(Observer):
        """Once iteration (3, 4) is in: the router dies 2 ms later (the agents are then
        in iteration (3, 5): its control, batches and reports are lost), and a new one
        starts on the same port 1.5 s later."""

        def iteration(self, view) -> None:  # noqa: ANN001
            if (view.step, view.iteration) == (3, 4):
                threading.Thread(target=self.outage, daemon=True).start()

        def outage(self) -> None:
            time.sleep(0.002)
            router[0].kill()
            done["killed"] = time.monotonic()
            time.sleep(1.5)
            router[0].start().wait_ready()
            done["restarted"] = time.monotonic()

    res = run_emulator(
        cfg, tmp_path, router="process", observer=KillRouter(),
        on_services=lambda s: router.append(s.router),
    )  # fmt: skip
    assert "restarted" in done and router[0].starts == 2
    recs = events(log)
    kinds = [r["event"] for r in recs]
    assert "robot_unreachable" in kinds and "robot_reconnected" in kinds
    assert "republish" in kinds
    assert res.extra["left"] == [] and res.extra["rejoined"] == []
    assert [h["step"] for h in res.history] == list(range(1, cfg.world.steps + 1))
    assert res.extra["agent_exit_codes"] == [0] * cfg.world.robots
    assert_bitwise(ref.estimates, tmp_path)


@pytest.mark.parametrize("when", ["step-end", "mid-iteration"])
def test_coordinator_killed_and_resumed_from_its_journal(tmp_path: Path, when: str) -> None:
    """The router, the coordinator (`swarm coordinator`) and the agents as processes of
    their own: SIGKILL to the coordinator once step 2 is done (``step-end``), or once
    robot 0 has reported iteration (3, 4) (``mid-iteration``: some robots are then an
    iteration ahead of the journal); it is started again with --resume, rebuilds the
    world from its journal, finds the agents (who kept their graphs) by their tokens and
    goes on; the results say `complete` false until the end, and the final estimates are
    those of the uninterrupted run, bit for bit."""
    cfg = config(n=4, steps=6, iters=10, dropout=0.3, loss=0.3)
    ref = run_gbp(cfg)
    run = "survive"
    log = tmp_path / run / "coordinator.jsonl"
    seen: dict[str, object] = {}

    def reported_3_4(rec: dict) -> bool:
        f = rec["fields"]
        return rec["event"] == "iteration" and (f["step"], f["iteration"]) == (3, 4)

    def on_services(services) -> None:  # noqa: ANN001
        def go() -> None:
            if when == "step-end":
                wait_for(log, step_done(2), timeout=120)
            else:
                wait_for(tmp_path / "logs" / "agent-000.jsonl", reported_3_4, timeout=120)
            services.coordinator.kill()  # wherever it is by now
            seen["partial"] = json.loads((tmp_path / run / "results.json").read_text())

        threading.Thread(target=go, daemon=True).start()

    res = run_emulator(
        cfg, tmp_path, run=run, router="process", coordinator="process",
        on_services=on_services,
    )  # fmt: skip
    partial = seen["partial"]
    assert isinstance(partial, dict) and partial["complete"] is False
    assert len(partial["history"]) >= 1  # (step 2 logged; its results may not be out)
    assert res.extra["coordinator_starts"] == 2
    recs = events(log)
    starts = [r for r in recs if r["event"] == "start"]
    assert len(starts) == 2 and starts[1]["fields"]["resumed"]["step"] >= 2
    assert [r["event"] for r in recs].count("resumed") == 1
    assert res.complete and [h["step"] for h in res.history] == list(range(1, 7))
    assert res.extra["left"] == [] and res.extra["rejoined"] == []
    assert res.extra["agent_exit_codes"] == [0] * cfg.world.robots
    assert_bitwise(ref.estimates, tmp_path)


def test_resume_without_a_journal_of_this_run_starts_afresh(tmp_path: Path) -> None:
    cfg = config(n=2, steps=1, iters=1)
    fresh = C.Coordinator(cfg, None, "x", tmp_path, resume=True)  # type: ignore[arg-type]
    fresh.close()
    assert fresh.resumed is None
    other = config(n=2, steps=1, iters=2)
    state = {"run": "x", "complete": False, "config": J.plain(other.to_dict())}
    state |= {"scenario": {}, "mode": "lockstep", "events_done": 3}
    j = J.CoordinatorJournal(tmp_path)
    j.reset()
    j.save(state, {}, 0)
    again = C.Coordinator(cfg, None, "x", tmp_path, resume=True)  # type: ignore[arg-type]
    again.close()
    assert again.resumed is None
    recs = events(tmp_path / "coordinator.jsonl")
    assert [r["event"] for r in recs] == ["journal_none", "journal_ignored"]
    assert recs[1]["fields"]["reason"] == "its run has another config"
