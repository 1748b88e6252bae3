"""The registry of fault kinds, and the names and fields derived from it.

Adding a kind: one :class:`~coordinator.runtime.faults.base.FaultKind` subclass and its
entry in :data:`KINDS` (the order is that of the schedule's error messages).
"""

from __future__ import annotations

from coordinator.runtime.faults.base import FaultKind
from coordinator.runtime.faults.container import Kill, Pause, Restart, Unpause
from coordinator.runtime.faults.network import Delay, Loss, Partition

KINDS: dict[str, FaultKind] = {
    k.name: k for k in (Loss(), Delay(), Partition(), Pause(), Unpause(), Kill(), Restart())
}

#: The action keys of a schedule entry.
ACTIONS = tuple(KINDS)
#: The fields every entry may have (``robots`` only where the kind takes it).
COMMON = ("at", "for", "robots", "note")
#: Each kind's own fields.
EXTRA = {name: k.extra for name, k in KINDS.items()}
#: The kinds that act on processes or containers (need a fault backend).
CONTAINER_ACTIONS = tuple(name for name, k in KINDS.items() if k.container)
#: Every field some entry may have.
FIELDS = frozenset(COMMON).union(*EXTRA.values())
