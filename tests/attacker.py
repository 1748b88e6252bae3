"""A live attacker of a running swarm, for tests: a Zenoh session of its own that captures
the robots' real GBP batches and puts forged copies on the same keys.

It speaks the wire format (``protocol.encode_gbp_batch``), so every batch it sends is
well-formed and passes the codec; what it changes is the content (the receivers' checks
must refuse it: docs/design/security.md). ``config`` is the session's Zenoh config (default:
an unauthenticated client of ``endpoint``); give one with credentials to attack a swarm that
requires them.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

import protocol as P
from agent.session import zenoh_config


@dataclass(frozen=True)
class Captured:
    """One batch seen on the wire: its key, bytes and decoded message."""

    key: str
    data: bytes
    msg: P.GbpBatch

    @property
    def at(self) -> tuple[int, int]:
        return self.msg.step, self.msg.iteration


def router_endpoint(procs: list[Any]) -> str:
    """The endpoint the launcher gave its agents (``--connect`` of the first one)."""
    args = list(procs[0].args)
    return args[args.index("--connect") + 1]


class Attacker:
    """Captures every batch on ``listen`` (default ``swarm/<run>/robot/*/gbp/*``: all of
    them, which only a run without access rules lets it hear) and puts bytes on any key."""

    def __init__(
        self,
        endpoint: str,
        run: str,
        config: zenoh.Config | None = None,
        listen: str | None = None,
    ) -> None:
        self.run = run
        self.session = zenoh.open(config or zenoh_config("client", (endpoint,), ()))
        self.captured: list[Captured] = []
        self.sent: list[tuple[str, str]] = []  # (what, key) of every forged batch put
        self._cv = threading.Condition()
        self._sub = self.session.declare_subscriber(
            listen or f"swarm/{run}/robot/*/gbp/*",
            zenoh.handlers.Callback(self._on, indirect=False),
        )

    def _on(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        try:
            msg = P.decode(data)
        except P.ProtocolError:
            return
        if isinstance(msg, P.GbpBatch):
            with self._cv:
                self.captured.append(Captured(str(sample.key_expr), data, msg))
                self._cv.notify_all()

    def wait_for(self, pred: Callable[[Captured], bool], timeout: float = 30.0) -> Captured:
        """The first captured batch ``pred`` accepts (waiting up to ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                hit = next((c for c in self.captured if pred(c)), None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("no such batch captured")
                self._cv.wait(left)

    def put(self, what: str, key: str, data: bytes) -> None:
        self.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent.append((what, key))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


# ----------------------------------------------------------------------------- forgeries


def _encode(msg: P.GbpBatch, blocks: list[Any], **head: int) -> bytes:
    h = {"sender": msg.sender, "receiver": msg.receiver, "step": msg.step}
    h |= {"iteration": msg.iteration} | head
    return P.encode_gbp_batch(h["sender"], h["receiver"], h["step"], h["iteration"], blocks)


class Blk:
    """A block's fields, what ``protocol.encode_gbp_batch`` takes (for tests)."""

    def __init__(self, edge, direction, point, eta, lam) -> None:  # noqa: ANN001
        self.edge, self.direction, self.point, self.eta, self.lam = (
            edge,
            direction,
            point,
            eta,
            lam,
        )

    @property
    def n(self) -> int:
        return len(self.edge)


def _copy(b: Any, **cols: np.ndarray) -> Blk:
    c = {k: np.array(getattr(b, k)) for k in ("edge", "direction", "point", "eta", "lam")}
    return Blk(**(c | cols))


def not_psd(c: Captured, **head: int) -> bytes:
    """The batch with its first Lambda negated: a belief of negative certainty (``head``:
    header fields to change, e.g. ``sender``, ``receiver``)."""
    blocks = [_copy(b) for b in c.msg.blocks]
    lam = blocks[0].lam
    lam[0] = -lam[0] - np.eye(lam.shape[1])
    return _encode(c.msg, blocks, **head)


def bad_rotation(c: Captured, **head: int) -> bytes:
    """The batch with its first block's messages at SE(3) points whose rotation is off
    orthonormal by 1e-3 (the robots share markers in R^n: no real batch has a rotation)."""
    b = c.msg.blocks[0]
    n = b.n
    point = np.tile(np.eye(4), (n, 1, 1))
    point[:, 0, 0] += 1e-3
    forged = _copy(b, point=point, eta=np.zeros((n, 6)), lam=np.tile(np.eye(6), (n, 1, 1)))
    return _encode(c.msg, [forged, *(_copy(x) for x in c.msg.blocks[1:])], **head)


def readdressed(c: Captured, sender: int, step: int, iteration: int, **head: int) -> bytes:
    """The messages of ``c`` (another robot's batch to the same receiver, or with
    ``receiver`` to another one) as if ``sender`` had sent them at (``step``,
    ``iteration``): edges of another robot pair."""
    blocks = [_copy(b) for b in c.msg.blocks]
    return _encode(c.msg, blocks, sender=sender, step=step, iteration=iteration, **head)
