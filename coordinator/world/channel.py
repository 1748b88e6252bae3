"""The radio channel model: which robot hears which, and which batches are lost.

Decided by the coordinator, enforced below the estimator (in the in-process delivery, or
in an agent's transport). A batch from ``sender`` to ``receiver`` after iteration ``k`` of
step ``t`` is delivered iff the link is up and

    uniform(seed, LOSS_TAG, sender, receiver, t, k) >= loss

so both backends make the same decisions. Faults of a schedule (:mod:`coordinator.runtime.faults`)
come on top by step: partitions replace the configured ones, and per-robot impairments
raise the loss of every link of that robot (:func:`agent.transport.link_loss`).

A link is up iff both robots are in one partition group (robots not named in any group
form a group of their own) and, when a ``comm_range`` is set, their true positions at step
``t`` are within it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.gbp.keys import uniform
from agent.transport import LOSS_TAG, link_loss


@dataclass(frozen=True)
class ChannelConfig:
    comm_range: float | None = None  # metres; None: unlimited
    loss: float = 0.0
    partitions: tuple[tuple[int, ...], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if self.comm_range is not None and self.comm_range < 0:
            raise ValueError(f"comm_range must be >= 0, got {self.comm_range}")
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"comm_loss must be in [0, 1], got {self.loss}")


def adjacency(
    positions: np.ndarray, comm_range: float | None, partitions: tuple[tuple[int, ...], ...] = ()
) -> np.ndarray:
    """(N, N) bool: links that are up given true positions (N, 3)."""
    n = len(positions)
    up = np.ones((n, n), bool)
    if comm_range is not None:
        d = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
        up &= d <= comm_range
    if partitions:
        group = np.full(n, -1)
        for g, members in enumerate(partitions):
            group[[m for m in members if m < n]] = g
        up &= group[:, None] == group[None, :]
    np.fill_diagonal(up, True)
    return up


@dataclass
class Channel:
    """Link state for the current step plus the loss decisions."""

    cfg: ChannelConfig
    up: np.ndarray = field(default_factory=lambda: np.ones((0, 0), bool))
    ever_up: np.ndarray | None = None
    robot_loss: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) impairments

    def update(
        self,
        positions: np.ndarray,
        partitions: tuple[tuple[int, ...], ...] | None = None,
        robot_loss: np.ndarray | None = None,
    ) -> None:
        """The link state of a new step; ``partitions`` (a fault) replace the configured
        ones, ``robot_loss`` (N,) are the per-robot loss faults (default none)."""
        parts = self.cfg.partitions if partitions is None else partitions
        self.up = adjacency(positions, self.cfg.comm_range, parts)
        self.ever_up = self.up.copy() if self.ever_up is None else (self.ever_up | self.up)
        n = len(positions)
        self.robot_loss = np.zeros(n) if robot_loss is None else np.asarray(robot_loss, float)

    def loss_of(self, snd: np.ndarray, rcv: np.ndarray) -> np.ndarray | float:
        """Drop probability of each link (the configured loss when nothing is impaired)."""
        if not self.robot_loss.any():
            return self.cfg.loss
        return link_loss(self.cfg.loss, self.robot_loss[snd], self.robot_loss[rcv])

    def delivered(self, snd: np.ndarray, rcv: np.ndarray, step: int, it: int) -> np.ndarray:
        return delivered(self.up, self.loss_of(snd, rcv), self.cfg.seed, snd, rcv, step, it)


def delivered(up: np.ndarray, loss, seed: int, snd, rcv, step: int, it: int) -> np.ndarray:
    """Whether batches ``snd -> rcv`` after iteration ``it`` of ``step`` arrive, given the
    link state ``up`` (N, N) of that step and the drop probability ``loss`` (scalar or per
    link). The one place this decision is written down for the coordinator's side."""
    ok = np.array(up[snd, rcv], dtype=bool, copy=True)
    if np.any(np.asarray(loss) > 0.0):
        ok &= uniform(seed, LOSS_TAG, snd, rcv, step, it) >= loss
    return ok
