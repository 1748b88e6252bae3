"""The emulator in containers (`swarm compose-run`): the acceptance run, and two sites.

Needs a Docker Engine, `docker compose` or `docker-compose`, and a few minutes; selected on
purpose (pyproject's default `-m` excludes them):

    .venv/bin/python -m pytest -m "docker and slow" tests/test_compose.py

One command builds the image if needed, runs a router, a coordinator and 8 agents with a
schedule that puts 50 % loss on every agent for 5 steps, partitions the swarm in two for
5 steps, kills one agent at step 8 and restarts it at step 12; then checks that the run
finished, that results.json lists the fault windows, that the restarted robot's final T_WB
error is within 1.5x of the swarm's median, that every agent's log is on the host, and that
nothing of the compose project is left behind.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.docker, pytest.mark.slow]


def docker_ok() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "info"], capture_output=True).returncode == 0


requires_docker = pytest.mark.skipif(not docker_ok(), reason="no Docker Engine")


def compose_run(out: Path, options: str, *more: str, timeout: float = 900) -> dict:
    """``swarm compose-run --out OUT OPTIONS MORE``, which must succeed; its results.json."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    env["COLUMNS"] = "120"
    args = ["compose-run", "--out", str(out), *options.split(), *more]
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return json.loads((out / "results.json").read_text())


def leftovers(project: str) -> list[str]:
    """Containers, networks and volumes of a compose project that are still there."""
    out = []
    for what in ("ps -a", "network ls", "volume ls"):
        r = subprocess.run(
            [
                "docker",
                *what.split(),
                "-q",
                "--filter",
                f"label=com.docker.compose.project={project}",
            ],
            capture_output=True,
            text=True,
        )
        out += r.stdout.split()
    return out


def assert_as_in_process(res: dict, opts: str, out: Path) -> None:
    """``res`` has the metrics of ``swarm sim OPTS``, every step's and the final ones,
    exactly."""
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "sim", *opts.split(), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    ref = json.loads((out / "results.json").read_text())
    assert res["final"] == ref["final"] and res["history"] == ref["history"]


def agent_logs(out: Path) -> list[list[dict]]:
    return [
        [json.loads(x) for x in p.read_text().splitlines()]
        for p in sorted((out / "logs").glob("agent-*.jsonl"))
    ]


