"""What a run plays: the :class:`Scenario` interface, which the simulated world
(:class:`coordinator.world.simulated.World`) and the MR.CLAM replay
(:class:`coordinator.world.mrclam.MrclamScenario`) both implement.

A scenario knows the truth and hands out what robots sense, step by step, in the protocol's
own vocabulary (:class:`protocol.Prior` when a robot starts, one :class:`protocol.Sense` per
robot and step), so the in-process runner, the coordinator process and the baselines feed
robots the very messages an agent receives.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

import protocol as P


class Estimates(NamedTuple):
    """Every robot's trajectory and extrinsics: ``T_WB`` (N, T+1, k, k), ``T_BS`` (N, k, k),
    ``t_BM`` (N, d)."""

    T_WB: np.ndarray
    T_BS: np.ndarray
    t_BM: np.ndarray  # noqa: N815 - the paper's name


class Scenario(Protocol):
    """A world (simulated or replayed) that robots sense."""

    priors: list[P.Prior]  # what robot i knows when it starts
    window: int | None  # the robots' sliding window (None: none)
    window_prior: str  # what a timestep leaving the window leaves (agent.window)

    @property
    def n(self) -> int:
        """Robots."""
        ...

    @property
    def steps(self) -> int:
        """Steps after step 0."""
        ...

    @property
    def seed(self) -> int: ...

    def advance(self) -> list[P.Sense]:
        """Move to the next step; every robot's sensing there, in robot order."""
        ...

    def positions(self) -> np.ndarray:
        """True base positions (N, d) at the current step (the channel's range gate)."""
        ...

    def truth(self) -> Estimates:
        """Ground truth of the steps so far."""
        ...


def dead_reckoning(priors: list[P.Prior], sensing: list[list[P.Sense]]) -> Estimates:
    """The robots' initial guesses: the noisy odometry integrated from the noisy start, and
    the factory calibration (what GBP starts from and the Initial column reports)."""
    T = np.stack([p.start_pose for p in priors])
    out = [T]
    for step in sensing:
        T = T @ np.stack([s.odometry.T for s in step])
        out.append(T)
    return Estimates(
        np.stack(out, 1),
        np.stack([p.sensor_calib for p in priors]),
        np.stack([p.marker_calib for p in priors]),
    )
