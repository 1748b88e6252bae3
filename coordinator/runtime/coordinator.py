"""The coordinator process: the world, the channel and run control, over Zenoh.

It answers join queries (assigning ids; a restarted robot may ask for its old one),
watches every robot's liveliness token, and drives the run in lockstep: for each step it
moves the world, publishes the link state and each robot's own sensing, then for each
step's iterations publishes one ``iterate`` naming, per iteration and robot, the senders
whose batches of the iteration before the channel delivers, and collects every live
robot's report of each iteration in turn while the robots go on (an agent that holds the
batches it expects goes to the next iteration at once). When a robot of the plan does not
report an iteration (it was lost), the rest of the step is planned again without it, and
the agents run by the newer plan.
A robot whose token disappears is dropped from the run at once; the run goes on and the
results say who left and when.

The run follows the one :class:`~coordinator.runs.schedule.Schedule` of the in-process runner:
the same events, here published to the agents and waited for.

Faults (:mod:`coordinator.runtime.faults`) are applied at step boundaries by a FaultInjector, from
a schedule or by hand (a query on ``ctl/fault``, see ``swarm fault``). A robot that is
paused or killed is left out of the lockstep at once; a robot that comes back (a restart:
it rejoins under its old id; or a thawed or reconnected one) is sent the sensing of every
step it missed (the coordinator keeps the world's sensing history) and takes part again
from the next step, expecting no batches of the iteration it missed.

Surviving the router and the coordinator (``docs/design/security.md``). The lockstep
tolerates lost controls and reports: when reports are missing for a while (:data:`RETRY_S`,
longer if iterations take longer) the coordinator publishes the step's sensing of the robots
it waits for, the link state and the step's iterations from the one it waits for; an agent
that has already run that iteration sends its reports and its batches from there again
instead of iterating twice. A robot
whose token vanishes while this session is cut off from its router
(:class:`agent.linkwatch.RouterWatch`) is not dropped: it is waited for until it reconnects
(or :data:`RECONNECT_GRACE_S` after the router is back). The results are written after every
step (``complete`` false until the end), and a lockstep run keeps a journal
(:mod:`coordinator.runtime.journal`) from which a restarted coordinator resumes it.
Callbacks hand the main thread their samples through a bounded :class:`EventQueue`.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

import protocol as P
from agent.jsonlog import JsonLog
from agent.linkwatch import SETTLE_S, RouterWatch
from coordinator.runs import schedule as S
from coordinator.runs.config import RunConfig
from coordinator.runs.metrics import metrics, pose_rmse
from coordinator.runs.observe import IterationView, Observer, StepView
from coordinator.runs.result import RunResult
from coordinator.runtime import journal as J
from coordinator.runtime.faults import FaultError, FaultInjector
from coordinator.world.channel import Channel, combined_loss, delivered, with_bursts
from coordinator.world.scenario import Estimates, Scenario, dead_reckoning
from coordinator.world.simulated import World


class RunAborted(RuntimeError):
    pass


#: Reports missing this long after the iteration was published: publish it again [s].
RETRY_S = 2.0
#: After this session reconnected to its router, ask again this soon [s].
RECONNECTED_RETRY_S = 0.5
#: A robot whose token vanished with the router has this long to reconnect once this session
#: is connected again (Zenoh clients retry every 1 to 4 s) [s].
RECONNECT_GRACE_S = 15.0
#: State reports the callbacks may queue for the main thread; beyond, they are dropped.
QUEUE_MAX = 4096


class EventQueue:
    """What the Zenoh callbacks hand the main thread. Liveliness changes always go in (a
    few per robot and run); state reports are bounded by ``maxsize``: one more is dropped
    and counted (:attr:`dropped`; the main thread logs it, and the lockstep asks for a
    missing report again)."""

    def __init__(self, maxsize: int = QUEUE_MAX) -> None:
        self.maxsize = maxsize
        self._q: queue.SimpleQueue[tuple[bool, tuple[str, Any]]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._held = 0
        self.dropped = 0

    def put(self, item: tuple[str, Any], bounded: bool = True) -> bool:
        """Queue ``item``; False if it was dropped (``bounded`` and the queue full)."""
        if bounded:
            with self._lock:
                if self._held >= self.maxsize:
                    self.dropped += 1
                    return False
                self._held += 1
        self._q.put((bounded, item))
        return True

    def get(self, timeout: float | None = None) -> tuple[str, Any]:
        """The next item; queue.Empty after ``timeout`` seconds."""
        bounded, item = self._q.get(timeout=timeout)
        if bounded:
            with self._lock:
                self._held -= 1
        return item

    def qsize(self) -> int:
        return self._q.qsize()


@dataclass
class RobotSlot:
    rid: int
    alive: bool = False
    joined_at: float = 0.0
    left_step: int | None = None
    estimates: dict[str, np.ndarray] = field(default_factory=dict)
    sent_msgs: int = 0
    sent_bytes: int = 0
    payload_bytes: int = 0
    reports: int = 0
    ident: tuple[str, int] | None = None  # (hostname, pid) of its latest join
    known_step: int = 0  # the last step whose sensing it has (as far as we know)
    ever_alive: bool = False
    last_report: tuple[int, int] = (-1, -1)  # (step, iteration) of its last report recorded


class Coordinator:
    def __init__(
        self,
        cfg: RunConfig,
        session: zenoh.Session,
        run: str,
        out_dir: Path,
        join_timeout_s: float = 120.0,
        report_timeout_s: float = 120.0,
        progress: Callable[[str, int, int], None] | None = None,
        scenario: Scenario | None = None,
        faults: FaultInjector | None = None,
        observer: Observer | None = None,
        resume: bool = False,
    ) -> None:
        """``scenario``: what to play (default: the simulated world of ``cfg.world``), e.g.
        the MR.CLAM replay (:class:`coordinator.world.mrclam.MrclamScenario`). ``resume``:
        go on from the journal in ``out_dir`` if it is one of this run (same name, config
        and scenario) that is not complete; else (and without it) start afresh."""
        self.cfg = cfg
        self.session = session
        self.run = run
        self.out = out_dir
        self.join_timeout_s = join_timeout_s
        self.report_timeout_s = report_timeout_s
        self.progress = progress
        self.world: Scenario = scenario if scenario is not None else World(cfg.world)
        self.n = self.world.n
        self.steps = self.world.steps
        self.slots = {i: RobotSlot(i) for i in range(self.n)}
        self.log = JsonLog(out_dir / "coordinator.jsonl", "coordinator")
        self.q = EventQueue(QUEUE_MAX)
        self._lock = threading.Lock()
        self._assigned: dict[int, tuple[str, int]] = {}
        self.bad_inputs = 0
        self.step = 0
        self.left: list[dict[str, Any]] = []
        self._handles: list[Any] = []
        self.instance = uuid.uuid4().hex[:12]  # this run's identity (journals check it)
        self.faults = faults if faults is not None else FaultInjector([], self.n)
        self.observer = observer or Observer()
        self.suspended: set[int] = set()  # paused or killed by a fault: not waited for
        self.sensing_log: list[list[P.Sense]] = []
        self.rejoins: list[dict[str, Any]] = []
        self.channel = Channel(cfg.channel)
        # who observed whom at which step, and the neighbours of the last two steps
        self._last_seen: dict[int, dict[int, int]] = {i: {} for i in range(self.n)}
        self._nbrs: dict[int, dict[int, set[int]]] = {}
        # surviving lost messages, the router and this process (see the module docstring)
        self.retry_s = RETRY_S
        self.reconnect_grace_s = RECONNECT_GRACE_S
        self.link: RouterWatch | None = None
        self._pending: dict[int, float] = {}  # robots whose token vanished (via a router): when
        self._unreachable: set[int] = set()  # of those, the ones that went with the router
        self._expected: set[int] = set()  # resuming: robots alive in the journal, not seen yet
        self.retries = 0  # iterations published again
        self.iterates = 0  # Iterates published, not counting those published again
        self.oversize = 0  # state samples refused unread for their size
        self._dropped_logged = 0
        self._iter_s = 0.0  # how long an iteration's reports take (moving average)
        self._last_links: P.LinkState | None = None
        self._bursts: list[P.Burst] = []  # this step's bursty losses (faults)
        self._last_iterate: P.Iterate | None = None  # the step's plan of iterations
        self._early: dict[tuple[int, int], list[P.StateReport]] = {}  # reports ahead of it
        self._stopping = False
        self._byes: set[int] = set()
        self._digests: list[str] = []  # each step's sensing digest (the journal's check)
        self._journal_digests: list[str] | None = None  # resuming: the journal's
        self._journal_idents: dict[int, tuple[str, int] | None] = {}
        self._journal_error = False
        self._events_done = 0
        self.manual_faults: list[tuple[dict[str, Any], int]] = []  # (spec, step) by hand
        self.history: list[dict[str, Any]] = []
        self._reported: set[int] = set()  # the robots that reported the last iteration
        self._est_version = 0  # bumped whenever a robot's estimates change
        self._wall_before = 0.0  # wall time of the run before a resume
        self._join_s: float | None = None
        self._t_start = time.perf_counter()
        self.journal = J.CoordinatorJournal(out_dir) if cfg.mode != "async" else None
        self.resumed: J.Resume | None = None
        if resume and self.journal is not None:
            self.resumed = self._load_journal()
        if self.resumed is not None:
            self.instance = str(self.resumed.state["instance"])

    # ------------------------------------------------------------------ callbacks
    def _query_message(self, query: zenoh.Query, cls: type, what: str) -> Any | None:
        """The query's payload as a ``cls`` message that belongs on the query's key; None
        (logged as bad input, counted) if it is not one."""
        try:
            payload = query.payload
            msg = P.decode(bytes(payload.to_bytes()) if payload is not None else b"")
            if not isinstance(msg, cls):
                raise P.ProtocolError(
                    f"{what}: expected {cls.model_fields['kind'].default}, got {msg.kind}"
                )
            P.check_key(msg, str(query.key_expr))
        except (P.ProtocolError, P.KeyExprError) as e:
            self.bad_inputs += 1
            self.log.event("bad_input", key=str(query.key_expr), reason=str(e))
            return None
        return msg

    def _on_join(self, query: zenoh.Query) -> None:
        """A JoinRequest on ``ctl/join`` (the id is assigned here) or on robot i's own
        ``ctl/join/<i>`` (the router lets only robot i's credentials query it: id i)."""
        req = self._query_message(query, P.JoinRequest, "join")
        if req is None:
            return
        key = str(query.key_expr)
        pk = P.parse(key)  # _query_message checked it
        with self._lock:
            rid, why = self._assign(req, pk.robot)
        if rid is None:
            self.log.event("join_refused", hostname=req.hostname, pid=req.pid, key=key, reason=why)
            return
        rep = P.JoinReply(
            run=self.run,
            robot_id=rid,
            n_robots=self.n,
            seed=self.world.seed,
            prior=self.world.priors[rid],
            settings={
                "gbp": self.cfg.gbp.model_dump(),
                "control": {
                    "mode": self.cfg.mode,
                    "rate_hz": self.cfg.rate_hz,
                    "instance": self.instance,
                },
                "robot": {"window": self.world.window, "window_prior": self.world.window_prior},
            }
            | self.observer.agent_settings(),
        )
        with self._lock:
            slot = self.slots[rid]
            slot.ident = (req.hostname, req.pid)
            slot.known_step = req.resume_step or 0 if req.want_id == rid else 0
        query.reply(key, P.encode(rep))
        self.log.event(
            "join",
            robot=rid,
            hostname=req.hostname,
            pid=req.pid,
            want_id=req.want_id,
            resume_step=req.resume_step,
            step=self.step,
        )

    def _on_fault(self, query: zenoh.Query) -> None:
        """A fault by hand (``swarm fault``): validated here, applied at a step boundary."""
        req = self._query_message(query, P.FaultRequest, "fault")
        if req is None:
            return
        try:
            f = self.faults.add(dict(req.spec), self.step, self.steps)
            self.manual_faults.append((dict(req.spec), self.step))  # for the journal
            rep = P.FaultReply(
                ok=True, step=f.start, message=f"{f.label}: {f.kind} {list(f.robots)}"
            )
            self.log.event(
                "fault_requested",
                step=self.step,
                requester=req.requester,
                spec=req.spec,
                at=f.start,
                id=f.label,
            )
        except FaultError as e:
            rep = P.FaultReply(ok=False, message=str(e))
            self.log.event(
                "fault_refused",
                step=self.step,
                requester=req.requester,
                spec=req.spec,
                reason=str(e),
            )
        query.reply(P.fault_key(self.run), P.encode(rep))

    def _assign(self, req: P.JoinRequest, owner: int | None = None) -> tuple[int | None, str]:
        """The id for ``req`` and, if none, why. ``owner``: the id its key proves (robot
        ``owner``'s credentials), which it gets unless a live process holds it."""
        ident = (req.hostname, req.pid)
        for rid, who in self._assigned.items():
            if who == ident:
                return rid, ""  # a retried query
        if owner is not None:
            if not 0 <= owner < self.n:
                return None, f"robot {owner}: not in this run of {self.n}"
            if self.slots[owner].alive and self._assigned.get(owner) is not None:
                return None, f"robot {owner}: held by a live process"
            self._assigned[owner] = ident
            return owner, ""
        if req.want_id is not None and 0 <= req.want_id < self.n:
            if not self.slots[req.want_id].alive or self._assigned.get(req.want_id) is None:
                self._assigned[req.want_id] = ident
                return req.want_id, ""
        for rid in range(self.n):
            if rid not in self._assigned:
                self._assigned[rid] = ident
                return rid, ""
        return None, "swarm full"

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            pk = P.parse(str(sample.key_expr))
        except P.KeyExprError as e:
            self.log.event("bad_input", key=str(sample.key_expr), reason=str(e))
            return
        up = sample.kind == zenoh.SampleKind.PUT
        self.q.put(("alive", (pk.robot, up, time.monotonic())), bounded=False)

    def _on_state(self, sample: zenoh.Sample) -> None:
        """A state report or bye, queued (bounded: :class:`EventQueue`); one larger than a
        message may be is refused before it is copied."""
        size = len(sample.payload)
        if size > P.MAX_MESSAGE_BYTES:
            self.oversize += 1
            self.q.put(("oversize", (str(sample.key_expr), size)), bounded=False)
            return
        self.q.put(("state", (str(sample.key_expr), bytes(sample.payload.to_bytes()))))

    # ------------------------------------------------------------------ helpers
    def _handle(self, item: tuple[str, Any]) -> P.StateReport | None:
        kind, val = item
        if kind == "oversize":
            key, size = val
            self.bad_inputs += 1
            self.log.event("bad_input", key=key, reason=f"{size} bytes: larger than any message")
            return None
        if kind == "alive":
            rid, up, at = val
            slot = self.slots.get(rid)
            if slot is None:
                return None
            if up and rid in self._pending:  # back after the router's outage: the same robot
                lost_s = time.monotonic() - self._pending.pop(rid)
                if rid in self._unreachable:
                    self._unreachable.discard(rid)
                    self.log.event("robot_reconnected", robot=rid, step=self.step, after_s=lost_s)
                return None
            if up and rid in self._expected:  # resuming: a robot of the journal
                self._expected.discard(rid)
                if slot.ident == self._journal_idents.get(rid):  # still the same process
                    slot.alive = True
                    self.log.event("robot_seen", robot=rid, step=self.step)
                    return None
                # else a new process joined meanwhile: a rejoin, caught up below
            if up and not slot.alive:
                slot.alive = True
                slot.joined_at = time.time()
                back = slot.ever_alive
                slot.ever_alive = True
                self.event("robot_up", robot=rid, step=self.step, rejoin=back)
                if back:
                    self.rejoins.append({"robot": rid, "step": self.step, "t": time.time()})
                if self.sensing_log and rid not in self.suspended:
                    self._catch_up(rid)
            elif not up and slot.alive:
                if self._stopping:  # the run is over: it leaves
                    slot.alive = False
                elif self.link is not None and self.link.via_router and rid not in self.suspended:
                    self._pending.setdefault(rid, at)  # judged by _poll: left, or cut off?
                else:
                    self._lose(rid)
            return None
        key, data = val
        try:
            msg = P.decode(data)
            P.check_key(msg, key)
        except (P.ProtocolError, P.KeyExprError) as e:
            self.bad_inputs += 1
            self.log.event("bad_input", key=key, reason=str(e))
            return None
        if isinstance(msg, P.StateReport):
            return msg
        if isinstance(msg, P.Bye):
            self._byes.add(msg.robot)
            self.log.event("bye", robot=msg.robot, reason=msg.reason)
        return None

    def _lose(self, rid: int, **why: Any) -> None:
        """Robot ``rid`` has left the run (its token vanished)."""
        slot = self.slots[rid]
        self._pending.pop(rid, None)
        self._unreachable.discard(rid)
        slot.alive = False
        slot.left_step = self.step
        with self._lock:
            self._assigned.pop(rid, None)
        self.left.append({"robot": rid, "step": self.step, "t": time.time()})
        self.event("robot_lost", robot=rid, step=self.step, **why)

    def _poll(self) -> None:
        """The main loop's housekeeping: log dropped reports; judge the tokens that vanished
        (through a router, a moment later: :mod:`agent.linkwatch`): gone while the router
        stayed, the robot left; gone with the router, it is unreachable, and lost only if
        it is not back :attr:`reconnect_grace_s` after this session reconnected."""
        dropped = self.q.dropped
        if dropped != self._dropped_logged:
            self.log.event(
                "queue_full", level="warning", dropped=dropped - self._dropped_logged,
                total=dropped, limit=self.q.maxsize, step=self.step,
            )  # fmt: skip
            self._dropped_logged = dropped
        if not self._pending or self.link is None:
            return
        now = time.monotonic()
        for rid, since in list(self._pending.items()):
            if now - since < SETTLE_S:
                continue
            if not self.link.explains(since):
                self._lose(rid)
            elif rid not in self._unreachable:
                self._unreachable.add(rid)
                self.log.event(
                    "robot_unreachable", level="warning", robot=rid, step=self.step,
                    reason="its token went with this session's router",
                )  # fmt: skip
            elif not self.link.cut_off and now - self.link.changed_at > self.reconnect_grace_s:
                self._lose(rid, reason=f"not back {self.reconnect_grace_s:g} s after the router")

    def _next(self, timeout: float) -> P.StateReport | None:
        """Housekeeping, then the next item of the queue handled (queue.Empty after
        ``timeout`` seconds); a state report to record, or None."""
        self._poll()
        return self._handle(self.q.get(timeout=timeout))

    def live(self) -> list[int]:
        """Robots taking part: alive and not paused or killed by a fault."""
        return [r for r, s in self.slots.items() if s.alive and r not in self.suspended]

    def _catch_up(self, rid: int) -> None:
        """Send a robot that comes back the sensing of every step it missed."""
        slot = self.slots[rid]
        first, last = slot.known_step + 1, len(self.sensing_log)
        for t in range(first, last + 1):
            self._put(P.sense_key(self.run, rid), self.sensing_log[t - 1][rid])
        slot.known_step = max(slot.known_step, last)
        self.log.event("catch_up", robot=rid, step=self.step, first=first, last=last)

    # ------------------------------------------------------------------ fault hooks
    def ident(self, robot: int) -> tuple[str, int] | None:
        return self.slots[robot].ident

    def suspend(self, robot: int) -> None:
        self.suspended.add(robot)

    def resume(self, robot: int) -> None:
        self.suspended.discard(robot)
        if self.slots[robot].alive and self.sensing_log:
            self._catch_up(robot)

    def wait_alive(self, robot: int, timeout_s: float) -> bool:
        return self._wait_liveliness(robot, True, timeout_s)

    def wait_gone(self, robot: int, timeout_s: float) -> bool:
        return self._wait_liveliness(robot, False, timeout_s)

    def _wait_liveliness(self, robot: int, alive: bool, timeout_s: float) -> bool:
        """Record reports until robot ``robot``'s token is (``alive``) or is not; False
        after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while self.slots[robot].alive != alive:
            if time.monotonic() > deadline:
                return False
            try:
                rep = self._next(0.2)
            except queue.Empty:
                continue
            if rep is not None:
                self._record(rep)
        return True

    def event(self, kind: str, **fields: Any) -> None:
        """Log an event (the fault injector's, a robot lost or back) and show it."""
        self.log.event(kind, **fields)
        self.observer.event(int(fields.get("step", self.step)), kind, fields)

    def _put(self, key: str, msg: Any) -> None:
        self.session.put(key, P.encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)

    # ------------------------------------------------------------------ the run
    def wait_for_joins(self) -> None:
        deadline = time.monotonic() + self.join_timeout_s
        while len(self.live()) < self.n:
            if time.monotonic() > deadline:
                raise RunAborted(
                    f"only {len(self.live())} of {self.n} robots joined in {self.join_timeout_s} s"
                )
            try:
                self._next(0.2)
            except queue.Empty:
                pass
            if self.progress:
                self.progress("joins", len(self.live()), self.n)

    def _collect(self, t: int, k: int, participants: set[int] | None = None) -> set[int]:
        """Wait for the reports of (t, k); returns the robots that reported. While reports
        are missing, the iteration is published again every :meth:`_retry_interval`
        (:meth:`_republish`); a report of another iteration, or a second one, is ignored.
        The report timeout runs from the start, and again from any change of this
        session's link to its router."""
        waiting = set(self.live()) if participants is None else set(participants) & set(self.live())
        reported: set[int] = set()
        energy, max_lambda = 0.0, 0.0
        early = self._early.pop((t, k), [])
        for old in [at for at in self._early if at < (t, k)]:
            del self._early[old]
        t0 = time.monotonic()
        retry_at = t0 + self._retry_interval()
        retried = False
        epoch = self.link.epoch if self.link is not None else 0
        while waiting:
            now = time.monotonic()
            changed = self.link.changed_at if self.link is not None else t0
            deadline = max(t0, changed) + self.report_timeout_s
            if self.link is not None and self.link.epoch != epoch and not self.link.cut_off:
                epoch = self.link.epoch  # reconnected: ask again soon (others reconnect too)
                retry_at = min(retry_at, now + RECONNECTED_RETRY_S)
            if now >= retry_at:
                self._republish(t, k, sorted(waiting))
                retried = True
                retry_at = now + self._retry_interval()
            try:
                rep = (
                    early.pop(0)
                    if early
                    else self._next(max(1e-3, min(0.5, deadline - now, retry_at - now)))
                )
            except queue.Empty:
                if time.monotonic() > deadline:
                    self.log.event("report_timeout", step=t, iteration=k, missing=sorted(waiting))
                    raise RunAborted(
                        f"robots {sorted(waiting)} did not report step {t} iteration {k}"
                    ) from None
                continue
            waiting &= set(self.live())
            if rep is not None and (rep.step, rep.iteration) > (t, k):
                self._early.setdefault((rep.step, rep.iteration), []).append(rep)
                continue  # a robot gone on ahead: its report is collected in its turn
            if rep is None or (rep.step, rep.iteration) != (t, k) or rep.robot not in waiting:
                continue
            self._record(rep)
            waiting.discard(rep.robot)
            reported.add(rep.robot)
            energy += rep.stats.energy
            max_lambda = max(max_lambda, rep.stats.max_lambda)
        if not retried:
            dt = time.monotonic() - t0
            self._iter_s = dt if self._iter_s == 0.0 else 0.8 * self._iter_s + 0.2 * dt
        self.observer.iteration(IterationView(t, k, energy, max_lambda))
        return reported

    def _retry_interval(self) -> float:
        """How long reports may be missing before the iteration is published again: at
        least :attr:`retry_s`, and several iterations' time."""
        return max(self.retry_s, 4.0 * self._iter_s)

    def _republish(self, t: int, k: int, robots: list[int]) -> None:
        """Reports of (t, k) are missing from ``robots``: a control, a report or a batch was
        lost (the router died, or this coordinator restarted). Publish again each one's
        sensing since its last report, the step's link state and the iteration: a robot
        that missed them runs it; one that ran it sends its report and batches again."""
        self.retries += 1
        cut = self.link is not None and self.link.cut_off
        self.log.event("republish", step=t, iteration=k, waiting=robots, cut_off=cut)
        if cut:
            return  # nobody would hear it; tried again in a while
        for r in robots:
            if r in self._pending:
                continue
            first = max(1, self.slots[r].last_report[0])
            for s in range(first, min(t, len(self.sensing_log)) + 1):
                self._put(P.sense_key(self.run, r), self.sensing_log[s - 1][r])
        if self._last_links is not None:
            self._put(P.ctl_key(self.run, "links"), self._last_links)
        if self._planned(t, k):
            assert self._last_iterate is not None
            self._put(P.ctl_key(self.run, "iterate"), self._last_iterate.sliced(k))

    def _open(self) -> None:
        run = self.run
        self._handles = [
            self.session.declare_queryable(P.join_key(run), self._on_join),
            self.session.declare_queryable(P.join_wildcard(run), self._on_join),
            self.session.liveliness().declare_subscriber(
                P.alive_wildcard(run), self._on_alive, history=True
            ),
            self.session.declare_subscriber(P.state_wildcard(run), self._on_state),
            self.session.declare_queryable(P.fault_key(run), self._on_fault),
        ]

    def execute(self) -> RunResult:
        """Run in the configured mode (resuming the journal's run if there is one to
        resume); returns the results."""
        res = self.resumed
        if res is not None:
            self._restore(res)  # before the tokens' history comes in
        resumed = None if res is None else {"events": res.events_done, "step": res.state["step"]}
        # logged first: a join answered by the queryables of _open comes after it
        self.log.event("start", config=self.cfg.to_dict(), run=self.run, resumed=resumed)
        self.link = RouterWatch(self.session)
        self._open()
        self._t_start = time.perf_counter()
        self.observer.start(self.cfg.to_dict() | {"backend": "zenoh"}, self.n)
        if res is not None:
            self.wait_for_known()
        else:
            if self.journal is not None:
                self._journal_reset()  # a fresh run: any older journal here goes
            self.wait_for_joins()
            self.log.event("all_joined", robots=self.live())
            self._join_s = time.perf_counter() - self._t_start
            self._checkpoint(0)  # the ids and the run instance, before anything else
        lockstep = self.cfg.mode != "async"
        if lockstep:
            self.run_lockstep(res.events_done if res is not None else 0)
        else:
            self.run_async()
        self.faults.finish(self.steps, self)
        if lockstep:
            self._stop()
        return self._results(self.cfg.mode)

    def _stop(self) -> None:
        """``Stop``, published again every :attr:`retry_s` until every robot still in the
        run has said bye or left (a Stop lost with the router would leave them waiting),
        for at most 10 s."""
        self._stopping = True
        msg = P.Stop(reason="run complete")
        self._put(P.ctl_key(self.run, "stop"), msg)
        deadline = time.monotonic() + min(10.0, self.report_timeout_s)
        again = time.monotonic() + self.retry_s
        while [r for r in self.live() if r not in self._byes]:
            now = time.monotonic()
            if now > deadline:
                break
            if now >= again:
                self._put(P.ctl_key(self.run, "stop"), msg)
                again = now + self.retry_s
            try:
                self._next(max(1e-3, min(0.1, deadline - now)))
            except queue.Empty:
                pass

    # ------------------------------------------------------------------ the journal
    def _scenario_id(self) -> dict[str, Any]:
        w = self.world
        return {"kind": type(w).__name__, "robots": self.n, "steps": self.steps, "seed": w.seed}

    def _load_journal(self) -> J.Resume | None:
        """The journal to resume from, or None (logged: none, or not this run's)."""
        assert self.journal is not None
        try:
            res = self.journal.load()
        except J.JournalError as e:
            self.log.event("journal_ignored", level="warning", reason=str(e))
            return None
        if res is None:
            self.log.event("journal_none", path=str(self.journal.path))
            return None
        why = J.check(res, self.run, self.cfg.to_dict(), self._scenario_id())
        if why is not None:
            self.log.event("journal_ignored", level="warning", reason=why)
            return None
        return res

    def _journal_state(self, events_done: int, complete: bool) -> dict[str, Any]:
        with self._lock:
            assigned = {str(r): list(v) for r, v in self._assigned.items()}
        slots = []
        for s in self.slots.values():
            d = {
                k: getattr(s, k)
                for k in (
                    "rid", "alive", "joined_at", "left_step", "sent_msgs", "sent_bytes",
                    "payload_bytes", "reports", "known_step", "ever_alive",
                )
            }  # fmt: skip
            d["ident"] = list(s.ident) if s.ident is not None else None
            d["last_report"] = list(s.last_report)
            slots.append(d)
        return {
            "run": self.run,
            "instance": self.instance,
            "config": J.plain(self.cfg.to_dict()),
            "scenario": J.plain(self._scenario_id()),
            "mode": "async" if self.cfg.mode == "async" else "lockstep",
            "complete": complete,
            "events_done": events_done,
            "step": self.step,
            "reported": sorted(self._reported),
            "slots": slots,
            "assigned": assigned,
            "suspended": sorted(self.suspended),
            "left": self.left,
            "rejoins": self.rejoins,
            "bad_inputs": self.bad_inputs,
            "retries": self.retries,
            "manual_faults": [[spec, step] for spec, step in self.manual_faults],
            "faults": J.faults_state(self.faults),
            "wall_s": self._wall(),
            "join_s": self._join_s,
        }

    def _journal_reset(self) -> None:
        assert self.journal is not None
        try:
            self.journal.reset()
        except OSError as e:
            self.log.event("journal_error", level="error", error=f"{type(e).__name__}: {e}")
            self._journal_error = True

    def _checkpoint(self, events_done: int, complete: bool = False) -> None:
        """Write the journal (a lockstep run): ``events_done`` events of the schedule are
        over. A journal that cannot be written is logged once; the run goes on."""
        if self.journal is None:
            return
        try:
            estimates = {r: s.estimates for r, s in self.slots.items() if s.estimates}
            self.journal.save(
                self._journal_state(events_done, complete), estimates, self._est_version
            )
        except (OSError, TypeError, ValueError) as e:
            if not self._journal_error:
                self.log.event("journal_error", level="error", error=f"{type(e).__name__}: {e}")
            self._journal_error = True

    def _journal_append(self, what: str, item: Any) -> None:
        if self.journal is None or self._journal_error:
            return
        try:
            self.journal.append(what, item)
        except OSError as e:
            self.log.event("journal_error", level="error", error=f"{type(e).__name__}: {e}")
            self._journal_error = True

    def _restore(self, res: J.Resume) -> None:
        """The journal's run state, before the session opens: every slot (a robot alive
        then is expected back, :meth:`wait_for_known`), the ids, the faults, the history."""
        st = res.state
        for d in st["slots"]:
            s = self.slots[int(d["rid"])]
            for k in ("joined_at", "left_step", "sent_msgs", "sent_bytes", "payload_bytes",
                      "reports", "known_step", "ever_alive"):  # fmt: skip
                setattr(s, k, d[k])
            s.ident = (str(d["ident"][0]), int(d["ident"][1])) if d["ident"] else None
            s.last_report = (int(d["last_report"][0]), int(d["last_report"][1]))
            s.estimates = dict(res.estimates.get(s.rid, {}))
            s.alive = False  # until its token is seen
            if d["alive"]:
                self._expected.add(s.rid)
                self._journal_idents[s.rid] = s.ident
        with self._lock:
            self._assigned = {int(r): (str(v[0]), int(v[1])) for r, v in st["assigned"].items()}
        self.suspended = set(st["suspended"])
        self.left, self.rejoins = list(st["left"]), list(st["rejoins"])
        self.bad_inputs, self.retries = int(st["bad_inputs"]), int(st["retries"])
        for spec, step in st["manual_faults"]:
            try:
                self.faults.add(dict(spec), int(step), self.steps)
                self.manual_faults.append((dict(spec), int(step)))
            except FaultError as e:
                self.log.event("journal_mismatch", fault=spec, reason=str(e))
        for why in J.restore_faults(self.faults, st["faults"]):
            self.log.event("journal_mismatch", reason=why)
        self.history = list(st["history"])
        self.step = int(st["step"])  # (the replay of the schedule's events sets it again)
        self._reported = set(st["reported"])
        self._wall_before = float(st["wall_s"])
        self._join_s = st["join_s"]
        self._journal_digests = list(st["sensing"])
        self._est_version = int(st.get("estimates_version") or 0)

    def wait_for_known(self) -> None:
        """Resuming: wait for the robots that were in the run to show their tokens (they
        kept their graphs: no join, no catch-up); one not back in the join timeout has
        left (if none is, the run is over: RunAborted)."""
        deadline = time.monotonic() + self.join_timeout_s
        expected = sorted(self._expected)
        while self._expected and time.monotonic() < deadline:
            try:
                self._next(0.2)
            except queue.Empty:
                pass
        for rid in sorted(self._expected):
            self._lose(rid, reason="not back after the coordinator's restart")
        self._expected.clear()
        self.log.event("resumed", robots=self.live(), step=self.step)
        if expected and not any(self.slots[r].alive for r in expected):
            raise RunAborted(
                f"resuming: none of robots {expected} is back after {self.join_timeout_s} s"
            )

    def _wall(self) -> float:
        return self._wall_before + time.perf_counter() - self._t_start

    # ------------------------------------------------------------------ events
    def _sense(self, t: int, replay: bool = False) -> None:
        """``Sense(t)``: faults of the step boundary, the world moves, each live robot gets
        its sensing; the robots' neighbours (while they share a remote edge: for ever, or,
        when the scenario's robots slide a window of W timesteps, while one observed the other
        in the last W steps). ``replay``: a resumed run's step, already done (no fault
        acts, nothing is published)."""
        self.step = t
        if not replay:
            self.faults.begin_step(t, self)
            self._checkpoint(self._events_done)  # the boundary's faults are journaled now
        sensing = self.world.advance()
        self.sensing_log.append(sensing)
        if self.journal is not None:
            self._digests.append(J.sensing_digest(sensing))
            if not replay:
                self._journal_append("sensing", self._digests[-1])
        live = set() if replay else set(self.live())
        for s in sensing:
            if s.robot in live:
                self._put(P.sense_key(self.run, s.robot), s)
                self.slots[s.robot].known_step = t
            for o in s.observations:
                self._last_seen[s.robot][o.target] = t
                self._last_seen[o.target][s.robot] = t
        w = self.world.window
        self._nbrs[t] = {
            i: {j for j, tl in v.items() if w is None or tl > t - w}
            for i, v in self._last_seen.items()
        }
        self._nbrs.pop(t - 2, None)

    def _links(self, t: int, replay: bool = False) -> None:
        """``Links(t)``: the channel of step t (faults included), published (``replay``:
        not published)."""
        cfg, channel = self.cfg, self.channel
        parts, robot_loss, impair, link_loss, bursts = self.faults.channel(t)
        self._bursts = bursts
        channel.update(
            self.world.positions(),
            partitions=parts,
            robot_loss=np.array(robot_loss),
            link_loss=link_loss,
        )
        unlimited = (
            cfg.channel.comm_range is None
            and not cfg.channel.partitions
            and parts is None
            and channel.own is None
        )
        up = None if unlimited else [self._reach(s) for s in range(self.n)]
        groups = [list(g) for g in (parts if parts is not None else cfg.channel.partitions)]
        self._last_links = P.LinkState(
            step=t,
            loss=cfg.channel.loss,
            seed=cfg.channel.seed,
            up=up,
            partitions=groups,
            impair=[
                P.Impairment(robot=r, loss=v[0], delay_ms=v[1], jitter_ms=v[2])
                for r, v in sorted(impair.items())
            ],
            bursts=bursts,
        )
        if not replay:
            self._put(P.ctl_key(self.run, "links"), self._last_links)

    def _reach(self, s: int) -> P.Reach:
        """Whom robot ``s`` reaches this step, with each link's path loss if there is one."""
        peers = np.array([r for r in np.flatnonzero(self.channel.up[s]) if r != s], np.int64)
        return P.Reach(
            robot=s, peers=[int(r) for r in peers], loss=self.channel.reach_loss(s, peers)
        )

    def _record(self, rep: P.StateReport) -> None:
        """Count a robot's report (in lockstep once: a report sent again, or one of an
        iteration before its last, is ignored)."""
        slot = self.slots[rep.robot]
        if self.cfg.mode != "async":
            at = (rep.step, rep.iteration)
            if at <= slot.last_report:
                return
            slot.last_report = at
        slot.reports += 1
        slot.sent_msgs += rep.stats.sent_msgs
        slot.sent_bytes += rep.stats.sent_bytes
        slot.payload_bytes += rep.stats.sent_payload_bytes
        if rep.estimates:
            slot.estimates = dict(rep.estimates)
            self._est_version += 1

    def _drain_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            try:
                rep = self._next(left)
            except queue.Empty:
                return
            if rep is not None:
                self._record(rep)

    def _step_done(self, t: int, history: list[dict[str, Any]]) -> None:
        """``StepDone(t)``: the step's metrics into the history, shown, and the results so
        far written (``complete`` false)."""
        history.append({"step": t, "metrics": self._metrics(t)})
        self._journal_append("history", history[-1])
        self.log.event("step_done", step=t, metrics=history[-1]["metrics"], live=self.live())
        robots = self._complete(t)
        if robots:
            gT, gS, gM = self.world.truth()
            self.observer.step(
                StepView(
                    step=t,
                    robots=robots,
                    estimates=Estimates(*self._estimate_arrays(robots)),
                    truth=Estimates(gT[robots, : t + 1], gS[robots], gM[robots]),
                    sensing=self.sensing_log[t - 1],
                    up=self.channel.up.copy(),
                    metrics=history[-1]["metrics"],
                    loss=self.channel.loss_of(*np.ogrid[: self.n, : self.n]),
                    info=self._pose_info(robots),
                    bursts=list(self._bursts),
                )
            )
        if t < self.steps:
            self._result(t, complete=False).write(self.out)

    def _pose_info(self, robots: list[int]) -> np.ndarray | None:
        """The current pose's belief information the robots reported (None: one did not)."""
        info = [self.slots[r].estimates.get("T_WB_info") for r in robots]
        return None if any(x is None for x in info) else np.stack(info)

    def run_lockstep(self, start: int = 0) -> list[dict[str, Any]]:
        """The schedule's events over Zenoh: a step's first ``Iterate`` publishes the plan of
        its iterations (:meth:`_plan`: per iteration and robot, the senders whose batches of
        the ``Deliver`` before it the channel passes); the reports of every robot taking
        part, collected in turn, close each iteration. ``start``: the events already over
        (a resumed run: they are replayed without publishing, :meth:`_replay`). Returns the
        history; the journal is written after each step's sensing, each iteration and each
        step's end."""
        iters = self.cfg.gbp.iters_per_step
        sched = S.Schedule(self.steps, iters, window=self.world.window)
        history = self.history
        expect: dict[int, list[int]] | None = None
        for i, ev in enumerate(sched.events()):
            self._events_done = i
            if i < start:
                self._replay(ev)
                continue
            if isinstance(ev, S.Sense):
                self._sense(ev.step)
                self._checkpoint(i + 1)
            elif isinstance(ev, S.Links):
                self._links(ev.step)
            elif isinstance(ev, S.Deliver) and not self._on_plan(ev.step, ev.iteration):
                # the agents take these batches in themselves; the next Iterate names them
                # (within a step's plan, while every robot of it reports, the plan has)
                self._last_iterate = None
                expect = self._expect(
                    set(self.live()),
                    self._reported,
                    self._nbrs[ev.step],
                    self.channel.up,
                    self.channel.robot_loss,
                    ev.step,
                    ev.iteration,
                )
            elif isinstance(ev, S.Iterate):
                t, k = ev.step, ev.iteration
                if not self._planned(t, k):
                    if expect is None:
                        expect = {r: [] for r in self.live()}
                    self._last_iterate = self._plan(t, k, iters, expect)
                    self._put(P.ctl_key(self.run, "iterate"), self._last_iterate)
                    self.iterates += 1
                    expect = None
                assert self._last_iterate is not None
                self._reported = self._collect(t, k, set(self._last_iterate.robots.tolist()))
                self._checkpoint(i + 1)
                if self.progress:
                    self.progress("iterations", (t - 1) * iters + k + 1, self.steps * iters)
            elif isinstance(ev, S.StepDone):
                self._step_done(ev.step, history)
                self._checkpoint(i + 1)
            self._events_done = i + 1
        return history

    def _on_plan(self, t: int, k: int) -> bool:
        """Whether the plan covers the iteration after (t, k) and every robot it names
        reported (t, k) (else the rest of the step is planned again: a robot was lost)."""
        it = self._last_iterate
        if it is None or not self._planned(t, k + 1):
            return False
        return self._reported == set(it.robots.tolist())

    def _planned(self, t: int, k: int) -> bool:
        """Whether the published plan covers iteration (t, k)."""
        it = self._last_iterate
        return it is not None and it.step == t and it.iteration <= k <= it.last

    def _plan(self, t: int, k: int, iters: int, expect: dict[int, list[int]]) -> P.Iterate:
        """Iterations k to the step's last: the first waits for ``expect`` (the senders of
        the iteration before that the channel delivered); each later one for the senders
        among the taking part whose batches the channel delivers, as the Deliver events in
        between would find them when every robot taking part reports (:meth:`_expect`)."""
        robots = set(expect)
        plan = [expect]
        for j in range(k, iters - 1):
            plan.append(
                self._expect(robots, robots, self._nbrs[t], self.channel.up,
                             self.channel.robot_loss, t, j)
            )  # fmt: skip
        return P.Iterate.plan(t, k, plan)

    def _replay(self, ev: S.Event) -> None:
        """An event a resumed run had already done: the world and the channel are brought
        to it (nothing is published, no fault acts); each step's sensing must be the one
        the journal recorded."""
        if isinstance(ev, S.Sense):
            self._sense(ev.step, replay=True)
            want = self._journal_digests or []
            t = ev.step
            if t > len(want) or want[t - 1] != self._digests[t - 1]:
                raise RunAborted(
                    f"resuming: the world's sensing of step {t} is not the journal's "
                    "(another world, or a world that does not replay from its seed)"
                )
        elif isinstance(ev, S.Links):
            self._links(ev.step, replay=True)

    def run_async(self) -> list[dict[str, Any]]:
        """Free-running: the world steps every ``iters / rate`` seconds; robots iterate at
        their own pace on whatever has arrived. Returns the history."""
        period = self.cfg.gbp.iters_per_step / self.cfg.rate_hz
        history = self.history
        for t in range(1, self.steps + 1):
            self._sense(t)
            self._links(t)
            self._drain_for(period)
            if t > 1:
                self._step_done(t - 1, history)
            if self.progress:
                self.progress("steps", t, self.steps)
        self._put(P.ctl_key(self.run, "stop"), P.Stop(reason="run complete"))
        T = self.steps
        deadline = time.monotonic() + self.report_timeout_s
        while time.monotonic() < deadline:
            if set(self.live()) <= set(self._complete(T)):
                break
            self._drain_for(0.1)
        self._step_done(T, history)
        return history

    def _result(self, t: int, complete: bool) -> RunResult:
        """The results as of step ``t`` (``complete``: the run is over)."""
        gt = self.world.truth()
        init = dead_reckoning(self.world.priors, self.sensing_log)
        done = self._complete(t)
        everyone = done == list(range(self.n))
        initial = metrics(*(x[done] for x in init), *(x[done] for x in gt)) if done else {}
        return RunResult(
            config=self.cfg.to_dict() | {"backend": "zenoh"},
            initial=initial,
            final=self._metrics(t),
            history=list(self.history),
            wall_s=self._wall(),
            traffic=self._traffic(self.cfg.gbp.iters_per_step),
            extra={
                "left": self.left,
                "join_s": self._join_s,
                "bad_inputs": self.bad_inputs,
                "faults": self.faults.records(),
                "rejoined": self.rejoins,
                "per_robot_final": self._per_robot(t),
                "steps_done": t,
                "retries": self.retries,
                "iterates": self.iterates,
                "dropped_reports": self.q.dropped,
                "resumed_at": None if self.resumed is None else self.resumed.state["step"],
            },
            estimates=Estimates(*self._estimate_arrays(done)) if everyone and complete else None,
            complete=complete,
        )

    def _results(self, mode: str) -> RunResult:
        """The final results, written (``results.json``, ``estimates.npz``; the journal
        marked complete)."""
        res = self._result(self.steps, complete=True)
        self._save_estimates()
        res.write(self.out)
        self._checkpoint(self._events_done, complete=True)
        self.log.event("done", wall_s=res.wall_s, final=res.final, mode=mode)
        self.observer.close(res, self.world.truth())
        return res

    def _expect(self, live, reported, nbrs, up, robot_loss, t, k) -> dict[int, list[int]]:  # noqa: ANN001
        """For each robot taking part in the next iteration, the senders whose batches of
        iteration (t, k) the channel delivered. Only robots that reported (t, k) sent any;
        a robot that did not take part in (t, k) (it was away) expects none."""
        cfg = self.cfg
        out: dict[int, list[int]] = {}
        for r in sorted(live):
            if r not in reported:
                out[r] = []
                continue
            snd = np.array(sorted(s for s in nbrs[r] if s in reported), dtype=np.int64)
            if len(snd) == 0:
                out[r] = []
                continue
            loss = combined_loss(cfg.channel.loss, robot_loss, self.channel.own, snd, r)
            loss = with_bursts(loss, self._bursts, cfg.channel.seed, snd, r, t, k)
            ok = delivered(up, loss, cfg.channel.seed, snd, r, t, k)
            out[r] = [int(s) for s in snd[ok]]
        return out

    def _per_robot(self, t: int) -> dict[str, Any]:
        """Final T_WB error of each robot whose estimates cover steps 0..t."""
        gT = self.world.truth()[0]
        out = {}
        for r in self._complete(t):
            out[str(r)] = {"T_WB": pose_rmse(self.slots[r].estimates["T_WB"], gT[r, : t + 1])}
        return out

    def _estimate_arrays(self, robots: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        e = [self.slots[r].estimates for r in robots]
        return (
            np.stack([x["T_WB"] for x in e]),
            np.stack([x["T_BS"] for x in e]),
            np.stack([x["t_BM"] for x in e]),
        )

    def _complete(self, t: int) -> list[int]:
        """Robots whose latest estimates cover steps 0..t."""
        return [r for r, s in self.slots.items() if len(s.estimates.get("T_WB", ())) == t + 1]

    def _metrics(self, t: int) -> dict[str, Any]:
        robots = self._complete(t)
        if not robots:
            return {}
        T_WB, T_BS, t_BM = self._estimate_arrays(robots)
        gT, gS, gM = self.world.truth()
        return metrics(T_WB, T_BS, t_BM, gT[robots, : t + 1], gS[robots], gM[robots])

    def _traffic(self, iters: int) -> dict[str, Any]:
        per = {
            str(r): {
                "sent_msgs": s.sent_msgs,
                "sent_bytes": s.sent_bytes,
                "payload_bytes": s.payload_bytes,
                "reports": s.reports,
            }
            for r, s in self.slots.items()
        }
        total_iters = max(1, self.steps * iters)
        sm = sum(s.sent_msgs for s in self.slots.values())
        sb = sum(s.sent_bytes for s in self.slots.values())
        pb = sum(s.payload_bytes for s in self.slots.values())
        return {
            "messages_per_robot_per_iter": sm / self.n / total_iters,
            "bytes_per_robot_per_iter": sb / self.n / total_iters,
            "payload_bytes_per_robot_per_iter": pb / self.n / total_iters,
            "wire_over_payload": sb / pb if pb else 0.0,
            "per_robot": per,
        }

    def _save_estimates(self) -> None:
        robots = [r for r in range(self.n) if "T_WB" in self.slots[r].estimates]
        arrays = {}
        for r in robots:
            for k, v in self.slots[r].estimates.items():
                arrays[f"{k}_{r}"] = v
        np.savez(self.out / "estimates.npz", **arrays)

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        if self.journal is not None:
            self.journal.close()
        for h in self._handles:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.log.close()
