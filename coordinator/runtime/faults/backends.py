"""Who acts on robots outside the channel model: the :class:`FaultBackend` protocol,
:class:`NoBackend` (channel-model faults only) and :class:`ProcessBackend` (``swarm run``:
signals to the agent processes). Compose's is
:class:`coordinator.deploy.dockerfaults.DockerBackend` (the Docker Engine API)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from coordinator.runtime.faults.errors import FaultError
from coordinator.runtime.faults.kinds import CONTAINER_ACTIONS


class FaultBackend(Protocol):
    """What applies faults outside the channel model. ``ident`` is what the robot said in
    its JoinRequest: ``(hostname, pid)``."""

    name: str

    def kernel(self) -> dict[str, str | None]:
        """How kernel-layer faults are made here: {"loss": "netem"|"iptables"|None,
        "delay": "netem"|None}."""
        ...

    def check(self, kinds: set[str]) -> None:
        """Raise FaultError at start if this backend cannot apply ``kinds``."""
        ...

    def set_kernel(
        self, robot: int, ident: tuple[str, int], loss: float, delay_ms: float, jitter_ms: float
    ) -> str: ...

    def pause(self, robot: int, ident: tuple[str, int]) -> str: ...

    def unpause(self, robot: int, ident: tuple[str, int]) -> str: ...

    def kill(self, robot: int, ident: tuple[str, int]) -> str: ...

    def restart(self, robot: int, ident: tuple[str, int]) -> str: ...


class NoBackend:
    """Channel-model faults only (no containers, no processes to act on)."""

    name = "none"

    def kernel(self) -> dict[str, str | None]:
        return {"loss": None, "delay": None}

    def check(self, kinds: set[str]) -> None:
        bad = sorted(kinds & set(CONTAINER_ACTIONS))
        if bad:
            raise FaultError(
                f"{bad[0]}: no fault backend can {bad[0]} robots here (use swarm run or compose, "
                "or SWARM_FAULT_BACKEND=docker with the Docker socket mounted)"
            )

    def set_kernel(self, robot, ident, loss, delay_ms, jitter_ms) -> str:  # noqa: ANN001
        return "none"

    def _no(self, what: str) -> str:
        raise FaultError(f"{what}: not available without a fault backend")

    def pause(self, robot, ident) -> str:  # noqa: ANN001
        return self._no("pause")

    def unpause(self, robot, ident) -> str:  # noqa: ANN001
        return self._no("unpause")

    def kill(self, robot, ident) -> str:  # noqa: ANN001
        return self._no("kill")

    def restart(self, robot, ident) -> str:  # noqa: ANN001
        return self._no("restart")


class ProcessBackend:
    """``swarm run``: the agents are child processes of this one. Pause/unpause are
    SIGSTOP/SIGCONT, kill is SIGKILL, restart starts a new agent process with the old one's
    journal directory. No kernel-layer impairment (no network namespace per agent)."""

    name = "process"

    def __init__(self, procs: list[Any], respawn: Callable[[int], Any]) -> None:
        """``procs``: the agents' Popen objects (index = process slot); ``respawn(slot)``
        starts a new agent in that slot (same journal dir) and returns its Popen."""
        self.procs = procs
        self.respawn = respawn

    def kernel(self) -> dict[str, str | None]:
        return {"loss": None, "delay": None}

    def check(self, kinds: set[str]) -> None:
        return None

    def _slot(self, ident: tuple[str, int]) -> int:
        for i, p in enumerate(self.procs):
            if p.pid == ident[1]:
                return i
        raise FaultError(f"no agent process with pid {ident[1]}")

    def set_kernel(self, robot, ident, loss, delay_ms, jitter_ms) -> str:  # noqa: ANN001
        return "not available (processes share the host's network namespace)"

    def _signal(self, ident: tuple[str, int], name: str) -> str:
        import signal

        self.procs[self._slot(ident)].send_signal(getattr(signal, name))
        return f"{name} pid {ident[1]}"

    def pause(self, robot: int, ident: tuple[str, int]) -> str:
        return self._signal(ident, "SIGSTOP")

    def unpause(self, robot: int, ident: tuple[str, int]) -> str:
        return self._signal(ident, "SIGCONT")

    def kill(self, robot: int, ident: tuple[str, int]) -> str:
        p = self.procs[self._slot(ident)]
        p.kill()
        p.wait()
        return f"SIGKILL pid {ident[1]}"

    def restart(self, robot: int, ident: tuple[str, int]) -> str:
        import signal
        import subprocess

        i = self._slot(ident)
        p = self.procs[i]
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs[i] = self.respawn(i)
        return f"new process pid {self.procs[i].pid} (slot {i})"
