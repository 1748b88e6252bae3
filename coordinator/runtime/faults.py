"""Fault schedules: what goes wrong, when, and who makes it happen.

A schedule is YAML (``--faults FILE`` / ``SWARM_FAULTS``), a list of faults, each at a step
and, for those that last, for a number of steps::

    faults:
      - {at: 3, for: 5, loss: 50}                       # 50 % loss on every robot
      - {at: 4, for: 5, delay: 80, jitter: 20, robots: [1, 2]}   # milliseconds
      - {at: 4, for: 5, partition: [[0, 1, 2, 3], [4, 5, 6, 7]]}
      - {at: 6, for: 2, pause: 5}                       # docker pause; unpaused at step 8
      - {at: 8, kill: 3}                                # docker kill
      - {at: 12, restart: 3}                            # docker start: rejoins, catches up

Fields: ``at`` (step >= 1, required), ``for`` (steps >= 1; without it a fault lasts to the
end of the run, or until its ``unpause``/``restart``), ``robots`` (ids or ``all``, the
default; for ``loss`` and ``delay``), ``note`` (free text), and exactly one action:

``loss: P``         percent (0-100) of packets lost on the robots' links; ``layer:`` ``kernel``
                    (iptables/netem in the containers), ``channel`` (the transport drops
                    whole GBP batches, deterministically), or ``both`` (default)
``delay: MS``       added latency, ``jitter: MS`` (uniform +-); ``layer`` as for loss
``partition: G``    groups of robots that only hear each other (``[[0, 1], [2, 3]]`` or
                    ``"0,1|2,3"``); robots not named form one more group
``pause: R``        freeze robots R (an id or a list); ``unpause: R`` thaws them
``kill: R``         kill robots R; with ``for`` they are restarted after it
``restart: R``      (re)start robots R; they rejoin under their old id, rebuild their graph
                    from their journal and catch up; ``wait: true`` (default) holds the run
                    until they are back (``timeout:`` seconds, default 120)

Every problem is reported at start, naming the entry, the field and the value, e.g.
``faults[2].kill: robot 9 does not exist (robots 0..7)``.

At run time a :class:`FaultInjector` applies the schedule at step boundaries: partitions and
channel-layer loss/delay go into the coordinator's channel model (``LinkState``), which
every backend enforces; kernel-layer impairments and pause/kill/restart go to a
:class:`FaultBackend`: :class:`ProcessBackend` for ``swarm run`` (signals to the agent
processes), ``coordinator.dockerfaults.DockerBackend`` for compose (the Docker Engine API).
Every fault applied and lifted is logged with its step and listed in ``results.json``.
"""

from __future__ import annotations

import contextlib
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

ACTIONS = ("loss", "delay", "partition", "pause", "unpause", "kill", "restart")
COMMON = ("at", "for", "robots", "note")
EXTRA = {
    "loss": ("layer",),
    "delay": ("jitter", "layer"),
    "partition": (),
    "pause": (),
    "unpause": (),
    "kill": (),
    "restart": ("wait", "timeout"),
}
LAYERS = ("kernel", "channel", "both")
CONTAINER_ACTIONS = ("pause", "unpause", "kill", "restart")


class FaultError(ValueError):
    """A bad fault schedule or fault; the message names the entry, field and value."""


@dataclass(frozen=True)
class Fault:
    """One validated fault. ``start`` is the first step it is active, ``end`` the step it
    is lifted at (exclusive; None: never, or until an explicit unpause/restart)."""

    index: int
    kind: str
    start: int
    end: int | None
    robots: tuple[int, ...] = ()
    loss: float = 0.0  # fraction
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    layer: str = "both"
    groups: tuple[tuple[int, ...], ...] = ()
    wait: bool = True
    timeout_s: float = 120.0
    note: str = ""
    source: str = "schedule"  # schedule | manual

    @property
    def label(self) -> str:
        return f"faults[{self.index}]" if self.source == "schedule" else f"manual[{self.index}]"

    def active(self, t: int) -> bool:
        return self.start <= t and (self.end is None or t < self.end)

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.label, "fault": self.kind, "robots": list(self.robots)}
        if self.kind == "loss":
            d |= {"loss_percent": 100.0 * self.loss, "layer": self.layer}
        elif self.kind == "delay":
            d |= {"delay_ms": self.delay_ms, "jitter_ms": self.jitter_ms, "layer": self.layer}
        elif self.kind == "partition":
            d |= {"groups": [list(g) for g in self.groups]}
        elif self.kind == "restart":
            d |= {"wait": self.wait}
        if self.note:
            d["note"] = self.note
        return d


