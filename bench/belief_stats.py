"""What clean runs send: the numbers behind the receive checks' tolerances.

Runs robots with their own graphs, as ``swarm-agent`` does, with every batch through the
agent's receive path (:class:`agent.transport.Inbox` with its checks and the graph's
:class:`agent.exchange.SenderCheck`), for several settings, and prints per run: the
largest |Lambda| entry and eigenvalue, the least eigenvalue over ``max(1, ||Lambda||_F)``
(the PSD rule's ratio), the largest asymmetry relative to the largest entry, the point
shapes on the wire, how far the engine's own SE(3) elements (every variable and edge
point) are from orthonormal, and how many batches a check refused (must be 0).
docs/design/security.md and the constants of :mod:`protocol.gbpwire` quote it.

    python -m bench.belief_stats            # every setting (a few minutes)
    python -m bench.belief_stats default range-only
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from typing import Any

import numpy as np

import protocol as P
from agent.exchange import SenderCheck, encode_outgoing, incoming, outgoing_stacked
from agent.gbp.settings import GBPSettings
from agent.robot import Robot
from agent.transport import Inbox
from coordinator.runs.config import RunConfig
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import World, WorldConfig

#: name -> (world settings, GBP settings) on top of 8 robots, 10 steps, 30 iterations.
SETTINGS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "default": ({}, {}),
    "range-only": ({"sensor": "range-only"}, {}),
    "window3-joint": ({"window": 3, "steps": 12}, {}),
    "window3-messages": ({"window": 3, "window_prior": "messages", "steps": 12}, {}),
    "outliers20": ({"outliers": 0.2}, {}),
    "no-calib-no-robust": ({}, {"calib": False, "robust": False}),
    "no-dropout": ({}, {"dropout_internal": 0.0, "dropout_external": 0.0}),
    "paper-lambda-40-steps": ({"steps": 40}, {"lambda_max": None}),
    "32-robots": ({"robots": 32}, {}),
}


def config(world: dict[str, Any], gbp: dict[str, Any], seed: int = 0) -> RunConfig:
    w = {"robots": 8, "steps": 10} | world
    return RunConfig(
        world=WorldConfig(seed=seed, **w),
        gbp=GBPSettings(seed=seed, iters_per_step=30, **gbp),
        channel=ChannelConfig(seed=seed),
    )


class Stats:
    """The extremes over every message sent."""

    def __init__(self) -> None:
        self.v: dict[str, float] = defaultdict(float)
        self.v["min_eig_ratio"] = np.inf
        self.shapes: set[tuple[int, ...]] = set()
        self.messages = 0

    def add(self, batch: P.GbpBatch) -> None:
        v = self.v
        for b in batch.blocks:
            lam = b.lam
            ev = np.linalg.eigvalsh(lam)
            fro = np.linalg.norm(lam, axis=(1, 2))
            scale = np.abs(lam).max(axis=(1, 2))
            asym = np.abs(lam - np.swapaxes(lam, 1, 2)).max(axis=(1, 2))
            v["max_abs_lam"] = max(v["max_abs_lam"], float(scale.max()))
            v["max_eig"] = max(v["max_eig"], float(ev[:, -1].max()))
            v["min_eig_ratio"] = min(
                v["min_eig_ratio"], float((ev[:, 0] / np.maximum(1, fro)).min())
            )
            v["max_asym_ratio"] = max(
                v["max_asym_ratio"], float((asym / np.maximum(scale, 1e-300)).max())
            )
            self.shapes.add(tuple(b.point.shape[1:]))
            self.messages += b.n


def engine_rotation_error(robots: list[Robot]) -> tuple[float, float]:
    """Largest max |R^T R - I| and last-row deviation over the SE(n) points of the graphs."""
    orth = last = 0.0
    for r in robots:
        for stores in (r.graph.vars, r.graph.edges):
            for st in stores.values():
                t = st.t
                for name in ("point", "f2v_out_pt", "f2v_in_pt", "v2f_out_pt", "v2f_in_pt"):
                    if name not in t or t.n == 0:
                        continue
                    x = t[name]
                    if x.ndim != 3:
                        continue
                    m = x.shape[1] - 1
                    R = x[:, :m, :m]
                    orth = max(orth, float(np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(m)).max()))
                    last = max(last, float(np.abs(x[:, m] - np.eye(m + 1)[m]).max()))
    return orth, last


def measure(cfg: RunConfig) -> dict[str, Any]:
    world = World(cfg.world)
    w = cfg.world
    robots = [
        Robot(i, p, cfg.gbp, window=w.window, window_prior=w.window_prior)
        for i, p in enumerate(world.priors)
    ]
    refused: Counter[str] = Counter()

    def report(what: str, sender: int, step: int, it: int, why: Any) -> None:
        refused[f"{what}:{why.check}"] += 1

    boxes = [Inbox(check=lambda r=r: SenderCheck(r.graph, r.id), report=report) for r in robots]
    stats = Stats()
    iters = cfg.gbp.iters_per_step
    for t in range(1, w.steps + 1):
        sensing = world.advance()
        for r in robots:
            r.sense(sensing[r.id])
        for k in range(iters):
            prev = (t, k - 1) if k > 0 else (t - 1, iters - 1)
            for r in robots:
                incoming(r.graph, boxes[r.id].release(prev))
                r.iterate(t, k)
            for r in robots:
                enc = encode_outgoing(outgoing_stacked(r.graph, r.id, t, k), r.id, t, k)
                for i, peer in enumerate(enc.receivers):
                    data = enc.batch(i)
                    msg = P.decode(data)
                    stats.add(msg)
                    boxes[peer].add(msg, data)
    orth, last = engine_rotation_error(robots)
    return {
        **stats.v,
        "messages": stats.messages,
        "point_shapes": sorted(stats.shapes),
        "engine_rotation_error": orth,
        "engine_last_row_error": last,
        "refused": dict(refused),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("settings", nargs="*", help=f"some of {', '.join(SETTINGS)} (default: all)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    unknown = sorted(set(a.settings) - set(SETTINGS))
    if unknown:
        p.error(f"unknown settings {unknown}; known: {', '.join(SETTINGS)}")
    print("| setting | max abs lam | max eig | min eig ratio | max asym ratio | shapes | "
          "engine R err | messages | refused |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in a.settings or SETTINGS:
        s = measure(config(*SETTINGS[name], seed=a.seed))
        print(
            f"| {name} | {s['max_abs_lam']:.3g} | {s['max_eig']:.3g} | "
            f"{s['min_eig_ratio']:.3g} | {s['max_asym_ratio']:.3g} | {s['point_shapes']} | "
            f"{s['engine_rotation_error']:.2g} / {s['engine_last_row_error']:.2g} | "
            f"{s['messages']} | {s['refused'] or 0} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
