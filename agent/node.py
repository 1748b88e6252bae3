"""``swarm-agent``: one robot as its own OS process, talking only through Zenoh.

Life of an agent: open a session (settings from flags or ``SWARM_*`` environment
variables), ask the coordinator for an id (a query on ``swarm/<run>/ctl/join``), declare
its liveliness token, then follow the coordinator's controls:

- ``links``: the channel state for this step (who this robot can reach, loss, seed);
- ``sense`` (its own key): grow the local graph with this step's measurements;
- ``iterate`` (t, k to k'): for each iteration in turn, wait for the batches of the
  previous one from the senders it names for it (a timeout turns a missing one into a
  logged loss), store them, run one GBP iteration, send one batch per neighbour, report
  statistics (and estimates at a step's end); no control comes between the iterations.
  An ``iterate`` that does not name this robot (it is paused, or catching up) is skipped;
- ``stop``: say bye and leave.

With a journal directory (:mod:`agent.journal`) it records every Sense it applies and its
graph at the end of each step; a restarted agent reads it, asks for its old id, rebuilds
its graph exactly and catches up on the steps it missed (the coordinator resends them).

Zenoh callbacks only queue (a bounded queue: the oldest GBP batches go first, a control
never); the main thread does all the work, so a busy numpy loop never stalls the network
threads. A peer's batch is used only if it passes the inbox's checks (a belief, on edges the
peer holds a side of, not a replay: :class:`agent.transport.Inbox`, docs/design/security.md);
a refused one is logged and counted per peer. The session is closed on every way out.
Every event goes to this robot's JSON-lines log.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import zenoh  # noqa: E402

import protocol as P  # noqa: E402
from agent import siblings  # noqa: E402
from agent.credentials import Credentials, CredentialsError  # noqa: E402
from agent.credentials import load as load_credentials  # noqa: E402
from agent.envsettings import (  # noqa: E402
    ArgumentParser,
    EnvError,
    apply_env_defaults,
    check_unknown,
    source,
    version,
)
from agent.exchange import (  # noqa: E402
    SenderCheck,
    encode_outgoing,
    incoming,
    outgoing_stacked,
)
from agent.gbp.settings import GBPSettings  # noqa: E402
from agent.journal import Journal, JournalState, RestoreError, restore  # noqa: E402
from agent.jsonlog import JsonLog  # noqa: E402
from agent.linkwatch import SETTLE_S, RouterWatch  # noqa: E402
from agent.robot import Robot  # noqa: E402
from agent.session import (  # noqa: E402
    ROUTER_TIMEOUT_HELP,
    RouterUnreachableError,
    Security,
    wait_for_router,
    zenoh_config,
)
from agent.transport import (  # noqa: E402
    DelayLine,
    Inbox,
    LinkView,
    PeerCounts,
    ReceiveQueue,
)
from agent.view import View, open_view  # noqa: E402


@dataclass(frozen=True)
class AgentConfig:
    run: str = "default"
    mode: str = "client"  # peer | client
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    log_dir: Path | None = None
    want_id: int | None = None
    journal_dir: Path | None = None
    join_timeout_s: float = 60.0
    batch_timeout_s: float = 30.0
    idle_timeout_s: float = 300.0
    router_timeout_s: float = 30.0
    connect_setting: str = "--connect"  # where ``connect`` came from (for error messages)
    health_file: Path | None = None  # touched by the main loop (a container health check)
    credentials: Credentials | None = None  # its identity (None: an unauthenticated bench)
    credentials_file: Path | None = None  # credentials still to come (await_credentials)
    credentials_wait_s: float = 0.0
    credentials_setting: tuple[str, str] = ("--credentials", "--want-id")
    belief_checks: bool = True  # the checks of docs/design/security.md (off: to measure them)
    processes: int = 1  # robots this command runs, each its own forked process (siblings.py)

    def zenoh_config(self) -> zenoh.Config:
        security = Security(credentials=self.credentials) if self.credentials else None
        return zenoh_config(self.mode, self.connect, self.listen, security=security)

    @property
    def join_key(self) -> str:
        """Its own join key when its credentials name its robot, else the anonymous one."""
        rid = self.credentials.robot if self.credentials is not None else None
        return P.join_key(self.run, rid)


def peak_rss_mb() -> float:
    """This process's peak resident memory. ``VmHWM`` rather than ``ru_maxrss``: Linux
    carries ``ru_maxrss`` across fork and exec, so a child started from a large parent
    would report the parent's peak."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def private_memory_mb() -> float | None:
    """Memory only this process holds now (``Private_Clean + Private_Dirty`` of
    ``/proc/self/smaps_rollup``): a forked agent's resident set also counts the pages it
    still shares with its parent; None where the file does not exist."""
    try:
        with open("/proc/self/smaps_rollup", encoding="ascii") as f:
            kb = sum(
                float(line.split()[1])
                for line in f
                if line.startswith(("Private_Clean:", "Private_Dirty:"))
            )
        return kb / 1024.0
    except (OSError, ValueError, IndexError):
        return None


