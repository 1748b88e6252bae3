"""The robot's transport: GBP batches on Zenoh, with the channel model enforced here.

Below the estimator and above Zenoh. Outgoing: one :class:`protocol.GbpBatch` per
neighbour per iteration (possibly empty, so the receiver knows the sender is done),
published with ``CongestionControl.BLOCK`` so that every loss is one the channel model
chose; a batch the model drops is never put on the wire. Incoming: batches are buffered
by (step, iteration) and released in order, so that a fast peer's next batch never leaks
into the current iteration. They are kept as their wire bytes, checked on arrival by
:func:`protocol.gbpwire.scan` (the full pydantic check only for a sender's first batch and
whatever the scan is not sure of) and stacked on release by :func:`protocol.gbpwire.gather`.

What a robot accepts of a peer is checked (docs/design/security.md): on arrival the values
(:func:`protocol.gbpwire.check_values`: bounded, positive semi-definite Lambdas, rotations
that are rotations) and the batch's (step, iteration) against the newest taken from that
sender (older: a replay; the same again: a duplicate, the first kept); on release, against
the graph of that step, that every edge is one the sender holds a side of
(:class:`agent.exchange.SenderCheck`). A refused batch changes nothing that was stored.
Memory is bounded: :class:`ReceiveQueue` between the Zenoh callbacks and the main thread,
and :class:`Inbox` itself, drop the oldest GBP batches first when full (never a control).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

import protocol as P
from agent.exchange import Block
from agent.gbp.keys import uniform
from protocol import gbpwire
from protocol.gbpwire import Rejection

LOSS_TAG = 0x10551  # the channel model's tag (coordinator.world.channel uses the same)
DELAY_TAG = 0xDE1A7  # per-batch jitter draws


BURST_TAG = 0xB0757  # the draws of the bursty-loss chains' states


def _uniform(*parts: int) -> float:
    return float(uniform(*parts))


def burst_bad(seed: int, snd, rcv, step: int, iters: int, burst: P.Burst) -> np.ndarray:
    """Whether each link ``snd -> rcv`` (arrays of one shape S) is in its bad state at
    iterations 0..``iters``-1 of ``step``: (*S, iters) bool. A pure function of the seed,
    the link and the step (the chain starts afresh every step, from its stationary share),
    so the coordinator and the sender decide the same at any iteration."""
    snd, rcv = np.asarray(snd, dtype=np.int64), np.asarray(rcv, dtype=np.int64)
    k = np.arange(iters, dtype=np.int64)
    u = uniform(seed, BURST_TAG, snd[..., None], rcv[..., None], step, k)
    bad = np.empty(u.shape, bool)
    bad[..., 0] = u[..., 0] < burst.bad_share
    for i in range(1, iters):
        prev = bad[..., i - 1]
        bad[..., i] = np.where(prev, u[..., i] >= burst.to_good, u[..., i] < burst.to_bad)
    return bad


#: Burst chains computed so far, by (burst, seed, step, links): the burst itself (held so
#: that its id stays its own) and the chain's states over the iterations it covers.
_CHAINS: dict[tuple, tuple[P.Burst, np.ndarray]] = {}
_CHAINS_MAX = 4096


def burst_bad_at(seed: int, snd, rcv, step: int, it: int, burst: P.Burst) -> np.ndarray:
    """:func:`burst_bad`'s state at iteration ``it`` alone (shape S), from a chain kept
    for the step and grown by doubling, so that asking for a step's iterations in turn
    costs O(K) draws instead of O(K^2). The chain's first i states do not depend on how
    long it is, so the answer is :func:`burst_bad`'s, bit for bit."""
    snd, rcv = np.asarray(snd, dtype=np.int64), np.asarray(rcv, dtype=np.int64)
    key = (id(burst), seed, step, snd.shape, snd.tobytes(), rcv.shape, rcv.tobytes())
    got = _CHAINS.get(key)
    if got is None or got[1].shape[-1] <= it:
        n = max(it + 1, 2 * (got[1].shape[-1] if got is not None else 0), 32)
        if len(_CHAINS) >= _CHAINS_MAX:
            _CHAINS.clear()
        got = _CHAINS[key] = (burst, burst_bad(seed, snd, rcv, step, n, burst))
    return got[1][..., it]


