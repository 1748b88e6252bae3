"""The agents' fork server: exit codes, stderr, signals, bad requests and shutdown."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time

import pytest

from agent import forkserver
from agent.forkserver import ForkedAgent, ForkServer, ForkServerError
from coordinator.runtime.launcher import agent_env, spawn_agent

pytestmark = pytest.mark.skipif(not forkserver.available(), reason="fork server: Linux only")


def unused_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def waiting_agent_argv(timeout_s: float = 60.0) -> list[str]:
    """An agent that keeps waiting for a router nobody runs (until ``timeout_s``)."""
    return ["--connect", f"tcp/127.0.0.1:{unused_port()}", "--router-timeout", str(timeout_s)]


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_bad_setting_exits_2_with_the_message_on_stderr(tmp_path):
    err = tmp_path / "agent.stderr"
    p = ForkedAgent(["--join-timeout", "0"], err, agent_env())
    assert p.wait(timeout=30) == 2
    assert p.poll() == 2
    assert "--join-timeout: must be > 0, got 0.0" in err.read_text()


def test_unreachable_router_exits_2_naming_the_setting(tmp_path):
    err = tmp_path / "agent.stderr"
    p = ForkedAgent(waiting_agent_argv(timeout_s=0.5), err, agent_env())
    assert p.wait(timeout=30) == 2
    assert "--connect" in err.read_text() and "cannot be reached" in err.read_text()


def test_signals_reach_the_child_and_exit_codes_say_so(tmp_path):
    p = ForkedAgent(waiting_agent_argv(), tmp_path / "e", agent_env())
    assert p.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(timeout=0.3)
    p.send_signal(signal.SIGSTOP)
    time.sleep(0.2)
    with open(f"/proc/{p.pid}/stat") as f:
        assert f.read().split()[2] == "T"  # stopped
    p.send_signal(signal.SIGCONT)
    p.kill()
    assert p.wait(timeout=10) == -signal.SIGKILL
    p.kill()  # a no-op once it has ended


def test_child_is_its_own_session(tmp_path):
    p = ForkedAgent(waiting_agent_argv(), tmp_path / "e", agent_env())
    try:
        deadline = time.monotonic() + 10.0
        while os.getsid(p.pid) != p.pid and time.monotonic() < deadline:
            time.sleep(0.01)  # the child calls setsid right after the fork
        assert os.getsid(p.pid) == p.pid != os.getsid(0)
    finally:
        p.kill()
        p.wait(timeout=10)


def test_child_gets_the_given_environment(tmp_path):
    """The agent reads its router from SWARM_CONNECT when the request's environment has it
    (the fork server's own environment has not)."""
    err = tmp_path / "e"
    env = agent_env() | {"SWARM_CONNECT": f"tcp/127.0.0.1:{unused_port()}"}
    p = ForkedAgent(["--router-timeout", "0.5"], err, env)
    assert p.wait(timeout=30) == 2
    assert f"SWARM_CONNECT={env['SWARM_CONNECT']!r}" in err.read_text()


def test_bad_request_is_refused_and_the_server_goes_on(tmp_path):
    srv = ForkServer()
    try:
        for req, why in (
            ({"argv": "--run x", "env": {}, "stderr": "e"}, "argv must be a list"),
            ({"argv": [], "env": {}}, "stderr must be a file name"),
            (["argv"], "not an object"),
        ):
            with pytest.raises(ForkServerError, match=f"bad request: {why}"):
                srv.request(req)  # type: ignore[arg-type]
        pid = srv.fork(["--join-timeout", "0"], tmp_path / "e", agent_env())
        assert srv.wait_exit(pid, 30) == 2
    finally:
        srv.close()


def test_closing_the_server_stops_its_children(tmp_path):
    srv = ForkServer()
    pids = [srv.fork(waiting_agent_argv(), tmp_path / f"e{i}", agent_env()) for i in range(2)]
    assert all(alive(p) for p in pids)
    srv.close()
    assert not srv.alive()
    assert not any(alive(p) for p in pids)


def test_launcher_spawn_methods(tmp_path):
    p = spawn_agent(0, "r", f"tcp/127.0.0.1:{unused_port()}", tmp_path, spawn="fork")
    assert isinstance(p, ForkedAgent)
    p.kill()
    assert p.wait(timeout=10) == -signal.SIGKILL
    with pytest.raises(ValueError, match="spawn: must be one of fork, exec, got 'thread'"):
        spawn_agent(0, "r", "tcp/127.0.0.1:1", tmp_path, spawn="thread")


def test_memory_figures_of_a_process() -> None:
    from agent.node import peak_rss_mb, private_memory_mb

    private, peak = private_memory_mb(), peak_rss_mb()
    assert private is not None and 0.0 < private <= peak


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    return kids


def descendants(pid: int) -> set[int]:
    kids, out, todo = _children(), set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


@pytest.mark.parametrize("spawn", ["fork", "exec"])
def test_ctrl_c_stops_every_process_of_swarm_run(tmp_path, spawn):
    """SIGINT to ``swarm run`` (a terminal's Ctrl-C reaches its process group) ends the
    coordinator, the fork server and every agent."""
    import sys

    cmd = [sys.executable, "-m", "coordinator.cli", "run", "--robots", "4", "--steps", "200"]
    cmd += ["--iters", "30", "--spawn", spawn, "--out", str(tmp_path)]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
        # a shell without job control starts background jobs with SIGINT ignored, and a
        # Python started so never raises KeyboardInterrupt: give it the terminal's default
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 120
        logs = tmp_path / "logs"
        while time.monotonic() < deadline and len(list(logs.glob("agent-*.jsonl"))) < 4:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            time.sleep(0.2)
        time.sleep(1.0)  # iterating
        family = descendants(proc.pid)
        assert len(family) >= 4  # the agents (and the fork server)
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 30
        while any(alive(p) for p in family) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in family if alive(p)]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
