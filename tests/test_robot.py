"""The one robot: its sensing checks a step before changing anything, and its window works
for spatial robots as for planar ones."""

from __future__ import annotations

import re

import numpy as np
import pytest

import protocol as P
from agent.gbp import keys as K
from agent.gbp.settings import GBPSettings
from agent.robot import Robot
from coordinator.runs import schedule as S
from coordinator.runs.inproc import Swarm, run_schedule
from coordinator.world.channel import Channel, ChannelConfig
from coordinator.world.simulated import World, WorldConfig


def _observing_robot() -> tuple[Robot, P.Sense]:
    """A robot of the simulated world and its step-1 sensing, in which it observes a peer."""
    world = World(WorldConfig(robots=4, steps=3, seed=1))
    step = world.advance()
    s = next(x for x in step if x.observations)
    return Robot(s.robot, world.priors[s.robot], GBPSettings(seed=1)), s


@pytest.mark.parametrize(
    ("case", "field"),
    [
        ("step", "step"),
        ("odometry", "odometry"),
        ("model", "observations[0].model"),
        ("z", "observations[0].z"),
    ],
)
def test_a_bad_sense_names_the_field_and_changes_nothing(case, field):
    robot, step = _observing_robot()
    o = step.observations[0]
    rest = list(step.observations[1:])
    change = {
        "step": {"step": 2},
        "odometry": {"odometry": None},
        "model": {"observations": [o.model_copy(update={"model": "no-such-model"}), *rest]},
        "z": {"observations": [o.model_copy(update={"z": o.z[:1], "sigma": o.sigma[:1]}), *rest]},
    }[case]
    before = (robot.graph.size(), robot.t)
    with pytest.raises(ValueError, match="^" + re.escape(field)):
        robot.sense(step.model_copy(update=change))
    assert (robot.graph.size(), robot.t) == before
    robot.sense(step)  # the good message still goes in
    assert robot.t == 1


@pytest.mark.parametrize("window_prior", ["joint", "messages"])
def test_a_spatial_robot_slides_its_window(window_prior):
    """Six 3-D robots with a window of 3 over 8 steps: each keeps only the poses of its
    window in the graph, reports every pose (those that left at their exit estimate), and
    ends near the run without a window (same world)."""
    W, T = 3, 8
    out = {}
    for w in (W, None):
        cfg = WorldConfig(robots=6, steps=T, seed=2, window=w, window_prior=window_prior)
        swarm = Swarm.of(World(cfg), GBPSettings(seed=2, iters_per_step=10))
        run_schedule(swarm, S.Schedule(T, 10, window=w), Channel(ChannelConfig(seed=2)))
        out[w] = swarm
    windowed = out[W]
    for r in windowed.robots:
        held = [
            k for k in range(T + 1) if r.graph.has_variable(r.group, K.var_key(K.V_T_WB, r.id, k))
        ]
        assert held == list(range(T - W + 1, T + 1))
        assert sorted(r.exits) == list(range(T - W + 1))
        assert r.T_WB().shape == (T + 1, 4, 4)
    ate = {w: s.metrics()["T_WB"]["ate_m"] for w, s in out.items()}
    gt, dr = windowed.scenario.truth().T_WB, windowed.initial().T_WB  # the same world in both
    dr_ate = float(np.sqrt(np.mean(np.sum((dr[..., :3, 3] - gt[..., :3, 3]) ** 2, -1))))
    print(f"T_WB ATE: window {ate[W]:.4f}, none {ate[None]:.4f}, dead reckoning {dr_ate:.4f}")
    assert ate[W] < 0.7 * dr_ate  # measured 0.59 (joint and messages)
    assert ate[W] < 1.2 * ate[None]  # measured 1.07 (0.0498 against 0.0465 m)
