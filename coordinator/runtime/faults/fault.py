"""One validated fault: :class:`Fault`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from coordinator.runtime.faults.base import FaultKind
from coordinator.runtime.faults.kinds import KINDS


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

    @property
    def action(self) -> FaultKind:
        """What this fault's kind is and does (:data:`~coordinator.runtime.faults.kinds.KINDS`)."""
        return KINDS[self.kind]

    def active(self, t: int) -> bool:
        return self.start <= t and (self.end is None or t < self.end)

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.label, "fault": self.kind, "robots": list(self.robots)}
        d |= self.action.describe(self)
        if self.note:
            d["note"] = self.note
        return d