@requires_docker
def test_acceptance_run_with_faults(tmp_path: Path) -> None:
    out = tmp_path / "acceptance"
    schedule = str(ROOT / "faults" / "acceptance.yaml")
    res = compose_run(out, "--robots 8 --steps 16 --iters 10 --seed 0", "--faults", schedule)

    # the run finished: every step, every robot complete at the end
    assert len(res["history"]) == 16
    assert set(res["per_robot_final"]) == {str(i) for i in range(8)}

    # the fault windows
    by = {f["kind"]: f for f in res["faults"]}
    loss, part, kill, restart = by["loss"], by["partition"], by["kill"], by["restart"]
    assert (loss["from_step"], loss["to_step"], loss["loss"]) == (2, 6, 0.5)
    assert loss["robots"] == list(range(8))
    assert loss["how"]["kernel"] in ("iptables", "netem")  # real packet drops in the agents
    assert (part["from_step"], part["to_step"]) == (4, 8)
    assert part["groups"] == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert (kill["robots"], kill["applied_step"], kill["lifted_step"]) == ([3], 8, 12)
    assert kill["to_step"] == 11 and "docker kill" in kill["how"]["3"]
    assert (restart["robots"], restart["applied_step"]) == ([3], 12)
    assert "docker start" in restart["how"]["3"]
    assert not any(f.get("errors") for f in res["faults"]), res["faults"]
    assert [x["robot"] for x in res["rejoined"]] == [3]
    assert [x["robot"] for x in res["left"]] == [3]

    # the restarted robot recovered: within 1.5x of the swarm's median final T_WB error
    ate = {int(k): v["T_WB"]["ate_m"] for k, v in res["per_robot_final"].items()}
    median = statistics.median(ate.values())
    assert ate[3] <= 1.5 * median, (ate, median)

    # every agent's log is on the host, complete; the coordinator's too
    logs = agent_logs(out)
    assert len(logs) == 8
    for recs in logs:
        assert recs[-1]["event"] == "bye"
    r3 = next(recs for recs in logs if recs[0]["fields"]["robot"] == 3)
    joined = [e["fields"] for e in r3 if e["event"] == "joined"]
    assert len(joined) == 2 and joined[1]["restored"]["step"] == 7  # from its journal
    coord = [json.loads(x) for x in (out / "coordinator.jsonl").read_text().splitlines()]
    assert coord[-1]["event"] == "done"
    hosts = {e["fields"]["robot"]: e["fields"]["hostname"] for e in coord if e["event"] == "join"}
    assert len(hosts) == 8  # robot id -> container, from the join events
    applied = [e for e in coord if e["event"] in ("fault_applied", "fault_lifted")]
    assert {(e["event"], e["fields"]["fault"], e["fields"]["step"]) for e in applied} >= {
        ("fault_applied", "loss", 2),
        ("fault_lifted", "loss", 7),
        ("fault_applied", "partition", 4),
        ("fault_lifted", "partition", 9),
        ("fault_applied", "kill", 8),
        ("fault_lifted", "kill", 12),
        ("fault_applied", "restart", 12),
    }
    assert (out / "compose.log").stat().st_size > 0
    assert res["compose"]["memory"]["by_service"]["agent"]["containers"] == 8

    # authenticated: each container was handed one robot's credentials, joined as that
    # robot, and its faults went to it by the placement, not by its declared hostname
    sec = res["compose"]["security"]
    assert sec["authentication"] == "usrpwd" and sec["access_control"] is True
    placement = sec["placement"]
    assert sorted(placement, key=int) == [str(i) for i in range(8)]
    assert len(set(placement.values())) == 8
    assert placement["3"] in kill["how"]["3"] and placement["3"] in restart["how"]["3"]
    assert all(
        e["fields"]["want_id"] == e["fields"]["robot"] for e in coord if e["event"] == "join"
    )
    import tempfile

    assert list(Path(tempfile.gettempdir()).glob("gbp-swarm-acceptance-*")) == []

    # torn down
    assert leftovers(res["compose"]["project"]) == []


@requires_docker
def test_two_sites_with_connected_routers(tmp_path: Path) -> None:
    """Two sites, authenticated: each router enforces the run's rules on its own site, the
    routers talk over mutual TLS (router_b to router-a's certificate name), and robots of
    both sites run the lockstep to its end."""
    out = tmp_path / "twosites"
    res = compose_run(out, "--sites 2 --robots 4 --steps 5 --iters 5", timeout=600)
    assert len(res["history"]) == 5 and set(res["per_robot_final"]) == {"0", "1", "2", "3"}
    sec = res["compose"]["security"]
    assert sec["authentication"] == "usrpwd" and sec["access_control"] is True
    assert sec["tls"] == "mutual, between the site routers"
    placement = sec["placement"]
    assert sorted(placement) == ["0", "1", "2", "3"]
    sites = ["agent_a" if "agent_a" in placement[k] else "agent_b" for k in "0123"]
    assert sites == ["agent_a", "agent_a", "agent_b", "agent_b"], placement
    log = (out / "compose.log").read_text()
    assert '"connect": ["tls/router-a:7448"]' in log  # router_b connects to router_a
    ups = [json.loads(x.split("| ", 1)[1]) for x in log.splitlines() if '"router_up"' in x]
    assert len(ups) == 2 and all(u["fields"]["tls"] and u["fields"]["access_control"] for u in ups)
    assert len(agent_logs(out)) == 4
    assert leftovers(res["compose"]["project"]) == []


def crash(project: str, service: str, marker: str) -> str:
    """Kill (SIGKILL) the process of ``service`` whose command line holds ``marker``, from
    inside its container, as a crash (not ``docker kill``, after which Docker restarts
    nothing); the container's init then exits and its restart policy starts it again."""
    import docker

    client = docker.from_env()
    (c,) = client.containers.list(
        filters={"label": [f"com.docker.compose.project={project}",
                           f"com.docker.compose.service={service}"]}
    )  # fmt: skip
    code = (
        "import os,signal\n"
        "pids = []\n"
        "for p in os.listdir('/proc'):\n"
        "    if p.isdigit() and int(p) not in (1, os.getpid()):\n"
        "        try: cmd = open(f'/proc/{p}/cmdline','rb').read()\n"
        "        except OSError: continue\n"
        f"        if {marker.encode()!r} in cmd: pids.append(int(p))\n"
        "print(*pids, flush=True)\n"
        "for p in pids: os.kill(p, signal.SIGKILL)\n"
    )
    r = c.exec_run(["python", "-c", code])
    # the container ends with its program, and this exec with it (137) if it is not done
    assert r.exit_code in (0, 137) and r.output.strip(), (r.exit_code, r.output)
    return c.name


