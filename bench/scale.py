"""Benchmark: the swarm at scale, in process and as agent processes, with its memory. Prints
a markdown table, one row per run, each run in its own process.

    python -m bench.scale --sim 256:10,1024:20 --run 256:10

``--sim N[:T],...``: ``swarm sim --robots N --steps T`` (T: ``--steps`` when not given;
numba threads as the environment has them); ``--run N[:T],...``: ``swarm run --robots N
--steps T`` (the coordinator and N forked agents). Memory: the process's peak RSS for
``sim``; for ``run`` the machine's used memory (``MemTotal - MemAvailable``) sampled every
0.5 s, its peak and its rise above the value before the run, which counts every agent, the
fork server and the coordinator.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def used_mb() -> float:
    """The machine's used memory [MB]: MemTotal - MemAvailable."""
    info = {}
    for line in Path("/proc/meminfo").read_text().splitlines():
        name, value = line.split(":", 1)
        info[name] = int(value.split()[0])
    return (info["MemTotal"] - info["MemAvailable"]) / 1024.0


class MemoryPeak:
    """Samples :func:`used_mb` in a thread until stopped."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.base = self.peak = used_mb()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s,), daemon=True)
        self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.peak = max(self.peak, used_mb())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, used_mb())


def one(cmd: str, n: int, steps: int, seed: int) -> dict:
    """One ``swarm cmd`` run in its own process: wall time, CPU, memory, final ATE."""
    out = Path(tempfile.mkdtemp(prefix=f"bench-scale-{cmd}-{n}-"))
    argv = ["--robots", str(n), "--steps", str(steps), "--seed", str(seed), "--out", str(out)]
    timed = [sys.executable, "-c", _CHILD, cmd, *argv]
    mem = MemoryPeak()
    t0 = time.perf_counter()
    proc = subprocess.run(timed, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    mem.stop()
    if proc.returncode != 0:
        raise RuntimeError(f"swarm {cmd} --robots {n} failed:\n{proc.stderr[-2000:]}")
    usage = json.loads(proc.stdout.strip().splitlines()[-1])
    final = json.loads((out / "results.json").read_text())["final"]["T_WB"]
    return {
        "cmd": f"swarm {cmd} --robots {n} --steps {steps} --seed {seed}",
        "wall": wall,
        "cpu": usage["user"] + usage["sys"],
        "sys": usage["sys"],
        "rss_mb": usage["maxrss_mb"],
        "mem_peak_mb": mem.peak,
        "mem_rise_mb": mem.peak - mem.base,
        "ate": final["ate_m"],
    }


#: The child: runs ``swarm`` quietly, then prints its own and its children's CPU and peak RSS.
_CHILD = """
import contextlib, io, json, resource, sys
from coordinator.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(sys.argv[1:])
s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"user": s.ru_utime + c.ru_utime, "sys": s.ru_stime + c.ru_stime,
                  "maxrss_mb": max(s.ru_maxrss, c.ru_maxrss) / 1024.0}))
sys.exit(code)
"""


def _cpu(r: dict) -> str:
    """CPU of a ``sim`` row; none for ``run``: its agents are the fork server's children,
    which this process's rusage does not see."""
    return "-" if r["cmd"].startswith("swarm run") else f"{r['cpu']:.0f} ({r['sys']:.0f})"


def _spec(text: str, steps: int) -> tuple[int, int]:
    """``N`` or ``N:T`` -> (N, T)."""
    n, _, t = text.partition(":")
    return int(n), int(t) if t else steps


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(allow_abbrev=False)
    p.add_argument("--sim", default="256:10,1024:20", help="in-process runs: N[:T],...")
    p.add_argument("--run", default="256:10", help="emulator runs: N[:T],... (empty: none)")
    p.add_argument("--steps", type=int, default=10, help="T where a run does not give it")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    jobs = [("sim", *_spec(x, a.steps)) for x in a.sim.split(",") if x]
    jobs += [("run", *_spec(x, a.steps)) for x in a.run.split(",") if x]
    rows = [one(cmd, n, t, a.seed) for cmd, n, t in jobs]
    print(
        f"`python -m bench.scale --sim {a.sim} --run {a.run} --steps {a.steps} --seed {a.seed}`\n"
    )
    print(
        "| run | wall [s] | CPU [s] (of which system) | peak RSS of one process [MB] | "
        "machine memory at peak / rise [MB] | final T_WB ATE [m] |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| `{r['cmd']}` | {r['wall']:.1f} | {_cpu(r)} | "
            f"{r['rss_mb']:.0f} | {r['mem_peak_mb']:.0f} / {r['mem_rise_mb']:.0f} | "
            f"{r['ate']:.4f} |"
        )


if __name__ == "__main__":
    main()
