"""Remote GBP messages between robots' graphs: what ``incoming`` stores, batched or not."""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.exchange import incoming, outgoing
from agent.gbp.settings import GBPSettings
from agent.robot import Robot
from coordinator.world.simulated import World, WorldConfig


def swarm_after_one_iteration(n: int = 5, steps: int = 3) -> list[Robot]:
    world = World(WorldConfig(robots=n, steps=steps, seed=4))
    robots = [Robot(i, world.priors[i], GBPSettings(seed=4)) for i in range(n)]
    for _ in range(steps):
        sensing = world.advance()
        for r in robots:
            r.sense(sensing[r.id])
    for r in robots:
        r.iterate(steps, 0)
    return robots


def blocks_to(robots: list[Robot], me: int) -> list:
    out = []
    for r in robots:
        if r.id != me:
            out.extend(outgoing(r.graph, r.id, 3, 0).get(me, []))
    return out


def tables(g) -> dict[str, np.ndarray]:
    return {
        f"{s}/{c}": es.t[c].copy()
        for s, es in g.edges.items()
        for c in es.t._spec  # noqa: SLF001
    }


def assert_same(a, b) -> None:
    ta, tb = tables(a), tables(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert np.array_equal(ta[k], tb[k], equal_nan=True), k


def test_batched_store_equals_one_block_at_a_time() -> None:
    robots = swarm_after_one_iteration()
    me = max(robots, key=lambda r: len(blocks_to(robots, r.id))).id
    blocks = blocks_to(robots, me)
    assert len({b.space for b in blocks}) < len(blocks)  # several blocks share a space
    g1, g2 = robots[me].graph, swarm_after_one_iteration()[me].graph  # same state twice
    n1 = incoming(g1, blocks)
    n2 = sum(incoming(g2, [b]) for b in blocks)
    assert n1 == n2 == sum(b.n for b in blocks)
    assert_same(g1, g2)


def test_repeated_edges_keep_the_last_message() -> None:
    """Two iterations of the same senders released together: the later one wins."""
    robots = swarm_after_one_iteration()
    me = max(robots, key=lambda r: len(blocks_to(robots, r.id))).id
    old = blocks_to(robots, me)
    new = [dataclasses.replace(b, eta=b.eta + 1.0, lam=2.0 * b.lam) for b in old]
    new = [
        dataclasses.replace(
            b,
            edge=b.edge[::-1].copy(),
            direction=b.direction[::-1].copy(),
            point=b.point[::-1].copy(),
            eta=b.eta[::-1].copy(),
            lam=b.lam[::-1].copy(),
        )
        for b in new
    ]  # other row order
    g1, g2, g3 = (swarm_after_one_iteration()[me].graph for _ in range(3))
    n1 = incoming(g1, old + new)
    for b in old + new:
        incoming(g2, [b])
    assert n1 == sum(b.n for b in old)  # each message stored once
    assert_same(g1, g2)
    incoming(g3, new)
    assert_same(g1, g3)  # nothing of the older iteration is left
