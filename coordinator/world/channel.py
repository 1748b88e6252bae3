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

With a ``path_loss`` model (:class:`PathLoss`) each link of an up pair also loses batches
with a probability that rises with the distance d between the robots' true positions
(log-distance path loss with log-normal shadowing); it is independent of the other losses:
``loss = 1 - (1 - loss) (1 - p(d))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from agent.gbp.keys import uniform
from agent.transport import LOSS_TAG, burst_bad_at, burst_loss, link_loss


@dataclass(frozen=True)
class PathLoss:
    """Log-distance path loss with log-normal shadowing: a batch over distance d is lost
    when the received power falls below the receiver's sensitivity,

        p(d) = Phi((10 n log10(max(d, d0) / d0) - margin) / sigma),

    ``n`` the path-loss exponent (2 in free space, 2.7-5 indoors and among obstacles),
    ``sigma`` the shadowing's standard deviation [dB], ``margin`` the link budget left at
    the reference distance ``d0`` [dB] (transmit power minus sensitivity minus the loss at
    d0). Half the batches are lost at ``d50 = d0 10^(margin / (10 n))``; ``sigma = 0`` is
    a hard range at d50 (lost beyond it, delivered within)."""

    n: float = 3.0
    sigma: float = 4.0
    margin: float = 20.0
    d0: float = 1.0

    FIELDS = ("n", "sigma", "margin", "d0")

    def __post_init__(self) -> None:
        for name, ok in (
            ("n", self.n > 0.0),
            ("sigma", self.sigma >= 0.0),
            ("margin", True),
            ("d0", self.d0 > 0.0),
        ):
            v = getattr(self, name)
            if not (ok and math.isfinite(v)):
                raise ValueError(f"path_loss.{name}: invalid value {v!r}")

    @property
    def d50(self) -> float:
        """The distance at which half the batches are lost [m]."""
        return self.d0 * 10.0 ** (self.margin / (10.0 * self.n))

    def loss(self, d: np.ndarray) -> np.ndarray:
        """p(d) for distances ``d`` [m] (any shape)."""
        d = np.maximum(np.asarray(d, dtype=np.float64), self.d0)
        excess = 10.0 * self.n * np.log10(d / self.d0) - self.margin
        if self.sigma == 0.0:
            return (excess > 0.0).astype(np.float64)
        return ndtr(excess / self.sigma)

    def spec(self) -> str:
        """As the ``--path-loss`` option writes it (``n=3,sigma=4,margin=20,d0=1``)."""
        return ",".join(f"{k}={getattr(self, k):g}" for k in self.FIELDS)

    @classmethod
    def parse(cls, text: str) -> PathLoss:
        """``n=3,sigma=4,margin=20,d0=1`` (any subset, the rest at their defaults);
        ValueError naming the field and the value."""
        kw: dict[str, float] = {}
        for part in (x.strip() for x in text.split(",")):
            if not part:
                continue
            key, sep, value = part.partition("=")
            key = key.strip()
            if not sep or key not in cls.FIELDS:
                raise ValueError(
                    f"path_loss: {part!r} is not one of {', '.join(f + '=' for f in cls.FIELDS)}"
                )
            try:
                kw[key] = float(value)
            except ValueError:
                raise ValueError(f"path_loss.{key}: invalid value {value.strip()!r}") from None
        return cls(**kw)


@dataclass(frozen=True)
class ChannelConfig:
    comm_range: float | None = None  # metres; None: unlimited
    loss: float = 0.0
    partitions: tuple[tuple[int, ...], ...] = ()
    seed: int = 0
    path_loss: PathLoss | None = None  # None: no loss that rises with distance

    def __post_init__(self) -> None:
        if self.comm_range is not None and self.comm_range < 0:
            raise ValueError(f"comm_range must be >= 0, got {self.comm_range}")
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"comm_loss must be in [0, 1], got {self.loss}")


def distances(positions: np.ndarray) -> np.ndarray:
    """(N, N) distances between true positions (N, 3)."""
    return np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)


