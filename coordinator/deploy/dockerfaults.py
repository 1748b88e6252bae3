"""Faults on containers through the Docker Engine API (the ``docker`` SDK), for a coordinator
given the Docker socket; what each fault does in a container: ``docs/compose.md``. A robot's
container is found from the hostname of its JoinRequest (under docker, its container id)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coordinator.runtime.faults import CONTAINER_ACTIONS, FaultError, NoBackend

CHAIN = "GBP_FAULT"


def _iptables_script(loss: float) -> str:
    rule = (
        f"iptables -A {CHAIN} ! -o lo -m statistic --mode random --probability {loss:.6f} -j DROP"
        if loss > 0.0
        else "true"
    )
    return (
        "set -e; "
        f"iptables -N {CHAIN} 2>/dev/null || true; "
        f"iptables -C OUTPUT -j {CHAIN} 2>/dev/null || iptables -I OUTPUT 1 -j {CHAIN}; "
        f"iptables -F {CHAIN}; {rule}"
    )


def _netem_script(loss: float, delay_ms: float, jitter_ms: float, rate_bps: float = 0.0) -> str:
    if loss <= 0.0 and delay_ms <= 0.0 and jitter_ms <= 0.0 and rate_bps <= 0.0:
        body = "tc qdisc del dev $d root 2>/dev/null || true"
    else:
        args = f"delay {delay_ms:.3f}ms"
        if jitter_ms > 0.0:
            args += f" {jitter_ms:.3f}ms"
        if loss > 0.0:
            args += f" loss {100.0 * loss:.4f}%"
        if rate_bps > 0.0:
            args += f" rate {rate_bps:.0f}bit"
        body = f"tc qdisc replace dev $d root netem {args}"
    return _every_interface(body)


def _every_interface(body: str) -> str:
    """``body`` for each network interface ``$d`` of the container but loopback."""
    return f"set -e; for d in $(ls /sys/class/net); do [ $d = lo ] && continue; {body}; done"


#: tbf's queue: what waits longer than this for tokens is dropped (TCP then backs off).
TBF_LATENCY_MS = 100


def tbf_burst_bytes(rate_bps: float) -> int:
    """The bucket: 10 ms of the rate, and at least one full-size frame (1514 bytes, with
    room); the smaller it is, the closer a short measurement comes to the rate."""
    return max(1600, int(rate_bps / 8 / 100))


def _tbf_script(rate_bps: float) -> str:
    """Each interface's egress through a token bucket of ``rate_bps`` (0: none)."""
    if rate_bps <= 0.0:
        return _every_interface("tc qdisc del dev $d root 2>/dev/null || true")
    return _every_interface(
        f"tc qdisc replace dev $d root tbf rate {rate_bps:.0f}bit "
        f"burst {tbf_burst_bytes(rate_bps)} latency {TBF_LATENCY_MS}ms"
    )