class Stopped(Exception):
    pass


class Agent:
    def __init__(self, cfg: AgentConfig, session: zenoh.Session) -> None:
        self.cfg = cfg
        self.session = session
        self.q = ReceiveQueue(report=self._queue_report)
        self.robot: Robot | None = None
        self.id: int | None = None
        self.log = JsonLog(None, "agent")
        self.links = LinkView()
        self.inbox = Inbox(check=self._sender_check, report=self._inbox_report)
        self.inbox.CHECKS = cfg.belief_checks
        self.rejections: dict[str, int] = {}  # check -> batches it refused
        self.counts: dict[int, PeerCounts] = {}
        self.bad_inputs = 0
        self.iters_per_step = 30
        self._subs: list[Any] = []
        self._gbp_pubs: dict[str, Any] = {}
        self._gbp_keys: dict[int, str] = {}  # peer -> the key of its batches from this robot
        self._token: Any = None
        self._pending_sense: dict[int, P.Sense] = {}
        self.dead: set[int] = set()  # peers whose liveliness token vanished
        self.journal = Journal(cfg.journal_dir) if cfg.journal_dir else None
        self.prior: JournalState | None = self.journal.load(cfg.run) if self.journal else None
        self.delay_line: DelayLine | None = None
        self.restored_from: int | None = None
        self._beat_at = 0.0
        self.view: View = View()  # the live view of its belief, if the coordinator asks
        # an Iterate asked again (lost messages, a restarted coordinator): _repeated
        self._doing: tuple[int, int] | None = None  # the iteration under way
        self._done: tuple[int, int] | None = None  # the last one reported
        # the reports as sent and the batches put, of the current step's iterations and the
        # last of the step before (:meth:`_keep`)
        self._reports: dict[tuple[int, int], bytes] = {}
        self._plan: P.Iterate | None = None  # the newest Iterate of the step
        self._sent: dict[tuple[int, int], list[tuple[str, bytes]]] = {}
        self.resent = 0  # Iterates answered again
        # whether a peer's token vanished or this session's router did (agent.linkwatch)
        self.link = RouterWatch(session) if session is not None else None
        self._alive_gen: dict[int, int] = {}  # per peer: its token's changes so far

    def beat(self) -> None:
        """Touch the health file (at most every 2 s): proof that the main loop runs."""
        if self.cfg.health_file is None:
            return
        now = time.monotonic()
        if now - self._beat_at < 2.0:
            return
        self._beat_at = now
        with contextlib.suppress(OSError):
            self.cfg.health_file.touch()

    # ------------------------------------------------------------------ plumbing
    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            rid = P.parse(str(sample.key_expr)).robot
        except P.KeyExprError:
            return
        gen = self._alive_gen[rid] = self._alive_gen.get(rid, 0) + 1
        if sample.kind != zenoh.SampleKind.DELETE:
            self.dead.discard(rid)
        elif self.link is None or not self.link.via_router:
            self.dead.add(rid)
        else:  # judged a moment later: the peer left, or our router went (agent.linkwatch)
            since = time.monotonic()

            def judge() -> None:
                if self._alive_gen.get(rid) == gen and not self.link.explains(since):
                    self.dead.add(rid)

            timer = threading.Timer(SETTLE_S, judge)
            timer.daemon = True
            timer.start()

    def _enqueue(self, sample: zenoh.Sample) -> None:
        """The Zenoh callback: queue (key, bytes); a payload over the size limit is counted
        and dropped before it is copied."""
        key = str(sample.key_expr)
        payload = sample.payload
        if len(payload) > P.MAX_MESSAGE_BYTES:
            self.q.refuse(key, len(payload))
            return
        self.q.put(key, payload.to_bytes())

    def _queue_report(self, event: str, fields: dict[str, Any]) -> None:
        """:class:`ReceiveQueue`'s drops and refusals (from a Zenoh thread, rate-limited)."""
        self.log.event(event, robot=self.id, **fields)

    def _sender_check(self) -> SenderCheck | None:
        """What a peer may send on, as this robot's graph has it now (the inbox's check)."""
        if self.robot is None or self.id is None:
            return None
        return SenderCheck(self.robot.graph, self.id)

    def _inbox_report(self, what: str, sender: int, step: int, it: int, why: Any) -> None:
        """A batch the inbox did not take: counted per sender; a rejection is logged
        (``batch_rejected``, with the check and the reason), a drop too (``batch_dropped``),
        a duplicate (a retransmission) only counted."""
        c = self.counts.get(sender)
        if c is None:
            c = self.counts[sender] = PeerCounts()
        if what == "duplicate":
            c.duplicates += 1
            return
        if what == "dropped":
            c.dropped += 1
        else:
            c.rejected += 1
            self.rejections[why.check] = self.rejections.get(why.check, 0) + 1
        self.log.event(
            "batch_rejected" if what == "rejected" else "batch_dropped",
            robot=self.id,
            sender=sender,
            step=step,
            iteration=it,
            check=why.check,
            reason=why.reason,
        )

    def _decode(self, key: str, data: bytes) -> Any | None:
        try:
            pk = P.parse(key)
            msg = P.decode(data)
            P.check_key(msg, pk)
            return msg
        except (P.ProtocolError, P.KeyExprError) as e:
            self.bad_inputs += 1
            sender = None
            try:
                sender = P.parse(key).sender
            except Exception:  # noqa: BLE001
                pass
            self.log.event("bad_input", key=key, sender=sender, reason=str(e), robot=self.id)
            return None

    def join(self) -> P.JoinReply:
        cred = self.cfg.credentials
        want = cred.robot if cred is not None and cred.robot is not None else self.cfg.want_id
        resume = None
        if self.prior is not None:
            want = self.prior.robot if want is None else want
            resume = self.prior.last_step if want == self.prior.robot else None
        req = P.JoinRequest(
            hostname=socket.gethostname(), pid=os.getpid(), want_id=want, resume_step=resume
        )
        deadline = time.monotonic() + self.cfg.join_timeout_s
        key = self.cfg.join_key
        while time.monotonic() < deadline:
            for reply in self.session.get(key, payload=P.encode(req), timeout=2.0):
                if reply.ok is None:
                    continue
                try:
                    msg = P.decode(bytes(reply.ok.payload.to_bytes()))
                except P.ProtocolError as e:
                    self.log.event("bad_input", key="join", reason=str(e))
                    continue
                if not isinstance(msg, P.JoinReply):
                    continue
                if cred is None or msg.robot_id == want:
                    return msg
                why = f"join reply: robot_id {msg.robot_id} is not {want}"
                self.log.event("bad_input", key=key, reason=why)
            time.sleep(0.2)
        raise TimeoutError(f"no coordinator answered on {key} in {self.cfg.join_timeout_s} s")

    def start(self, rep: P.JoinReply) -> None:
        self.id = rep.robot_id
        run = self.cfg.run
        log_path = (
            self.cfg.log_dir / f"agent-{rep.robot_id:03d}.jsonl" if self.cfg.log_dir else None
        )
        self.log = JsonLog(log_path, f"agent-{rep.robot_id}")
        control = dict(rep.settings.get("control", {}))
        settings = GBPSettings(**rep.settings.get("gbp", {}))
        self.iters_per_step = settings.iters_per_step
        self.mode = str(control.get("mode", "lockstep"))
        self.rate_hz = float(control.get("rate_hz", 20.0))
        robot = rep.settings.get("robot", {})
        self.robot = Robot(
            rep.robot_id,
            rep.prior,
            settings,
            window=robot.get("window"),
            window_prior=robot.get("window_prior", "joint"),
        )
        self.view = open_view(rep.settings.get("view"), self.id, self.iters_per_step, self.log)
        instance = str(control.get("instance", ""))
        restored = self._restore(rep, instance)
        self.pub_state = self.session.declare_publisher(
            P.state_key(run, self.id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for key in (P.ctl_wildcard(run), P.sense_key(run, self.id), P.gbp_inbox(run, self.id)):
            self._subs.append(
                self.session.declare_subscriber(
                    key, zenoh.handlers.Callback(self._enqueue, indirect=False)
                )
            )
        self._subs.append(
            self.session.liveliness().declare_subscriber(
                P.alive_wildcard(run), self._on_alive, history=True
            )
        )
        self._token = self.session.liveliness().declare_token(P.alive_key(run, self.id))
        self.log.event(
            "joined",
            robot=self.id,
            run=run,
            n_robots=rep.n_robots,
            settings=rep.settings,
            hostname=socket.gethostname(),
            restored=restored,
        )

    def _restore(self, rep: P.JoinReply, instance: str) -> dict[str, Any] | None:
        """Rebuild the graph from the journal if it is this robot's in this run instance;
        else start a new journal. Returns what was restored (for the log)."""
        if self.journal is None:
            return None
        st = self.prior
        if st is None or st.robot != rep.robot_id or st.instance != instance:
            self.journal.reset(self.cfg.run, instance, rep.robot_id)
            return None
        r = self.robot
        t0 = time.perf_counter()
        state_ok = False
        for s in st.senses:
            if st.state is not None and s.step == st.state_step + 1 and not state_ok:
                state_ok = self._restore_state(st)
            r.sense(s)
        if st.state is not None and st.state_step == r.t and not state_ok:
            state_ok = self._restore_state(st)
        self.journal.adopt(st)
        self.restored_from = r.t
        info = {
            "senses": len(st.senses),
            "step": r.t,
            "state_step": st.state_step if state_ok else None,
            "ms": 1e3 * (time.perf_counter() - t0),
        }
        return info

    def _restore_state(self, st: JournalState) -> bool:
        assert st.state is not None
        try:
            restore(self.robot, st.state)
            return True
        except RestoreError as e:
            self.log.event("journal_mismatch", robot=self.id, reason=str(e))
            return False

    # ------------------------------------------------------------------ main loop
    def serve(self) -> None:
        if self.mode == "async":
            self.serve_async()
            return
        idle_deadline = time.monotonic() + self.cfg.idle_timeout_s
        while True:
            self.beat()
            try:
                key, data = self.q.get(timeout=1.0)
            except queue.Empty:
                if time.monotonic() > idle_deadline:
                    raise TimeoutError("no control from the coordinator") from None
                continue
            idle_deadline = time.monotonic() + self.cfg.idle_timeout_s
            self._dispatch(key, data)

    def _dispatch(self, key: str, data: bytes) -> None:
        if self._take_gbp(key, data):
            return
        msg = self._decode(key, data)
        if msg is not None:
            self._dispatch_msg(key, data, msg)

    def _take_gbp(self, key: str, data: bytes) -> bool:
        """The fast path of a GBP batch from a known sender (:meth:`Inbox.take`): True if
        it is stored; else it takes the full decode."""
        got = self.inbox.take(key, data)
        if got is None:
            return False
        sender, n_msgs = got  # n_msgs: 0 if the batch was refused (reported)
        c = self.counts.get(sender)
        if c is None:
            c = self.counts[sender] = PeerCounts()
        c.recv_msgs += n_msgs
        c.recv_bytes += len(data)
        return True

    def _dispatch_msg(self, key: str, data: bytes, msg: Any) -> None:
        if isinstance(msg, P.GbpBatch):
            if msg.receiver != self.id:
                self.bad_inputs += 1
                self.log.event("bad_input", key=key, sender=msg.sender, reason="receiver is not me")
                return
            stored = self.inbox.add(msg, data, key)  # its key takes the fast path from now on
            c = self.counts.setdefault(msg.sender, PeerCounts())
            c.recv_msgs += stored
            c.recv_bytes += len(data)
        elif isinstance(msg, P.Sense):
            if self.robot is not None and msg.step <= self.robot.t:
                return  # a resent step this robot has already (a catch-up after a rejoin)
            self._pending_sense[msg.step] = msg
            self._apply_sense()
        elif isinstance(msg, P.LinkState):
            self.links = LinkView.from_msg(msg, self.id)
        elif isinstance(msg, P.Iterate):
            self._iterate(msg)
        elif isinstance(msg, P.Stop):
            raise Stopped(msg.reason)

    def serve_async(self) -> None:
        """Free-running: iterate at ``rate_hz`` on whatever has arrived."""
        r = self.robot
        assert r is not None and self.id is not None
        period = 1.0 / self.rate_hz
        k = 0
        step_seen = r.t
        next_tick = time.monotonic()
        idle_deadline = time.monotonic() + self.cfg.idle_timeout_s
        try:
            while True:
                timeout = max(0.0, next_tick - time.monotonic())
                try:
                    key, data = self.q.get(timeout=timeout)
                    idle_deadline = time.monotonic() + self.cfg.idle_timeout_s
                    if self._take_gbp(key, data):
                        continue
                    msg = self._decode(key, data)
                    if isinstance(msg, P.Sense) and r.t >= 1:
                        self._report(r.t, k, None, final=True)  # estimates of the step just ended
                    if msg is not None:
                        self._dispatch_msg(key, data, msg)
                    continue
                except queue.Empty:
                    pass
                if time.monotonic() > idle_deadline:
                    raise TimeoutError("no control from the coordinator")
                self.beat()
                next_tick += period
                if r.t < 1:
                    continue
                if r.t != step_seen:
                    step_seen, k = r.t, 0
                incoming(r.graph, self.inbox.release((1 << 62, 1 << 62)))
                st = r.iterate(r.t, k)
                sent = self._send(r.t, k)
                self._report(r.t, k, st, final=False, sent=sent)
                k += 1
        except Stopped:
            self._report(r.t, k, None, final=True)
            raise

    def _apply_sense(self) -> None:
        r = self.robot
        assert r is not None
        while r.t + 1 in self._pending_sense:
            s = self._pending_sense.pop(r.t + 1)
            r.sense(s)
            if self.journal is not None:
                self.journal.add_sense(s)
            self.log.event(
                "step",
                robot=self.id,
                step=s.step,
                observations=len(s.observations),
                observed_by=list(s.observed_by),
                landmarks=len(s.landmarks),
            )

    def _wait_for(self, prev: tuple[int, int], expect: Callable[[], list[int]]) -> list[int]:
        """Process the queue until every batch of ``prev`` that ``expect()`` names is in
        (and passes the inbox's sender check); returns the senders still missing at the
        timeout. ``expect`` is asked again after every message: a newer plan of the step
        (a robot lost meanwhile) may name fewer."""
        deadline = time.monotonic() + self.cfg.batch_timeout_s
        missing = self._missing(prev, expect())
        while missing and time.monotonic() < deadline:
            self.beat()
            try:
                key, data = self.q.get(timeout=max(1e-3, min(0.2, deadline - time.monotonic())))
                self._dispatch(key, data)
            except queue.Empty:
                pass
            missing = self._missing(prev, expect())
        return sorted(set(expect()) - self.inbox.senders(*prev) - self.dead)

    def _missing(self, prev: tuple[int, int], expect: list[int]) -> set[int]:
        """Expected senders of ``prev`` whose batch is not in: while some have sent nothing,
        by what arrived; then by what passes the sender check (checked once, all at once)."""
        want = set(expect) - self.dead
        missing = want - self.inbox.arrived(*prev)
        return missing or want - self.inbox.senders(*prev)

    def _repeated(self, t: int, k: int) -> bool:
        """Whether Iterate (t, k) is one this robot has run, or is running: the coordinator
        asks again when reports are missing (a control, a report or a batch was lost, with
        the router; or the coordinator restarted, its journal behind this robot). This robot
        then sends again what it has put since: its batches from the iteration before
        (t, k) on (the input peers still waiting may lack) and its reports from (t, k) on;
        nothing is iterated twice (the bytes are the same: a peer that has them keeps the
        first). An Iterate older than what it keeps (:meth:`_keep`): ignored."""
        cur = self._doing or self._done
        if cur is None or (t, k) > cur:
            return False
        prev = self._before(t, k)
        if self._reports and (t, k) < min(self._reports):
            return True  # older than anything kept
        batches = [b for at in sorted(self._sent) if at >= prev for b in self._sent[at]]
        reports = [d for at, d in sorted(self._reports.items()) if at >= (t, k)]
        for key, data in batches:
            self._put_gbp(key, data)
        for data in reports:
            self.pub_state.put(data)
        self.resent += 1
        self.log.event(
            "resend", robot=self.id, step=t, iteration=k, batches=len(batches),
            reports=len(reports),
        )  # fmt: skip
        return True

    def _before(self, t: int, k: int) -> tuple[int, int]:
        """The iteration before (t, k): the previous step's last for a step's first."""
        return (t, k - 1) if k > 0 else (t - 1, self.iters_per_step - 1)

    def _keep(self, store: dict[tuple[int, int], Any]) -> None:
        """Forget all but the last ``iters_per_step + 1`` iterations of ``store``."""
        for old in sorted(store)[: -(self.iters_per_step + 1)]:
            del store[old]

    def _iterate(self, msg: P.Iterate) -> None:
        """Iterations ``msg.iteration`` to ``msg.last`` of step ``msg.step``, one after the
        other, each once the batches the step's newest plan names for it are in. A plan
        that comes while an iteration is under way (the coordinator planned the rest of the
        step again: a robot taking part was lost) replaces the one it runs by."""
        assert self.id is not None
        t, k0 = msg.step, msg.iteration
        if not msg.includes(self.id):
            return  # left out of these iterations (paused, or not yet caught up)
        if self._plan is None or (t, k0) >= (self._plan.step, self._plan.iteration):
            self._plan = msg
        if self._repeated(t, k0) or self._doing is not None:
            return  # asked again: sent again, not iterated twice; or under way: goes on
        k = k0
        while self._plan.step == t and k <= self._plan.last:
            self._iterate_one(t, k)
            k += 1

    def _expected(self, t: int, k: int) -> list[int]:
        """The senders the newest plan names for iteration (t, k) (none if it has none)."""
        p = self._plan
        assert self.id is not None
        if p is None or p.step != t or not p.iteration <= k <= p.last:
            return []
        return p.expected(self.id, k)

    def _iterate_one(self, t: int, k: int) -> None:
        r = self.robot
        assert r is not None and self.id is not None
        self._doing = (t, k)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        deadline = time.monotonic() + self.cfg.batch_timeout_s
        while r.t < t:  # the step's sensing must be in before its first iteration
            try:
                key, data = self.q.get(timeout=max(1e-3, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"no sensing for step {t} (have step {r.t})") from None
            self._dispatch(key, data)
        prev = self._before(t, k)
        plan, want = self._plan, self._expected(t, k)

        def expect() -> list[int]:  # the newest plan's (one a lost robot made is smaller)
            nonlocal plan, want
            if self._plan is not plan:
                plan, want = self._plan, self._expected(t, k)
            return want

        missing = self._wait_for(prev, expect)
        if missing:
            self.log.event("batch_timeout", robot=self.id, step=t, iteration=k, missing=missing)
        released = self.inbox.release(prev)
        recv = incoming(r.graph, released)
        t1 = time.perf_counter()
        st = r.iterate(t, k)
        t2 = time.perf_counter()
        sent = self._send(t, k)
        if self.delay_line is not None:
            # lockstep: report only once the delayed batches are out, so that "reported"
            # still means "sent" (a robot frozen right after its report loses nothing)
            self.delay_line.drain(self.cfg.batch_timeout_s)
        t3 = time.perf_counter()
        self._report(
            t,
            k,
            st,
            final=k == self.iters_per_step - 1,
            sent=sent,
            recv=recv,
            timing={
                "peers": sent[4],
                "wait_ms": 1e3 * (t1 - t0),
                "gbp_ms": 1e3 * (t2 - t1),
                "send_ms": 1e3 * (t3 - t2),
            },
            cpu_start=c0,
        )

    def _send(self, t: int, k: int) -> tuple[int, int, int, int, dict[str, dict[str, int]]]:
        """One batch per neighbour (possibly empty), unless the channel drops it."""
        r = self.robot
        assert r is not None and self.id is not None
        out = encode_outgoing(outgoing_stacked(r.graph, self.id, t, k), self.id, t, k)
        sent_msgs = sent_bytes = dropped = payload = 0
        per_peer: dict[str, dict[str, int]] = {}
        put: list[tuple[str, bytes]] = []  # what went on the wire, to send again if asked
        self._sent[(t, k)] = put
        self._keep(self._sent)
        for i, peer in enumerate(out.receivers):  # every neighbour, in id order
            n_msgs = out.messages[i]
            c = self.counts.setdefault(peer, PeerCounts())
            if not self.links.delivered(self.id, peer, t, k):
                c.dropped_batches += 1
                dropped += n_msgs
                per_peer[str(peer)] = {"dropped": n_msgs}
                continue
            data = out.batch(i)
            key = self._gbp_keys.get(peer)
            if key is None:
                key = self._gbp_keys[peer] = P.gbp_key(self.cfg.run, peer, self.id)
            delay = self.links.delay_s(self.id, peer, t, k)
            if delay > 0.0:
                if self.delay_line is None:
                    self.delay_line = DelayLine(self._put_gbp)
                self.delay_line.send(delay, key, data)
                per_peer.setdefault(str(peer), {})["delay_ms"] = round(1e3 * delay, 3)
            else:
                self._put_gbp(key, data)
            put.append((key, data))
            c.sent_msgs += n_msgs
            c.sent_bytes += len(data)
            sent_msgs += n_msgs
            sent_bytes += len(data)
            size = 8 * out.floats[i]
            payload += size
            per_peer.setdefault(str(peer), {}).update(sent=n_msgs, bytes=len(data), payload=size)
        return sent_msgs, sent_bytes, dropped, payload, per_peer

    def _put_gbp(self, key: str, data: bytes) -> None:
        pub = self._gbp_pubs.get(key)
        if pub is None:  # one publisher per neighbour: the route is resolved once
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._gbp_pubs[key] = pub
        pub.put(data)

    def _report(
        self,
        t: int,
        k: int,
        st: Any,
        final: bool,
        sent: tuple | None = None,
        recv: int | None = None,
        timing: dict[str, Any] | None = None,
        cpu_start: float | None = None,
    ) -> None:
        """Publish the state report of iteration ``(t, k)`` (with the estimates when
        ``final``, after saving the journal state) and log the iteration. ``st`` None: no
        iteration ran, only the estimates go out. ``recv``, ``timing`` and ``cpu_start``
        (thread CPU time at the iteration's start): lockstep's extra counters and log
        fields."""
        r = self.robot
        assert r is not None and self.id is not None
        est = None
        if final:
            est = {"T_WB": r.T_WB(), "T_BS": r.T_BS(), "t_BM": r.t_BM()}
            est["T_WB_info"] = r.pose_info()  # the current pose's belief, for the observers
        if final and self.journal is not None:
            self.journal.save_state(r)
        sm, sb, dr, pl, _ = sent if sent is not None else (0, 0, 0, 0, {})
        stats = P.IterationStats(
            energy=st.energy if st else 0.0,
            max_lambda=st.max_lambda if st else 0.0,
            n_factors=st.n_factors if st else 0,
            n_vars=sum(v.t.n for v in r.graph.vars.values()),
            sent_msgs=sm,
            sent_bytes=sb,
            recv_msgs=recv or 0,
            dropped_msgs=dr,
            sent_payload_bytes=pl,
        )
        data = P.encode(
            P.StateReport(robot=self.id, step=t, iteration=k, stats=stats, estimates=est)
        )
        self.pub_state.put(data)
        self._reports[(t, k)] = data
        self._keep(self._reports)
        self._done, self._doing = (t, k), None
        self.view.report(r, t, k, st, final)
        if st is None:
            return
        fields: dict[str, Any] = {
            "energy": st.energy,
            "max_lambda": st.max_lambda,
            "active": st.n_active,
        }
        if recv is not None:
            fields["recv"] = recv
        fields.update(sent=sm, sent_bytes=sb, dropped=dr, **(timing or {}))
        if cpu_start is not None:
            fields["cpu_ms"] = 1e3 * (time.thread_time() - cpu_start)
        self.log.event("iteration", robot=self.id, step=t, iteration=k, **fields)

    def _traffic(self) -> dict[str, dict[str, int]]:
        """Per peer: its :class:`PeerCounts`, ``dropped`` with the batches the receive queue
        dropped (peer -1: keys without a robot id)."""
        out = {p: dict(vars(c)) for p, c in self.counts.items()}
        for p, n in self.q.drops()[0].items():
            out.setdefault(p, dict(vars(PeerCounts())))["dropped"] += n
        return {str(p): c for p, c in sorted(out.items())}

    def close(self, reason: str) -> None:
        try:
            if self.delay_line is not None:
                self.delay_line.close()
            self.view.close()
            if self.id is not None:
                self.pub_state.put(P.encode(P.Bye(robot=self.id, reason=reason)))
                rss_mb = peak_rss_mb()
                self.log.event(
                    "bye",
                    robot=self.id,
                    reason=reason,
                    bad_inputs=self.bad_inputs + sum(self.q.drops()[1].values()),
                    max_rss_mb=rss_mb,
                    private_mb=private_memory_mb(),
                    cpu_s=round(sum(os.times()[:2]), 3),
                    traffic=self._traffic(),
                    rejected=dict(sorted(self.rejections.items())),
                )
        finally:
            self.log.close()


def parse_args(argv: list[str] | None) -> AgentConfig:
    env = os.environ
    p = ArgumentParser(
        prog="swarm-agent",
        description="one robot of the swarm; every option is also a SWARM_* environment "
        "variable (--join-timeout: SWARM_JOIN_TIMEOUT)",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s (gbp-swarm) {version()}")
    p.add_argument("--run", default="default", help="the run's name (its Zenoh keys)")
    p.add_argument(
        "--mode", default="client", choices=["peer", "client"], help="Zenoh session mode"
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help="Zenoh endpoint to connect to, repeatable (env SWARM_CONNECT or SWARM_ROUTER, "
        "comma-separated) (default: tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--listen", action="append", default=None, help="Zenoh endpoint to listen on (repeatable)"
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=None,
        help="folder of its agent-<id>.jsonl log (default: $SWARM_OUT/<run>/logs, else none)",
    )
    p.add_argument("--journal-dir", type=Path, default=None, help="its journal, to restart from")
    p.add_argument(
        "--want-id",
        type=int,
        default=None,
        help="ask for this robot id [integer] (default: none, any free one)",
    )
    p.add_argument(
        "--credentials",
        type=Path,
        default=None,
        help='its credentials file, mode 600 ({"user": "robot-<id>", "password": ...}; '
        "its id comes from the user name) (default: none, an unauthenticated bench)",
    )
    p.add_argument(
        "--belief-checks",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="check every received batch's values, edges and order (docs/design/security.md); "
        "--no-belief-checks only to measure what they cost",
    )
    p.add_argument(
        "--credentials-wait",
        type=float,
        default=0.0,
        help="wait this long for the --credentials file to appear [s] (0: it must exist)",
    )
    p.add_argument(
        "--join-timeout", type=float, default=60.0, help="wait for the coordinator's id [s]"
    )
    p.add_argument(
        "--batch-timeout",
        type=float,
        default=30.0,
        help="wait for a peer's batch before it counts as lost [s]",
    )
    p.add_argument("--router-timeout", type=float, default=30.0, help=ROUTER_TIMEOUT_HELP)
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help="run this many robots, each its own process forked from this one after the "
        "imports (agent/siblings.py: credentials robot-<k>.json, journal <dir>/<k>) [count]",
    )
    p.add_argument(
        "--health-file",
        type=Path,
        default=None,
        help="a file the main loop touches every few seconds, for health checks",
    )
    try:
        check_unknown(env)
        applied = apply_env_defaults(p, env, rename={"connect": "-", "listen": "-"})
    except EnvError as e:
        p.error(str(e))
    a = p.parse_args(argv)
    connect_setting = "--connect"
    if a.connect is None:
        for name in ("SWARM_CONNECT", "SWARM_ROUTER"):
            if env.get(name):
                a.connect = [e for e in env[name].split(",") if e]
                connect_setting = name
                break
    if a.log_dir is None and env.get("SWARM_OUT"):
        a.log_dir = Path(env["SWARM_OUT"]) / a.run / "logs"
    for flag, dest in (
        ("--join-timeout", "join_timeout"),
        ("--batch-timeout", "batch_timeout"),
        ("--router-timeout", "router_timeout"),
    ):
        v = getattr(a, dest)
        if not v > 0:
            p.error(f"{source(flag, dest, v, applied)}: must be > 0, got {v}")
    if a.processes < 1:
        p.error(f"{source('--processes', 'processes', a.processes, applied)}: must be >= 1")
    if a.processes > 1 and a.want_id is not None:
        p.error(
            f"{source('--want-id', 'want_id', a.want_id, applied)}: one id for "
            f"{a.processes} robots (--processes)"
        )
    if a.want_id is not None and a.want_id < 0:
        p.error(f"{source('--want-id', 'want_id', a.want_id, applied)}: must be >= 0")
    try:
        P.join_key(a.run)
    except P.KeyExprError as e:
        p.error(f"{source('--run', 'run', a.run, applied)}: {e}")
    cred = None
    where = source("--credentials", "credentials", a.credentials, applied)
    want_where = source("--want-id", "want_id", a.want_id, applied)
    if not a.credentials_wait >= 0:
        wait_where = source("--credentials-wait", "credentials_wait", a.credentials_wait, applied)
        p.error(f"{wait_where}: must be >= 0, got {a.credentials_wait}")
    if a.processes > 1 and a.credentials is not None and a.credentials_wait == 0:
        p.error(f"{where}: several robots (--processes) wait for their files: --credentials-wait")
    if (
        a.processes == 1
        and a.credentials is not None
        and (a.credentials.exists() or a.credentials_wait == 0)
    ):
        try:
            cred = robot_identity(a.credentials, a.want_id, where, want_where)
        except ValueError as e:
            p.error(str(e))
    return AgentConfig(
        run=a.run,
        mode=a.mode,
        connect=tuple(a.connect or ("tcp/127.0.0.1:7447",)),
        listen=tuple(a.listen or ()),
        log_dir=a.log_dir,
        want_id=a.want_id,
        journal_dir=a.journal_dir,
        join_timeout_s=a.join_timeout,
        batch_timeout_s=a.batch_timeout,
        router_timeout_s=a.router_timeout,
        connect_setting=connect_setting,
        health_file=a.health_file,
        credentials=cred,
        credentials_file=a.credentials if cred is None else None,
        credentials_wait_s=a.credentials_wait,
        credentials_setting=(where, want_where),
        belief_checks=a.belief_checks,
        processes=a.processes,
    )


def robot_identity(path: Path, want_id: int | None, where: str, want_where: str) -> Credentials:
    """A robot's credentials from ``path``; ValueError naming the setting if the file is
    unusable, not a robot's, or another robot's than ``want_id``."""
    try:
        cred = load_credentials(path)
    except CredentialsError as e:
        raise ValueError(f"{where}: {e}") from None
    if cred.robot is None:
        raise ValueError(f"{where}: user {cred.user!r} is not a robot's (robot-<id>)")
    if want_id is not None and want_id != cred.robot:
        raise ValueError(f"{want_where}: the credentials are robot {cred.robot}'s")
    return cred


def await_credentials(cfg: AgentConfig) -> AgentConfig:
    """``cfg`` with the credentials of ``cfg.credentials_file`` once it exists (they are
    handed to a container after it starts: ``swarm compose-run``); ValueError naming the
    setting after ``credentials_wait_s`` seconds."""
    path = cfg.credentials_file
    if path is None:
        return cfg
    deadline = time.monotonic() + cfg.credentials_wait_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise ValueError(
                f"{cfg.credentials_setting[0]}: no such file after {cfg.credentials_wait_s:g} s"
            )
        time.sleep(0.2)
    time.sleep(0.2)  # the file is written whole by one tar extraction; let it land
    cred = robot_identity(path, cfg.want_id, *cfg.credentials_setting)
    return dataclasses.replace(cfg, credentials=cred, credentials_file=None)


def _raise_stop(signum: int, _frame: Any) -> None:
    raise Stopped(f"signal {signum}")


def main(argv: list[str] | None = None, sibling: int | None = None) -> int:
    """``swarm-agent``: one robot; with ``--processes K`` K robots, each a forked child
    that runs this again as ``sibling`` k (:mod:`agent.siblings`)."""
    cfg = parse_args(argv)
    if sibling is not None:
        cfg = siblings.as_sibling(cfg, sibling)
    elif cfg.processes > 1:
        return siblings.run(cfg.processes, lambda k: main(argv, sibling=k))
    zenoh.init_log_from_env_or("warn")
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    try:  # cheap checks first: a bad setting fails at once, before the kernels load
        cfg = await_credentials(cfg)
        wait_for_router(cfg.connect, cfg.router_timeout_s, cfg.connect_setting)
    except (RouterUnreachableError, ValueError) as e:
        print(f"swarm-agent: {e}", file=sys.stderr)
        return 2
    from agent.warmup import main as warm

    warm()  # load (or compile once) the kernels before joining the swarm
    session = zenoh.open(cfg.zenoh_config())
    agent = Agent(cfg, session)
    agent.beat()
    reason = "done"
    code = 0
    try:
        agent.start(agent.join())
        agent.serve()
    except Stopped as e:
        reason = str(e)
    except Exception as e:  # noqa: BLE001 - log every way out, then exit non-zero
        reason = f"error: {type(e).__name__}: {e}"
        agent.log.event("error", robot=agent.id, reason=reason)
        print(f"swarm-agent: {reason}", file=sys.stderr)
        code = 1
    finally:
        try:
            agent.close(reason)
        finally:
            session.close()
    return code


if __name__ == "__main__":
    sys.exit(main())