def adjacency(
    positions: np.ndarray, comm_range: float | None, partitions: tuple[tuple[int, ...], ...] = ()
) -> np.ndarray:
    """(N, N) bool: links that are up given true positions (N, 3)."""
    n = len(positions)
    up = np.ones((n, n), bool)
    if comm_range is not None:
        up &= distances(positions) <= comm_range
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
    #: (N, N) each link's own loss this step (path loss, and faults on some links), or None
    own: np.ndarray | None = None

    def update(
        self,
        positions: np.ndarray,
        partitions: tuple[tuple[int, ...], ...] | None = None,
        robot_loss: np.ndarray | None = None,
        link_loss: np.ndarray | None = None,
    ) -> None:
        """The link state of a new step; ``partitions`` (a fault) replace the configured
        ones, ``robot_loss`` (N,) are the per-robot loss faults and ``link_loss`` (N, N)
        those of single links, one direction each (default none)."""
        parts = self.cfg.partitions if partitions is None else partitions
        self.up = adjacency(positions, self.cfg.comm_range, parts)
        self.ever_up = self.up.copy() if self.ever_up is None else (self.ever_up | self.up)
        n = len(positions)
        self.robot_loss = np.zeros(n) if robot_loss is None else np.asarray(robot_loss, float)
        self.own = None
        if self.cfg.path_loss is not None:
            self.own = self.cfg.path_loss.loss(distances(positions))
            np.fill_diagonal(self.own, 0.0)
        if link_loss is not None:
            faults = np.asarray(link_loss, dtype=np.float64)
            self.own = faults if self.own is None else 1.0 - (1.0 - self.own) * (1.0 - faults)

    def loss_of(self, snd: np.ndarray, rcv: np.ndarray) -> np.ndarray | float:
        """Drop probability of each link (the configured loss when nothing is impaired and
        there is no path loss)."""
        return combined_loss(self.cfg.loss, self.robot_loss, self.own, snd, rcv)

    def reach_loss(self, s: int, peers: np.ndarray) -> list[float] | None:
        """The own loss of ``s``'s links to ``peers`` (what its ``Reach`` carries), None
        without path loss or faults on single links."""
        if self.own is None:
            return None
        return [float(x) for x in self.own[s, peers]]

    def delivered(self, snd: np.ndarray, rcv: np.ndarray, step: int, it: int) -> np.ndarray:
        return delivered(self.up, self.loss_of(snd, rcv), self.cfg.seed, snd, rcv, step, it)


def combined_loss(
    loss: float, robot_loss: np.ndarray | None, own: np.ndarray | None, snd, rcv
) -> np.ndarray | float:
    """The drop probability of links ``snd -> rcv``: the channel's ``loss``, both robots'
    impairments (``robot_loss``, (N,)) and the links' ``own`` loss ((N, N): path loss and
    faults on single links), independent;
    exactly ``loss`` when there are neither (so the decisions of such a run stay the same)."""
    p = loss
    if robot_loss is not None and np.any(robot_loss > 0):
        p = link_loss(loss, robot_loss[snd], robot_loss[rcv])
    if own is not None:
        p = 1.0 - (1.0 - p) * (1.0 - own[snd, rcv])
    return p


def with_bursts(loss, bursts: list, seed: int, snd: np.ndarray, rcv: int, step: int, it: int):
    """``loss`` of the links ``snd -> rcv`` at iteration ``it`` of ``step`` with the bursty
    losses ``bursts`` (``protocol.Burst``, in ``LinkState``'s order, as the senders'
    transports apply them: :meth:`agent.transport.LinkView.delivered`) on top."""
    for b in bursts:
        if rcv not in b.receivers:
            continue
        on = np.isin(snd, b.senders) & (snd != rcv)
        if on.any():
            loss = np.array(np.broadcast_to(loss, snd.shape), dtype=np.float64)
            bad = burst_bad_at(seed, snd[on], rcv, step, it, b)
            loss[on] = burst_loss(loss[on], bad, b)
    return loss


def delivered(up: np.ndarray, loss, seed: int, snd, rcv, step: int, it: int) -> np.ndarray:
    """Whether batches ``snd -> rcv`` after iteration ``it`` of ``step`` arrive, given the
    link state ``up`` (N, N) of that step and the drop probability ``loss`` (scalar or per
    link). The one place this decision is written down for the coordinator's side."""
    ok = np.array(up[snd, rcv], dtype=bool, copy=True)
    if np.any(np.asarray(loss) > 0.0):
        ok &= uniform(seed, LOSS_TAG, snd, rcv, step, it) >= loss
    return ok
