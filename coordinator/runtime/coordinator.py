"""The coordinator process: the world, the channel and run control, over Zenoh.

It answers join queries (assigning ids; a restarted robot may ask for its old one),
watches every robot's liveliness token, and drives the run in lockstep: for each step it
moves the world, publishes the link state and each robot's own sensing, then for each
iteration publishes ``iterate`` naming, per robot, the senders whose batches of the
previous iteration the channel delivered, and waits until every live robot has reported.
A robot whose token disappears is dropped from the run at once; the run goes on and the
results say who left and when.

The run follows the one :class:`~coordinator.runs.schedule.Schedule` of the in-process runner:
the same events, here published to the agents and waited for.

Faults (:mod:`coordinator.runtime.faults`) are applied at step boundaries by a FaultInjector, from
a schedule or by hand (a query on ``ctl/fault``, see ``swarm fault``). A robot that is
paused or killed is left out of the lockstep at once; a robot that comes back (a restart:
it rejoins under its old id; or a thawed or reconnected one) is sent the sensing of every
step it missed (the coordinator keeps the world's sensing history) and takes part again
from the next iteration, expecting no batches of the iteration it missed.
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
from agent.transport import link_loss
from coordinator.runs import schedule as S
from coordinator.runs.config import RunConfig
from coordinator.runs.metrics import metrics, pose_rmse
from coordinator.runs.observe import IterationView, Observer, StepView
from coordinator.runs.result import RunResult
from coordinator.runtime.faults import FaultError, FaultInjector
from coordinator.world.channel import Channel, delivered
from coordinator.world.scenario import Estimates, Scenario, dead_reckoning
from coordinator.world.simulated import World


class RunAborted(RuntimeError):
    pass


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
    ) -> None:
        """``scenario``: what to play (default: the simulated world of ``cfg.world``), e.g.
        the MR.CLAM replay (:class:`coordinator.world.mrclam.MrclamScenario`)."""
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
        self.q: queue.Queue[tuple[str, Any]] = queue.Queue()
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

    # ------------------------------------------------------------------ callbacks
    def _query_message(self, query: zenoh.Query, cls: type, what: str) -> Any | None:
        """The query's payload as a ``cls`` message; None (logged as bad input, counted) if
        it is not one."""
        try:
            payload = query.payload
            msg = P.decode(bytes(payload.to_bytes()) if payload is not None else b"")
            if not isinstance(msg, cls):
                raise P.ProtocolError(
                    f"{what}: expected {cls.model_fields['kind'].default}, got {msg.kind}"
                )
        except P.ProtocolError as e:
            self.bad_inputs += 1
            self.log.event("bad_input", key=str(query.key_expr), reason=str(e))
            return None
        return msg

    def _on_join(self, query: zenoh.Query) -> None:
        req = self._query_message(query, P.JoinRequest, "join")
        if req is None:
            return
        with self._lock:
            rid = self._assign(req)
        if rid is None:
            self.log.event("join_refused", hostname=req.hostname, pid=req.pid, reason="swarm full")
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
        query.reply(P.join_key(self.run), P.encode(rep))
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

    def _assign(self, req: P.JoinRequest) -> int | None:
        ident = (req.hostname, req.pid)
        for rid, who in self._assigned.items():
            if who == ident:
                return rid  # a retried query
        if req.want_id is not None and 0 <= req.want_id < self.n:
            if not self.slots[req.want_id].alive or self._assigned.get(req.want_id) is None:
                self._assigned[req.want_id] = ident
                return req.want_id
        for rid in range(self.n):
            if rid not in self._assigned:
                self._assigned[rid] = ident
                return rid
        return None

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            pk = P.parse(str(sample.key_expr))
        except P.KeyExprError as e:
            self.log.event("bad_input", key=str(sample.key_expr), reason=str(e))
            return
        self.q.put(("alive", (pk.robot, sample.kind == zenoh.SampleKind.PUT)))

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.q.put(("state", (str(sample.key_expr), bytes(sample.payload.to_bytes()))))

    # ------------------------------------------------------------------ helpers
    def _handle(self, item: tuple[str, Any]) -> P.StateReport | None:
        kind, val = item
        if kind == "alive":
            rid, up = val
            slot = self.slots.get(rid)
            if slot is None:
                return None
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
                slot.alive = False
                slot.left_step = self.step
                with self._lock:
                    self._assigned.pop(rid, None)
                self.left.append({"robot": rid, "step": self.step, "t": time.time()})
                self.event("robot_lost", robot=rid, step=self.step)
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
            self.log.event("bye", robot=msg.robot, reason=msg.reason)
        return None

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
        deadline = time.monotonic() + timeout_s
        while not self.slots[robot].alive:
            if time.monotonic() > deadline:
                return False
            try:
                rep = self._handle(self.q.get(timeout=0.2))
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
                self._handle(self.q.get(timeout=0.2))
            except queue.Empty:
                pass
            if self.progress:
                self.progress("joins", len(self.live()), self.n)

    def _collect(self, t: int, k: int, participants: set[int] | None = None) -> set[int]:
        """Wait for the reports of (t, k); returns the robots that reported."""
        waiting = set(self.live()) if participants is None else set(participants) & set(self.live())
        reported: set[int] = set()
        energy, max_lambda = 0.0, 0.0
        deadline = time.monotonic() + self.report_timeout_s
        while waiting:
            try:
                item = self.q.get(timeout=max(1e-3, min(0.5, deadline - time.monotonic())))
            except queue.Empty:
                if time.monotonic() > deadline:
                    self.log.event("report_timeout", step=t, iteration=k, missing=sorted(waiting))
                    raise RunAborted(
                        f"robots {sorted(waiting)} did not report step {t} iteration {k}"
                    ) from None
                continue
            rep = self._handle(item)
            waiting &= set(self.live())
            if rep is None or (rep.step, rep.iteration) != (t, k):
                continue
            self._record(rep)
            waiting.discard(rep.robot)
            reported.add(rep.robot)
            energy += rep.stats.energy
            max_lambda = max(max_lambda, rep.stats.max_lambda)
        self.observer.iteration(IterationView(t, k, energy, max_lambda))
        return reported

    def _open(self) -> None:
        run = self.run
        self._handles = [
            self.session.declare_queryable(P.join_key(run), self._on_join),
            self.session.liveliness().declare_subscriber(
                P.alive_wildcard(run), self._on_alive, history=True
            ),
            self.session.declare_subscriber(P.state_wildcard(run), self._on_state),
            self.session.declare_queryable(P.fault_key(run), self._on_fault),
        ]

    def execute(self) -> RunResult:
        """Run in the configured mode; returns the results."""
        self._open()
        t_start = time.perf_counter()
        self.log.event("start", config=self.cfg.to_dict(), run=self.run)
        self.observer.start(self.cfg.to_dict() | {"backend": "zenoh"}, self.n)
        self.wait_for_joins()
        self.log.event("all_joined", robots=self.live())
        t_joined = time.perf_counter()
        lockstep = self.cfg.mode != "async"
        history = self.run_lockstep() if lockstep else self.run_async()
        self.faults.finish(self.steps, self)
        if lockstep:
            self._put(P.ctl_key(self.run, "stop"), P.Stop(reason="run complete"))
        return self._results(t_start, t_joined, history, self.cfg.mode)

    # ------------------------------------------------------------------ events
    def _sense(self, t: int) -> None:
        """``Sense(t)``: faults of the step boundary, the world moves, each live robot gets
        its sensing; the robots' neighbours (while they share a remote edge: for ever, or,
        when the scenario's robots slide a window of W timesteps, while one observed the other
        in the last W steps)."""
        self.step = t
        self.faults.begin_step(t, self)
        sensing = self.world.advance()
        self.sensing_log.append(sensing)
        live = set(self.live())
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

    def _links(self, t: int) -> None:
        """``Links(t)``: the channel of step t (faults included), published."""
        cfg, channel = self.cfg, self.channel
        parts, robot_loss, impair = self.faults.channel(t)
        channel.update(self.world.positions(), partitions=parts, robot_loss=np.array(robot_loss))
        unlimited = cfg.channel.comm_range is None and not cfg.channel.partitions and parts is None
        up = (
            None
            if unlimited
            else [
                P.Reach(robot=s, peers=[int(r) for r in np.flatnonzero(channel.up[s]) if r != s])
                for s in range(self.n)
            ]
        )
        groups = [list(g) for g in (parts if parts is not None else cfg.channel.partitions)]
        self._put(
            P.ctl_key(self.run, "links"),
            P.LinkState(
                step=t,
                loss=cfg.channel.loss,
                seed=cfg.channel.seed,
                up=up,
                partitions=groups,
                impair=[
                    P.Impairment(robot=r, loss=v[0], delay_ms=v[1], jitter_ms=v[2])
                    for r, v in sorted(impair.items())
                ],
            ),
        )

    def _record(self, rep: P.StateReport) -> None:
        slot = self.slots[rep.robot]
        slot.reports += 1
        slot.sent_msgs += rep.stats.sent_msgs
        slot.sent_bytes += rep.stats.sent_bytes
        slot.payload_bytes += rep.stats.sent_payload_bytes
        if rep.estimates:
            slot.estimates = dict(rep.estimates)

    def _drain_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            try:
                rep = self._handle(self.q.get(timeout=left))
            except queue.Empty:
                return
            if rep is not None:
                self._record(rep)

    def _step_done(self, t: int, history: list[dict[str, Any]]) -> None:
        history.append({"step": t, "metrics": self._metrics(t)})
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
                )
            )

    def _pose_info(self, robots: list[int]) -> np.ndarray | None:
        """The current pose's belief information the robots reported (None: one did not)."""
        info = [self.slots[r].estimates.get("T_WB_info") for r in robots]
        return None if any(x is None for x in info) else np.stack(info)

    def run_lockstep(self) -> list[dict[str, Any]]:
        """The schedule's events over Zenoh: ``Iterate`` names, per robot, the senders whose
        batches of the previous ``Deliver`` the channel passed; the reports of every live
        robot close an iteration. Returns the history."""
        iters = self.cfg.gbp.iters_per_step
        sched = S.Schedule(self.steps, iters, window=self.world.window)
        history: list[dict[str, Any]] = []
        reported: set[int] = set()
        expect: dict[int, list[int]] | None = None
        for ev in sched.events():
            if isinstance(ev, S.Sense):
                self._sense(ev.step)
            elif isinstance(ev, S.Links):
                self._links(ev.step)
            elif isinstance(ev, S.Deliver):
                # the agents take these batches in themselves; the next Iterate names them
                expect = self._expect(
                    set(self.live()),
                    reported,
                    self._nbrs[ev.step],
                    self.channel.up,
                    self.channel.robot_loss,
                    ev.step,
                    ev.iteration,
                )
            elif isinstance(ev, S.Iterate):
                t, k = ev.step, ev.iteration
                if expect is None:
                    expect = {r: [] for r in self.live()}
                self._put(P.ctl_key(self.run, "iterate"), P.Iterate.of(t, k, expect))
                reported = self._collect(t, k, set(expect))
                expect = None
                if self.progress:
                    self.progress("iterations", (t - 1) * iters + k + 1, self.steps * iters)
            elif isinstance(ev, S.StepDone):
                self._step_done(ev.step, history)
        return history

    def run_async(self) -> list[dict[str, Any]]:
        """Free-running: the world steps every ``iters / rate`` seconds; robots iterate at
        their own pace on whatever has arrived. Returns the history."""
        period = self.cfg.gbp.iters_per_step / self.cfg.rate_hz
        history: list[dict[str, Any]] = []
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

    def _results(self, t_start, t_joined, history, mode) -> RunResult:  # noqa: ANN001
        gt = self.world.truth()
        init = dead_reckoning(self.world.priors, self.sensing_log)
        alive_end = self._complete(self.steps)
        complete = alive_end == list(range(self.n))
        res = RunResult(
            config=self.cfg.to_dict() | {"backend": "zenoh"},
            initial=metrics(*(x[alive_end] for x in init), *(x[alive_end] for x in gt)),
            final=self._metrics(self.steps),
            history=history,
            wall_s=time.perf_counter() - t_start,
            traffic=self._traffic(self.cfg.gbp.iters_per_step),
            extra={
                "left": self.left,
                "join_s": t_joined - t_start,
                "bad_inputs": self.bad_inputs,
                "faults": self.faults.records(),
                "rejoined": self.rejoins,
                "per_robot_final": self._per_robot(self.steps),
            },
            estimates=Estimates(*self._estimate_arrays(alive_end)) if complete else None,
        )
        self._save_estimates()
        self.log.event("done", wall_s=res.wall_s, final=res.final, mode=mode)
        self.observer.close(res, gt)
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
            loss = cfg.channel.loss
            if robot_loss is not None and np.any(robot_loss > 0):
                loss = link_loss(cfg.channel.loss, robot_loss[snd], robot_loss[r])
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
        for h in self._handles:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.log.close()
