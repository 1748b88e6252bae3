"""What a fault kind is: :class:`FaultKind`, the interface every kind implements.

A kind declares the key of its schedule entries (``name``) and the fields it takes besides
``at``/``for``/``note``; it parses its value into :class:`Fault` fields, describes a fault
of its kind for the log and ``results.json``, adds to the channel model's and the kernel's
impairments of a step, and acts on processes/containers when a fault starts and ends.
The defaults are those of a fault that only changes the links.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from coordinator.runtime.faults.values import robot_list

if TYPE_CHECKING:
    from coordinator.runtime.faults.fault import Fault
    from coordinator.runtime.faults.impairments import Impairments
    from coordinator.runtime.faults.injector import FaultInjector, Hooks, Window

Caps = dict[str, str | None]


class FaultKind:
    """One kind of fault (a singleton in :data:`coordinator.runtime.faults.kinds.KINDS`)."""

    #: The action key of a schedule entry, e.g. ``kill`` in ``{at: 8, kill: 3}``.
    name: ClassVar[str]
    #: The fields it takes besides at/for/note (and robots, with ``takes_robots``).
    extra: ClassVar[tuple[str, ...]] = ()
    #: ``robots:`` selects the robots it acts on (else its value names them).
    takes_robots: ClassVar[bool] = False
    #: Acts on processes or containers: needs a fault backend.
    container: ClassVar[bool] = False
    #: Happens at one step: ``for:`` is an error.
    instantaneous: ClassVar[bool] = False
    #: One at a time: two of its faults must not overlap.
    exclusive: ClassVar[bool] = False

    # ------------------------------------------------------------------ the schedule
    def parse(self, entry: dict[str, Any], where: str, n: int) -> dict[str, Any]:
        """The :class:`Fault` fields of an entry's value and extra fields (default: the
        value names robots)."""
        return {"robots": robot_list(entry[self.name], f"{where}.{self.name}", n)}

    def from_text(self, text: str) -> Any:
        """The entry's value from ``swarm fault KIND VALUE`` (default: ids or ``all``)."""
        return "all" if text == "all" else [int(x) for x in text.split(",") if x.strip()]

    def describe(self, f: Fault) -> dict[str, Any]:
        """The fields of a fault of this kind in the log and ``results.json``."""
        return {}

    # ------------------------------------------------------------------ the links
    def channel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        """Add what an active fault does to the channel model's links."""

    def kernel(self, f: Fault, imp: Impairments, caps: Caps) -> None:
        """Add what an active fault does in the robots' kernels (netem/iptables)."""

    def how(self, f: Fault, caps: Caps, backend: str) -> dict[str, str]:
        """How a fault of this kind is made, by layer (``results.json`` ``how``)."""
        return {}

    # ------------------------------------------------------------------ step boundaries
    def apply(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        """At the fault's first step."""
        w.how |= self.how(w.fault, inj.caps, inj.backend.name)
        inj.applied(w, t, hooks)

    def lift(self, inj: FaultInjector, w: Window, t: int, hooks: Hooks) -> None:
        """At the step its ``for`` ends."""
        inj.lifted(w, t, hooks)

    def finish(self, inj: FaultInjector, w: Window, hooks: Hooks) -> None:
        """At the end of the run, if it is still in force."""