def burst_loss(p, bad: np.ndarray, burst: P.Burst):
    """``p`` with a burst's loss on top: ``1 - (1 - p)(1 - h)``, h its state's loss."""
    h = np.where(bad, burst.loss_bad, burst.loss_good)
    return 1.0 - (1.0 - p) * (1.0 - h)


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
    own: dict[int, float] = field(default_factory=dict)  # peer -> its link's own loss
    bursts: list[P.Burst] = field(default_factory=list)  # bursty loss on some links

    @classmethod
    def from_msg(cls, msg: P.LinkState, me: int | None) -> LinkView:
        reach = msg.reachable(me) if me is not None else None
        return cls(
            up=reach or set(),
            unlimited=reach is None,
            loss=msg.loss,
            seed=msg.seed,
            impair={i.robot: (i.loss, i.delay_ms, i.jitter_ms) for i in msg.impair},
            own=msg.own_loss(me) if me is not None else {},
            bursts=[b for b in msg.bursts if me in b.senders] if me is not None else [],
        )

    def delivered(self, me: int, peer: int, step: int, it: int) -> bool:
        """Whether this robot's batch to ``peer`` after iteration ``it`` of ``step`` goes
        out: as :func:`coordinator.world.channel.combined_loss` and ``delivered`` decide it
        (the same formula, the same draws)."""
        if not self.unlimited and peer not in self.up:
            return False
        p = self.loss
        if self.impair:
            p = float(
                link_loss(
                    self.loss, self.impair.get(me, (0.0,))[0], self.impair.get(peer, (0.0,))[0]
                )
            )
        if self.own:
            p = 1.0 - (1.0 - p) * (1.0 - self.own.get(peer, 0.0))
        for b in self.bursts:
            if peer in b.receivers and peer != me:
                bad = burst_bad_at(self.seed, me, peer, step, it, b)
                p = float(burst_loss(p, bad, b))
        return p <= 0.0 or _uniform(self.seed, LOSS_TAG, me, peer, step, it) >= p

    def delay_s(self, me: int, peer: int, step: int, it: int) -> float:
        """How long the batch to ``peer`` is held back (0 without delay faults)."""
        if not self.impair:
            return 0.0
        return link_delay_s(self.seed, self.impair, me, peer, step, it)


@dataclass
class PeerCounts:
    """This robot's traffic with one peer: GBP messages and wire bytes each way
    (``recv_msgs``: the messages stored), the batches to it the channel dropped, and of its
    batches: those refused by a check (``rejected``), exact repeats (``duplicates``) and
    those dropped unread from a full queue or inbox (``dropped``)."""

    sent_msgs: int = 0
    sent_bytes: int = 0
    recv_msgs: int = 0
    recv_bytes: int = 0
    dropped_batches: int = 0
    rejected: int = 0
    duplicates: int = 0
    dropped: int = 0


class SenderChecker(Protocol):
    """What :class:`Inbox` asks of the receiver's graph (:class:`agent.exchange.SenderCheck`):
    ``epoch`` is the same object as long as the answers cannot change; ``many`` gives for
    each batch why it names an edge its sender (the header's, which the key named) does not
    hold a side of, or None."""

    epoch: object

    def many(self, data: list[bytes]) -> list[Rejection | None]: ...


#: What :class:`Inbox` tells its owner of a batch it did not take: (what, sender, step,
#: iteration, why), ``what`` one of ``rejected`` (a check refused it), ``duplicate`` (an
#: exact repeat, or a batch of an iteration already taken from that sender) and ``dropped``
#: (no room).
InboxReport = Callable[[str, int, int, int, Rejection], None]


class _Candidate:
    """A batch waiting in the inbox, with the verdict of the sender check (``epoch``: the
    check's epoch it holds for)."""

    __slots__ = ("data", "epoch", "why")

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.epoch: object = None
        self.why: Rejection | None = None