# ----------------------------------------------------------------------------- parsing


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _robot_list(v: Any, where: str, n: int, allow_all: bool = True) -> tuple[int, ...]:
    if allow_all and (v is None or v == "all"):
        return tuple(range(n))
    if _is_int(v):
        v = [v]
    elif isinstance(v, str):
        try:
            v = [int(x) for x in v.replace(" ", "").split(",") if x]
        except ValueError:
            raise FaultError(f"{where}: {v!r} is not a robot id, a list of ids or 'all'") from None
    if not isinstance(v, list | tuple) or not v:
        raise FaultError(f"{where}: {v!r} is not a robot id, a list of ids or 'all'")
    out = []
    for r in v:
        if not _is_int(r):
            raise FaultError(f"{where}: {r!r} is not a robot id")
        if not 0 <= r < n:
            raise FaultError(f"{where}: robot {r} does not exist (robots 0..{n - 1})")
        if r in out:
            raise FaultError(f"{where}: robot {r} is named twice")
        out.append(r)
    return tuple(sorted(out))


_MS = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|s)?\s*$")


def _millis(v: Any, where: str) -> float:
    if isinstance(v, bool):
        raise FaultError(f"{where}: {v!r} is not a duration in milliseconds")
    if isinstance(v, int | float):
        ms = float(v)
    elif isinstance(v, str) and (m := _MS.match(v.strip())) is not None:
        ms = float(m.group(1)) * (1000.0 if m.group(2) == "s" else 1.0)
    elif isinstance(v, str) and v.strip().startswith("-"):
        raise FaultError(f"{where}: must be >= 0, got {v!r}")
    else:
        raise FaultError(f"{where}: {v!r} is not a duration in milliseconds (e.g. 50 or '50ms')")
    if not ms >= 0.0 or ms == float("inf"):
        raise FaultError(f"{where}: must be a finite duration >= 0, got {v!r}")
    return ms


def _percent(v: Any, where: str) -> float:
    raw = v
    if isinstance(v, str) and v.strip().endswith("%"):
        v = v.strip()[:-1]
    try:
        if isinstance(v, bool):
            raise ValueError
        p = float(v)
    except (TypeError, ValueError):
        raise FaultError(f"{where}: {raw!r} is not a percentage (0-100)") from None
    if not 0.0 <= p <= 100.0:
        raise FaultError(f"{where}: must be a percentage in 0..100, got {raw!r}")
    return p / 100.0


def _groups(v: Any, where: str, n: int) -> tuple[tuple[int, ...], ...]:
    if isinstance(v, str):
        try:
            v = [[int(x) for x in g.split(",") if x.strip()] for g in v.split("|")]
        except ValueError:
            raise FaultError(f"{where}: cannot parse {v!r} (use e.g. '0,1,2|3,4')") from None
    if not isinstance(v, list | tuple) or not v:
        raise FaultError(f"{where}: {v!r} is not a list of groups of robots")
    seen: set[int] = set()
    out = []
    for i, g in enumerate(v):
        if not isinstance(g, list | tuple) or not g:
            raise FaultError(f"{where}[{i}]: {g!r} is not a non-empty list of robots")
        grp = _robot_list(list(g), f"{where}[{i}]", n, allow_all=False)
        dup = seen & set(grp)
        if dup:
            raise FaultError(f"{where}[{i}]: robot {min(dup)} is in two groups")
        seen |= set(grp)
        out.append(grp)
    return tuple(out)


