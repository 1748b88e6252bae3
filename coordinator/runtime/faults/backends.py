"""Who acts on robots outside the channel model: the :class:`FaultBackend` protocol,
:class:`NoBackend` and :class:`ProcessBackend` (``swarm run``); compose's is
:class:`coordinator.deploy.dockerfaults.DockerBackend`."""

from __future__ import annotations

import signal
import subprocess
from collections.abc import Callable
from functools import partialmethod
from typing import Any, Protocol

from coordinator.runtime.faults.kinds import CONTAINER_ACTIONS, Caps
from coordinator.runtime.faults.values import FaultError


class FaultBackend(Protocol):
    """What applies faults outside the channel model: ``kernel()`` says how kernel-layer
    faults are made here ({"loss": "netem"|"iptables"|None, "delay": "netem"|None}),
    ``check(kinds)`` raises FaultError at start if it cannot apply those kinds; ``ident`` is
    what the robot said in its JoinRequest: ``(hostname, pid)``."""

    name: str

    def kernel(self) -> Caps: ...

    def check(self, kinds: set[str]) -> None: ...

    def set_kernel(
        self,
        robot: int,
        ident: tuple[str, int],
        loss: float,
        delay_ms: float,
        jitter_ms: float,
        rate_bps: float = 0.0,
    ) -> str: ...

    def pause(self, robot: int, ident: tuple[str, int]) -> str: ...

    def unpause(self, robot: int, ident: tuple[str, int]) -> str: ...

    def kill(self, robot: int, ident: tuple[str, int]) -> str: ...

    def restart(self, robot: int, ident: tuple[str, int]) -> str: ...

    def cut(self, robots: tuple[int, ...]) -> str: ...

    def heal(self, robots: tuple[int, ...]) -> str: ...


class NoBackend:
    """Channel-model faults only (no containers, no processes to act on)."""

    name = "none"

    def kernel(self) -> Caps:
        return {"loss": None, "delay": None, "rate": None}

    def check(self, kinds: set[str]) -> None:
        bad = sorted(kinds & set(CONTAINER_ACTIONS))
        if bad:
            raise FaultError(
                f"{bad[0]}: no fault backend can {bad[0]} robots here (use swarm run or compose, "
                "or SWARM_FAULT_BACKEND=docker with the Docker socket mounted)"
            )

    def set_kernel(self, robot, ident, loss, delay_ms, jitter_ms, rate_bps=0.0) -> str:  # noqa: ANN001
        return "none"

    def _no(self, robot: int, ident: tuple[str, int], what: str) -> str:
        raise FaultError(f"{what}: not available without a fault backend")

    pause = partialmethod(_no, what="pause")
    unpause = partialmethod(_no, what="unpause")
    kill = partialmethod(_no, what="kill")
    restart = partialmethod(_no, what="restart")

    def cut(self, robots: tuple[int, ...]) -> str:
        raise FaultError("cut: not available without a fault backend")

    heal = cut


class ProcessBackend:
    """``swarm run``: the agents are child processes of this one (pause/unpause: SIGSTOP/
    SIGCONT, kill: SIGKILL, restart: a new agent process on the old one's journal). No
    kernel layer: the processes share the host's network namespace."""

    name = "process"

    def __init__(self, procs: list[Any], respawn: Callable[[int], Any]) -> None:
        """``procs``: the agents' Popen objects (index = process slot); ``respawn(slot)``
        starts a new agent in that slot (same journal dir) and returns its Popen."""
        self.procs = procs
        self.respawn = respawn

    def kernel(self) -> Caps:
        return {"loss": None, "delay": None, "rate": None}

    def check(self, kinds: set[str]) -> None:
        if "cut" in kinds:
            raise FaultError(
                "cut: swarm run has one router and one site; a cut needs two sites "
                "(swarm compose-run --sites 2)"
            )

    def _slot(self, ident: tuple[str, int]) -> int:
        for i, p in enumerate(self.procs):
            if p.pid == ident[1]:
                return i
        raise FaultError(f"no agent process with pid {ident[1]}")

    def set_kernel(self, robot, ident, loss, delay_ms, jitter_ms, rate_bps=0.0) -> str:  # noqa: ANN001
        return "not available (processes share the host's network namespace)"

    def _signal(self, robot: int, ident: tuple[str, int], name: str) -> str:
        self.procs[self._slot(ident)].send_signal(getattr(signal, name))
        return f"{name} pid {ident[1]}"

    pause = partialmethod(_signal, name="SIGSTOP")
    unpause = partialmethod(_signal, name="SIGCONT")

    def kill(self, robot: int, ident: tuple[str, int]) -> str:
        p = self.procs[self._slot(ident)]
        p.kill()
        p.wait()
        return f"SIGKILL pid {ident[1]}"

    def restart(self, robot: int, ident: tuple[str, int]) -> str:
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

    def cut(self, robots: tuple[int, ...]) -> str:
        raise FaultError("cut: not available in swarm run (one router)")

    heal = cut
