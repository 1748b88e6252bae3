"""Benchmark: what authentication, access control and the belief checks cost an emulator
run, measured in one run. Prints a markdown table.

    python -m bench.security_cost --robots 32 --steps 10 --repeats 4

After one untimed run (it starts the agents' fork server and fills the caches), runs three
settings in turn, ``--repeats`` times each, in a rotating order: everything on
(``swarm run``'s default), authentication and access control without the receivers'
belief checks, and none of it (``swarm run --insecure``, checks off). Reports each one's
wall times, median and ratio to the last, and the same of the CPU time the run's processes
used (the agents' own, from their ``bye`` events, and this process's: the coordinator and
the embedded router), which other jobs on the machine disturb less than the wall time; the
estimates of every run must be equal (the checks refuse nothing in a clean run).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from coordinator.runtime.launcher import run_emulator
from experiments.common import make_config

#: name -> (secure, belief_checks)
SETTINGS = {
    "authenticated, access control, belief checks": (True, True),
    "authenticated, access control": (True, False),
    "`--insecure`, no checks": (False, False),
}


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def agents_cpu(out: Path) -> float:
    """The CPU seconds of a run's agents, summed over their ``bye`` events."""
    total = 0.0
    for f in (out / "logs").glob("agent-*.jsonl"):
        for line in f.read_text().splitlines():
            if '"bye"' in line:
                total += float(json.loads(line)["fields"]["cpu_s"])
    return total


def one(cfg, out: Path, secure: bool, checks: bool) -> tuple[float, float, list[np.ndarray]]:  # noqa: ANN001
    """Wall time, CPU time and estimates of one ``swarm run``."""
    t0, c0 = time.perf_counter(), _self_cpu()
    res = run_emulator(cfg, out, secure=secure, belief_checks=checks)
    wall = time.perf_counter() - t0
    cpu = _self_cpu() - c0 + agents_cpu(out)
    assert res.estimates is not None, "a robot reported no estimates"
    assert res.extra["refused"]["rejected"] == {}, res.extra["refused"]
    return wall, cpu, list(res.estimates)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", type=int, default=32)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--repeats", type=int, default=4)
    a = p.parse_args(argv)
    cfg = make_config(a.robots, a.steps, a.seed, a.iters)
    root = Path(tempfile.mkdtemp(prefix="bench-security-"))
    names = list(SETTINGS)
    times: dict[str, list[float]] = {n: [] for n in names}
    cpus: dict[str, list[float]] = {n: [] for n in names}
    _, _, ref = one(cfg, root / "warm-up", True, True)
    for r in range(a.repeats):
        for j in range(len(names)):
            name = names[(r + j) % len(names)]
            wall, cpu, est = one(cfg, root / f"{r}-{j}", *SETTINGS[name])
            times[name].append(wall)
            cpus[name].append(cpu)
            for x, y in zip(ref, est, strict=True):
                assert np.array_equal(x, y), "the estimates differ between runs"
            print(f"repeat {r}: {name}: {wall:.1f} s, {cpu:.1f} s of CPU", flush=True)
    base = statistics.median(times[names[-1]])
    cbase = statistics.median(cpus[names[-1]])
    print()
    print(f"`python -m bench.security_cost --robots {a.robots} --steps {a.steps} "
          f"--iters {a.iters} --seed {a.seed} --repeats {a.repeats}`")  # fmt: skip
    print()
    print(
        "| run | wall times [s] | median [s] | median / insecure "
        "| CPU times [s] | median [s] | median / insecure |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        med, cmed = statistics.median(times[name]), statistics.median(cpus[name])
        walls = ", ".join(f"{t:.1f}" for t in times[name])
        cs = ", ".join(f"{t:.1f}" for t in cpus[name])
        print(
            f"| {name} | {walls} | {med:.1f} | {med / base:.3f} "
            f"| {cs} | {cmed:.1f} | {cmed / cbase:.3f} |"
        )
    print("\nestimates: equal in every run")


if __name__ == "__main__":
    main()
