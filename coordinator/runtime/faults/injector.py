"""The schedule at run time: :class:`FaultInjector` applies and lifts faults at step
boundaries, each through its kind, and keeps a :class:`Window` per fault for the log and
``results.json``."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

import protocol as P
from coordinator.runtime.faults.backends import FaultBackend, NoBackend
from coordinator.runtime.faults.schedule import Fault, check_schedule, parse_fault

Link = tuple[float, float, float]  # what a robot's links suffer: loss, delay_ms, jitter_ms
#: What a robot's kernel is set to: loss, delay_ms, jitter_ms, rate_bps (0: no cap).
Kernel = tuple[float, float, float, float]
KERNEL_FIELDS = ("loss", "delay_ms", "jitter_ms", "rate_bps")
Groups = tuple[tuple[int, ...], ...]
NO_IMPAIRMENT: Link = (0.0, 0.0, 0.0)
NO_KERNEL: Kernel = (0.0, 0.0, 0.0, 0.0)


class Hooks(Protocol):
    """What the injector needs from the coordinator."""

    def ident(self, robot: int) -> tuple[str, int] | None: ...

    def suspend(self, robot: int) -> None: ...

    def resume(self, robot: int) -> None: ...

    def wait_alive(self, robot: int, timeout_s: float) -> bool: ...

    def wait_gone(self, robot: int, timeout_s: float) -> bool: ...

    def event(self, kind: str, **fields: Any) -> None: ...


class Impairments:
    """What the active faults do to the links at one step, added up by the kinds: per robot
    the fraction of its packets kept, the delay and jitter added (ms); the partition groups
    (None: the configured ones)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.groups: Groups | None = None
        self.keep = [1.0] * n
        self.delay = [0.0] * n
        self.jitter = [0.0] * n
        self.rate = [0.0] * n  # bit/s, 0: no cap
        self.link_keep: np.ndarray | None = None  # (N, N) of the links from: to: name
        self.bursts: list[P.Burst] = []

    def burst(self, f: Fault) -> None:
        """A bursty loss (:class:`~coordinator.runtime.faults.kinds.Burst`) on its links."""
        to_good = 1.0 / f.burst
        self.bursts.append(
            P.Burst(
                senders=list(f.frm),
                receivers=list(f.to),
                loss_good=f.loss_good,
                loss_bad=f.loss_bad,
                to_bad=f.bad_share * to_good / (1.0 - f.bad_share),
                to_good=to_good,
                bad_share=f.bad_share,
            )
        )

    def lose_links(self, frm: tuple[int, ...], to: tuple[int, ...], fraction: float) -> None:
        """Lose ``fraction`` of the batches from each robot of ``frm`` to each of ``to``."""
        if self.link_keep is None:
            self.link_keep = np.ones((self.n, self.n))
        for s in frm:
            for r in to:
                if s != r:
                    self.link_keep[s, r] *= 1.0 - fraction

    def link_loss(self) -> np.ndarray | None:
        """(N, N) the loss of each link the faults name by from:/to:, None if none does."""
        if self.link_keep is None:
            return None
        return np.where(self.link_keep == 1.0, 0.0, 1.0 - self.link_keep)

    def lose(self, robots: tuple[int, ...], fraction: float) -> None:
        for r in robots:
            self.keep[r] *= 1.0 - fraction

    def hold(self, robots: tuple[int, ...], delay_ms: float, jitter_ms: float) -> None:
        for r in robots:
            self.delay[r] += delay_ms
            self.jitter[r] += jitter_ms

    def cap(self, robots: tuple[int, ...], bps: float) -> None:
        for r in robots:
            self.rate[r] = bps if self.rate[r] == 0.0 else min(self.rate[r], bps)

    def loss(self) -> list[float]:
        return [0.0 if k == 1.0 else 1.0 - k for k in self.keep]

    def by_robot(self) -> dict[int, Link]:
        loss = self.loss()
        return {r: (loss[r], self.delay[r], self.jitter[r]) for r in range(self.n)}

    def kernels(self) -> dict[int, Kernel]:
        """Per robot what its kernel is set to."""
        return {r: (*link, self.rate[r]) for r, link in self.by_robot().items()}


