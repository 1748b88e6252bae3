"""Benchmark: what one agent's iteration costs, part by part, without processes or Zenoh.

Every robot gets its own graph, as in ``swarm-agent``; after each iteration its remote
messages take the agent's own path (``exchange.outgoing``, ``protocol.encode_gbp_batch``,
``protocol.decode``, ``Inbox``, ``exchange.incoming``) to the peer's
graph in the same process, so the times are the CPU cost of each part with nothing else
running. The world and GBP settings are those of ``swarm sim`` (all links up, no loss).
Prints the median per agent-iteration over the last ``--window`` steps, in microseconds.

    python -m bench.agent_iteration --robots 64 --steps 50
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

import protocol as P
from agent.exchange import incoming, neighbours, outgoing
from agent.robot import Robot
from agent.transport import Inbox
from coordinator.world.simulated import World
from experiments.common import make_config

PARTS = ("gbp", "outgoing", "encode", "decode", "incoming")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--window", type=int, default=5, help="steps at the end that are timed")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    cfg = make_config(a.robots, a.steps, a.seed, a.iters)
    world = World(cfg.world)
    robots = [Robot(i, prior, cfg.gbp) for i, prior in enumerate(world.priors)]
    inboxes = [Inbox() for _ in robots]
    times: dict[str, list[float]] = defaultdict(list)
    counts: list[int] = []
    clock = time.perf_counter
    for t in range(1, a.steps + 1):
        sensing = world.advance()
        for r in robots:
            r.sense(sensing[r.id])
        timed = t > a.steps - a.window
        for k in range(a.iters):
            prev = (t, k - 1) if k > 0 else (t - 1, a.iters - 1)
            wire: list[tuple[int, bytes]] = []
            for r in robots:
                t0 = clock()
                incoming(r.graph, inboxes[r.id].release(prev))
                t1 = clock()
                r.iterate(t, k)
                t2 = clock()
                out = outgoing(r.graph, r.id, t, k)
                t3 = clock()
                n_msgs = 0
                for peer in sorted(neighbours(r.graph, r.id)):
                    blocks = out.get(peer, [])
                    n_msgs += sum(b.n for b in blocks)
                    wire.append((peer, P.encode_gbp_batch(r.id, peer, t, k, blocks)))
                t4 = clock()
                if timed:
                    times["incoming"].append(t1 - t0)
                    times["gbp"].append(t2 - t1)
                    times["outgoing"].append(t3 - t2)
                    times["encode"].append(t4 - t3)
                    counts.append(n_msgs)
            per_robot: dict[int, float] = defaultdict(float)
            for peer, data in wire:
                t0 = clock()
                inboxes[peer].add(P.decode(data))
                per_robot[peer] += clock() - t0
            if timed:
                times["decode"].extend(per_robot.get(r.id, 0.0) for r in robots)
    med = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
    mean = {k: 1e6 * float(np.mean(v)) for k, v in times.items()}
    print(
        f"`python -m bench.agent_iteration --robots {a.robots} --steps {a.steps} "
        f"--iters {a.iters} --window {a.window}`: per agent-iteration over steps "
        f"{a.steps - a.window + 1}-{a.steps}, {float(np.mean(counts)):.1f} messages sent\n"
    )
    print("| part | median [us] | mean [us] |\n| --- | --- | --- |")
    for k in PARTS:
        print(f"| {k} | {med[k]:.0f} | {mean[k]:.0f} |")
    print(f"| total | {sum(med.values()):.0f} | {sum(mean.values()):.0f} |")


if __name__ == "__main__":
    main()