@requires_docker
def test_router_and_coordinator_crash_and_the_run_goes_on(tmp_path: Path) -> None:
    """Authenticated compose run of 4 robots: the router process crashes after step 2 (its
    container restarts it: `init`, `restart: unless-stopped`), the coordinator crashes
    after step 5 (restarted by `restart: on-failure`, it resumes from its journal with
    SWARM_RESUME). The run completes with the metrics of `swarm sim` with the same options,
    every step's and the final ones, exactly."""
    import threading
    import time

    opts = "--robots 4 --steps 8 --iters 5 --seed 1"
    out, project = tmp_path / "crashes", "gbp-crashes"
    crashed: dict[str, str] = {}

    def wait_step(step: int, timeout: float = 400.0) -> None:
        log, deadline = out / "coordinator.jsonl", time.monotonic() + timeout
        while time.monotonic() < deadline:
            if log.exists() and any(
                '"step_done"' in x and json.loads(x)["fields"]["step"] == step
                for x in log.read_text().splitlines()
                if x.endswith("}")
            ):
                return
            time.sleep(0.05)
        raise AssertionError(f"step {step} never done")

    def chaos() -> None:
        try:
            wait_step(2)
            crashed["router"] = crash(project, "router", "coordinator.runtime.router")
            wait_step(5)
            crashed["coordinator"] = crash(project, "coordinator", "coordinator")
        except Exception as e:  # reported by the asserts below
            crashed["error"] = repr(e)

    t = threading.Thread(target=chaos, daemon=True)
    t.start()
    res = compose_run(out, opts, "--project", project, timeout=900)
    t.join(5.0)
    assert set(crashed) == {"router", "coordinator"}, crashed
    assert res["complete"] is True and [h["step"] for h in res["history"]] == list(range(1, 9))
    coord = [json.loads(x) for x in (out / "coordinator.jsonl").read_text().splitlines()]
    starts = [r for r in coord if r["event"] == "start"]
    assert len(starts) == 2 and starts[1]["fields"]["resumed"]["step"] >= 5
    log = (out / "compose.log").read_text()
    assert log.count('"router_up"') == 2  # the router came back
    assert res["left"] == [] and res["rejoined"] == []
    assert_as_in_process(res, opts, tmp_path / "sim")
    assert leftovers(project) == []