class _Slot:
    """The batches of one (step, iteration): each sender's in arrival order (``plain``
    while each has one), their count and bytes, and the senders whose batches are not
    checked yet (``fresh``) or have one that passed (``ok``)."""

    __slots__ = ("by_sender", "fresh", "n", "nbytes", "ok", "plain")

    def __init__(self) -> None:
        self.by_sender: dict[int, list[_Candidate]] = {}
        self.fresh: set[int] = set()
        self.ok: set[int] = set()
        self.n = self.nbytes = 0
        self.plain = True


class Inbox:
    """Received batches by (step, iteration), released in order.

    A batch is stored as wire bytes :func:`protocol.gbpwire.scan` accepts whose values
    :func:`protocol.gbpwire.check_values` accepts (one pass: ``scan_checked``). Of one
    sender and (step, iteration) the first batch is the one taken: an exact repeat is a
    duplicate, a different one waits behind it (at most :attr:`MAX_CANDIDATES`) in case the
    first fails the sender check; a batch of an iteration older than the newest taken from
    its sender is a replay, of that iteration itself a duplicate. The sender check
    (``check()``, e.g. the receiver's graph: :class:`agent.exchange.SenderCheck`; None:
    none) runs on :meth:`senders` and :meth:`release`, where the graph has the step of the
    batch, once a batch while its ``epoch`` stays. Whatever is not taken is told to
    ``report`` (:data:`InboxReport`). At most :attr:`MAX_BATCHES` batches and
    :attr:`MAX_BYTES` bytes wait; beyond that the oldest iteration's go first (of a
    paused robot's backlog, the ones later batches supersede).

    :meth:`take` is the fast path, for batches on a key that :meth:`add` was given (one
    per sender, after the full check); :meth:`add` takes a batch :func:`protocol.decode`
    accepted."""

    #: Whether the value and sender checks run (False only to measure what they cost,
    #: ``bench.security_cost``; replays, duplicates and the bounds stay).
    CHECKS = True
    #: Most keys remembered for the fast path (one per sender).
    MAX_KEYS = 4096
    #: Most different batches kept of one sender and iteration.
    MAX_CANDIDATES = 4
    #: Most batches waiting, and their bytes (a clean run holds two iterations' worth).
    MAX_BATCHES = 4096
    MAX_BYTES = P.MAX_MESSAGE_BYTES

    def __init__(
        self,
        check: Callable[[], SenderChecker | None] | None = None,
        report: InboxReport | None = None,
    ) -> None:
        self._by_iter: dict[tuple[int, int], _Slot] = {}
        self._keys: dict[str, tuple[int, int]] = {}  # key -> its (sender, receiver)
        self._newest: dict[int, tuple[int, int]] = {}  # sender -> its last iteration taken
        self._n = self._bytes = 0
        self._check = check
        self._report = report

    def take(self, key: str, data: bytes) -> tuple[int, int] | None:
        """Handle ``data`` if it came on a key :meth:`add` was given and is a valid batch
        (:func:`protocol.gbpwire.scan`) of that key's sender and receiver: returns (sender,
        messages stored: 0 if it was not stored). None: not handled (the caller decodes it
        with :func:`protocol.decode` and ``check_key``, and hands a valid batch to
        :meth:`add`)."""
        ids = self._keys.get(key)
        if ids is None or type(data) is not bytes:
            return None
        h, bad = gbpwire.scan_checked(data) if self.CHECKS else (gbpwire.scan(data), None)
        if h is None or h.sender != ids[0] or h.receiver != ids[1]:
            return None
        stored = self._offer(h.sender, h.step, h.iteration, data, bad)
        return h.sender, h.messages if stored else 0

    def add(self, batch: P.GbpBatch, data: bytes | None = None, key: str | None = None) -> int:
        """Handle a batch :func:`protocol.decode` accepted; ``data``: its bytes, if at hand.
        ``key``: the key it came on, which ``check_key`` accepted for it, addressed to this
        robot: later batches on that key take :meth:`take`. Returns the messages stored
        (0 if it was not stored)."""
        h, bad = gbpwire.scan_checked(data) if data is not None else (None, None)
        if h is None:  # no bytes, or not in our layout
            data = P.encode_gbp_batch(
                batch.sender, batch.receiver, batch.step, batch.iteration, batch.blocks
            )
            h, bad = gbpwire.scan_checked(data)
            if h is None:  # not a batch encode writes: never so for one decode accepted
                bad = gbpwire.check_values(data)
        if key is not None and len(self._keys) < self.MAX_KEYS:
            self._keys[key] = (batch.sender, batch.receiver)
        if not self.CHECKS:
            bad = None
        stored = self._offer(batch.sender, batch.step, batch.iteration, bytes(data), bad)
        return batch.n_messages if stored else 0

    def _offer(self, sender: int, step: int, it: int, data: bytes, bad: Rejection | None) -> bool:
        """Store a scanned batch unless a check on arrival refuses it (``bad``: the value
        checks'), it is a replay or a duplicate, or there is no room (reported)."""
        if bad is not None:
            self._tell("rejected", sender, step, it, bad)
            return False
        at = (step, it)
        last = self._newest.get(sender)
        if last is not None and at <= last:
            if at == last:
                self._tell("duplicate", sender, step, it, _TAKEN)
            else:
                why = f"(step, iteration) {at} is older than {last}, the newest taken from it"
                self._tell("rejected", sender, step, it, Rejection("replay", why))
            return False
        slot = self._by_iter.get(at)
        waiting = slot.by_sender.get(sender) if slot is not None else None
        if waiting is not None:
            if any(c.data == data for c in waiting):
                self._tell("duplicate", sender, step, it, _REPEAT)
                return False
            if len(waiting) >= self.MAX_CANDIDATES:
                self._tell("dropped", sender, step, it, _MANY)
                return False
        size = len(data)
        if self._n >= self.MAX_BATCHES or self._bytes + size > self.MAX_BYTES:
            self._make_room(size)
            slot = self._by_iter.get(at)
            waiting = slot.by_sender.get(sender) if slot is not None else None
        if slot is None:
            slot = self._by_iter[at] = _Slot()
        if waiting is None:
            slot.by_sender[sender] = [_Candidate(data)]
        else:
            waiting.append(_Candidate(data))
            slot.plain = False
        slot.fresh.add(sender)
        slot.n += 1
        slot.nbytes += size
        self._n += 1
        self._bytes += size
        return True

    def _make_room(self, size: int) -> None:
        """Drop batches, the oldest iteration's first (of it the highest sender's latest),
        until one of ``size`` bytes fits."""
        while self._by_iter and (
            self._n + 1 > self.MAX_BATCHES or self._bytes + size > self.MAX_BYTES
        ):
            at = min(self._by_iter)
            slot = self._by_iter[at]
            sender = max(slot.by_sender)
            waiting = slot.by_sender[sender]
            self._forget(slot, waiting.pop())
            slot.ok.discard(sender)  # what is left of it is checked again
            if waiting:
                slot.fresh.add(sender)
            else:
                del slot.by_sender[sender]
                slot.fresh.discard(sender)
            if not slot.by_sender:
                del self._by_iter[at]
            self._tell("dropped", sender, at[0], at[1], _FULL)

    def _forget(self, slot: _Slot, c: _Candidate) -> None:
        slot.n -= 1
        slot.nbytes -= len(c.data)
        self._n -= 1
        self._bytes -= len(c.data)

    def _checker(self) -> SenderChecker | None:
        return self._check() if self._check is not None and self.CHECKS else None

    def _tell(self, what: str, sender: int, step: int, it: int, why: Rejection) -> None:
        if self._report is not None:
            self._report(what, sender, step, it, why)

    @staticmethod
    def _verify(items: list[_Candidate], check: SenderChecker | None) -> int:
        """Give each batch of ``items`` its verdict for ``check``'s epoch, one call for
        those without one; returns how many of those fail."""
        if check is None:
            return 0
        epoch = check.epoch
        todo = [c for c in items if c.epoch is not epoch]
        if not todo:
            return 0
        whys = check.many([c.data for c in todo])
        for c, why in zip(todo, whys, strict=True):
            c.why, c.epoch = why, epoch
        return len(whys) - whys.count(None)

    def _sift(self, at: tuple[int, int], slot: _Slot, sender: int) -> list[_Candidate]:
        """The batches of ``sender`` in ``slot`` that passed the sender check; the others
        are dropped (reported)."""
        keep = []
        for c in slot.by_sender[sender]:
            if c.why is None:
                keep.append(c)
            else:
                self._forget(slot, c)
                self._tell("rejected", sender, at[0], at[1], c.why)
        if keep:
            slot.by_sender[sender] = keep
        else:
            del slot.by_sender[sender]
            slot.ok.discard(sender)
        return keep

    def arrived(self, step: int, it: int) -> set[int]:
        """Senders with a batch of (step, iteration) waiting, checked or not."""
        slot = self._by_iter.get((step, it))
        return set(slot.by_sender) if slot is not None else set()

    def senders(self, step: int, it: int) -> set[int]:
        """Senders with a batch of (step, iteration) that passes the sender check (the
        batches not checked yet are checked now)."""
        at = (step, it)
        slot = self._by_iter.get(at)
        if slot is None:
            return set()
        if slot.fresh:
            fresh, slot.fresh = slot.fresh, set()
            check = self._checker()
            items = [c for s in fresh for c in slot.by_sender[s]]
            if self._verify(items, check) or not slot.plain:
                fresh = {s for s in fresh if self._sift(at, slot, s)}
            slot.ok |= fresh
            if not slot.by_sender:
                del self._by_iter[at]
        return set(slot.ok)

    def release(self, upto: tuple[int, int]) -> list[gbpwire.Rows]:
        """The messages of every iteration up to and including ``upto``, in (iteration,
        sender) order, of each sender and iteration the first batch that passes the sender
        check (the others are reported), stacked by point shape, of each (edge, direction)
        only the last (:func:`protocol.gbpwire.gather`); they are removed from the inbox."""
        ats = sorted(k for k in self._by_iter if k <= upto)
        slots = [(at, self._by_iter.pop(at)) for at in ats]
        failed = 0
        check = self._checker() if slots else None
        if check is not None:
            items = [c for _, sl in slots for cs in sl.by_sender.values() for c in cs]
            failed = self._verify(items, check)
        batches: list[bytes] = []
        for at, slot in slots:
            if failed or not slot.plain:
                for s in list(slot.by_sender):
                    keep = self._sift(at, slot, s)
                    for _ in keep[1:]:
                        self._tell("rejected", s, at[0], at[1], _OTHER)
            by_sender = slot.by_sender
            batches.extend(by_sender[s][0].data for s in sorted(by_sender))
            self._newest.update(dict.fromkeys(by_sender, at))  # ascending: the newest
            self._n -= slot.n
            self._bytes -= slot.nbytes
        return gbpwire.gather(batches)


