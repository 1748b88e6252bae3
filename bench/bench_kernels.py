"""Benchmark the numba kernels of agent.kernels against the numpy reference.

    python bench/bench_kernels.py [--quick] [--e2e-reps N] [--no-e2e]

Prints, per kernel and batch size (100, 1000, 10000), the median time of the numpy
reference and of the kernel and the speed-up of the medians (and of the minima); then the
end-to-end reference run (16 robots, 15 steps, seed 0, robust off) with
``gaussian.USE_KERNELS`` off (numpy, the code before the kernels) and on, in fresh
interleaved subprocesses, with wall and CPU time and the final metrics of both.

Run ``python -m agent.warmup`` first so that no compile time is measured (the kernels
are loaded before timing anyway). On a shared machine prefer the CPU times and minima.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agent.gbp import gaussian as g  # noqa: E402
from agent.gbp import keys  # noqa: E402
from agent.kernels import lie as KL  # noqa: E402
from agent.kernels import rng as KR  # noqa: E402
from agent.lie import R3, SE3  # noqa: E402

SIZES = (100, 1000, 10000)


def timeit(f: Callable[[], object], budget: float = 0.3, reps: int = 7) -> tuple[float, float]:
    """(median, min) seconds per call over ``reps`` samples of about ``budget`` / reps."""
    f()
    t = time.perf_counter()
    f()
    one = max(time.perf_counter() - t, 1e-7)
    inner = max(1, int(budget / reps / one))
    samples = []
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(inner):
            f()
        samples.append((time.perf_counter() - t) / inner)
    return statistics.median(samples), min(samples)


def spd(rng: np.random.Generator, n: int, D: int) -> np.ndarray:
    A = rng.normal(size=(n, D, D))
    return A @ np.swapaxes(A, -1, -2) / D + 0.1 * np.eye(D)


def cases(n: int, rng: np.random.Generator) -> list[tuple[str, Callable, Callable]]:
    """(name, numpy reference, kernel) closures on batches of n."""
    out = []

    def case(name: str, ref: Callable, kernel: Callable, *args: object) -> None:
        out.append((name, partial(ref, *args), partial(kernel, *args)))

    for D, k in ((12, 6), (18, 6), (9, 3)):
        args = (spd(rng, n, D), rng.normal(size=(n, D)), slice(0, k), np.r_[k:D])
        case(f"marginal D={D} keep={k}", g.marginal_numpy, g.marginal, *args)
    for D in (6, 3):
        case(f"solve D={D}", g.solve_numpy, g.solve, spd(rng, n, D), rng.normal(size=(n, D)))
    P = SE3.random(rng, (n,))
    X = P @ SE3.exp(rng.normal(size=(n, 6)) * 0.3)
    lam6, eta6 = spd(rng, n, 6), rng.normal(size=(n, 6))
    case("transport SE3", g.transport_numpy, g.transport, SE3, P, eta6, lam6, X)
    p3, x3 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    lam3, eta3 = spd(rng, n, 3), rng.normal(size=(n, 3))
    case("transport R3", g.transport_numpy, g.transport, R3, p3, eta3, lam3, x3)
    d = rng.normal(size=(n, 6)) * 0.1
    step = (SE3, eta6, lam6, SE3.jr_inv(d), d)
    case("transport_by_step SE3", g.transport_by_step_numpy, g.transport_by_step, *step)
    for dims, m in (((6, 6), 6), ((6, 6, 6), 6), ((6, 3), 3)):
        offs = np.cumsum((0,) + dims)
        D = int(offs[-1])
        J, L, Lr = rng.normal(size=(n, m, D)), spd(rng, n, m), rng.normal(size=(n, m))
        il = [spd(rng, n, q) for q in dims]
        ie = [rng.normal(size=(n, q)) for q in dims]
        joint = (J, L, Lr, np.ones(n), np.full(n, 10.0), il, ie, offs)
        case(f"factor_joint {dims} m={m}", g.factor_joint_numpy, g.factor_joint, *joint)
        msgs = (*g.factor_joint_numpy(*joint), il, ie, offs)
        case(f"factor_messages {dims}", g.factor_messages_numpy, g.factor_messages, *msgs)
    # the groups' numpy paths (SE3.jr_inv, minus and plus run the kernels on batches)
    a = SE3.minus(X, P)
    out.append(("SE3.jr_inv", lambda: SE3._jr_inv(a), lambda: KL.jr_inv(6, a)))
    out.append(("SE3.minus", lambda: SE3.log(SE3.inverse(P) @ X), lambda: KL.minus(6, X, P)))
    out.append(("SE3.plus", lambda: P @ SE3.exp(a), lambda: KL.plus(P, a)))
    case("keys.uniform", keys.uniform, KR.uniform, 0, rng.integers(0, 2**62, n), 1, 7, 3)
    return out


def micro(sizes: tuple[int, ...], budget: float) -> None:
    rng = np.random.default_rng(0)
    rows = {}
    for n in sizes:
        for name, ref, ker in cases(n, rng):
            rows.setdefault(name, {})[n] = (timeit(ref, budget), timeit(ker, budget))
    w = max(len(k) for k in rows) + 2
    cw = 36
    head = "".join(f"{'n=' + str(n):>{cw}s}" for n in sizes)
    print(
        "\nper call, median time in microseconds: numpy | numba | speed-up of the medians"
        " (of the minima)\n"
    )
    print(f"{'kernel':{w}s}{head}")
    for name, per_n in rows.items():
        cells = []
        for n in sizes:
            (rm, rmin), (km, kmin) = per_n[n]
            cells.append(
                f"{rm * 1e6:9.1f} | {km * 1e6:8.1f} | {rm / km:5.1f}x ({rmin / kmin:4.1f}x)"
            )
        print(f"{name:{w}s}" + "".join(f"{c:>{cw}s}" for c in cells))


_E2E = """
import json, sys, time
import agent.gbp.gaussian as g
g.USE_KERNELS = sys.argv[1] == "1"
import numpy as np
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import run_gbp
from coordinator.world.simulated import WorldConfig
from agent.gbp.settings import GBPSettings
g.marginal(np.eye(3)[None], np.ones((1, 3)), slice(0, 1), np.r_[1:3])  # load the cache
t, c = time.perf_counter(), time.process_time()
cfg = RunConfig(world=WorldConfig(robots=16, steps=15, seed=0), gbp=GBPSettings(robust=False))
r = run_gbp(cfg)
print(json.dumps({"wall": time.perf_counter() - t, "cpu": time.process_time() - c,
                  "final": r.final}))
