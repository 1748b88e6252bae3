"""One log line schema for agents, coordinator and router, and ``swarm logs DIR``: a run's
logs merged into one timeline (and :func:`coordinator.runs.logs.records`, the hook the
recordings use)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coordinator import cli
from coordinator.runtime.launcher import free_port

#: Every line's keys, whoever wrote it.
KEYS = {"time", "source", "pid", "level", "event", "fields"}
LEVELS = {"debug", "info", "warning", "error"}


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def router_output(tmp_path: Path) -> list[str]:
    """The stdout lines of a real router process that a client session opened and closed,
    stopped by SIGTERM."""
    import zenoh

    from agent.session import zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "coordinator.runtime.router", "--listen", endpoint]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert '"router_up"' in first, first
        with zenoh.open(zenoh_config("client", (endpoint,), ())):
            time.sleep(0.3)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    return [first, *rest.splitlines()]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A `swarm run` of 3 robots, with a compose.log holding a router's lines as `docker
    compose logs --no-color` writes them (``router-1  | <line>``) among other output."""
    out = tmp_path_factory.mktemp("run")
    assert (
        cli.main(["run", "--robots", "3", "--steps", "2", "--iters", "2", "--out", str(out)]) == 0
    )
    router = router_output(out)
    text = "".join(f"router-1  | {x.rstrip()}\n" for x in router)
    text += "coordinator-1  | results: /runs/run/results.json\nagent-2  | not JSON\n"
    (out / "compose.log").write_text(text)
    return out


def test_every_process_writes_the_one_schema(run_dir: Path) -> None:
    coord = lines(run_dir / "coordinator.jsonl")
    agents = {p.name: lines(p) for p in sorted((run_dir / "logs").glob("agent-*.jsonl"))}
    router = [
        json.loads(x.split(" | ", 1)[1])
        for x in (run_dir / "compose.log").read_text().splitlines()[:-2]
    ]
    assert len(agents) == 3
    for recs in (coord, router, *agents.values()):
        for r in recs:
            assert set(r) == KEYS, r
            assert isinstance(r["time"], float) and r["level"] in LEVELS, r
            assert isinstance(r["event"], str) and isinstance(r["fields"], dict), r
    assert {r["source"] for r in coord} == {"coordinator"}
    for name, recs in agents.items():
        rid = int(name[len("agent-") : -len(".jsonl")])
        assert {r["source"] for r in recs} == {f"agent-{rid}"}
        assert recs[-1]["event"] == "bye" and recs[-1]["fields"]["robot"] == rid
    assert coord[0]["event"] == "start" and coord[-1]["event"] == "done"
    events = [r["event"] for r in router]
    assert {r["source"] for r in router} == {"router"}
    assert events[0] == "router_up" and events[-2:] == ["router_stopping", "router_down"]
    assert {"transport_opened", "transport_closed"} <= set(events), events
    assert router[0]["fields"]["listen"][0].startswith("tcp/127.0.0.1:")


def test_swarm_logs_merges_a_runs_logs_into_one_timeline(run_dir: Path, capsys) -> None:
    want = lines(run_dir / "coordinator.jsonl")
    for p in sorted((run_dir / "logs").glob("agent-*.jsonl")):
        want += lines(p)
    for x in (run_dir / "compose.log").read_text().splitlines()[:-2]:
        want.append(json.loads(x.split(" | ", 1)[1]) | {"source": "router-1"})
    want.sort(key=lambda r: r["time"])
    assert cli.main(["logs", str(run_dir), "--json"]) == 0
    got = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [r["time"] for r in got] == sorted(r["time"] for r in got)
    key = lambda r: json.dumps(r, sort_keys=True)  # noqa: E731
    assert sorted(map(key, got)) == sorted(map(key, want))
    assert {r["source"] for r in got} == {
        "coordinator",
        "agent-0",
        "agent-1",
        "agent-2",
        "router-1",
    }

    assert cli.main(["logs", str(run_dir)]) == 0  # the timeline: one line per record
    text = capsys.readouterr().out.splitlines()
    assert len(text) == len(want)
    for line, r in zip(text, sorted(want, key=lambda r: r["time"]), strict=True):
        t = time.strftime("%H:%M:%S", time.localtime(r["time"]))
        assert line.startswith(t) and f" {r['source']} " in line and f" {r['event']} " in line + " "

    assert (
        cli.main(["logs", str(run_dir), "--json", "--source", "agent-*", "--event", "iter*"]) == 0
    )
    only = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    n_iters = sum(1 for r in want if r["event"] == "iteration")
    assert len(only) == n_iters == 3 * 2 * 2


def test_swarm_logs_of_a_folder_without_logs_exits_2(tmp_path, capsys) -> None:
    assert cli.main(["logs", str(tmp_path)]) == 2
    assert (
        "holds no coordinator.jsonl, logs/agent-*.jsonl or compose.log" in capsys.readouterr().err
    )
    assert cli.main(["logs", str(tmp_path / "nope")]) == 2
    assert f"DIR: {str(tmp_path / 'nope')!r} is not a folder" in capsys.readouterr().err


