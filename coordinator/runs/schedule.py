"""One schedule for every way of running the robots (model: gbpplanner's
``Simulator::timestep()``).

:class:`Schedule` yields a run's events in their one order. The in-process runner
(:mod:`coordinator.runs.inproc`) drives a shared graph and an in-memory channel with them;
the coordinator process (:mod:`coordinator.runtime.coordinator`) drives agent processes over
Zenoh with the same events, so what they compute is the same by construction. Per step
``t`` of an incremental run (``K`` iterations per step, window ``W``)::

    Sense(t)                   the world moves; every robot adds the step's measurements
    Slide(t, t - W)            (t >= W) timestep t - W leaves every robot's window
    Deliver(t - 1, K - 1)      (t > 1) the batches sent after the previous step's last
                               iteration arrive: after this step's sensing, as in an agent
    Links(t)                   the channel's link state of step t
    Iterate(t, k), Deliver(t, k)     for k < K - 1
    Iterate(t, K - 1)
    StepDone(t)                report: metrics of the step

and, after the last step, ``Deliver(T, K - 1)``. The whole-graph schedule (``batch``, the
paper's Fig. 4) senses every step first (``Sense(t), Links(t)`` for each t), then iterates
``batch_iters`` times under the step key ``T``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class Sense:
    """The world moves to step ``step``; every robot adds what it senses there."""

    step: int


@dataclass(frozen=True)
class Slide:
    """Timestep ``leaving`` leaves every robot's window (after step ``step``'s sensing)."""

    step: int
    leaving: int


@dataclass(frozen=True)
class Links:
    """The channel's link state of step ``step`` (range, partitions, faults)."""

    step: int


@dataclass(frozen=True)
class Iterate:
    """Every robot runs GBP iteration ``iteration`` of step ``step`` and sends its batches."""

    step: int
    iteration: int


@dataclass(frozen=True)
class Deliver:
    """The batches sent after iteration ``iteration`` of step ``step`` arrive."""

    step: int
    iteration: int


@dataclass(frozen=True)
class StepDone:
    """Step ``step``'s iterations are over: report its metrics."""

    step: int


Event = Sense | Slide | Links | Iterate | Deliver | StepDone


@dataclass(frozen=True)
class Schedule:
    steps: int
    iters: int  # GBP iterations per step
    window: int | None = None
    batch: bool = False  # the whole graph first, then ``batch_iters`` iterations
    batch_iters: int | None = None

    def __post_init__(self) -> None:
        if self.steps < 0 or self.iters < 1:
            raise ValueError(f"steps must be >= 0 and iters >= 1, got {self.steps}, {self.iters}")
        if self.batch_iters is not None and self.batch_iters < 0:
            raise ValueError(f"batch_iters must be >= 0, got {self.batch_iters}")

    @property
    def total_iterations(self) -> int:
        if self.batch:
            return self.steps * self.iters if self.batch_iters is None else self.batch_iters
        return self.steps * self.iters

    def events(self) -> Iterator[Event]:
        return self._batch() if self.batch else self._incremental()

    def _incremental(self) -> Iterator[Event]:
        T, K, W = self.steps, self.iters, self.window
        for t in range(1, T + 1):
            yield Sense(t)
            if W is not None and t >= W:
                yield Slide(t, t - W)
            if t > 1:
                yield Deliver(t - 1, K - 1)
            yield Links(t)
            for k in range(K):
                yield Iterate(t, k)
                if k < K - 1:
                    yield Deliver(t, k)
            yield StepDone(t)
        if T > 0:
            yield Deliver(T, K - 1)

    def _batch(self) -> Iterator[Event]:
        T, K = self.steps, self.total_iterations
        for t in range(1, T + 1):
            yield Sense(t)
            yield Links(t)
        if T == 0:
            yield Links(0)
        for k in range(K):
            yield Iterate(T, k)
            if k < K - 1:
                yield Deliver(T, k)
        yield StepDone(T)
        if K > 0:
            yield Deliver(T, K - 1)
