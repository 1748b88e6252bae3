"""The fault kinds, one class each, and their registry :data:`KINDS` (what a kind declares
and does: ``docs/design/faults.md``). Adding a kind: its class and its entry in ``KINDS``
(whose order is that of the schedule's error messages)."""

from __future__ import annotations

import contextlib
import time
from typing import TYPE_CHECKING, Any, ClassVar

from coordinator.runtime.faults.values import (
    FaultError,
    bitrate,
    fraction,
    groups,
    layer,
    millis,
    robot_list,
    seconds,
)

if TYPE_CHECKING:
    from coordinator.runtime.faults.injector import FaultInjector, Hooks, Impairments, Window
    from coordinator.runtime.faults.schedule import Fault

Caps = dict[str, str | None]


class FaultKind:
    """One kind of fault; the defaults are those of a fault that only changes the links."""

    name: ClassVar[str]  # the action key of its entries: kill in {at: 8, kill: 3}
    extra: ClassVar[tuple[str, ...]] = ()  # its fields besides at/for/note (and robots)
    takes_robots: ClassVar[bool] = False  # robots: selects its robots (else its value does)
    container: ClassVar[bool] = False  # acts on processes or containers: needs a backend
    instantaneous: ClassVar[bool] = False  # happens at one step: for: is an error
    exclusive: ClassVar[bool] = False  # one at a time: two of its faults must not overlap

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        """The :class:`Fault` fields of an entry (default: its value names the robots)."""
        return {"robots": robot_list(entry[self.name], f"{where}.{self.name}", n)}

    def from_text(self, text: str) -> Any:
        """The entry's value from ``swarm fault KIND VALUE`` (default: ids or ``all``)."""
        return "all" if text == "all" else [int(x) for x in text.split(",") if x.strip()]

    def describe(self, f: Fault) -> dict[str, Any]:
        """Its own fields in the log and ``results.json``."""
        return {}

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        """Add what it does, while active, to the channel model's links."""

    def kernel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        """Add what it does, while active, in the robots' kernels (netem/iptables)."""

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        """How it is made, by layer (``results.json`` ``how``)."""
        return {}

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        """At its first step."""
        w.how |= self.how(w.fault, inj.caps, inj.backend.name)
        inj.applied(w, t, hooks)

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        """At the step its ``for`` ends."""
        inj.lifted(w, t, hooks)

    def finish(self, inj: FaultInjector, w: Window, hooks: Hooks) -> None:
        """At the end of the run, if it is still in force."""


# ----------------------------------------------------------------------------- the links


class Impairment(FaultKind):
    """Loss or delay on the links of ``robots:`` (default all), made where ``layer:`` says."""

    takes_robots = True
    on_channel_how: ClassVar[str]  # how["channel"] when the channel model makes it

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        raise NotImplementedError

    def add(self, f: Fault, imp: Impairments) -> None:
        raise NotImplementedError

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        kw = self.parse_value(entry, where)
        kw["robots"] = robot_list(entry.get("robots"), f"{where}.robots", n)
        if "layer" in entry:
            kw["layer"] = layer(entry["layer"], f"{where}.layer")
        return kw

    def from_text(self, text: str) -> Any:
        return text if text.endswith(("%", "ms", "s")) else float(text)

    def on_channel(self, f: Fault, caps: Caps) -> bool:
        return f.layer in ("channel", "both")

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        if self.on_channel(f, caps):
            self.add(f, imp)

    def kernel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        if f.layer in ("kernel", "both") and caps.get(self.name):
            self.add(f, imp)

    def kernel_missing(self, caps: Caps, backend: str) -> str:
        return f"not available with the {backend} backend"

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        how: dict[str, str] = {}
        if f.layer in ("kernel", "both"):
            how["kernel"] = caps.get(self.name) or self.kernel_missing(caps, backend)
        if self.on_channel(f, caps):
            how["channel"] = self.on_channel_how
        return how


