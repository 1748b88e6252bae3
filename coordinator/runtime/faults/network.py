"""The faults on the links: ``loss`` and ``delay`` (in the kernel, the channel model or
both) and ``partition`` (the channel model)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from coordinator.runtime.faults.base import Caps, FaultKind
from coordinator.runtime.faults.values import groups, layer, millis, percent, robot_list

if TYPE_CHECKING:
    from coordinator.runtime.faults.fault import Fault
    from coordinator.runtime.faults.impairments import Impairments


class Impairment(FaultKind):
    """Loss or delay on the links of ``robots:`` (default all); ``layer:`` says where it is
    made: ``kernel`` (netem/iptables in the robots' containers), ``channel`` (the transport,
    deterministically) or ``both``."""

    takes_robots = True
    #: ``how["channel"]`` when the channel model makes it.
    on_channel_how: ClassVar[str]

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        raise NotImplementedError

    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        kw = self.parse_value(entry, where)
        kw["robots"] = robot_list(entry.get("robots"), f"{where}.robots", n)
        if "layer" in entry:
            kw["layer"] = layer(entry["layer"], f"{where}.layer")
        return kw

    def from_text(self, text: str) -> Any:
        return text if text.endswith(("%", "ms", "s")) else float(text)

    def add(self, f: Fault, imp: Impairments) -> None:
        raise NotImplementedError

    def on_channel(self, f: Fault, caps: Caps) -> bool:
        return f.layer in ("channel", "both")

    def on_kernel(self, f: Fault, caps: Caps) -> bool:
        return f.layer in ("kernel", "both") and bool(caps.get(self.name))

    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        if self.on_channel(f, caps):
            self.add(f, imp)

    def kernel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        if self.on_kernel(f, caps):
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
    """``loss: P``: percent (0-100) of the robots' packets lost."""

    name = "loss"
    extra = ("layer",)
    on_channel_how = "transport drops GBP batches (LinkState.impair)"

    def parse_value(self, entry: dict[str, Any], where: str) -> dict[str, Any]:
        return {"loss": percent(entry["loss"], f"{where}.loss")}

    def describe(self, f: Fault) -> dict[str, Any]:
        return {"loss_percent": 100.0 * f.loss, "layer": f.layer}

    def add(self, f: Fault, imp: Impairments) -> None:
        imp.lose(f.robots, f.loss)


class Delay(Impairment):
    """``delay: MS``: latency added to the robots' packets, ``jitter: MS`` (uniform +-).
    Without netem in the kernel, ``layer: both`` makes it in the channel model."""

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


class Partition(FaultKind):
    """``partition: G``: groups of robots that only hear each other (``[[0, 1], [2, 3]]``
    or ``"0,1|2,3"``); robots not named form one more group. One at a time."""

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
