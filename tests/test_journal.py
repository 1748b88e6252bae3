"""A robot's journal: written as it runs, read back after a crash, the graph rebuilt exactly.

No Zenoh and no docker here: the agent's restore path runs on a session-less Agent.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest

import protocol as P
from agent.gbp.settings import GBPSettings
from agent.journal import Journal, RestoreError, restore, snapshot
from agent.node import Agent, AgentConfig
from agent.robot import Robot
from coordinator.world.simulated import World, WorldConfig

RUN, INSTANCE, RID = "jrun", "inst-1", 1


def world_and_sensing(steps: int = 5):
    world = World(WorldConfig(robots=4, steps=steps, seed=11))
    return world, [world.advance() for _ in range(steps)]


def make_robot(world: World, settings: GBPSettings) -> Robot:
    return Robot(RID, world.priors[RID], settings)


def same_graph(a: Robot, b: Robot) -> None:
    sa, sb = snapshot(a), snapshot(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def run_original(tmp: Path, crash_after_sense: bool = True):
    """Robot RID senses 4 steps with 5 iterations each (journaled, checkpoint at each
    step's end), then senses step 5 and 'crashes' before the step's checkpoint."""
    settings = GBPSettings(seed=3, iters_per_step=5)
    world, sensing = world_and_sensing()
    r = make_robot(world, settings)
    j = Journal(tmp)
    j.reset(RUN, INSTANCE, RID)
    for t in range(1, 5):
        r.sense(sensing[t - 1][RID])
        j.add_sense(sensing[t - 1][RID])
        for k in range(settings.iters_per_step):
            r.iterate(t, k)
        j.save_state(r)
    if crash_after_sense:
        r.sense(sensing[4][RID])
        j.add_sense(sensing[4][RID])
    return world, sensing, settings, r


def restarted_agent(
    tmp: Path, world: World, settings: GBPSettings, instance: str = INSTANCE
) -> Agent:
    """What swarm-agent does on start with that journal: read it, join (here: a reply
    naming the same robot and run instance), rebuild."""
    agent = Agent(AgentConfig(run=RUN, journal_dir=tmp), session=None)  # type: ignore[arg-type]
    assert agent.prior is not None and agent.prior.robot == RID
    agent.id = RID
    agent.robot = make_robot(world, settings)
    agent._restore(types.SimpleNamespace(robot_id=RID), instance)
    return agent


def test_journal_round_trip_rebuilds_the_graph_exactly(tmp_path: Path) -> None:
    world, sensing, settings, original = run_original(tmp_path)
    st = Journal(tmp_path).load(RUN)
    assert st is not None
    assert (st.run, st.instance, st.robot) == (RUN, INSTANCE, RID)
    assert [s.step for s in st.senses] == [1, 2, 3, 4, 5]
    assert st.state_step == 4 and st.last_step == 5
    assert st.senses[2] == sensing[2][RID]  # bit-exact on the wire

    agent = restarted_agent(tmp_path, world, settings)
    rebuilt = agent.robot
    assert agent.restored_from == 5 and rebuilt.t == 5
    # every column of the graph (points, beliefs, messages, regularisers) is the original's
    same_graph(original, rebuilt)
    # and it goes on computing exactly what the original would have computed
    for k in range(settings.iters_per_step):
        sa, sb = original.iterate(5, k), rebuilt.iterate(5, k)
        assert sa.energy == sb.energy
    same_graph(original, rebuilt)
    np.testing.assert_array_equal(original.T_WB(), rebuilt.T_WB())


def test_journal_without_checkpoint_replays_the_sensing(tmp_path: Path) -> None:
    world, sensing = world_and_sensing(2)
    settings = GBPSettings(seed=3, iters_per_step=5)
    j = Journal(tmp_path)
    j.reset(RUN, INSTANCE, RID)
    j.add_sense(sensing[0][RID])
    agent = restarted_agent(tmp_path, world, settings)
    assert agent.robot.t == 1
    fresh = make_robot(world, settings)
    fresh.sense(sensing[0][RID])
    same_graph(fresh, agent.robot)


def test_journal_of_another_run_instance_is_wiped(tmp_path: Path) -> None:
    world, _, settings, _ = run_original(tmp_path)
    agent = restarted_agent(tmp_path, world, settings, instance="another-run")
    assert agent.robot.t == 0  # started afresh
    st = Journal(tmp_path).load(RUN)
    assert st is not None and st.instance == "another-run" and st.senses == []
    assert Journal(tmp_path).load("other-run-name") is None


def test_damaged_or_missing_journal_starts_afresh(tmp_path: Path) -> None:
    assert Journal(tmp_path / "none").load(RUN) is None
    run_original(tmp_path)
    (tmp_path / "journal.json").write_text("{not json")
    assert Journal(tmp_path).load(RUN) is None


def test_a_truncated_sense_file_ends_the_replay_there(tmp_path: Path) -> None:
    run_original(tmp_path)
    (tmp_path / "sense" / "000003.msgpack").write_bytes(b"\x93garbage")
    st = Journal(tmp_path).load(RUN)
    assert st is not None and st.last_step == 2
    assert st.state is None  # the checkpoint (step 4) is beyond what can be replayed


def test_restore_refuses_a_graph_of_another_structure(tmp_path: Path) -> None:
    world, sensing, settings, original = run_original(tmp_path, crash_after_sense=False)
    other = make_robot(world, settings)
    other.sense(sensing[0][RID])
    with pytest.raises(RestoreError):
        restore(other, snapshot(original))


def test_planar_window_checkpoint_restores_onto_a_replayed_graph() -> None:
    """A planar robot whose window has slid (joint priors in its graph): replaying the
    same sensing without iterating builds a graph of the same structure, and restoring
    the checkpoint onto it gives back every column, the priors' constants included."""
    from agent.lie import SE2

    rng = np.random.default_rng(3)
    start = P.Prior(
        start_pose=np.eye(3),
        start_sigma=np.array([0.01, 0.01, 0.02]),
        sensor_calib=SE2.exp(np.array([0.02, -0.01, 0.1])),
        sensor_sigma=np.array([0.05, 0.05, 0.17]),
        marker_calib=np.zeros(2),
        marker_sigma=np.array([0.05, 0.05]),
    )
    s = GBPSettings(iters_per_step=5)
    odo_sigma = np.array([0.05, 0.01, 0.09])
    steps = []
    for t in range(1, 13):
        Z = SE2.exp(np.array([0.3, 0.0, 0.1]) + rng.normal(size=3) * 0.01)
        lm = P.LandmarkObservation(
            landmark=7,
            xy=np.array([4.0, 1.0]),
            z=np.array([3.0 + 0.1 * t, 0.2]),
            sigma=np.array([0.08, 0.035]),
        )
        steps.append(
            P.Sense(robot=0, step=t, odometry=P.Odometry(T=Z, sigma=odo_sigma), landmarks=[lm])
        )
    live = Robot(0, start, s, window=4)
    for msg in steps:
        live.sense(msg)
        for k in range(s.iters_per_step):
            live.iterate(msg.step, k)
    assert any(name.startswith("marginal_prior") for name in live.graph.blocks)
    arrays = snapshot(live)
    again = Robot(0, start, s, window=4)
    for msg in steps:
        again.sense(msg)
    restore(again, arrays)
    for name, a in snapshot(again).items():
        np.testing.assert_array_equal(a, arrays[name], err_msg=name)
    for t in (13, 14):
        Z = SE2.exp(np.array([0.3, 0.0, 0.1]))
        for r in (live, again):
            r.sense(P.Sense(robot=0, step=t, odometry=P.Odometry(T=Z, sigma=odo_sigma)))
            for k in range(s.iters_per_step):
                r.iterate(t, k)
    np.testing.assert_array_equal(live.T_WB(), again.T_WB())
    np.testing.assert_array_equal(live.T_BS(), again.T_BS())