class Loss(Impairment):
    """``loss: P``: the fraction (0..1) of the robots' packets lost. With ``from:`` and
    ``to:`` (robot lists) only the batches from those robots to those, one direction (one
    link: ``from: [0], to: [3]``), in the channel model only: every byte goes through the
    router, so the kernel of a robot cannot tell one link from another."""

    name = "loss"
    extra = ("layer", "from", "to")
    on_channel_how = "transport drops GBP batches (LinkState.impair)"
    on_links_how = "transport drops GBP batches on those links (LinkState.up[].loss)"

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        return {"loss": fraction(entry["loss"], f"{where}.loss")}

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        if "from" not in entry and "to" not in entry:
            return super().parse(entry, where, n)
        for k in ("from", "to"):
            if k not in entry:
                other = "to" if k == "from" else "from"
                raise FaultError(f"{where}.{k}: missing ({other}: needs it: the links' ends)")
        if "robots" in entry:
            raise FaultError(
                f"{where}.robots: not with from/to (value {entry['robots']!r}; from/to name "
                "the links)"
            )
        if entry.get("layer", "channel") != "channel":
            raise FaultError(
                f"{where}.layer: a loss on some links is made in the channel model only, "
                f"got {entry['layer']!r} (the kernel sees every batch go to the router)"
            )
        kw = self.parse_value(entry, where)
        kw["frm"] = robot_list(entry["from"], f"{where}.from", n)
        kw["to"] = robot_list(entry["to"], f"{where}.to", n)
        kw["layer"] = "channel"
        return kw

    def describe(self, f: Fault) -> dict[str, Any]:
        d: dict[str, Any] = {"loss": f.loss, "layer": f.layer}
        if f.frm:
            d |= {"from": list(f.frm), "to": list(f.to)}
        return d

    def add(self, f: Fault, imp: Impairments) -> None:
        if f.frm:
            imp.lose_links(f.frm, f.to, f.loss)
        else:
            imp.lose(f.robots, f.loss)

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        if f.frm:
            return {"channel": self.on_links_how}
        return super().how(f, caps, backend)


class Burst(FaultKind):
    """``burst: L``: bursty loss (Gilbert-Elliott) on the links ``from:`` robots ``to:``
    robots (default all to all, one direction each), in the channel model: each link is
    good or bad, losing ``loss_good`` (default 0) or ``loss_bad`` (default 1) of its
    batches; bursts last ``L`` iterations on average (>= 1) and take ``bad_share`` (0..1,
    required) of the iterations. The chain starts each step afresh from that share."""

    name = "burst"
    extra = ("from", "to", "bad_share", "loss_bad", "loss_good")

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        length = entry["burst"]
        if isinstance(length, bool) or not isinstance(length, int | float) or not length >= 1:
            raise FaultError(
                f"{where}.burst: a mean burst length of at least 1 iteration, got {length!r}"
            )
        if "bad_share" not in entry:
            raise FaultError(f"{where}.bad_share: missing (the share of iterations in bursts)")
        share = fraction(entry["bad_share"], f"{where}.bad_share")
        to_good = 1.0 / float(length)
        if share >= 1.0 or share * to_good / (1.0 - share) > 1.0:
            raise FaultError(
                f"{where}.bad_share: {share!r} cannot go with bursts of {length!r} iterations "
                "(the chain would have to go bad more often than every iteration)"
            )
        return {
            "burst": float(length),
            "bad_share": share,
            "loss_bad": fraction(entry.get("loss_bad", 1.0), f"{where}.loss_bad"),
            "loss_good": fraction(entry.get("loss_good", 0.0), f"{where}.loss_good"),
            "frm": robot_list(entry.get("from"), f"{where}.from", n),
            "to": robot_list(entry.get("to"), f"{where}.to", n),
            "layer": "channel",
        }

    def from_text(self, text: str) -> Any:
        return float(text)

    def describe(self, f: Fault) -> dict[str, Any]:
        return {
            "burst": f.burst,
            "bad_share": f.bad_share,
            "loss_bad": f.loss_bad,
            "loss_good": f.loss_good,
            "from": list(f.frm),
            "to": list(f.to),
            "mean_loss": (1 - f.bad_share) * f.loss_good + f.bad_share * f.loss_bad,
        }

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        imp.burst(f)

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        return {"channel": "transport drops GBP batches in bursts (LinkState.bursts)"}


