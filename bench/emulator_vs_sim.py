"""Benchmark: the Zenoh emulator (``swarm run``) against the in-process runner (``swarm sim``)
on one configuration, measured in one run. Prints a markdown table.

    python -m bench.emulator_vs_sim --robots 64 --steps 50

The in-process run is timed before and after the emulator (``--no-bracket``: before only)
and the ratio is taken against the mean of the two: on a shared machine the CPU's speed
drifts over a quarter of an hour, and the two in-process times show by how much.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from coordinator.runs.inproc import run_gbp
from coordinator.runtime.launcher import run_emulator
from experiments.common import make_config


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--bracket",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="time the in-process run again after the emulator",
    )
    a = p.parse_args(argv)
    cfg = make_config(a.robots, a.steps, a.seed, a.iters)  # swarm sim's defaults
    t0 = time.perf_counter()
    sim = run_gbp(cfg)
    t_sim = time.perf_counter() - t0
    rss_sim = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = a.out or Path(tempfile.mkdtemp(prefix="bench-emu-"))
    t0 = time.perf_counter()
    emu = run_emulator(cfg, out)
    t_emu = time.perf_counter() - t0
    t_sims = [t_sim]
    if a.bracket:
        t0 = time.perf_counter()
        again = run_gbp(cfg)
        t_sims.append(time.perf_counter() - t0)
        for x, y in zip(sim.estimates, again.estimates, strict=True):
            assert np.array_equal(x, y), "the in-process run is not deterministic"
    t_ref = float(np.mean(t_sims))
    assert emu.estimates is not None, "a robot reported no estimates"
    diff = max(
        float(np.max(np.abs(e - ref))) for e, ref in zip(emu.estimates, sim.estimates, strict=True)
    )
    tr = emu.traffic
    mem = emu.extra.get("agent_max_rss_mb", {})
    rows = [
        (
            "command",
            f"python -m bench.emulator_vs_sim --robots {a.robots} --steps {a.steps}"
            f" --iters {a.iters} --seed {a.seed}" + ("" if a.bracket else " --no-bracket"),
        ),
        (
            "swarm sim wall [s]" + (" (before / after)" if a.bracket else ""),
            " / ".join(f"{t:.1f}" for t in t_sims),
        ),
        ("swarm run wall [s] (incl. start-up)", f"{t_emu:.1f}"),
        ("  of which joining [s]", f"{emu.extra['join_s']:.1f}"),
        ("run / sim" + (" (mean of the two)" if a.bracket else ""), f"{t_emu / t_ref:.2f}"),
        ("max |estimate difference|", f"{diff:.1e}"),
        (
            "peak RSS per agent [MB] (median / max)",
            f"{mem.get('median', float('nan')):.0f} / {mem.get('max', float('nan')):.0f}",
        ),
        (
            "memory only the agent holds at its end [MB] (median)",
            f"{mem.get('private_median', float('nan')):.0f}",
        ),
        ("peak RSS of the in-process run [MB]", f"{rss_sim:.0f}"),
        ("GBP messages per robot per iteration", f"{tr['messages_per_robot_per_iter']:.2f}"),
        ("wire bytes per robot per iteration", f"{tr['bytes_per_robot_per_iter']:.0f}"),
        (
            "Gaussian payload bytes per robot per iteration",
            f"{tr['payload_bytes_per_robot_per_iter']:.0f}",
        ),
        ("wire / payload", f"{tr['wire_over_payload']:.2f}"),
        (
            "final T_WB ATE sim / run [m]",
            f"{sim.final['T_WB']['ate_m']:.4f} / {emu.final['T_WB']['ate_m']:.4f}",
        ),
    ]
    print("| quantity | value |\n| --- | --- |")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
