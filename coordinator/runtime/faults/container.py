"""The faults on robots' processes or containers, through a fault backend: ``pause`` and
``unpause``, ``kill`` and ``restart``. Their value names the robots (an id, a list, all)."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any

from coordinator.runtime.faults.base import FaultKind
from coordinator.runtime.faults.errors import FaultError
from coordinator.runtime.faults.values import robot_list

if TYPE_CHECKING:
    from coordinator.runtime.faults.fault import Fault
    from coordinator.runtime.faults.injector import FaultInjector, Hooks, Window


class ContainerFault(FaultKind):
    container = True


class Stop(ContainerFault):
    """Takes its robots down: the coordinator stops waiting for them until they are back."""

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        for r in w.fault.robots:
            inj.act(w, t, hooks, r, self.name, stops=True)
        inj.applied(w, t, hooks)


def thaw(inj: FaultInjector, w: Window, t: int, hooks: Hooks, lift: bool) -> None:
    """Unpause the robots of ``w`` (``lift``: its pause ends, else it is an ``unpause``)."""
    for r in w.fault.robots:
        if inj.act(w, t, hooks, r, "unpause"):
            inj.down.discard(r)
            hooks.resume(r)
    (inj.lifted if lift else inj.applied)(w, t, hooks)


def start(
    inj: FaultInjector, w: Window, t: int, hooks: Hooks, wait: bool, timeout_s: float, lift: bool
) -> None:
    """(Re)start the robots of ``w`` and, with ``wait``, hold the run until they rejoin
    (``lift``: its kill ends, else it is a ``restart``)."""
    started = [r for r in w.fault.robots if inj.act(w, t, hooks, r, "restart")]
    for r in started:
        inj.down.discard(r)
        inj.forget_kernel(r)  # a new container has a clean network namespace
        hooks.resume(r)
    back = {r: hooks.wait_alive(r, timeout_s) for r in started} if wait else {}
    (inj.lifted if lift else inj.applied)(w, t, hooks, rejoined=back)
    for r, ok in back.items():
        if not ok:
            inj.error(w, t, hooks, r, f"step {t}: robot {r} did not rejoin within {timeout_s:g} s")


class Pause(Stop):
    """``pause: R``: freeze robots R (SIGSTOP, docker pause); thawed after ``for`` or by an
    ``unpause``, and at the end of the run."""

    name = "pause"

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        thaw(inj, w, t, hooks, lift=True)

    def finish(self, inj: FaultInjector, w: Window, hooks: Hooks) -> None:
        for r in w.fault.robots:  # thawed, so that they can leave
            ident = hooks.ident(r)
            if ident is not None:
                with contextlib.suppress(Exception):
                    inj.backend.unpause(r, ident)


class Unpause(ContainerFault):
    """``unpause: R``: thaw robots R; ends the open pauses of R."""

    name = "unpause"
    instantaneous = True

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        inj.close_open("pause", w.fault.robots, t, hooks)
        thaw(inj, w, t, hooks, lift=False)


class Kill(Stop):
    """``kill: R``: kill robots R (SIGKILL, docker kill); with ``for`` they are restarted
    after it (and the run waits for them), else by a ``restart``."""

    name = "kill"

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        start(inj, w, t, hooks, wait=True, timeout_s=120.0, lift=True)


class Restart(ContainerFault):
    """``restart: R``: (re)start robots R; they rejoin under their old id, rebuild their
    graph from their journal and catch up. ``wait: true`` (default) holds the run until they
    are back (``timeout:`` seconds, default 120). Ends the open kills of R."""

    name = "restart"
    extra = ("wait", "timeout")
    instantaneous = True

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        robots = robot_list(entry["restart"], f"{where}.restart", n)
        w = entry.get("wait", True)
        if not isinstance(w, bool):
            raise FaultError(f"{where}.wait: must be true or false, got {w!r}")
        to = entry.get("timeout", 120.0)
        if isinstance(to, bool) or not isinstance(to, int | float) or not to > 0:
            raise FaultError(f"{where}.timeout: must be a number of seconds > 0, got {to!r}")
        return {"robots": robots, "wait": w, "timeout_s": float(to)}

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"wait": f.wait}

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        inj.close_open("kill", w.fault.robots, t, hooks)
        start(inj, w, t, hooks, wait=w.fault.wait, timeout_s=w.fault.timeout_s, lift=False)