class Delay(Impairment):
    """``delay: MS``, ``jitter: MS``: latency added; in the channel model where the kernel
    has no netem."""

    name = "delay"
    extra = ("jitter", "layer")
    on_channel_how = "transport holds GBP batches back (LinkState.impair)"

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        return {
            "delay_ms": millis(entry["delay"], f"{where}.delay"),
            "jitter_ms": millis(entry.get("jitter", 0), f"{where}.jitter"),
        }

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"delay_ms": f.delay_ms, "jitter_ms": f.jitter_ms, "layer": f.layer}

    def add(self, f: Fault, imp: Impairments) -> None:
        imp.hold(f.robots, f.delay_ms, f.jitter_ms)

    def on_channel(self, f: Fault, caps: Caps) -> bool:
        return f.layer == "channel" or (f.layer == "both" and caps.get("delay") is None)

    def kernel_missing(self, caps: Caps, backend: str) -> str:
        if caps.get("loss") == "iptables":
            return "not available: this kernel has no netem"
        return super().kernel_missing(caps, backend)


class Rate(Impairment):
    """``rate: R``: each of the robots' egress capped at ``R`` (bit/s, or ``"500kbit"``,
    ``"2mbit"``), by a token bucket in its kernel (``tc tbf``; netem's ``rate`` where the
    kernel has netem); the kernel layer only: the channel model has no bandwidth. Faults on
    one robot that overlap: the lowest cap holds."""

    name = "rate"
    extra = ("layer",)

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        if entry.get("layer", "kernel") != "kernel":
            raise FaultError(
                f"{where}.layer: a rate is made in the kernel only (tc), got {entry['layer']!r}"
            )
        return {"rate_bps": bitrate(entry["rate"], f"{where}.rate")}

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        return super().parse(entry, where, n) | {"layer": "kernel"}

    def from_text(self, text: str) -> Any:
        return text if text[-1:].isalpha() else float(text)

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"rate_bps": f.rate_bps, "layer": f.layer}

    def add(self, f: Fault, imp: Impairments) -> None:
        imp.cap(f.robots, f.rate_bps)

    def kernel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        if caps.get("rate"):
            self.add(f, imp)


class Partition(FaultKind):
    """``partition: G``: groups of robots that only hear each other; one at a time."""

    name = "partition"
    exclusive = True

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        g = groups(entry["partition"], f"{where}.partition", n)
        return {"groups": g, "robots": tuple(sorted(r for grp in g for r in grp))}

    def from_text(self, text: str) -> Any:
        return str(text)

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"groups": [list(g) for g in f.groups]}

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        imp.groups = f.groups

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        return {"partition": "channel model (LinkState partitions)"}


# ----------------------------------------------------------------------------- processes


class ContainerFault(FaultKind):
    """Acts on its robots' processes or containers through the fault backend; by default it
    takes them down (the coordinator stops waiting for them until they are back)."""

    container = True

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


class Pause(ContainerFault):
    """``pause: R``: freeze robots R; thawed when its ``for`` ends, by an ``unpause``, and at
    the end of the run."""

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
    """``unpause: R``: thaw robots R, ending their open pauses."""

    name = "unpause"
    instantaneous = True

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        inj.close_open("pause", w.fault.robots, t, hooks)
        thaw(inj, w, t, hooks, lift=False)


class Kill(ContainerFault):
    """``kill: R``: kill robots R; restarted when its ``for`` ends (the run waits for them)
    or by a ``restart``."""

    name = "kill"

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        start(inj, w, t, hooks, wait=True, timeout_s=120.0, lift=True)


