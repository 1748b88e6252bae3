"""Shared machinery of the paper's experiments (``python -m experiments.NAME``).

- command lines: every script takes ``--quick`` (small N, few seeds: minutes), ``--out DIR``
  (default ``experiments/results/``), ``--seeds N`` and, where it makes sense,
  ``--backend inproc|zenoh``; :func:`command_line` is the exact command that ran;
- runs and their cache: :func:`gbp_run` / :func:`lm_run` run one configuration (in process,
  or through the Zenoh emulator via :func:`coordinator.runtime.launcher.run_emulator`) and keep its
  ``results.json`` (the results schema of :mod:`coordinator.runs.result`) in a directory named
  after the configuration; an interrupted sweep resumes from what is there. A cached run is
  reused only if its stored ``config`` equals the requested one (:func:`cached_json`, which
  also keeps any other computation, such as Fig. 4's block Gauss-Seidel runs);
- aggregation over seeds: :func:`mean_std` (sample standard deviation, ``ddof = 1``; 0 for
  one seed) and :func:`aggregate` on the schema's metrics ``M``;
- outputs: :func:`write_outputs` writes ``NAME.md`` and ``NAME.json`` (numbers, checks, the
  command line, the git commit) next to the PNGs, :func:`finish` also prints the page;
  :func:`md_table`, :func:`pm` and :func:`metric_cells` format;
- plots: :func:`plt` (matplotlib on the Agg backend) and :func:`band` (mean with a +-std band);
- progress: :class:`Bar`, a rich progress bar with one line for the sweep and one for the
  iterations of the run in progress.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from agent.gbp.settings import GBPSettings
from coordinator.runs.config import RunConfig
from coordinator.runs.result import write_json
from coordinator.world.channel import Channel, ChannelConfig
from coordinator.world.simulated import World, WorldConfig

ROOT = Path(__file__).resolve().parent
DEFAULT_OUT = ROOT / "results"
VARS = ("T_WB", "T_BS", "t_BM")
RUNS_USED: dict[str, float] = {}  # run directory -> wall time [s] of each run an invocation used
INVOCATION: dict[str, Any] = {}  # git state when the invocation started (:func:`start`)
FIELDS = {"T_WB": ("ate_m", "are_deg"), "T_BS": ("ate_m", "are_deg"), "t_BM": ("ate_m",)}
METRICS = [(var, f) for var, fields in FIELDS.items() for f in fields]  # the table columns
PANELS = [(var, "ate_m") for var in VARS]  # the figure rows
LABELS = {(v, f): f"{v} {'ATE [m]' if f == 'ate_m' else 'ARE [deg]'}" for v, f in METRICS}
#: Fields a run's config gained after runs in the cache were made, with the value those runs
#: had: a cached config without them is the same config.
LATER_FIELDS: dict[str, Any] = {"sensor": "range-bearing", "window": None, "window_prior": "joint"}


# ----------------------------------------------------------------------------- command line
def parser(
    name: str,
    doc: str | None,
    backend: bool = True,
    seeds: bool = True,
    quick: str = "small configuration (minutes)",
) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python -m experiments.{name}",
        description=(doc or "").strip().splitlines()[0] if doc else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument(
        "--out", type=Path, default=None, help=f"default {DEFAULT_OUT}[/quick with --quick]"
    )
    if seeds:
        p.add_argument("--seeds", type=int, default=None, help="number of seeds (0..N-1)")
    if backend:
        p.add_argument(
            "--backend",
            choices=["inproc", "zenoh"],
            default="inproc",
            help="in-process robots (default) or the Zenoh emulator (one process per robot)",
        )
    return p


def parse(
    p: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    quick: dict[str, Any],
    full: dict[str, Any],
) -> argparse.Namespace:
    """Parse ``argv``, fill every option left unset from the preset (``quick`` with
    ``--quick``, else ``full``), and send quick runs to ``DEFAULT_OUT / "quick"`` unless
    ``--out`` is given."""
    args = p.parse_args(argv)
    from coordinator.cli.extras import MissingExtraError, require

    try:
        require("viz", p.prog)  # the figures
    except MissingExtraError as e:
        p.exit(2, f"{p.prog}: {e}\n")
    for k, v in (quick if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.out is None and args.quick:
        args.out = DEFAULT_OUT / "quick"
    return args


def out_dir(args: argparse.Namespace) -> Path:
    return Path(args.out) if args.out is not None else DEFAULT_OUT


def command_line(name: str, argv: Sequence[str] | None) -> str:
    argv = list(sys.argv[1:] if argv is None else argv)
    return " ".join(["python", "-m", f"experiments.{name}", *map(shlex.quote, argv)])


def git_state() -> dict[str, Any]:
    def git(*a: str) -> str:
        return subprocess.run(
            ["git", *a], cwd=ROOT.parent, capture_output=True, text=True, check=False
        ).stdout.strip()

    commit = git("rev-parse", "HEAD")
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"commit": commit or None, "dirty": dirty}


@functools.cache
def code_state() -> dict[str, Any]:
    """:func:`git_state` when this process first asked, before its first run: the code the
    process imported, whatever the checkout holds later (a sweep's worker processes
    outlive commits made while they run)."""
    return git_state()


# ----------------------------------------------------------------------------- configs
def make_config(
    robots: int,
    steps: int,
    seed: int,
    iters: int = 30,
    *,
    calib: bool = True,
    robust: bool = True,
    outliers: float = 0.0,
    comm_range: float | None = None,
    loss: float = 0.0,
    same_extrinsics: bool = False,
) -> RunConfig:
    """The paper's defaults (GBPSettings) with one seed for world, GBP dropout and channel."""
    world = WorldConfig(
        robots=robots, steps=steps, seed=seed, outliers=outliers, same_extrinsics=same_extrinsics
    )
    gbp = GBPSettings(seed=seed, calib=calib, robust=robust, iters_per_step=iters)
    channel = ChannelConfig(comm_range=comm_range, loss=loss, seed=seed)
    return RunConfig(world=world, gbp=gbp, channel=channel)


