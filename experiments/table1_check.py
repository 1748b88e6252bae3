"""Re-run Table I's GBP columns with this engine and compare them, seed by seed, with the
committed table (``experiments/results/table1.json``). Prints a markdown table.

    python -m experiments.table1_check --robots 16,32 --seeds 10 --jobs 2

For each N: the committed and the new mean of every metric of ``gbp_calib`` and
``gbp_nocalib`` (final T_WB, T_BS ATE/ARE, t_BM ATE), and the largest relative
difference of any one seed's metric.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from experiments.common import make_config, set_threads, worker_threads

TABLE = Path(__file__).parent / "results" / "table1.json"
COLUMNS = {"gbp_calib": True, "gbp_nocalib": False}


def _run(job: tuple[int, int, bool]) -> dict:
    from coordinator.runs.inproc import run_gbp

    n, seed, calib = job
    return run_gbp(make_config(n, 50, seed, 30, calib=calib, robust=False)).final


def _numbers(final: dict) -> dict[str, float]:
    return {f"{v} {m}": float(x) for v, ms in sorted(final.items()) for m, x in sorted(ms.items())}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--robots", default="16,32", help="comma-separated N")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args(argv)
    table = json.loads(TABLE.read_text())["data"]["results"]
    ns = [int(x) for x in a.robots.split(",")]
    jobs = [(n, s, calib) for n in ns for calib in COLUMNS.values() for s in range(a.seeds)]
    with ProcessPoolExecutor(
        a.jobs, initializer=set_threads, initargs=(worker_threads(a.jobs),)
    ) as pool:
        got = dict(zip(jobs, pool.map(_run, jobs), strict=True))
    print(
        f"`python -m experiments.table1_check --robots {a.robots} --seeds {a.seeds}` "
        f"against {TABLE.name} (T = 50, 30 iterations, robust off)\n"
    )
    print("| N | column | metric | committed mean | this engine's mean | max seed rel. diff |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in ns:
        for col, calib in COLUMNS.items():
            old = [_numbers(x) for x in table[str(n)]["per_seed"][col][: a.seeds]]
            new = [_numbers(got[(n, s, calib)]) for s in range(a.seeds)]
            for key in old[0]:
                o = np.array([x[key] for x in old])
                w = np.array([x[key] for x in new])
                rel = float(np.max(np.abs(w - o) / np.abs(o)))
                print(f"| {n} | {col} | {key} | {o.mean():.5f} | {w.mean():.5f} | {rel:.1e} |")


if __name__ == "__main__":
    main()