"""


def e2e(reps: int) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res: dict[str, list[dict]] = {"numpy": [], "numba": []}
    for _ in range(reps):
        for flag, name in (("0", "numpy"), ("1", "numba")):
            out = subprocess.run(
                [sys.executable, "-c", _E2E, flag],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            res[name].append(json.loads(out.strip().splitlines()[-1]))
    print(
        f"\nend to end: run_gbp(16 robots, 15 steps, seed 0, robust off), {reps} interleaved runs\n"
    )
    print(f"{'':8s}{'wall median':>12s}{'wall min':>10s}{'cpu median':>12s}{'cpu min':>10s}")
    stats = {}
    for name, rs in res.items():
        wall = [r["wall"] for r in rs]
        cpu = [r["cpu"] for r in rs]
        stats[name] = (statistics.median(wall), min(wall), statistics.median(cpu), min(cpu))
        print(f"{name:8s}" + "".join(f"{v:10.2f} s" for v in stats[name]))
    sp = [a / b for a, b in zip(stats["numpy"], stats["numba"], strict=True)]
    print(f"{'speed-up':8s}" + "".join(f"{v:11.2f}x" for v in sp))
    print("\nfinal metrics (numpy | numba | |difference|):")
    f0, f1 = res["numpy"][0]["final"], res["numba"][0]["final"]
    worst = 0.0
    for var, ms in f0.items():
        for m, v0 in ms.items():
            v1 = f1[var][m]
            worst = max(worst, abs(v1 - v0))
            print(f"  {var:5s} {m:8s} {v0:.15f} | {v1:.15f} | {abs(v1 - v0):.1e}")
    same = all(r["final"] == res["numba"][0]["final"] for r in res["numba"])
    print(f"  max |difference| {worst:.1e}; numba runs bitwise identical to each other: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--quick", action="store_true", help="shorter timing budget")
    ap.add_argument("--e2e-reps", type=int, default=3)
    ap.add_argument("--no-e2e", action="store_true")
    a = ap.parse_args()
    micro(SIZES, 0.1 if a.quick else 0.4)
    if not a.no_e2e:
        e2e(a.e2e_reps)


if __name__ == "__main__":
    main()