def parse_fault(
    entry: Any,
    index: int,
    n: int,
    steps: int | None,
    source: str = "schedule",
    default_at: int | None = None,
) -> Fault:
    """Validate one schedule entry (a mapping) into a :class:`Fault`."""
    where = f"faults[{index}]" if source == "schedule" else "fault"
    if not isinstance(entry, dict):
        raise FaultError(f"{where}: expected a mapping such as {{at: 8, kill: 3}}, got {entry!r}")
    keys = [str(k) for k in entry]
    acts = [k for k in keys if k in ACTIONS]
    if len(acts) != 1:
        raise FaultError(
            f"{where}: needs exactly one action of {', '.join(ACTIONS)}, got "
            f"{', '.join(acts) if acts else 'none'} (keys: {', '.join(keys)})"
        )
    kind = acts[0]
    allowed = set(COMMON) | set(EXTRA[kind]) | {kind}
    if kind in CONTAINER_ACTIONS or kind == "partition":
        allowed.discard("robots")
    for k in keys:
        if k not in allowed:
            why = (
                "unknown key"
                if k not in set(COMMON) | {x for e in EXTRA.values() for x in e}
                else f"not a field of {kind}"
            )
            takes = ", ".join(sorted(allowed))
            raise FaultError(f"{where}.{k}: {why} (value {entry[k]!r}; {kind} takes: {takes})")
    kw: dict[str, Any] = {}
    val = entry[kind]
    if kind == "loss":
        kw["loss"] = _percent(val, f"{where}.loss")
        kw["robots"] = _robot_list(entry.get("robots"), f"{where}.robots", n)
    elif kind == "delay":
        kw["delay_ms"] = _millis(val, f"{where}.delay")
        kw["jitter_ms"] = _millis(entry.get("jitter", 0), f"{where}.jitter")
        kw["robots"] = _robot_list(entry.get("robots"), f"{where}.robots", n)
    elif kind == "partition":
        kw["groups"] = _groups(val, f"{where}.partition", n)
        kw["robots"] = tuple(sorted(r for g in kw["groups"] for r in g))
    else:
        kw["robots"] = _robot_list(val, f"{where}.{kind}", n, allow_all=True)
    if "layer" in entry:
        if entry["layer"] not in LAYERS:
            raise FaultError(
                f"{where}.layer: must be one of {', '.join(LAYERS)}, got {entry['layer']!r}"
            )
        kw["layer"] = entry["layer"]
    if kind == "restart":
        w = entry.get("wait", True)
        if not isinstance(w, bool):
            raise FaultError(f"{where}.wait: must be true or false, got {w!r}")
        kw["wait"] = w
        to = entry.get("timeout", 120.0)
        if isinstance(to, bool) or not isinstance(to, int | float) or not to > 0:
            raise FaultError(f"{where}.timeout: must be a number of seconds > 0, got {to!r}")
        kw["timeout_s"] = float(to)
    at = entry.get("at", default_at)
    if at is None:
        raise FaultError(f"{where}.at: missing (the step the fault starts at)")
    if not _is_int(at) or at < 1:
        raise FaultError(f"{where}.at: must be a step >= 1, got {at!r}")
    if steps is not None and at > steps:
        raise FaultError(f"{where}.at: step {at} is after the run's last step ({steps})")
    dur = entry.get("for")
    if dur is not None and (not _is_int(dur) or dur < 1):
        raise FaultError(f"{where}.for: must be a number of steps >= 1, got {dur!r}")
    if kind in ("unpause", "restart") and dur is not None:
        raise FaultError(f"{where}.for: {kind} is instantaneous, got for={dur!r}")
    end = None if dur is None else at + dur
    note = entry.get("note", "")
    if not isinstance(note, str):
        raise FaultError(f"{where}.note: must be text, got {note!r}")
    return Fault(index=index, kind=kind, start=at, end=end, note=note, source=source, **kw)


def check_schedule(faults: list[Fault]) -> None:
    """Cross-entry checks: overlapping partitions are ambiguous."""
    parts = [f for f in faults if f.kind == "partition"]
    for i, a in enumerate(parts):
        for b in parts[i + 1 :]:
            a_end = a.end if a.end is not None else float("inf")
            b_end = b.end if b.end is not None else float("inf")
            if a.start < b_end and b.start < a_end:
                raise FaultError(
                    f"{b.label}.partition: overlaps {a.label} (steps {a.start}.."
                    f"{'end' if a.end is None else a.end - 1}); one partition at a time"
                )