class ChannelFaults(NamedTuple):
    """The faults' part of a step's channel: the partition ``groups`` (None: the configured
    ones), the per-robot ``robot_loss`` (N,), the channel-layer ``impair`` of the robots
    that have any (for ``LinkState.impair``), the ``link_loss`` of the links faults name by
    from:/to: ((N, N), None if none does) and the ``bursts`` (for ``LinkState.bursts``)."""

    groups: Groups | None
    robot_loss: list[float]
    impair: dict[int, Link]
    link_loss: np.ndarray | None
    bursts: list[P.Burst]


@dataclass
class Window:
    """One fault at run time: when it was applied and lifted, how, and what went wrong."""

    fault: Fault
    applied_step: int | None = None
    lifted_step: int | None = None
    how: dict[str, str] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def open(self) -> bool:
        """Applied and not lifted yet."""
        return self.applied_step is not None and self.lifted_step is None

    def record(self) -> dict[str, Any]:
        """The fault's entry in ``results.json`` ``faults``."""
        d = self.fault.describe()
        d = {"id": d.pop("id"), "kind": d.pop("fault"), **d}
        end = self.fault.end if self.fault.end is not None else self.lifted_step
        d |= {
            "from_step": self.fault.start,
            "to_step": None if end is None else end - 1,
            "applied_step": self.applied_step,
            "lifted_step": self.lifted_step,
            "how": self.how,
        }
        if self.errors:
            d["errors"] = self.errors
        return d