class DockerBackend:
    name = "docker"

    def __init__(self, client: Any = None, placement: Path | None = None) -> None:
        """``placement``: the file of robot ids to containers that ``swarm compose-run``
        wrote when it handed each container its robot's credentials
        (:mod:`coordinator.deploy.identities`); with it, a robot's faults go to that
        container and never to the hostname its JoinRequest declared."""
        import docker

        try:
            self.client = client or docker.from_env(timeout=60)
            self.client.ping()
        except Exception as e:  # noqa: BLE001 - docker raises many kinds
            raise FaultError(
                f"the Docker Engine API does not answer ({e}); container faults need the "
                "Docker socket (compose mounts /var/run/docker.sock into the coordinator)"
            ) from None
        self._caps: dict[str, str | None] | None = None
        self._rated: dict[int, bool] = {}  # robots whose containers have a tbf now
        self.placement = placement

    def _name(self, ident: tuple[str, int], robot: int | None) -> tuple[str, str]:
        """The container of ``robot`` and where its name came from."""
        if self.placement is None:
            return ident[0], "the robot's hostname"
        from coordinator.deploy.identities import read_placement

        where = read_placement(self.placement) or {}
        if robot is None or robot not in where:
            raise FaultError(f"robot {robot}: not in the placement {self.placement}")
        return where[robot], f"robot {robot}'s container in {self.placement.name}"

    def _container(self, ident: tuple[str, int], robot: int | None = None) -> Any:
        import docker

        name, why = self._name(ident, robot)
        try:
            return self.client.containers.get(name)
        except docker.errors.NotFound:
            raise FaultError(f"no container {name!r} ({why})") from None

    def _exec(self, ident: tuple[str, int], script: str, robot: int | None = None) -> str:
        c = self._container(ident, robot)
        code, out = c.exec_run(["sh", "-c", script], user="root")
        text = out.decode(errors="replace").strip() if out else ""
        if code != 0:
            raise FaultError(f"container {ident[0]}: `{script}` failed ({code}): {text}")
        return text

    def probe(self, ident: tuple[str, int], robot: int | None = None) -> dict[str, str | None]:
        """Find out, in a robot's container, whether the kernel has netem."""
        if self._caps is None:
            try:
                self._exec(
                    ident,
                    "tc qdisc add dev lo root netem delay 0ms && tc qdisc del dev lo root",
                    robot,
                )
                self._caps = {"loss": "netem", "delay": "netem", "rate": "netem"}
            except FaultError:
                self._caps = {"loss": None, "delay": None, "rate": None}
                try:
                    self._exec(ident, "iptables -L OUTPUT -n >/dev/null", robot)
                    self._caps["loss"] = "iptables"
                except FaultError:
                    pass
                try:
                    self._exec(
                        ident,
                        "tc qdisc add dev lo root tbf rate 1mbit burst 1600 latency 100ms && "
                        "tc qdisc del dev lo root",
                        robot,
                    )
                    self._caps["rate"] = "tbf"
                except FaultError:
                    pass
        return self._caps

    def kernel(self) -> dict[str, str | None]:
        return self._caps or {"loss": None, "delay": None, "rate": None}

    def check(self, kinds: set[str]) -> None:
        return None  # every kind is possible; failures at run time are logged per fault

    def set_kernel(
        self,
        robot: int,
        ident: tuple[str, int],
        loss: float,
        delay_ms: float,
        jitter_ms: float,
        rate_bps: float = 0.0,
    ) -> str:
        caps = self.probe(ident, robot)
        c = self._container(ident, robot).name
        if caps.get("loss") == "netem":
            self._exec(ident, _netem_script(loss, delay_ms, jitter_ms, rate_bps), robot)
            rate = f", rate {rate_bps:g} bit/s" if rate_bps > 0.0 else ""
            return (
                f"netem in {c}: loss {100 * loss:.1f} %, delay {delay_ms:g} ms +- "
                f"{jitter_ms:g} ms{rate}"
            )
        done = []
        if caps.get("loss") == "iptables":
            self._exec(ident, _iptables_script(loss), robot)
            done.append(f"iptables in {c}: egress drop {100 * loss:.1f} %")
        elif loss > 0.0:
            raise FaultError(f"container {c}: neither netem nor iptables work (NET_ADMIN?)")
        if caps.get("rate") == "tbf":
            if rate_bps > 0.0 or self._rated.get(robot):  # set, changed or lifted
                self._exec(ident, _tbf_script(rate_bps), robot)
                done.append(f"tbf in {c}: egress rate {rate_bps:g} bit/s (0: none)")
            self._rated[robot] = rate_bps > 0.0
        elif rate_bps > 0.0:
            raise FaultError(f"container {c}: tc tbf does not work (NET_ADMIN?)")
        return "; ".join(done) or "none"

    def _site_router(self, robots: tuple[int, ...]) -> tuple[Any, Any, str]:
        """The router container, the backbone network and the name of the site that holds
        exactly ``robots`` (by the placement and the containers' compose services); a site
        other than the coordinator's (``a``)."""
        from coordinator.deploy.engines import PROJECT, SERVICE
        from coordinator.deploy.identities import read_placement

        where = read_placement(self.placement) if self.placement is not None else None
        if not where:
            raise FaultError(
                "cut: no placement of robots in containers (swarm compose-run --sites 2 "
                "writes it when it hands out the credentials; --insecure has none)"
            )
        service = {
            r: self.client.containers.get(name).labels.get(SERVICE, "?")
            for r, name in where.items()
        }
        sites = sorted({service[r] for r in robots if r in service})
        if len(sites) != 1 or not sites[0].startswith("agent_"):
            raise FaultError(f"cut: robots {list(robots)} are not one site's (services {sites})")
        site = sites[0].removeprefix("agent_")
        held = sorted(r for r, s in service.items() if s == sites[0])
        if held != sorted(robots):
            raise FaultError(f"cut: site {site} holds robots {held}, not {sorted(robots)}")
        if site == "a":
            raise FaultError("cut: site a is the coordinator's; cut the other site")
        project = self.client.containers.get(where[robots[0]]).labels[PROJECT]
        flt = {"label": [f"{PROJECT}={project}", f"{SERVICE}=router_{site}"]}
        routers = self.client.containers.list(all=True, filters=flt)
        if not routers:
            raise FaultError(f"cut: project {project} has no router_{site} container")
        return routers[0], self.client.networks.get(f"{project}_backbone"), site

    def cut(self, robots: tuple[int, ...]) -> str:
        """Site ``robots``'s router off the backbone: no byte between the sites' routers."""
        router, net, site = self._site_router(robots)
        net.disconnect(router, force=True)
        return f"docker network disconnect {net.name} {router.name}"

    def heal(self, robots: tuple[int, ...]) -> str:
        """Site ``robots``'s router back on the backbone, under its name in its certificate."""
        from protocol.access import router_user

        router, net, site = self._site_router(robots)
        net.reload()
        if router.id in {c.id for c in net.containers}:
            return f"{router.name} is on {net.name}"
        net.connect(router, aliases=[router_user(ord(site) - ord("a"))])
        return f"docker network connect {net.name} {router.name}"

    def _thawed(self, ident: tuple[str, int], robot: int | None = None) -> Any:
        """The robot's container, unpaused if it was paused (its status as it was)."""
        c = self._container(ident, robot)
        c.reload()
        if c.status == "paused":
            c.unpause()
        return c

    def pause(self, robot: int, ident: tuple[str, int]) -> str:
        c = self._container(ident, robot)
        c.pause()
        return f"docker pause {c.name}"

    def unpause(self, robot: int, ident: tuple[str, int]) -> str:
        return f"docker unpause {self._thawed(ident, robot).name}"

    def kill(self, robot: int, ident: tuple[str, int]) -> str:
        c = self._thawed(ident, robot)
        c.kill()
        return f"docker kill {c.name}"

    def restart(self, robot: int, ident: tuple[str, int]) -> str:
        c = self._thawed(ident, robot)
        if c.status in ("running", "paused", "restarting"):
            c.stop(timeout=10)
        c.start()
        return f"docker start {c.name}"


def make_backend(kind: str, kinds: set[str], placement: Path | None = None) -> Any:
    """The backend for ``--fault-backend`` (auto: docker when container faults are
    scheduled or the socket is there, else none)."""
    import os

    if kind == "none":
        return NoBackend()
    sock = os.path.exists("/var/run/docker.sock") or bool(os.environ.get("DOCKER_HOST"))
    if kind == "docker" or (kind == "auto" and sock):
        return DockerBackend(placement=placement)
    if kinds & set(CONTAINER_ACTIONS):
        raise FaultError(
            f"{sorted(kinds & set(CONTAINER_ACTIONS))[0]}: container faults need the Docker "
            "Engine API: mount /var/run/docker.sock into the coordinator (compose does)"
        )
    return NoBackend()