_TAKEN = Rejection("duplicate", "a batch of this iteration was taken from it already")
_REPEAT = Rejection("duplicate", "the same bytes as a batch waiting")
_MANY = Rejection("candidates", f"{Inbox.MAX_CANDIDATES} different batches of it wait already")
_FULL = Rejection("inbox_full", f"the inbox is full ({Inbox.MAX_BATCHES} batches or its bytes)")
_OTHER = Rejection("conflict", "another batch of this sender and iteration was taken")


#: GBP batches :class:`ReceiveQueue` holds at most, and their bytes (any one valid message
#: fits: :data:`protocol.MAX_MESSAGE_BYTES`).
QUEUE_BATCHES = 4096
QUEUE_BYTES = P.MAX_MESSAGE_BYTES


_UNKNOWN = object()


def gbp_sender(key: str) -> int | None:
    """The sender of a GBP batch's key (``.../robot/<to>/gbp/<from>``), -1 if that is not
    a robot id; None for any other key (a control)."""
    head, sep, last = key.rpartition("/")
    if not sep or not head.endswith("/gbp"):
        return None
    try:
        return int(last)
    except ValueError:
        return -1


class ReceiveQueue:
    """(key, bytes) from the Zenoh callbacks to the main thread, in arrival order.

    Controls (every key but a GBP batch's, :func:`gbp_sender`) always get in. GBP batches
    are bounded to ``max_batches`` and ``max_bytes``: one that does not fit drops the
    oldest waiting first (its bytes are let go at once; the main thread skips its place),
    counted per sender (:attr:`dropped`, ``-1``: a key without a robot id).
    ``report(event, fields)`` (from the callback thread) hears of drops and of the payloads
    given to :meth:`refuse`, at most once a second for each event, with the counts since
    the last time. :meth:`get` is ``queue.Queue.get``'s (``queue.Empty`` at the timeout).
    A ``queue.SimpleQueue`` carries the samples, so a clean run pays a lock and a few
    appends a sample for the bound."""

    def __init__(
        self,
        max_batches: int = QUEUE_BATCHES,
        max_bytes: int = QUEUE_BYTES,
        report: Callable[[str, dict[str, Any]], None] | None = None,
        every_s: float = 1.0,
    ) -> None:
        self.max_batches, self.max_bytes = max_batches, max_bytes
        self._q: queue.SimpleQueue[list[Any]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._gbp: deque[list[Any]] = deque()  # the GBP entries waiting, oldest first
        self._n = self._bytes = self._dead = 0
        self.dropped: dict[int, int] = defaultdict(int)  # sender -> GBP batches dropped
        self.refused: dict[int, int] = defaultdict(int)  # sender (-1 for a control) -> payloads
        self._report = report
        self._every = every_s
        self._told: dict[str, tuple[float, dict[int, int]]] = {}  # event -> (when, counts)
        self._senders: dict[str, int | None] = {}  # key -> gbp_sender(key)

    def __len__(self) -> int:
        """Samples waiting (dropped ones not counted)."""
        with self._lock:
            return self._q.qsize() - self._dead

    def put(self, key: str, data: bytes) -> None:
        """Queue one sample (a GBP batch may drop older ones)."""
        sender = self._senders.get(key, _UNKNOWN)
        if sender is _UNKNOWN:  # a key not seen yet (remembered: a robot has few)
            sender = gbp_sender(key)
            if len(self._senders) < Inbox.MAX_KEYS:
                self._senders[key] = sender
        entry = [key, data, sender]  # data None once dropped
        if sender is None:
            self._q.put(entry)
            return
        dropped: list[int] = []
        size = len(data)
        with self._lock:  # the two queues in one order
            while self._gbp and (
                self._n + 1 > self.max_batches or self._bytes + size > self.max_bytes
            ):
                old = self._gbp.popleft()
                self._n -= 1
                self._bytes -= len(old[1])
                old[1] = None
                self._dead += 1
                self.dropped[old[2]] += 1
                dropped.append(old[2])
            if size > self.max_bytes:  # not even alone
                self.dropped[sender] += 1
                dropped.append(sender)
            else:
                self._gbp.append(entry)
                self._n += 1
                self._bytes += size
                self._q.put(entry)
        if dropped:
            self._tell("queue_drop", dropped)

    def drops(self) -> tuple[dict[int, int], dict[int, int]]:
        """Copies of (:attr:`dropped`, :attr:`refused`)."""
        with self._lock:
            return dict(self.dropped), dict(self.refused)

    def refuse(self, key: str, size: int) -> None:
        """Count a payload not taken (over the size limit, seen before any copy)."""
        sender = gbp_sender(key)
        s = -1 if sender is None else sender
        with self._lock:
            self.refused[s] += 1
        self._tell("payload_refused", [s], key=key, bytes=size, limit=P.MAX_MESSAGE_BYTES)

    def get(self, block: bool = True, timeout: float | None = None) -> tuple[str, bytes]:
        """The oldest sample waiting; ``queue.Empty`` if none comes within ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            e = self._q.get(block, left)
            if e[2] is None:
                return e[0], e[1]
            with self._lock:
                if e[1] is None:
                    self._dead -= 1
                    continue
                self._gbp.popleft()  # e: every older GBP entry is gone already
                self._n -= 1
                self._bytes -= len(e[1])
            return e[0], e[1]

    def _tell(self, event: str, senders: list[int], **fields: Any) -> None:
        """Report ``event`` for ``senders`` if the last report of it is ``every_s`` old."""
        if self._report is None:
            return
        now = time.monotonic()
        with self._lock:
            when, counts = self._told.get(event, (float("-inf"), {}))
            for s in senders:
                counts[s] = counts.get(s, 0) + 1
            if now - when < self._every:
                self._told[event] = (when, counts)
                return
            self._told[event] = (now, {})
        self._report(event, {"counts": {str(s): n for s, n in sorted(counts.items())}, **fields})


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