def pairs_ever_in_range(world_cfg: WorldConfig, comm_range: float | None) -> float:
    """Share of ordered robot pairs whose link was up at some step (the channel's range gate
    on the true positions after each motion, as ``run_gbp`` counts it)."""
    from coordinator.runs.inproc import pairs_ever_in_range as share

    world = World(world_cfg)
    ch = Channel(ChannelConfig(comm_range=comm_range))
    for _ in range(world_cfg.steps):
        world.advance()
        ch.update(world.positions())
    return share(ch, world.n)


# ----------------------------------------------------------------------------- progress
class Bar:
    """Two progress lines: the sweep (runs done / planned) and the current run."""

    def __init__(self, total_runs: int, title: str, console: Console | None = None) -> None:
        self.p = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console or Console(stderr=True),
            transient=False,
        )
        self._runs = self.p.add_task(title, total=total_runs)
        self._it = self.p.add_task("", total=1, visible=False)

    def __enter__(self) -> Bar:
        self.p.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.p.__exit__(*exc)

    def start(self, label: str) -> None:
        self.p.update(self._it, description=label, completed=0, total=1, visible=True)

    def iteration(self, done: int, total: int) -> None:
        self.p.update(self._it, completed=done, total=max(total, 1))

    def emulator(self, what: str, done: int, total: int) -> None:
        self.iteration(done, total)

    def done(self) -> None:
        self.p.advance(self._runs)


# ----------------------------------------------------------------------------- runs + cache
def _load(path: Path, config: dict[str, Any]) -> dict[str, Any] | None:
    f = path / "results.json"
    if not f.exists():
        return None
    try:
        res = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    stored = res.get("config")
    if isinstance(stored, dict):
        stored = {k: v for k, v in LATER_FIELDS.items() if k in config} | stored
    return res if stored == config else None


def start() -> float:
    """Start of an invocation: resets the run counters and notes the checkout's git state
    (what :func:`write_outputs` records: its own figure files, rewritten on the way, do not
    make a clean checkout dirty); returns the time for :func:`write_outputs`."""
    RUNS_USED.clear()
    INVOCATION["git"] = git_state()
    return time.time()


def load_estimates(path: Path) -> dict[str, np.ndarray]:
    z = np.load(path / "estimates.npz")
    return {k: z[k] for k in z.files}


def run_key(cfg: RunConfig, kind: str) -> str:
    """A readable directory name for one run (its config is checked on reuse)."""
    w, g, c = cfg.world, cfg.gbp, cfg.channel
    parts = [kind, f"N{w.robots}", f"T{w.steps}", f"it{g.iters_per_step}", f"s{w.seed}"]
    parts.append("calib" if g.calib else "nocalib")
    parts.append("dcs" if g.robust else "nodcs")
    if w.outliers:
        parts.append(f"out{w.outliers:g}")
    if c.comm_range is not None:
        parts.append(f"r{c.comm_range:g}")
    if c.loss:
        parts.append(f"loss{c.loss:g}")
    if w.same_extrinsics:
        parts.append("same")
    return "_".join(parts)


