"""Fault schedules: what goes wrong, when, and who makes it happen.

A schedule is YAML (``--faults FILE`` / ``SWARM_FAULTS``), a list of faults, each at a step
and, for those that last, for a number of steps, e.g. ``{at: 8, kill: 3}``; its format, the
fields of each kind and the layers that make them: ``docs/design/faults.md``.

- :mod:`~.schedule`: YAML to validated :class:`Fault` records (:mod:`~.fault`); every problem
  is a :class:`FaultError` naming the entry, the field and the value;
- :mod:`~.kinds`: the registry of fault kinds (:mod:`~.network`: loss, delay, partition;
  :mod:`~.container`: pause, unpause, kill, restart), each a :class:`~.base.FaultKind`;
- :mod:`~.injector`: :class:`FaultInjector` applies the schedule at step boundaries;
- :mod:`~.backends`: who acts on processes (:class:`ProcessBackend`) or nothing
  (:class:`NoBackend`); containers: :mod:`coordinator.deploy.dockerfaults`.
"""

from __future__ import annotations

from coordinator.runtime.faults.backends import FaultBackend, NoBackend, ProcessBackend
from coordinator.runtime.faults.base import FaultKind
from coordinator.runtime.faults.errors import FaultError
from coordinator.runtime.faults.fault import Fault
from coordinator.runtime.faults.injector import FaultInjector, Hooks, Window
from coordinator.runtime.faults.kinds import ACTIONS, COMMON, CONTAINER_ACTIONS, EXTRA, KINDS
from coordinator.runtime.faults.schedule import (
    check_schedule,
    load_schedule,
    parse_fault,
    parse_schedule,
)
from coordinator.runtime.faults.values import LAYERS

__all__ = [
    "ACTIONS",
    "COMMON",
    "CONTAINER_ACTIONS",
    "EXTRA",
    "KINDS",
    "LAYERS",
    "Fault",
    "FaultBackend",
    "FaultError",
    "FaultInjector",
    "FaultKind",
    "Hooks",
    "NoBackend",
    "ProcessBackend",
    "Window",
    "check_schedule",
    "load_schedule",
    "parse_fault",
    "parse_schedule",
]
