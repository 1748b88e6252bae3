"""In-process runs: every robot an object on one shared graph, an in-memory channel.

The fast path for sweeps and tests. The robots are :class:`agent.robot.Robot`, the class an
agent process runs; the shared graph batches every robot's factors of one type into one
array operation, while remote edges (an observation factor to the observed robot's marker)
still pass through the channel between iterations. :func:`run_schedule` drives them with the
one :class:`~coordinator.runs.schedule.Schedule` the coordinator process drives agents with.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import protocol as P
from agent import window
from agent.gbp.graph import FactorGraph, IterStats
from agent.gbp.settings import GBPSettings
from agent.robot import Robot
from coordinator.runs import schedule as S
from coordinator.runs.config import RunConfig
from coordinator.runs.metrics import metrics
from coordinator.runs.observe import IterationView, Observer, StepView
from coordinator.runs.result import Metrics, RunResult
from coordinator.world.channel import Channel
from coordinator.world.scenario import Estimates, Scenario, dead_reckoning
from coordinator.world.simulated import World


@dataclass
class Swarm:
    """A scenario's robots on one shared graph, and what they have sensed."""

    scenario: Scenario
    graph: FactorGraph
    robots: list[Robot]
    sensing: list[list[P.Sense]] = field(default_factory=list)

    @classmethod
    def of(cls, scenario: Scenario, settings: GBPSettings, windowed: bool = True) -> Swarm:
        """``windowed=False``: no sliding window even if the scenario's robots have one (the
        centralised baselines keep the whole graph)."""
        graph = FactorGraph(settings)
        robots = [
            Robot(
                i,
                prior,
                settings,
                graph,
                window=scenario.window if windowed else None,
                window_prior=scenario.window_prior,
                defer_slide=True,
            )
            for i, prior in enumerate(scenario.priors)
        ]
        return cls(scenario, graph, robots)

    def sense(self) -> list[P.Sense]:
        """The scenario's next step, fed to every robot."""
        step = self.scenario.advance()
        self.sensing.append(step)
        for r in self.robots:
            r.sense(step[r.id])
        return step

    def sense_all(self) -> Swarm:
        """Every remaining step, no iterations: the whole graph (the batch baselines')."""
        while len(self.sensing) < self.scenario.steps:
            self.sense()
        return self

    def estimates(self) -> Estimates:
        T_WB, T_BS, t_BM = zip(*(r.estimates() for r in self.robots), strict=True)
        return Estimates(np.stack(T_WB), np.stack(T_BS), np.stack(t_BM))

    def metrics(self) -> Metrics:
        """The results schema's ``M`` of the current estimates against the truth so far."""
        return metrics(*self.estimates(), *self.scenario.truth())

    def initial(self) -> Estimates:
        return dead_reckoning(self.scenario.priors, self.sensing)

    def view(self, step: int, up: np.ndarray, m: Metrics) -> StepView:
        """What an observer is shown after ``step``."""
        return StepView(
            step=step,
            robots=[r.id for r in self.robots],
            estimates=self.estimates(),
            truth=self.scenario.truth(),
            sensing=self.sensing[-1] if self.sensing else [],
            up=up.copy(),
            metrics=m,
            info=self.pose_info(),
        )

    def pose_info(self) -> np.ndarray:
        """Each robot's belief information of its current pose, (N, d, d)."""
        return np.stack([r.pose_info() for r in self.robots])


@dataclass
class IterationInfo:
    """What a per-iteration callback of :func:`run_schedule` is handed after every iteration.

    ``step`` and ``iteration`` are the keys the iteration ran under (the dropout and channel
    decisions depend on them); ``count`` the number of iterations so far (1-based); ``stats``
    the engine's :class:`agent.gbp.graph.IterStats`. :meth:`metrics` computes the schema's
    ``M`` now (not free: it reads every robot's estimates, so call it only when needed)."""

    step: int
    iteration: int
    count: int
    stats: IterStats
    swarm: Swarm

    def metrics(self) -> Metrics:
        return self.swarm.metrics()