def parse_schedule(doc: Any, n: int, steps: int | None) -> list[Fault]:
    """A parsed YAML document (``{faults: [...]}`` or a bare list) to validated faults."""
    if doc is None:
        return []
    if isinstance(doc, dict):
        extra = [k for k in doc if k != "faults"]
        if extra:
            raise FaultError(
                f"{extra[0]}: unknown key at the top of the schedule "
                f"(value {doc[extra[0]]!r}; expected 'faults')"
            )
        doc = doc.get("faults") or []
    if not isinstance(doc, list):
        raise FaultError(f"faults: expected a list of faults, got {doc!r}")
    out = [parse_fault(e, i, n, steps) for i, e in enumerate(doc)]
    check_schedule(out)
    return out


def load_schedule(
    path: Path | str, n: int, steps: int | None, setting: str = "--faults"
) -> list[Fault]:
    """Read and validate a YAML schedule; FaultError names ``setting`` and the file."""
    import yaml

    p = Path(path)
    where = setting if "=" in setting else f"{setting}={str(path)!r}"
    try:
        text = p.read_text()
    except OSError as e:
        raise FaultError(f"{where}: cannot read the fault schedule ({e.strerror or e})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise FaultError(f"{where}: not valid YAML ({e})") from None
    try:
        return parse_schedule(doc, n, steps)
    except FaultError as e:
        raise FaultError(f"{where}: {e}") from None


# ----------------------------------------------------------------------------- backends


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

    def pause(self, robot: int, ident: tuple[str, int]) -> str:
        import signal

        self.procs[self._slot(ident)].send_signal(signal.SIGSTOP)
        return f"SIGSTOP pid {ident[1]}"

    def unpause(self, robot: int, ident: tuple[str, int]) -> str:
        import signal

        self.procs[self._slot(ident)].send_signal(signal.SIGCONT)
        return f"SIGCONT pid {ident[1]}"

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


# ----------------------------------------------------------------------------- the injector


class Hooks(Protocol):
    """What the injector needs from the coordinator."""

    def ident(self, robot: int) -> tuple[str, int] | None: ...

    def suspend(self, robot: int) -> None: ...

    def resume(self, robot: int) -> None: ...

    def wait_alive(self, robot: int, timeout_s: float) -> bool: ...

    def event(self, kind: str, **fields: Any) -> None: ...


@dataclass
class Window:
    fault: Fault
    applied_step: int | None = None
    lifted_step: int | None = None
    how: dict[str, str] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    def record(self) -> dict[str, Any]:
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
        self._kernel_now: dict[int, tuple[float, float, float]] = {}
        self._caps = self.backend.kernel()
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
                f = Fault(
                    **{
                        **f.__dict__,
                        "start": current_step + 1,
                        "end": None if f.end is None else current_step + 1 + (f.end - f.start),
                    }
                )
            if f.kind in CONTAINER_ACTIONS:
                self.backend.check({f.kind})
            check_schedule([w.fault for w in self.windows] + [f])
            self._manual += 1
            self.windows.append(Window(f))
        return f

    # -------------------------------------------------------------- channel state
    def channel(
        self, t: int
    ) -> tuple[
        tuple[tuple[int, ...], ...] | None, list[float], dict[int, tuple[float, float, float]]
    ]:
        """For step ``t``: the partition groups (None: the configured ones), the per-robot
        channel loss (N,), and the channel-layer impairments {robot: (loss, delay_ms,
        jitter_ms)} for ``LinkState.impair``."""
        parts = None
        keep = [1.0] * self.n
        delay = [0.0] * self.n
        jitter = [0.0] * self.n
        for f in self.faults:
            if not f.active(t):
                continue
            if f.kind == "partition":
                parts = f.groups
            elif f.kind == "loss" and f.layer in ("channel", "both"):
                for r in f.robots:
                    keep[r] *= 1.0 - f.loss
            elif f.kind == "delay" and (
                f.layer == "channel" or (f.layer == "both" and self._caps.get("delay") is None)
            ):
                for r in f.robots:
                    delay[r] += f.delay_ms
                    jitter[r] += f.jitter_ms
        loss = [0.0 if k == 1.0 else 1.0 - k for k in keep]
        imp = {
            r: (loss[r], delay[r], jitter[r])
            for r in range(self.n)
            if loss[r] > 0.0 or delay[r] > 0.0 or jitter[r] > 0.0
        }
        return parts, loss, imp

    def _kernel_targets(self, t: int) -> dict[int, tuple[float, float, float]]:
        keep = [1.0] * self.n
        delay = [0.0] * self.n
        jitter = [0.0] * self.n
        for f in self.faults:
            if not f.active(t) or f.layer not in ("kernel", "both"):
                continue
            if f.kind == "loss" and self._caps.get("loss"):
                for r in f.robots:
                    keep[r] *= 1.0 - f.loss
            elif f.kind == "delay" and self._caps.get("delay"):
                for r in f.robots:
                    delay[r] += f.delay_ms
                    jitter[r] += f.jitter_ms
        return {r: (1.0 - keep[r], delay[r], jitter[r]) for r in range(self.n)}

    # -------------------------------------------------------------- step boundaries
    def begin_step(self, t: int, hooks: Hooks) -> None:
        """Lift what ends at ``t``, apply what starts at ``t`` (container actions first,
        then kernel impairments); channel-layer faults are read by :meth:`channel`."""
        if not self._probed:  # what the kernel can do, asked in a robot's container
            ident = next((i for r in range(self.n) if (i := hooks.ident(r)) is not None), None)
            if ident is not None:
                try:
                    self._caps = self.backend.probe(ident)  # type: ignore[attr-defined]
                except Exception as e:  # noqa: BLE001
                    hooks.event("fault_error", step=t, error=f"probing the kernel: {e}")
                self._probed = True
                hooks.event("fault_backend", step=t, backend=self.backend.name, kernel=self._caps)
        with self._lock:
            windows = list(self.windows)
        for w in windows:  # lifts first: a robot killed for 4 steps is back before others act
            f = w.fault
            if f.end == t and w.applied_step is not None and w.lifted_step is None:
                if f.kind == "kill":
                    self._restart(w, t, hooks, f.robots, wait=True, timeout_s=120.0, lift=True)
                elif f.kind == "pause":
                    self._unpause(w, t, hooks, f.robots, lift=True)
                else:
                    w.lifted_step = t
                    hooks.event("fault_lifted", step=t, **f.describe())
        for w in windows:
            f = w.fault
            if f.start != t or w.applied_step is not None:
                continue
            w.applied_step = t
            if f.kind == "kill":
                for r in f.robots:
                    self._act(w, t, hooks, r, "kill")
                hooks.event("fault_applied", step=t, how=w.how, **f.describe())
            elif f.kind == "pause":
                for r in f.robots:
                    self._act(w, t, hooks, r, "pause")
                hooks.event("fault_applied", step=t, how=w.how, **f.describe())
            elif f.kind == "unpause":
                self._close_open("pause", f.robots, t, hooks)
                self._unpause(w, t, hooks, f.robots, lift=False)
            elif f.kind == "restart":
                self._close_open("kill", f.robots, t, hooks)
                self._restart(w, t, hooks, f.robots, wait=f.wait, timeout_s=f.timeout_s, lift=False)
            else:
                if f.kind == "partition":
                    w.how["partition"] = "channel model (LinkState partitions)"
                else:
                    w.how |= self._how_impair(f)
                hooks.event("fault_applied", step=t, how=w.how, **f.describe())
        self._apply_kernel(t, hooks)

    def _how_impair(self, f: Fault) -> dict[str, str]:
        how: dict[str, str] = {}
        cap = self._caps.get(f.kind)
        if f.layer in ("kernel", "both"):
            if cap:
                how["kernel"] = cap
            elif f.kind == "delay" and self._caps.get("loss") == "iptables":
                how["kernel"] = "not available: this kernel has no netem"
            else:
                how["kernel"] = f"not available with the {self.backend.name} backend"
        if f.kind == "loss" and f.layer in ("channel", "both"):
            how["channel"] = "transport drops GBP batches (LinkState.impair)"
        if f.kind == "delay" and (f.layer == "channel" or (f.layer == "both" and cap is None)):
            how["channel"] = "transport holds GBP batches back (LinkState.impair)"
        return how

    def _close_open(self, kind: str, robots: tuple[int, ...], t: int, hooks: Hooks) -> None:
        """An explicit unpause/restart ends the open pause/kill windows of its robots."""
        for w in list(self.windows):
            f = w.fault
            if (
                f.kind == kind
                and w.applied_step is not None
                and w.lifted_step is None
                and set(f.robots) & set(robots)
            ):
                w.lifted_step = t
                hooks.event("fault_lifted", step=t, **f.describe())

    def _act(self, w: Window, t: int, hooks: Hooks, r: int, what: str) -> bool:
        ident = hooks.ident(r)
        if ident is None:
            w.errors.append(f"step {t}: robot {r} has no known process or container")
            hooks.event("fault_error", step=t, id=w.fault.label, robot=r, error=w.errors[-1])
            return False
        if what in ("kill", "pause"):
            hooks.suspend(r)
            self.down.add(r)
        try:
            key = str(r) if str(r) not in w.how else f"{r} {what}"
            w.how[key] = getattr(self.backend, what)(r, ident)
            return True
        except Exception as e:  # noqa: BLE001 - a fault that cannot be applied is logged
            w.errors.append(f"step {t}: {what} robot {r}: {e}")
            hooks.event("fault_error", step=t, id=w.fault.label, robot=r, error=w.errors[-1])
            return False

    def _unpause(
        self, w: Window, t: int, hooks: Hooks, robots: tuple[int, ...], lift: bool
    ) -> None:
        for r in robots:
            if self._act(w, t, hooks, r, "unpause"):
                self.down.discard(r)
                hooks.resume(r)
        if lift:
            w.lifted_step = t
            hooks.event("fault_lifted", step=t, **w.fault.describe())
        else:
            w.applied_step = t
            hooks.event("fault_applied", step=t, how=w.how, **w.fault.describe())

    def _restart(
        self,
        w: Window,
        t: int,
        hooks: Hooks,
        robots: tuple[int, ...],
        wait: bool,
        timeout_s: float,
        lift: bool,
    ) -> None:
        started = [r for r in robots if self._act(w, t, hooks, r, "restart")]
        for r in started:
            self.down.discard(r)
            self._kernel_now.pop(r, None)  # a new container has a clean network namespace
            hooks.resume(r)
        back = {r: hooks.wait_alive(r, timeout_s) for r in started} if wait else {}
        if lift:
            w.lifted_step = t
            hooks.event("fault_lifted", step=t, rejoined=back, **w.fault.describe())
        else:
            hooks.event("fault_applied", step=t, how=w.how, rejoined=back, **w.fault.describe())
        for r, ok in back.items():
            if not ok:
                w.errors.append(f"step {t}: robot {r} did not rejoin within {timeout_s:g} s")
                hooks.event("fault_error", step=t, id=w.fault.label, robot=r, error=w.errors[-1])

    def _apply_kernel(self, t: int, hooks: Hooks) -> None:
        if not (self._caps.get("loss") or self._caps.get("delay")):
            return
        for r, target in self._kernel_targets(t).items():
            if self._kernel_now.get(r, (0.0, 0.0, 0.0)) == target or r in self.down:
                continue
            ident = hooks.ident(r)
            if ident is None:
                continue
            try:
                how = self.backend.set_kernel(r, ident, *target)
                self._kernel_now[r] = target
                hooks.event(
                    "kernel_impairment",
                    step=t,
                    robot=r,
                    loss=target[0],
                    delay_ms=target[1],
                    jitter_ms=target[2],
                    how=how,
                )
            except Exception as e:  # noqa: BLE001
                hooks.event("fault_error", step=t, robot=r, error=f"kernel impairment: {e}")

    def finish(self, t: int, hooks: Hooks) -> None:
        """At the end of the run: clear kernel impairments, thaw paused robots (so that they
        can leave), close open windows."""
        for r in list(self._kernel_now):
            ident = hooks.ident(r)
            if ident is not None and self._kernel_now[r] != (0.0, 0.0, 0.0):
                with contextlib.suppress(Exception):
                    self.backend.set_kernel(r, ident, 0.0, 0.0, 0.0)
        for w in self.windows:
            if w.fault.kind == "pause" and w.applied_step is not None and w.lifted_step is None:
                for r in w.fault.robots:
                    ident = hooks.ident(r)
                    if ident is not None:
                        with contextlib.suppress(Exception):
                            self.backend.unpause(r, ident)

    def records(self) -> list[dict[str, Any]]:
        with self._lock:
            return [w.record() for w in self.windows]