class FaultInjector:
    """Applies a schedule (plus faults added by hand) at step boundaries."""

    def __init__(self, faults: list[Fault], n: int, backend: FaultBackend | None = None) -> None:
        self.n = n
        self.backend: FaultBackend = backend or NoBackend()
        self.windows: list[Window] = [Window(f) for f in faults]
        self._lock = threading.Lock()
        self._manual = 0
        self._kernel_now: dict[int, Kernel] = {}
        self.caps = self.backend.kernel()  # how kernel-layer faults are made (FaultBackend)
        self._probed = not hasattr(self.backend, "probe")
        self.down: set[int] = set()  # killed or paused robots, by the schedule
        kinds = {f.kind for f in faults}
        if kinds:
            self.backend.check(kinds)

    @property
    def faults(self) -> list[Fault]:
        with self._lock:
            return [w.fault for w in self.windows]

    def add(self, spec: dict[str, Any], current_step: int, steps: int | None) -> Fault:
        """A fault by hand (``swarm fault``): applied at ``at`` or the next step."""
        with self._lock:
            idx = self._manual
            f = parse_fault(spec, idx, self.n, steps, source="manual", default_at=current_step + 1)
            if f.start <= current_step:
                start = current_step + 1
                end = None if f.end is None else start + (f.end - f.start)
                f = dataclasses.replace(f, start=start, end=end)
            if f.action.container:
                self.backend.check({f.kind})
            check_schedule([w.fault for w in self.windows] + [f])
            self._manual += 1
            self.windows.append(Window(f))
        return f

    def _impairments(self, t: int, layer: str) -> Impairments:
        imp = Impairments(self.n)
        for f in self.faults:
            if f.active(t):
                getattr(f.action, layer)(f, imp, self.caps)
        return imp

    def channel(self, t: int) -> ChannelFaults:
        """What the faults do to the channel model at step ``t``."""
        imp = self._impairments(t, "channel")
        some = {r: v for r, v in imp.by_robot().items() if v != NO_IMPAIRMENT}
        return ChannelFaults(imp.groups, imp.loss(), some, imp.link_loss(), imp.bursts)

    # -------------------------------------------------------------- step boundaries
    def begin_step(self, t: int, hooks: Hooks) -> None:
        """Lift what ends at ``t``, apply what starts at ``t`` (container actions first,
        then kernel impairments); channel-layer faults are read by :meth:`channel`."""
        if not self._probed:
            self._probe(t, hooks)
        with self._lock:
            windows = list(self.windows)
        for w in windows:  # lifts first: a robot killed for 4 steps is back before others act
            if w.fault.end == t and w.open:
                w.fault.action.lift(self, w, t, hooks)
        for w in windows:
            if w.fault.start == t and w.applied_step is None:
                w.applied_step = t
                w.fault.action.apply(self, w, t, hooks)
        self._apply_kernel(t, hooks)

    def _probe(self, t: int, hooks: Hooks) -> None:
        """What the kernel can do, asked in a robot's container (once one has joined)."""
        robot = next((r for r in range(self.n) if hooks.ident(r) is not None), None)
        if robot is None:
            return
        ident = hooks.ident(robot)
        try:
            self.caps = self.backend.probe(ident, robot)  # type: ignore[attr-defined]
        except Exception as e:  # noqa: BLE001
            hooks.event("fault_error", step=t, error=f"probing the kernel: {e}")
        self._probed = True
        hooks.event("fault_backend", step=t, backend=self.backend.name, kernel=self.caps)

    # -------------------------------------------------------------- what the kinds call
    def applied(self, w: Window, t: int, hooks: Hooks, **extra: Any) -> None:
        hooks.event("fault_applied", step=t, how=w.how, **extra, **w.fault.describe())

    def lifted(self, w: Window, t: int, hooks: Hooks, **extra: Any) -> None:
        w.lifted_step = t
        hooks.event("fault_lifted", step=t, **extra, **w.fault.describe())

    def error(self, w: Window, t: int, hooks: Hooks, r: int | None, message: str) -> None:
        w.errors.append(message)
        hooks.event("fault_error", step=t, id=w.fault.label, robot=r, error=message)

    def close_open(self, kind: str, robots: tuple[int, ...], t: int, hooks: Hooks) -> None:
        """An explicit unpause/restart ends the open pause/kill windows of its robots."""
        for w in list(self.windows):
            if w.fault.kind == kind and w.open and set(w.fault.robots) & set(robots):
                self.lifted(w, t, hooks)

    def act(self, w: Window, t: int, hooks: Hooks, r: int, what: str, stops: bool = False) -> bool:
        """``backend.<what>`` on robot ``r`` (``stops``: it goes down); False if it failed."""
        ident = hooks.ident(r)
        if ident is None:
            self.error(w, t, hooks, r, f"step {t}: robot {r} has no known process or container")
            return False
        if stops:
            hooks.suspend(r)
            self.down.add(r)
        try:
            key = str(r) if str(r) not in w.how else f"{r} {what}"
            w.how[key] = getattr(self.backend, what)(r, ident)
            return True
        except Exception as e:  # noqa: BLE001 - a fault that cannot be applied is logged
            self.error(w, t, hooks, r, f"step {t}: {what} robot {r}: {e}")
            return False

    def forget_kernel(self, r: int) -> None:
        """Robot ``r`` has no kernel impairment any more (a new network namespace)."""
        self._kernel_now.pop(r, None)

    # -------------------------------------------------------------- the kernel layer
    def _apply_kernel(self, t: int, hooks: Hooks) -> None:
        if not any(self.caps.get(k) for k in ("loss", "delay", "rate")):
            return
        for r, target in self._impairments(t, "kernel").kernels().items():
            if self._kernel_now.get(r, NO_KERNEL) == target or r in self.down:
                continue
            ident = hooks.ident(r)
            if ident is None:
                continue
            try:
                how = self.backend.set_kernel(r, ident, *target)
                self._kernel_now[r] = target
                impaired = dict(zip(KERNEL_FIELDS, target, strict=True))
                hooks.event("kernel_impairment", step=t, robot=r, **impaired, how=how)
            except Exception as e:  # noqa: BLE001
                hooks.event("fault_error", step=t, robot=r, error=f"kernel impairment: {e}")

    def finish(self, t: int, hooks: Hooks) -> None:
        """At the end of the run: clear kernel impairments, thaw paused robots (so that they
        can leave), close open windows."""
        for r in list(self._kernel_now):
            ident = hooks.ident(r)
            if ident is not None and self._kernel_now[r] != NO_KERNEL:
                with contextlib.suppress(Exception):
                    self.backend.set_kernel(r, ident, *NO_KERNEL)
        for w in self.windows:
            if w.open:
                w.fault.action.finish(self, w, hooks)

    def records(self) -> list[dict[str, Any]]:
        with self._lock:
            return [w.record() for w in self.windows]