class Cut(ContainerFault):
    """``cut: R``: the robots R of one site are cut off from the coordinator's site for
    real: the backend takes their site's router off the link between the sites' routers
    (``docker network disconnect`` of the backbone), and gives it back when the fault ends.
    While cut, R are left out of the lockstep (the coordinator cannot reach them) and the
    channel model partitions them from the rest; when it ends the run waits until their
    liveliness is back through the routers (``timeout:``, default 120 s) and sends them the
    sensing they missed. One cut at a time. The run holds at both ends until the routers
    have seen the link go (their session lease) and come back."""

    name = "cut"
    exclusive = True
    extra = ("timeout",)

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        robots = robot_list(entry["cut"], f"{where}.cut", n, allow_all=False)
        return {"robots": robots, "timeout_s": seconds(entry.get("timeout", 120.0), where)}

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"timeout_s": f.timeout_s}

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        """Every group (those of a partition, and the robots it names not) split in two:
        the cut robots and the others."""
        cut, groups = set(f.robots), imp.groups or ()
        rest = tuple(r for r in range(imp.n) if all(r not in g for g in groups))
        halves = ((tuple(r for r in g if r in cut), tuple(r for r in g if r not in cut))
                  for g in (*groups, rest))  # fmt: skip
        imp.groups = tuple(h for pair in halves for h in pair if h)

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        for r in w.fault.robots:
            hooks.suspend(r)
            inj.down.add(r)
        try:
            w.how["cut"] = inj.backend.cut(w.fault.robots)
            hooks.event("cut_made", step=t, id=w.fault.label, how=w.how["cut"])
        except Exception as e:  # noqa: BLE001 - a fault that cannot be applied is logged
            inj.error(w, t, hooks, None, f"step {t}: cut robots {list(w.fault.robots)}: {e}")
            inj.applied(w, t, hooks)
            return
        # the run goes on once the routers have seen the link go (their lease), so that
        # "back" at the heal means back through the new link
        gone = {r: hooks.wait_gone(r, w.fault.timeout_s) for r in w.fault.robots}
        inj.applied(w, t, hooks, gone=gone)

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        self.heal(inj, w, t, hooks)
        back = {r: hooks.wait_alive(r, w.fault.timeout_s) for r in w.fault.robots}
        for r in w.fault.robots:
            inj.down.discard(r)
            hooks.resume(r)
        inj.lifted(w, t, hooks, rejoined=back)
        for r, ok in back.items():
            if not ok:
                msg = f"step {t}: robot {r} not back within {w.fault.timeout_s:g} s of the heal"
                inj.error(w, t, hooks, r, msg)

    def heal(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        began = time.time()  # the link may carry bytes before the call returns
        try:
            w.how["heal"] = inj.backend.heal(w.fault.robots)
            hooks.event("cut_healed", step=t, id=w.fault.label, how=w.how["heal"], began=began)
        except Exception as e:  # noqa: BLE001
            inj.error(w, t, hooks, None, f"step {t}: heal robots {list(w.fault.robots)}: {e}")

    def finish(self, inj: FaultInjector, w: Window, hooks: Hooks) -> None:
        with contextlib.suppress(Exception):
            inj.backend.heal(w.fault.robots)


class Restart(ContainerFault):
    """``restart: R``: (re)start robots R, ending their open kills; ``wait:`` holds the run
    until they are back (``timeout:`` seconds)."""

    name = "restart"
    extra = ("wait", "timeout")
    instantaneous = True

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        robots = robot_list(entry["restart"], f"{where}.restart", n)
        w = entry.get("wait", True)
        if not isinstance(w, bool):
            raise FaultError(f"{where}.wait: must be true or false, got {w!r}")
        timeout_s = seconds(entry.get("timeout", 120.0), where)
        return {"robots": robots, "wait": w, "timeout_s": timeout_s}

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"wait": f.wait}

    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        inj.close_open("kill", w.fault.robots, t, hooks)
        start(inj, w, t, hooks, wait=w.fault.wait, timeout_s=w.fault.timeout_s, lift=False)


KINDS: dict[str, FaultKind] = {
    k.name: k
    for k in (
        Loss(),
        Burst(),
        Delay(),
        Rate(),
        Partition(),
        Cut(),
        Pause(),
        Unpause(),
        Kill(),
        Restart(),
    )
}
ACTIONS = tuple(KINDS)  # the action keys of a schedule entry
CONTAINER_ACTIONS = tuple(name for name, k in KINDS.items() if k.container)