def cached_json(
    path: Path,
    config: dict[str, Any],
    fn: Callable[[], dict[str, Any]],
    bar: Bar | None = None,
    label: str | None = None,
    reuse: bool = True,
) -> dict[str, Any]:
    """One cached computation, in ``path/results.json``: the stored results if their
    ``config`` equals ``config`` (and ``reuse``), else ``fn()`` (a JSON-able dict holding
    that ``config``), stored. Shown on ``bar`` as ``label`` (default: the directory name)
    and noted in :data:`RUNS_USED`, keyed by the directory: a run that serves two rows
    (Fig. 5's outlier-free run is also its unlimited radius) costs its wall time once."""
    if bar is not None:
        bar.start(label or path.name)
    res = _load(path, config) if reuse else None
    if res is None:
        path.mkdir(parents=True, exist_ok=True)
        res = fn()
        write_json(path / "results.json", res)
    if bar is not None:
        bar.done()
    RUNS_USED[str(path)] = float(res.get("wall_s") or 0.0)
    return res


def gbp_run(
    cfg: RunConfig,
    runs_dir: Path,
    bar: Bar | None = None,
    *,
    backend: str = "inproc",
    estimates: bool = False,
    batch: bool = False,
    batch_iters: int | None = None,
    per_iteration: bool = False,
    label: str | None = None,
) -> tuple[dict[str, Any], Path]:
    """One GBP run, cached in ``runs_dir/<key>/results.json``.

    ``estimates``: also keep ``estimates.npz`` (T_WB, T_BS, t_BM). ``batch``/``batch_iters``:
    the whole graph from the start (in process only). ``per_iteration``: the results gain
    ``"per_iteration"``, the metrics after every iteration (index 0: the initial guess);
    in process only."""
    key, want = run_key(cfg, "gbp"), cfg.to_dict()
    if batch:
        key += f"_batch{batch_iters}"
        want |= {"schedule": "batch", "batch_iters": batch_iters}
    if backend != "inproc":
        if batch or per_iteration:
            raise ValueError("batch and per-iteration runs need the in-process backend")
        key += f"_{backend}"
        want |= {"backend": backend}
    path = runs_dir / key
    code = code_state()

    def run() -> dict[str, Any]:
        hist: list[dict[str, Any]] = []
        if backend == "zenoh":
            from coordinator.runtime.launcher import run_emulator

            out = run_emulator(cfg, path / "emulator", progress=bar.emulator if bar else None)
            out.traffic["pairs_ever_in_range"] = pairs_ever_in_range(
                cfg.world, cfg.channel.comm_range
            )
        else:
            from coordinator.runs.inproc import run_gbp

            cb = (lambda info: hist.append(info.metrics())) if per_iteration else None
            progress = bar.iteration if bar else None
            out = run_gbp(cfg, progress, on_iteration=cb, batch=batch, batch_iters=batch_iters)
        res = out.to_json()
        if per_iteration:
            res["per_iteration"] = [res["initial"], *hist]
        if estimates:
            assert out.estimates is not None, "a robot reported no estimates"
            T_WB, T_BS, t_BM = out.estimates
            np.savez_compressed(path / "estimates.npz", T_WB=T_WB, T_BS=T_BS, t_BM=t_BM)
        return res | {"git": code}

    have = not estimates or (path / "estimates.npz").exists()
    return cached_json(path, want, run, bar, label, have), path


def lm_run(
    cfg: RunConfig, runs_dir: Path, bar: Bar | None = None, label: str | None = None
) -> tuple[dict[str, Any], Path]:
    """GTSAM Levenberg-Marquardt on the same world (batch), cached like :func:`gbp_run`."""
    from coordinator.baselines.lm import run_lm

    path = runs_dir / run_key(cfg, "lm")
    code = code_state()
    want = replace(cfg, solver="lm").to_dict()
    return cached_json(path, want, lambda: run_lm(cfg).to_json() | {"git": code}, bar, label), path