@dataclass
class Counters:
    delivered: int = 0
    max_lambda: float = 0.0
    max_size: dict[str, int] = field(default_factory=lambda: {"vars": 0, "factors": 0, "edges": 0})


def run_schedule(
    swarm: Swarm,
    sched: S.Schedule,
    channel: Channel,
    progress: Callable[[int, int], None] | None = None,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    observer: Observer | None = None,
) -> tuple[list[dict[str, Any]], Counters]:
    """Play ``sched`` on ``swarm``; returns the history (metrics at every ``StepDone``)
    and the counters. ``observer`` sees every iteration and step."""
    history: list[dict[str, Any]] = []
    c = Counters()
    count, total = 0, sched.total_iterations
    graph, robots = swarm.graph, swarm.robots
    for ev in sched.events():
        if isinstance(ev, S.Sense):
            swarm.sense()
        elif isinstance(ev, S.Slide):
            window.slide(robots, ev.leaving)
        elif isinstance(ev, S.Deliver):
            c.delivered += graph.deliver_local(ev.step, ev.iteration, channel.delivered)
        elif isinstance(ev, S.Links):
            channel.update(swarm.scenario.positions())
        elif isinstance(ev, S.Iterate):
            st = graph.iterate(ev.step, ev.iteration)
            c.max_lambda = max(c.max_lambda, st.max_lambda)
            count += 1
            if on_iteration is not None:
                on_iteration(IterationInfo(ev.step, ev.iteration, count, st, swarm))
            if observer is not None:
                observer.iteration(IterationView(ev.step, ev.iteration, st.energy, st.max_lambda))
            if progress is not None:
                progress(count, total)
        elif isinstance(ev, S.StepDone):
            size = graph.size()
            c.max_size = {k: max(v, size[k]) for k, v in c.max_size.items()}
            history.append({"step": ev.step, "metrics": swarm.metrics()})
            if observer is not None:
                observer.step(swarm.view(ev.step, channel.up, history[-1]["metrics"]))
    return history, c


def pairs_ever_in_range(channel: Channel, n: int) -> float:
    """Share of ordered robot pairs whose link was up at some step."""
    ever = channel.ever_up
    if ever is None or n < 2:
        return 0.0
    return float((ever.sum() - n) / (n * (n - 1)))


def run_gbp(
    cfg: RunConfig,
    progress: Callable[[int, int], None] | None = None,
    *,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    batch: bool = False,
    batch_iters: int | None = None,
    observer: Observer | None = None,
) -> RunResult:
    """The paper's incremental GBP on the simulated world, in process.

    ``batch``: the whole graph from the start (paper Fig. 4): every step is sensed first,
    then GBP runs ``batch_iters`` iterations (default ``steps * iters_per_step``) under step
    key ``steps``; ``history`` then has the final step only and ``config`` gains
    ``"schedule": "batch"`` and ``"batch_iters"``."""
    t0 = time.perf_counter()
    swarm = Swarm.of(World(cfg.world), cfg.gbp)
    sched = S.Schedule(
        cfg.world.steps,
        cfg.gbp.iters_per_step,
        window=cfg.world.window,
        batch=batch,
        batch_iters=batch_iters,
    )
    channel = Channel(cfg.channel)
    config = cfg.to_dict()
    if batch:
        config |= {"schedule": "batch", "batch_iters": sched.total_iterations}
    if observer is not None:
        observer.start(config, swarm.scenario.n)
    history, c = run_schedule(swarm, sched, channel, progress, on_iteration, observer)
    gt = swarm.scenario.truth()
    est = swarm.estimates()
    res = RunResult(
        config=config,
        initial=metrics(*swarm.initial(), *gt),
        final=metrics(*est, *gt),
        history=history,
        wall_s=time.perf_counter() - t0,
        traffic={
            "inter_robot_messages_delivered": c.delivered,
            "max_lambda": c.max_lambda,
            "pairs_ever_in_range": pairs_ever_in_range(channel, swarm.scenario.n),
        },
        estimates=est,
    )
    if observer is not None:
        observer.close(res, gt)
    return res