def swarm_state() -> tuple[str, list[str]]:
    """The Engine's swarm membership and its networks' names."""
    info = subprocess.run(
        ["docker", "info", "--format", "{{.Swarm.LocalNodeState}}"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    nets = subprocess.run(
        ["docker", "network", "ls", "--format", "{{.Name}}"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    return info.stdout.strip(), sorted(nets.stdout.split())


@requires_docker
def test_a_stack_on_a_swarm_runs_and_leaves_the_swarm_as_found(tmp_path: Path) -> None:
    """`swarm compose-run --engine swarm`: an authenticated stack of 4 robots on a swarm (a
    one-node swarm made for the run where the Engine is in none) with kernel-layer loss on
    robot 1 and a 2 Mbit/s cap on robot 2, two steps each (iptables and tc tbf in their
    tasks' containers: TCP repairs and waits, so lockstep's estimates do not change). The
    run ends with `swarm sim`'s metrics exactly, every log gathered from the services, and
    the Engine as it was: the same swarm state, the same networks, nothing of the stack
    left."""
    before = swarm_state()
    opts = "--robots 4 --steps 6 --iters 5 --seed 1"
    out, stack = tmp_path / "stack", "gbp-stack"
    schedule = tmp_path / "loss.yaml"
    schedule.write_text(
        "faults:\n  - {at: 2, for: 2, loss: 0.2, robots: [1], layer: kernel}\n"
        "  - {at: 3, for: 2, rate: 2mbit, robots: [2]}\n"
    )
    res = compose_run(out, opts, "--engine", "swarm", "--project", stack, "--faults", str(schedule))

    comp = res["compose"]
    assert comp["engine"] == "swarm" and comp["project"] == stack
    assert comp["swarm"]["found"] == before[0]
    assert comp["swarm"]["initialised"] == (before[0] == "inactive") == comp["swarm"]["left"]
    # each task's container got one robot's credentials; the faults went there
    sec = comp["security"]
    assert sec["authentication"] == "usrpwd" and sec["access_control"] is True
    placement = sec["placement"]
    assert sorted(placement, key=int) == ["0", "1", "2", "3"]
    assert all(name.startswith(f"{stack}_agent.") for name in placement.values())
    assert len(set(placement.values())) == 4
    loss, rate = res["faults"]
    assert (loss["from_step"], loss["to_step"], loss["robots"]) == (2, 3, [1])
    assert loss["how"]["kernel"] == "iptables" and not loss.get("errors"), loss
    assert (rate["from_step"], rate["to_step"], rate["robots"]) == (3, 4, [2])
    assert rate["how"]["kernel"] == "tbf" and rate["rate_bps"] == 2e6, rate
    coord = [json.loads(x) for x in (out / "coordinator.jsonl").read_text().splitlines()]
    made = [e["fields"] for e in coord if e["event"] == "kernel_impairment"]
    assert [(f["robot"], f["step"], round(f["loss"], 9), f["rate_bps"]) for f in made] == [
        (1, 2, 0.2, 0.0),
        (2, 3, 0.0, 2e6),
        (1, 4, 0.0, 0.0),
        (2, 5, 0.0, 0.0),
    ]
    assert all(f"iptables in {placement['1']}" in f["how"] for f in made[::2]), made
    assert all(f"tbf in {placement['2']}" in f["how"] for f in made[1::2]), made
    assert all(
        e["fields"]["want_id"] == e["fields"]["robot"] for e in coord if e["event"] == "join"
    )
    assert comp["memory"]["by_service"]["agent"]["containers"] == 4

    # every agent's log, and every container's output, gathered from the services
    logs = agent_logs(out)
    assert len(logs) == 4 and all(recs[-1]["event"] == "bye" for recs in logs)
    output = (out / "compose.log").read_text()
    assert f"{stack}_router." in output and f"{stack}_coordinator." in output

    # the same estimates as in process
    assert_as_in_process(res, opts, tmp_path / "sim")

    # the Engine as it was found
    assert swarm_state() == before
    left = subprocess.run(
        ["docker", "ps", "-aq", "--filter", f"label=com.docker.stack.namespace={stack}"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert left.stdout.split() == []


@requires_docker
def test_a_stack_with_several_robots_per_task(tmp_path: Path) -> None:
    """`--engine swarm --agents-per-container 2`: 4 authenticated robots in 2 tasks of the
    stack (replicas from the file compose-run writes), each robot its own process forked in
    its task's container, kernel-layer loss on the whole second task for two steps: the
    estimates are `swarm sim`'s exactly, each task holds 2 robots by the placement, and the
    Engine is left as it was found."""
    before = swarm_state()
    opts = "--robots 4 --steps 4 --iters 5 --seed 4"
    out, stack = tmp_path / "stk2", "gbp-stk2"
    schedule = tmp_path / "loss.yaml"
    schedule.write_text("faults:\n  - {at: 2, for: 2, loss: 0.2, robots: [2, 3], layer: kernel}\n")
    res = compose_run(
        out, opts, "--engine", "swarm", "--project", stack, "--agents-per-container", "2",
        "--faults", str(schedule),
    )  # fmt: skip
    assert (out / "compose.stack.tasks.yaml").read_text().rstrip().endswith("replicas: 2")
    mem = res["compose"]["memory"]
    assert mem["by_service"]["agent"]["containers"] == 2 and mem["robots_per_container"] == 2
    placement = res["compose"]["security"]["placement"]
    held = {c: sorted(int(r) for r in placement if placement[r] == c) for c in placement.values()}
    assert sorted(held.values()) == [[0, 1], [2, 3]]
    assert all(c.startswith(f"{stack}_agent.") for c in held)
    (loss,) = res["faults"]
    assert loss["how"]["kernel"] == "iptables" and not loss.get("errors"), loss
    logs = agent_logs(out)
    assert len(logs) == 4 and all(recs[-1]["event"] == "bye" for recs in logs)
    pid = {recs[-1]["fields"]["robot"]: recs[-1]["pid"] for recs in logs}
    assert all(len({pid[r] for r in robots}) == 2 for robots in held.values())  # 2 processes
    assert_as_in_process(res, opts, tmp_path / "sim")
    assert swarm_state() == before


@requires_docker
def test_several_robots_per_container(tmp_path: Path) -> None:
    """`--agents-per-container 4`: 8 authenticated robots in 2 agent containers, each robot
    its own process forked in its container from one warmed parent; kernel-layer loss on the
    whole second container for two steps. The estimates are `swarm sim`'s exactly; each
    container holds 4 robots by the placement, and the memory per robot is reported."""
    opts = "--robots 8 --steps 4 --iters 5 --seed 2"
    out = tmp_path / "per4"
    schedule = tmp_path / "loss.yaml"
    schedule.write_text(
        "faults:\n  - {at: 2, for: 2, loss: 0.2, robots: [4, 5, 6, 7], layer: kernel}\n"
    )
    res = compose_run(out, opts, "--agents-per-container", "4", "--faults", str(schedule))
    mem = res["compose"]["memory"]
    assert mem["by_service"]["agent"]["containers"] == 2 and mem["robots_per_container"] == 4
    assert abs(mem["per_robot_mb"] - mem["by_service"]["agent"]["total_mb"] / 8) <= 0.05
    placement = res["compose"]["security"]["placement"]
    held = {c: sorted(int(r) for r in placement if placement[r] == c) for c in placement.values()}
    assert sorted(held.values()) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    (loss,) = res["faults"]
    assert loss["how"]["kernel"] in ("iptables", "netem") and not loss.get("errors"), loss
    logs = agent_logs(out)
    assert len(logs) == 8 and all(recs[-1]["event"] == "bye" for recs in logs)
    pid = {recs[-1]["fields"]["robot"]: recs[-1]["pid"] for recs in logs}
    assert all(len({pid[r] for r in robots}) == 4 for robots in held.values())  # 4 processes
    assert_as_in_process(res, opts, tmp_path / "sim")
    assert leftovers(res["compose"]["project"]) == []


class ReceivedIPv4:
    """The IPv4 frames a container receives on its interface of a network, each with its
    time and size: a packet socket on the host's end of the container's veth (what that
    end sends, the container receives), IPv4 only: the bridge's own frames (ARP, the host
    bridge's IPv6 router solicitations of 70 bytes) are not counted. Needs
    root on the host, as the Docker Engine does."""

    def __init__(self, client, project: str, service: str, network: str) -> None:  # noqa: ANN001
        import threading

        self.client, self.network = client, network
        self.labels = [f"com.docker.compose.project={project}",
                       f"com.docker.compose.service={service}"]  # fmt: skip
        self.frames: list[tuple[float, int]] = []
        self.errors: list[str] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> ReceivedIPv4:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(10)

    def _host_end(self) -> str | None:
        """The host's name of the container's veth on the network (None: not up yet)."""
        import socket

        found = self.client.containers.list(filters={"label": self.labels})
        if not found:
            return None
        (c,) = found
        nets = c.attrs["NetworkSettings"]["Networks"]
        if self.network not in nets or not nets[self.network]["IPAddress"]:
            return None
        ip = nets[self.network]["IPAddress"]
        out = c.exec_run(["ip", "-o", "-4", "addr"]).output.decode()
        (dev,) = [x.split()[1] for x in out.splitlines() if f" {ip}/" in x]
        peer = int(c.exec_run(["cat", f"/sys/class/net/{dev}/iflink"]).output)
        return socket.if_indextoname(peer)

    def _run(self) -> None:
        import errno
        import socket
        import time

        ETH_P_ALL, ETH_P_IP = 0x0003, b"\x08\x00"  # (frames sent are seen with ALL only)
        host_end = None
        while host_end is None and not self.stop.is_set():
            try:
                host_end = self._host_end()
            except Exception as e:  # noqa: BLE001 - the container is still starting
                self.errors.append(repr(e))
            if host_end is None:
                time.sleep(0.2)
        if host_end is None:
            return
        with socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL)) as sk:
            sk.bind((host_end, ETH_P_ALL))
            sk.settimeout(0.2)
            while not self.stop.is_set():
                try:
                    data, addr = sk.recvfrom(65536)
                except TimeoutError:
                    continue
                except OSError as e:
                    self.errors.append(repr(e))
                    if e.errno == errno.ENETDOWN:  # it went down (and up) as it started
                        continue
                    return  # the veth went away with the container
                # the host's end sends it: the container receives it
                if addr[2] == socket.PACKET_OUTGOING and data[12:14] == ETH_P_IP:
                    self.frames.append((time.time(), len(data)))


@requires_docker
def test_a_cut_between_two_sites_stops_their_routers_traffic_until_it_heals(
    tmp_path: Path,
) -> None:
    """`cut: [2, 3]` on an authenticated two-site run (robots 0, 1 at site a with the
    coordinator, 2, 3 at site b): site b's router is taken off the backbone for real. From
    the cut to the heal (the run holds some 10 s for the routers' lease in between), site
    a's router receives no IPv4 frame on the backbone (a packet socket on its veth), site
    b's robots do not iterate while site a's do, and after the heal the link carries
    traffic again, site b's robots are back and the run completes."""
    import docker

    client = docker.from_env()
    out, project = tmp_path / "cut", "gbp-cut"
    schedule = tmp_path / "cut.yaml"
    schedule.write_text("faults:\n  - {at: 3, for: 4, cut: [2, 3]}\n")
    with ReceivedIPv4(client, project, "router_a", f"{project}_backbone") as seen:
        res = compose_run(
            out,
            "--robots 4 --steps 9 --iters 10 --seed 3 --sites 2",
            "--project", project, "--faults", str(schedule),
        )  # fmt: skip
    (cut,) = res["faults"]
    router_b = cut["how"]["cut"].rsplit(" ", 1)[1]  # compose's name
    assert "router_b" in router_b, cut["how"]
    assert cut["how"]["cut"] == f"docker network disconnect {project}_backbone {router_b}"
    assert cut["how"]["heal"] == f"docker network connect {project}_backbone {router_b}"
    assert not cut.get("errors"), cut
    coord = [json.loads(x) for x in (out / "coordinator.jsonl").read_text().splitlines()]
    (made,) = [e for e in coord if e["event"] == "cut_made"]
    (applied,) = [e for e in coord if e["event"] == "fault_applied"]
    (healed,) = [e for e in coord if e["event"] == "cut_healed"]
    (lifted,) = [e for e in coord if e["event"] == "fault_lifted"]
    assert applied["fields"]["gone"] == {"2": True, "3": True}
    assert lifted["fields"]["rejoined"] == {"2": True, "3": True}
    # the cut is made when `docker network disconnect` has returned; the link may carry
    # bytes again once `docker network connect` has begun
    heal_began = healed["fields"]["began"]
    assert made["time"] < heal_began < healed["time"], (made, healed)
    assert seen.frames, seen.errors
    before = [n for at, n in seen.frames if at < made["time"]]
    during = [(at, n) for at, n in seen.frames if made["time"] < at < heal_began]
    after = [n for at, n in seen.frames if at > lifted["time"]]
    assert heal_began - made["time"] > 5.0  # the routers' lease in between
    assert len(before) > 10 and during == [] and len(after) > 10, (len(before), during)
    # site b's robots sat the cut out; site a's went on
    iters = {
        recs[-1]["fields"]["robot"]: {
            e["fields"]["step"] for e in recs if e["event"] == "iteration"
        }
        for recs in agent_logs(out)
    }
    for r in (0, 1):
        assert {3, 4, 5, 6} <= iters[r]
    for r in (2, 3):
        assert not iters[r] & {3, 4, 5, 6} and {1, 2, 7, 8, 9} <= iters[r], iters[r]
    assert res["complete"] is True and sorted(res["per_robot_final"]) == ["0", "1", "2", "3"]
    assert leftovers(project) == []