def add_jobs_option(p: argparse.ArgumentParser) -> None:
    """``--jobs N``: run the runs N at a time in worker processes (see :func:`prefetch`)."""
    p.add_argument(
        "--jobs",
        type=_positive_int,
        default=1,
        help="runs at once, each in its own process (default 1; wall times per run are "
        "then those of runs sharing the machine)",
    )


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def worker_threads(jobs: int) -> int:
    """numba threads for each of ``jobs`` worker processes: the cores shared out, at least
    one (more threads than cores make the parallel kernels' threads wait on each other)."""
    return max(1, (os.cpu_count() or 1) // jobs)


def set_threads(n: int) -> None:
    """A worker process's numba threads (results do not depend on them)."""
    import numba

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def prefetch(calls: Sequence[tuple[Callable[..., Any], tuple, dict]], jobs: int, bar: Bar) -> None:
    """Run the cached runs ``calls`` (``(lm_run or gbp_run, args, kwargs)``, no bar) in
    ``jobs`` worker processes, so that the caller's own pass then reads every result from
    the cache. Each worker is a fresh interpreter (``spawn``: this process may have a
    progress thread running); an error in any run is raised here."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    init = {"initializer": set_threads, "initargs": (worker_threads(jobs),)}
    with ProcessPoolExecutor(jobs, mp_context=ctx, **init) as ex:
        bar.start(f"{len(calls)} runs on {jobs} worker processes")
        futures = [ex.submit(fn, *args, **kw) for fn, args, kw in calls]
        for i, f in enumerate(as_completed(futures), 1):
            f.result()
            bar.iteration(i, len(calls))


# ----------------------------------------------------------------------------- aggregation
def mean_std(values: Iterable[float]) -> tuple[float, float]:
    v = np.asarray(list(values), dtype=np.float64)
    if len(v) == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def aggregate(ms: Sequence[dict[str, dict[str, float]]]) -> dict[str, dict[str, dict[str, float]]]:
    """Mean and std over seeds of metrics ``M``: ``{var: {field: {"mean", "std", "n"}}}``."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for var, f in METRICS:
        if all(var in m for m in ms):
            mu, sd = mean_std(m[var][f] for m in ms)
            out.setdefault(var, {})[f] = {"mean": mu, "std": sd, "n": len(ms)}
    return out


def curves(
    series: Sequence[Sequence[dict[str, dict[str, float]]]], var: str, field: str
) -> np.ndarray:
    """(seeds, K) array of one metric along per-iteration histories (truncated to the
    shortest)."""
    k = min(len(s) for s in series)
    return np.array([[h[var][field] for h in s[:k]] for s in series])


# ----------------------------------------------------------------------------- outputs
def pm(m: dict[str, float] | None, digits: int = 3) -> str:
    if m is None:
        return "-"
    if m.get("n", 1) > 1:
        return f"{m['mean']:.{digits}f} ± {m['std']:.{digits}f}"
    return f"{m['mean']:.{digits}f}"


def metric_cells(a: dict[str, dict[str, dict[str, float]]], digits: int = 4) -> list[str]:
    """:func:`pm` of every metric of an :func:`aggregate`, in the order of :data:`LABELS`."""
    return [pm(a[v][f], digits) for v, f in METRICS]


def md_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(map(str, headers)) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


@dataclass
class Check:
    name: str
    ok: bool
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "ok": bool(self.ok), "detail": self.detail}


def write_outputs(
    out: Path,
    stem: str,
    title: str,
    command: str,
    body_md: str,
    data: dict[str, Any],
    checks: Sequence[Check] = (),
    started: float | None = None,
) -> tuple[Path, Path]:
    """``out/stem.md`` (title, command, body, checks) and ``out/stem.json`` (the numbers)."""
    out.mkdir(parents=True, exist_ok=True)
    git = INVOCATION.get("git") or git_state()
    wall = None if started is None else time.time() - started
    stamp = f"git {git['commit']}{' (with uncommitted changes)' if git['dirty'] else ''}; "
    stamp += time.strftime("%Y-%m-%d %H:%M:%S")
    if wall:
        stamp += f"; wall time of this invocation {wall:.0f} s (cached runs are not re-run)"
    md = (
        f"# {title}\n\nProduced by\n\n```\n{command}\n```\n\n{stamp}\n\n{len(RUNS_USED)} runs, "
        f"{sum(RUNS_USED.values()):.0f} s of run wall time in total (what this command costs "
        "without its cache; each run timed on the machine that ran it).\n\n"
        + body_md.rstrip()
        + "\n"
    )
    if checks:
        cells = [(c.name, "yes" if c.ok else "**no**", c.detail) for c in checks]
        md += "\n## Checks\n\n" + md_table(["check", "holds", "measured"], cells) + "\n"
    pmd = out / f"{stem}.md"
    pmd.write_text(md)
    pj = out / f"{stem}.json"
    pj.write_text(
        json.dumps(
            {
                "command": command,
                "git": git,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "wall_s": wall,
                "runs_wall_s": sum(RUNS_USED.values()),
                "runs": len(RUNS_USED),
                "checks": [c.to_dict() for c in checks],
                "data": data,
            },
            indent=1,
        )
    )
    return pmd, pj


def finish(*args: Any, **kwargs: Any) -> int:
    """The end of a script's ``main``: :func:`write_outputs` (same arguments), then the page
    printed; returns the exit code, 0."""
    md, _ = write_outputs(*args, **kwargs)
    print(md.read_text())
    return 0


# ----------------------------------------------------------------------------- plots
def plt():  # noqa: ANN201 - matplotlib.pyplot, imported on the Agg backend
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def band(ax, x: np.ndarray, ys: np.ndarray, label: str, **kw: Any) -> None:  # noqa: ANN001
    """Mean over rows of ``ys`` with a +-std band."""
    ys = np.atleast_2d(ys)
    mu = ys.mean(0)
    (line,) = ax.plot(x, mu, label=label, **kw)
    if len(ys) > 1:
        sd = ys.std(0, ddof=1)
        ax.fill_between(x, mu - sd, mu + sd, color=line.get_color(), alpha=0.2, linewidth=0)
