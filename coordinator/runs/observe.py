"""What a run shows to whoever watches it: :class:`Observer` and the views it is handed.

The in-process runner (:func:`coordinator.runs.inproc.run_schedule`) and the coordinator
process (:class:`coordinator.runtime.coordinator.Coordinator`) call the same methods at the
same events of the schedule, so an output (trajectory files, a recording, a live view)
is written once for every way of running. Every method has a no-op default; an observer
overrides what it needs. :class:`Observers` fans one call out to several.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

import protocol as P
from coordinator.world.scenario import Estimates


@dataclass
class StepView:
    """The run after step ``step``'s iterations.

    ``estimates`` of the robots that have reported every step so far (``robots``: their
    ids), ``truth`` of the same robots, ``sensing`` the step's measurements (robot order,
    every robot), ``up`` the channel's link state of the step (N, N), ``metrics`` the
    results schema's ``M``. ``info`` (where known) the information matrix of each robot's
    current pose in its tangent space, (len(robots), d, d). ``loss`` (where known) the
    channel's drop probability of the step's batches, faults included: one for every link,
    or (N, N) per link (None: the config's ``comm_loss``); ``bursts`` the step's bursty
    losses on top (``protocol.Burst``, the link state's).
    """

    step: int
    robots: list[int]
    estimates: Estimates
    truth: Estimates
    sensing: list[P.Sense]
    up: np.ndarray
    metrics: dict[str, Any]
    info: np.ndarray | None = None
    loss: float | np.ndarray | None = None
    bursts: list[P.Burst] = field(default_factory=list)


@dataclass
class IterationView:
    """One iteration: keys ``(step, iteration)``, the summed energy and largest regulariser
    of the robots that reported it."""

    step: int
    iteration: int
    energy: float
    max_lambda: float


class Observer:
    """Watches a run; every method is optional (the defaults do nothing)."""

    def start(self, config: dict[str, Any], n: int) -> None:
        """Before the first step: the run's config and its number of robots."""

    def agent_settings(self) -> dict[str, Any]:
        """Settings the coordinator adds to every agent's JoinReply (after :meth:`start`),
        e.g. a live view's ``{"view": ...}`` (:mod:`agent.view`)."""
        return {}

    def iteration(self, view: IterationView) -> None:
        """After every iteration."""

    def step(self, view: StepView) -> None:
        """After every step's last iteration."""

    def event(self, step: int, kind: str, fields: dict[str, Any]) -> None:
        """A fault applied or lifted, a robot lost or back (the coordinator's log events)."""

    def close(self, result: Any, truth: Estimates | None) -> None:
        """At the end: the :class:`~coordinator.runs.result.RunResult` and the ground truth of
        every robot (None where the scenario has none)."""


@dataclass
class Observers(Observer):
    """Several observers as one, called in order."""

    members: list[Observer] = field(default_factory=list)

    def start(self, config: dict[str, Any], n: int) -> None:
        for o in self.members:
            o.start(config, n)

    def agent_settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for o in self.members:
            out |= o.agent_settings()
        return out

    def iteration(self, view: IterationView) -> None:
        for o in self.members:
            o.iteration(view)

    def step(self, view: StepView) -> None:
        for o in self.members:
            o.step(view)

    def event(self, step: int, kind: str, fields: dict[str, Any]) -> None:
        for o in self.members:
            o.event(step, kind, fields)

    def close(self, result: Any, truth: Estimates | None) -> None:
        for o in self.members:
            o.close(result, truth)
