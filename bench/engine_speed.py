"""Benchmark: the in-process engine's wall time, numpy phases against the compiled ones,
beside GTSAM's LM on the same graph, each configuration measured in one run. Prints a
markdown table.

    python -m bench.engine_speed --robots 64 --steps 50 --no-robust --lm

Engines: ``reference`` (the numpy phases, :mod:`agent.gbp.reference`),
``numpy-linearise`` (compiled phases, each factor type's numpy linearisation: bitwise the
reference) and ``compiled`` (the default: the compiled linearisations too). The engines
run one after the other in this process, so every kernel is loaded before the first timing
starts (a warm-up run of two steps). Numba's threads: as the process has them
(``NUMBA_NUM_THREADS``).
"""

from __future__ import annotations

import argparse
import time

import numba

from agent.gbp.graph import FactorGraph
from coordinator.runs.inproc import run_gbp
from experiments.common import make_config

ENGINES = {
    "reference": (True, False),
    "numpy-linearise": (False, False),
    "compiled": (False, True),
}


def engine(name: str) -> None:
    """Select an engine (:data:`ENGINES`) for the runs that follow."""
    FactorGraph.reference, FactorGraph.compiled_linearise = ENGINES[name]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--robust", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--engines", default=",".join(ENGINES), help="comma-separated")
    p.add_argument("--lm", action="store_true", help="also GTSAM's LM on the same graph")
    a = p.parse_args(argv)
    cfg = make_config(a.robots, a.steps, a.seed, a.iters, robust=a.robust)
    names = a.engines.split(",")
    for name in names:  # load every kernel before timing
        engine(name)
        run_gbp(make_config(4, 2, 0, 2, robust=a.robust))
    rows = []
    for name in names:
        engine(name)
        t0 = time.perf_counter()
        res = run_gbp(cfg)
        rows.append((f"GBP, {name}", time.perf_counter() - t0, res.final["T_WB"]["ate_m"]))
    engine("compiled")
    if a.lm:
        from coordinator.baselines.lm import run_lm

        t0 = time.perf_counter()
        res = run_lm(cfg)
        rows.append(("GTSAM LM", time.perf_counter() - t0, res.final["T_WB"]["ate_m"]))
    lm = rows[-1] if a.lm else None
    robust = "" if a.robust else " --no-robust"
    print(
        f"`python -m bench.engine_speed --robots {a.robots} --steps {a.steps} --iters {a.iters} "
        f"--seed {a.seed}{robust}{' --lm' if a.lm else ''}` ({numba.get_num_threads()} numba "
        "threads)\n"
    )
    head = "| run | wall [s] | vs reference | final T_WB ATE [m] |"
    if lm:
        head += " wall / LM | ATE / LM |"
    print(head)
    print("|" + " --- |" * (head.count("|") - 1))
    ref = rows[0][1]
    for label, wall, ate in rows:
        line = f"| {label} | {wall:.1f} | {wall / ref:.2f} | {ate:.4f} |"
        if lm:
            line += f" {wall / lm[1]:.2f} | {ate / lm[2]:.3f} |"
        print(line)


if __name__ == "__main__":
    main()
