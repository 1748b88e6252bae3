"""The emulator as a Docker Swarm stack, for ``swarm compose-run --engine swarm``
(``docs/compose.md``, "Docker Swarm"): :func:`swarm_mode` (a one-node swarm where there is
none, left as it was found) and a :class:`Stack` through its life cycle, the same as a
compose :class:`~coordinator.deploy.compose.Project`'s."""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coordinator.deploy.compose import ROOT, ComposeError, Project, _service_container
from coordinator.deploy.engines import SWARM

STACK_FILE = "compose.stack.yaml"
#: Authentication and access control over STACK_FILE (swarm secrets; identities.py).
SECURE_STACK_FILE = "compose.stack.secure.yaml"
#: --agents-per-container: the agents' replicas, written beside the run's results.
TASKS_FILE = "compose.stack.tasks.yaml"
GWBRIDGE = "docker_gwbridge"  # the bridge the Engine makes for a node's overlay endpoints


@dataclass
class SwarmMode:
    """The Engine's swarm membership before a run, and what the run did to it."""

    found: str  # LocalNodeState: "inactive" or "active"
    initialised: bool = False  # this run made a one-node swarm (and leaves it at the end)
    left: bool = False
    notes: list[str] = field(default_factory=list)

    def record(self) -> dict[str, Any]:
        return {
            "found": self.found,
            "initialised": self.initialised,
            "left": self.left,
            "notes": self.notes,
        }


def _has_network(client: Any, name: str) -> bool:
    return any(n.name == name for n in client.networks.list(names=[name]))


@contextlib.contextmanager
def swarm_mode(client: Any, log: Callable[[str], None], keep: bool = False) -> Iterator[SwarmMode]:
    """A swarm manager for the run: this Engine if it is one; a one-node swarm made here if
    the Engine is in no swarm, which is left (``swarm leave --force``) at the end, with the
    ``docker_gwbridge`` network the Engine made for it, unless ``keep`` (the stack left
    running). ComposeError on a worker node (a stack is deployed from a manager) or a swarm
    in any other state."""
    info = client.info().get("Swarm") or {}
    state = str(info.get("LocalNodeState", "?"))
    if state == "active":
        if not info.get("ControlAvailable"):
            raise ComposeError(
                "--engine swarm: this Docker Engine is a worker of a swarm; deploy from one of "
                "its managers"
            )
        yield SwarmMode(found=state)
        return
    if state != "inactive":
        raise ComposeError(
            f"--engine swarm: the Docker Engine's swarm state is {state!r} (want inactive or "
            "active); see `docker info`"
        )
    mode = SwarmMode(found=state)
    gw_before = _has_network(client, GWBRIDGE)
    try:
        client.swarm.init()
    except Exception as e:  # noqa: BLE001 - several addresses: name one
        if "advertise" not in str(e):
            raise ComposeError(f"--engine swarm: docker swarm init failed: {e}") from None
        client.swarm.init(advertise_addr="127.0.0.1", listen_addr="127.0.0.1:2377")
        mode.notes.append("advertised on 127.0.0.1 (the host has several addresses)")
    mode.initialised = True
    log("docker swarm init: a one-node swarm for this run (left at its end)")
    try:
        yield mode
    finally:
        if keep:
            log("--keep: the one-node swarm made for the run is left in place")
        else:
            client.swarm.leave(force=True)
            mode.left = True
            if not gw_before and _has_network(client, GWBRIDGE):
                with contextlib.suppress(Exception):
                    for n in client.networks.list(names=[GWBRIDGE]):
                        n.remove()
            log("docker swarm leave --force: the Engine is in no swarm again")


