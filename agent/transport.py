"""The robot's transport: GBP batches on Zenoh, with the channel model enforced here.

Below the estimator and above Zenoh. Outgoing: one :class:`protocol.GbpBatch` per
neighbour per iteration (possibly empty, so the receiver knows the sender is done),
published with ``CongestionControl.BLOCK`` so that every loss is one the channel model
chose; a batch the model drops is never put on the wire. Incoming: batches are buffered
by (step, iteration) and released in order, so that a fast peer's next batch never leaks
into the current iteration. They are kept as their wire bytes, checked on arrival by
:func:`protocol.gbpwire.scan` (the full pydantic check only for a sender's first batch and
whatever the scan is not sure of) and stacked on release by :func:`protocol.gbpwire.gather`.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

import protocol as P
from agent.exchange import Block
from agent.gbp.keys import uniform
from protocol import gbpwire

LOSS_TAG = 0x10551  # the channel model's tag (coordinator.world.channel uses the same)
DELAY_TAG = 0xDE1A7  # per-batch jitter draws


def _uniform(*parts: int) -> float:
    return float(uniform(*parts))


def link_loss(loss: float, loss_s, loss_r):
    """Drop probability of a batch from s to r: the channel's ``loss`` and both robots'
    impairments, independent. Exactly ``loss`` when neither robot is impaired (so the
    decisions of an unimpaired run do not change). Works on arrays."""
    ls, lr = np.asarray(loss_s, dtype=np.float64), np.asarray(loss_r, dtype=np.float64)
    p = 1.0 - (1.0 - loss) * (1.0 - ls) * (1.0 - lr)
    return np.where((ls == 0.0) & (lr == 0.0), loss, p)


def link_delay_s(
    seed: int, impair: dict[int, tuple[float, float, float]], snd: int, rcv: int, step: int, it: int
) -> float:
    """Seconds a batch from ``snd`` to ``rcv`` is held back: each impaired end adds its
    ``delay_ms`` plus a jitter uniform in [-jitter_ms, jitter_ms] (drawn from the seed and
    the batch's identity), clipped at zero."""
    total = 0.0
    for end, tag in ((snd, 0), (rcv, 1)):
        imp = impair.get(end)
        if imp is None:
            continue
        _, delay_ms, jitter_ms = imp
        d = delay_ms
        if jitter_ms > 0.0:
            d += jitter_ms * (2.0 * _uniform(seed, DELAY_TAG, tag, snd, rcv, step, it) - 1.0)
        total += max(0.0, d)
    return total / 1e3


@dataclass
class LinkView:
    """What this robot's transport knows of the channel for the current step."""

    up: set[int] = field(default_factory=set)  # peers this robot can reach
    unlimited: bool = True
    loss: float = 0.0
    seed: int = 0
    impair: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # loss, ms, ms

    @classmethod
    def from_msg(cls, msg: P.LinkState, me: int | None) -> LinkView:
        reach = msg.reachable(me) if me is not None else None
        return cls(
            up=reach or set(),
            unlimited=reach is None,
            loss=msg.loss,
            seed=msg.seed,
            impair={i.robot: (i.loss, i.delay_ms, i.jitter_ms) for i in msg.impair},
        )

    def delivered(self, me: int, peer: int, step: int, it: int) -> bool:
        if not self.unlimited and peer not in self.up:
            return False
        p = self.loss
        if self.impair:
            p = float(
                link_loss(
                    self.loss, self.impair.get(me, (0.0,))[0], self.impair.get(peer, (0.0,))[0]
                )
            )
        return p <= 0.0 or _uniform(self.seed, LOSS_TAG, me, peer, step, it) >= p

    def delay_s(self, me: int, peer: int, step: int, it: int) -> float:
        """How long the batch to ``peer`` is held back (0 without delay faults)."""
        if not self.impair:
            return 0.0
        return link_delay_s(self.seed, self.impair, me, peer, step, it)


@dataclass
class PeerCounts:
    """This robot's traffic with one peer: GBP messages and wire bytes each way, and the
    batches the channel dropped."""

    sent_msgs: int = 0
    sent_bytes: int = 0
    recv_msgs: int = 0
    recv_bytes: int = 0
    dropped_batches: int = 0


class Inbox:
    """Received batches by (step, iteration), released in order.

    A batch is stored as wire bytes :func:`protocol.gbpwire.scan` accepts, the latest per
    (step, iteration, sender). :meth:`take` is the fast path, for batches on a key that
    :meth:`add` was given (one per sender, after the full check); :meth:`add` takes a
    batch :func:`protocol.decode` accepted."""

    #: Most keys remembered for the fast path (one per sender).
    MAX_KEYS = 4096

    def __init__(self) -> None:
        self._by_iter: dict[tuple[int, int], dict[int, bytes]] = defaultdict(dict)
        self._keys: dict[str, tuple[int, int]] = {}  # key -> its (sender, receiver)

    def take(self, key: str, data: bytes) -> tuple[int, int] | None:
        """Store ``data`` if it came on a key :meth:`add` was given and is a valid batch
        (:func:`protocol.gbpwire.scan`) of that key's sender and receiver: returns (sender,
        messages). None: not stored (the caller decodes it with :func:`protocol.decode`
        and ``check_key``, and hands a valid batch to :meth:`add`)."""
        ids = self._keys.get(key)
        if ids is None or type(data) is not bytes:
            return None
        h = gbpwire.scan(data)
        if h is None or h.sender != ids[0] or h.receiver != ids[1]:
            return None
        self._by_iter[(h.step, h.iteration)][h.sender] = data
        return h.sender, h.messages

    def add(self, batch: P.GbpBatch, data: bytes | None = None, key: str | None = None) -> None:
        """Store a batch :func:`protocol.decode` accepted; ``data``: its bytes, if at hand.
        ``key``: the key it came on, which ``check_key`` accepted for it, addressed to this
        robot: later batches on that key take :meth:`take`."""
        if data is None or gbpwire.scan(data) is None:  # no bytes, or not in our layout
            data = P.encode_gbp_batch(
                batch.sender, batch.receiver, batch.step, batch.iteration, batch.blocks
            )
        self._by_iter[(batch.step, batch.iteration)][batch.sender] = bytes(data)
        if key is not None and len(self._keys) < self.MAX_KEYS:
            self._keys[key] = (batch.sender, batch.receiver)

    def senders(self, step: int, it: int) -> set[int]:
        return set(self._by_iter.get((step, it), {}))

    def release(self, upto: tuple[int, int]) -> list[gbpwire.Rows]:
        """The messages of every iteration up to and including ``upto``, in (iteration,
        sender) order, stacked by point shape, of each (edge, direction) only the last
        (:func:`protocol.gbpwire.gather`); they are removed from the inbox."""
        batches: list[bytes] = []
        for k in sorted(k for k in self._by_iter if k <= upto):
            by_sender = self._by_iter.pop(k)
            batches.extend(by_sender[s] for s in sorted(by_sender))
        return gbpwire.gather(batches)


def payload_bytes(blocks: list[Block]) -> int:
    """Bytes of the Gaussians themselves (point, eta, Lambda as float64)."""
    return sum(8 * (b.point.size + b.eta.size + b.lam.size) for b in blocks)


class DelayLine:
    """Puts (key, data) on the wire at a due time, from a worker thread: the emulated link
    delay of a delay fault (the kernel's netem, where it exists, does this below TCP).
    Order between batches follows their due times, as netem's jitter reorders packets."""

    def __init__(self, put) -> None:
        import heapq
        import threading

        self._put = put
        self._heap: list[tuple[float, int, str, bytes]] = []
        self._heapq = heapq
        self._cv = threading.Condition()
        self._seq = 0
        self._busy = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="delay-line", daemon=True)
        self._thread.start()

    def send(self, delay_s: float, key: str, data: bytes) -> None:
        import time

        with self._cv:
            self._seq += 1
            self._heapq.heappush(self._heap, (time.monotonic() + delay_s, self._seq, key, data))
            self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._heap) + self._busy

    def drain(self, timeout: float = 30.0) -> bool:
        """Wait until everything sent so far is on the wire."""
        import time

        deadline = time.monotonic() + timeout
        with self._cv:
            while self._heap or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    def _run(self) -> None:
        import time

        while True:
            with self._cv:
                while not self._heap and not self._closed:
                    self._cv.wait()
                if not self._heap:
                    return
                due = self._heap[0][0]
                now = time.monotonic()
                if due > now and not self._closed:
                    self._cv.wait(due - now)
                    continue
                _, _, key, data = self._heapq.heappop(self._heap)
                self._busy += 1
            try:
                self._put(key, data)
            except Exception:  # noqa: BLE001 - a closed session at exit
                pass
            finally:
                with self._cv:
                    self._busy -= 1
                    self._cv.notify_all()

    def close(self, timeout: float = 5.0) -> None:
        """Flush what is pending (at once) and stop the worker."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout)
