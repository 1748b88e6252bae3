"""What the active faults do to the robots' links at one step, added up."""

from __future__ import annotations


class Impairments:
    """Per robot: the fraction of its packets kept, the delay and jitter added (ms); and the
    partition groups (None: the configured ones). Faults add to it (:meth:`lose`,
    :meth:`hold`), the channel model and the kernel read it (:meth:`loss`, :meth:`by_robot`)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.groups: tuple[tuple[int, ...], ...] | None = None
        self.keep = [1.0] * n
        self.delay = [0.0] * n
        self.jitter = [0.0] * n

    def lose(self, robots: tuple[int, ...], fraction: float) -> None:
        for r in robots:
            self.keep[r] *= 1.0 - fraction

    def hold(self, robots: tuple[int, ...], delay_ms: float, jitter_ms: float) -> None:
        for r in robots:
            self.delay[r] += delay_ms
            self.jitter[r] += jitter_ms

    def loss(self) -> list[float]:
        """The fraction of each robot's packets lost, (N,)."""
        return [0.0 if k == 1.0 else 1.0 - k for k in self.keep]

    def by_robot(self) -> dict[int, tuple[float, float, float]]:
        """{robot: (loss, delay_ms, jitter_ms)} for every robot."""
        loss = self.loss()
        return {r: (loss[r], self.delay[r], self.jitter[r]) for r in range(self.n)}