@dataclass
class Stack(Project):
    """The stack of one run: :meth:`up` (``docker stack deploy``), then as a compose
    project; :meth:`close` removes the stack and waits until its containers, network and
    secrets are gone. ``command`` is ``["docker", "stack"]``."""

    def __post_init__(self) -> None:
        self.engine = SWARM
        super().__post_init__()
        files = ["-c", str(self.file)]
        if self.secrets is not None:
            files += ["-c", str(ROOT / SECURE_STACK_FILE)]
        if self.per_container > 1:
            files += ["-c", str(self.write_tasks())]
        self.deploy_args = ["deploy", *files, "--resolve-image", "never", self.name]
        self.base = list(self.command)

    def write_tasks(self) -> Path:
        """``--agents-per-container K``: the stack file that makes the agents
        ``robots / K`` replicas (``compose.stack.yaml`` has one per robot), written beside
        the run's results; each replica forks its K robots (``SWARM_PROCESSES``)."""
        path = self.out / TASKS_FILE
        self.out.mkdir(parents=True, exist_ok=True)
        path.write_text(
            "# made by swarm compose-run --engine swarm --agents-per-container "
            f"{self.per_container}\n"
            'version: "3.8"\nservices:\n  agent:\n    deploy:\n'
            f"      replicas: {self.robots // self.per_container}\n"
        )
        return path

    def up(self) -> None:
        """Deploy the stack (the agents: ``SWARM_ROBOTS`` replicas, or one per
        ``per_container`` robots); hand out the robots' credentials; sample memory from now
        on."""
        self.dc(*self.deploy_args, timeout=300)
        if self.secrets is not None:
            self.hand_out()
        self.up_s = time.perf_counter() - self.t0
        self.sampler.start()
        self.coordinator = _service_container(
            self.client, self.name, "coordinator", timeout=120, engine=self.engine
        )

    def output(self) -> str:
        """Every task container's output, ``<container> | <line>`` as compose prints it
        (the containers of a finished swarm task stay until the stack is removed)."""
        lines: list[str] = []
        cs = self.client.containers.list(all=True, filters={"label": self.engine.label(self.name)})
        for c in sorted(cs, key=lambda c: (self.engine.service(c, self.name), c.name)):
            try:
                text = c.logs(stdout=True, stderr=True).decode(errors="replace")
            except Exception as e:  # noqa: BLE001 - a container removed meanwhile
                text = f"(no output: {e})\n"
            lines += [f"{c.name} | {x}" for x in text.splitlines()]
        return "\n".join(lines) + "\n"

    def leftovers(self) -> list[str]:
        """What of the stack the Engine still holds: containers, networks, secrets."""
        flt = {"label": self.engine.label(self.name)}
        out = [f"container {c.name}" for c in self.client.containers.list(all=True, filters=flt)]
        out += [f"network {n.name}" for n in self.client.networks.list(filters=flt)]
        with contextlib.suppress(Exception):  # no swarm any more: no secrets either
            out += [f"secret {s.name}" for s in self.client.secrets.list(filters=flt)]
        return out

    def close(self, keep: bool = False, timeout: float = 120.0) -> None:
        """Stop sampling; unless ``keep``, ``docker stack rm`` and wait (it returns at once)
        until nothing of the stack is left; remove the run's credentials."""
        self.sampler.stop()
        if keep:
            return
        self.dc("rm", self.name, check=False, timeout=300)
        deadline = time.monotonic() + timeout
        while (left := self.leftovers()) and time.monotonic() < deadline:
            time.sleep(1.0)
        if self.secrets is not None:
            self.secrets.remove()
        if left:
            raise ComposeError(
                f"docker stack rm {self.name}: still there after {timeout:g} s: {left}"
            )


def stack_command() -> list[str]:
    """``docker stack`` (the Docker CLI's; the Python SDK has no stacks)."""
    try:
        r = subprocess.run(["docker", "stack", "--help"], capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ComposeError(f"--engine swarm needs the docker CLI: {e}") from None
    if r.returncode != 0:
        raise ComposeError("--engine swarm: this docker CLI has no `docker stack`")
    return ["docker", "stack"]
