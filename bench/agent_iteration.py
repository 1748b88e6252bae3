"""Benchmark: what one agent's iteration costs, part by part, without processes or Zenoh.

Every robot gets its own graph, as in ``swarm-agent``; after each iteration its remote
messages take the agent's own path (``exchange.outgoing_stacked``,
``exchange.encode_outgoing``, ``Inbox.take`` (``protocol.gbpwire.scan`` and the value
checks; a sender's first batch ``protocol.decode`` and ``Inbox.add``), ``Inbox.senders``
and ``Inbox.release`` (with the sender check on the receiver's graph,
``exchange.SenderCheck``) and ``exchange.incoming``) to the peer's graph in the same
process, so the times are the CPU cost of each part with nothing else running (Zenoh's own
work excluded). The world and GBP settings are those of ``swarm sim`` (all links up, no
loss). Prints the median per agent-iteration over the last ``--window`` steps, in
microseconds.

    python -m bench.agent_iteration --robots 64 --steps 50
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

import protocol as P
from agent.exchange import SenderCheck, encode_outgoing, incoming, outgoing_stacked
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
    inboxes = [Inbox(check=lambda r=r: SenderCheck(r.graph, r.id)) for r in robots]
    keys: dict[tuple[int, int], str] = {}  # (receiver, sender) -> key (Zenoh gives it)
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
            wire: list[tuple[int, str, bytes]] = []
            for r in robots:
                t0 = clock()
                inboxes[r.id].senders(*prev)  # as the agent waits for them
                incoming(r.graph, inboxes[r.id].release(prev))
                t1 = clock()
                r.iterate(t, k)
                t2 = clock()
                out = outgoing_stacked(r.graph, r.id, t, k)
                t3 = clock()
                enc = encode_outgoing(out, r.id, t, k)
                batches = [enc.batch(i) for i in range(len(enc.receivers))]
                t4 = clock()
                for peer, data in zip(enc.receivers, batches, strict=True):
                    key = keys.get((peer, r.id)) or keys.setdefault(
                        (peer, r.id), P.gbp_key("bench", peer, r.id)
                    )
                    wire.append((peer, key, data))
                n_msgs = sum(enc.messages)
                if timed:
                    times["incoming"].append(t1 - t0)
                    times["gbp"].append(t2 - t1)
                    times["outgoing"].append(t3 - t2)
                    times["encode"].append(t4 - t3)
                    counts.append(n_msgs)
            per_robot: dict[int, float] = defaultdict(float)
            for peer, key, data in wire:
                t0 = clock()
                inbox = inboxes[peer]
                if inbox.take(key, data) is None:  # a sender's first batch: the full check
                    msg = P.decode(data)
                    P.check_key(msg, P.parse(key))
                    inbox.add(msg, data, key)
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
