"""Fault schedules: what goes wrong, when, and who makes it happen (``docs/design/faults.md``).

:mod:`~.values` (:class:`FaultError`, the fields' values), :mod:`~.kinds` (one class per
kind, the registry), :mod:`~.schedule` (YAML to :class:`Fault`), :mod:`~.injector` (the
schedule at run time), :mod:`~.backends` (who acts on processes).
"""

from __future__ import annotations

from coordinator.runtime.faults.backends import FaultBackend, NoBackend, ProcessBackend
from coordinator.runtime.faults.injector import FaultInjector, Hooks
from coordinator.runtime.faults.kinds import ACTIONS, CONTAINER_ACTIONS, KINDS
from coordinator.runtime.faults.schedule import Fault, load_schedule, parse_schedule
from coordinator.runtime.faults.values import LAYERS, FaultError

__all__ = [
    "ACTIONS",
    "CONTAINER_ACTIONS",
    "KINDS",
    "LAYERS",
    "Fault",
    "FaultBackend",
    "FaultError",
    "FaultInjector",
    "Hooks",
    "NoBackend",
    "ProcessBackend",
    "load_schedule",
    "parse_schedule",
]