def test_logs_of_the_earlier_schemas_read_as_this_one(tmp_path) -> None:
    """Run folders written before the one schema still merge: the agents' and
    coordinator's ``t, src, pid, kind`` lines and the router's ``ts, proc, event``."""
    from coordinator.runs.logs import records

    (tmp_path / "logs").mkdir()
    (tmp_path / "coordinator.jsonl").write_text(
        '{"t": 2.0, "src": "coordinator", "pid": 7, "kind": "done", "wall_s": 1.5}\n'
    )
    (tmp_path / "logs" / "agent-000.jsonl").write_text(
        '{"t": 1.0, "src": "agent-0", "pid": 8, "kind": "bye", "robot": 0}\n{"t": 1.5, "src"'
    )
    (tmp_path / "compose.log").write_text(
        'router-1  | {"ts": 0.5, "proc": "router", "event": "router up", "zid": "ab"}\n'
    )
    got = list(records(tmp_path))
    assert got == [
        {
            "time": 0.5,
            "source": "router-1",
            "pid": None,
            "level": "info",
            "event": "router_up",
            "fields": {"zid": "ab"},
        },
        {
            "time": 1.0,
            "source": "agent-0",
            "pid": 8,
            "level": "info",
            "event": "bye",
            "fields": {"robot": 0},
        },
        {
            "time": 2.0,
            "source": "coordinator",
            "pid": 7,
            "level": "info",
            "event": "done",
            "fields": {"wall_s": 1.5},
        },
    ]


def test_levels() -> None:
    from agent.jsonlog import JsonLog

    log = JsonLog(None, "coordinator")
    with pytest.raises(ValueError, match="level: 'loud' is not one of debug, info, warning, error"):
        log.event("step_done", level="loud", step=1)


def test_swarm_logs_records_into_mcap_and_into_a_runs_rerun_recording(
    run_dir: Path, tmp_path: Path, capsys
) -> None:
    """``--mcap``: every selected record as an ``rcl_interfaces/msg/Log`` that
    mcap-ros2-support decodes; ``--rerun-save`` onto a run's recording: the records join
    that recording (same recording id, the run's entities kept), one text log per source."""
    pytest.importorskip("mcap_ros2")
    pytest.importorskip("rerun")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rerun.chunk import RrdReader

    rrd = tmp_path / "run.rrd"
    sim = ["sim", "--robots", "3", "--steps", "2", "--iters", "2", "--out", str(tmp_path / "s")]
    assert cli.main([*sim, "--rerun-save", str(rrd)]) == 0
    (before,) = RrdReader(rrd).recordings()
    entities_before = {c.entity_path for c in RrdReader(rrd).stream(store=before)}
    capsys.readouterr()
    mcap = tmp_path / "logs.mcap"
    args = ["logs", str(run_dir), "--json", "--source", "agent-*"]
    assert cli.main([*args, "--mcap", str(mcap), "--rerun-save", str(rrd)]) == 0
    want = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(want) > 10

    with open(mcap, "rb") as f:
        got = [
            (ch.topic, m.log_time, msg)
            for _, ch, m, msg in make_reader(
                f, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages()
        ]
    assert len(got) == len(want)
    for (topic, t_ns, msg), r in zip(got, want, strict=True):
        assert topic == "/gbp/log" and msg.name == r["source"] and msg.function == r["event"]
        assert abs(t_ns * 1e-9 - r["time"]) < 1e-6
        assert msg.stamp.sec + msg.stamp.nanosec * 1e-9 == pytest.approx(r["time"], abs=1e-6)
        assert msg.level == {"debug": 10, "info": 20, "warning": 30, "error": 40}[r["level"]]
        assert json.loads(msg.msg.split(" ", 1)[1]) == json.loads(json.dumps(r["fields"]))

    reader = RrdReader(rrd)
    (after,) = reader.recordings()
    assert after.recording_id == before.recording_id
    rows: dict[str, list[str]] = {}
    for chunk in reader.stream(store=after):
        rb = chunk.to_record_batch()
        texts = [n for n in rb.schema.names if n.endswith("TextLog:text")]
        if chunk.entity_path.startswith("/logs/") and texts:
            for v in rb.column(texts[0]).to_pylist():
                rows.setdefault(chunk.entity_path, []).extend(v)
    assert entities_before <= {c.entity_path for c in reader.stream(store=after)}
    assert set(rows) == {f"/logs/{s}" for s in {r["source"] for r in want}}
    assert sum(len(v) for v in rows.values()) == len(want)
    for r in want[:5]:
        assert (
            f"{r['event']} {json.dumps(r['fields'], default=str, sort_keys=True)}"
            in rows[f"/logs/{r['source']}"]
        )
