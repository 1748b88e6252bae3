"""Benchmark: what authentication, access control and the belief checks cost an emulator
run, measured in one run. Prints a markdown table.

    python -m bench.security_cost --robots 32 --steps 10 --repeats 3

After one untimed run (it starts the agents' fork server and fills the caches), alternates a
run with everything on (``swarm run``'s default) and one with none of it
(``swarm run --insecure`` and the receivers' belief checks off), ``--repeats`` times each,
and reports each one's median wall time and their ratio; the estimates of every run must be
equal (the checks refuse nothing in a clean run).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from coordinator.runtime.launcher import run_emulator
from experiments.common import make_config


def one(cfg, out: Path, secure: bool) -> tuple[float, list[np.ndarray]]:  # noqa: ANN001
    """Wall time and estimates of one ``swarm run``; ``secure`` False: no credentials, no
    access rules, no belief checks."""
    t0 = time.perf_counter()
    res = run_emulator(cfg, out, secure=secure, belief_checks=secure)
    wall = time.perf_counter() - t0
    assert res.extra["refused"]["rejected"] == {}, res.extra["refused"]
    assert res.estimates is not None, "a robot reported no estimates"
    return wall, list(res.estimates)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", type=int, default=32)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args(argv)
    cfg = make_config(a.robots, a.steps, a.seed, a.iters)
    root = Path(tempfile.mkdtemp(prefix="bench-security-"))
    times: dict[bool, list[float]] = {True: [], False: []}
    _, ref = one(cfg, root / "warm-up", True)
    for r in range(a.repeats):
        for secure in (True, False) if r % 2 == 0 else (False, True):
            wall, est = one(cfg, root / f"{'on' if secure else 'off'}-{r}", secure)
            times[secure].append(wall)
            for x, y in zip(ref, est, strict=True):
                assert np.array_equal(x, y), "the estimates differ between runs"
            print(f"run {r}: {'secured' if secure else 'insecure'} {wall:.1f} s", flush=True)
    on, off = statistics.median(times[True]), statistics.median(times[False])
    print()
    print(f"`python -m bench.security_cost --robots {a.robots} --steps {a.steps} "
          f"--iters {a.iters} --seed {a.seed} --repeats {a.repeats}`")  # fmt: skip
    print()
    print("| run | wall times [s] | median [s] |")
    print("| --- | --- | --- |")
    print(f"| authenticated, access control, belief checks | "
          f"{', '.join(f'{t:.1f}' for t in times[True])} | {on:.1f} |")  # fmt: skip
    print(f"| `--insecure`, no checks | "
          f"{', '.join(f'{t:.1f}' for t in times[False])} | {off:.1f} |")  # fmt: skip
    print(f"| ratio | | **{on / off:.3f}** |")
    print("\nestimates: equal in every run")


if __name__ == "__main__":
    main()
