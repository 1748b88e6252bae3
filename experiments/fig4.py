"""Fig. 4 of the paper: convergence against iterations, the whole graph given from the start.

Left: N = 16 robots, 10 motions, robust kernel off: RMSE of T_WB, T_BS, t_BM after every
iteration of GBP (all robots in parallel, the paper's 30 % message dropout), block
Gauss-Seidel and block SOR (one iteration = one ordered sweep over the robots, each robot a
damped Gauss-Newton step on its own variables, see :mod:`coordinator.baselines.gauss_seidel`),
the same two with Choudhary et al.'s single linearisation (GS-lin, SOR-lin) and with one block
per variable instead of per robot (GS-var, SOR-var), with GTSAM Levenberg-Marquardt's final
error as a horizontal line.

Right: N = 16, 50 motions, robust kernel on (paper defaults), a share of the inter-robot GBP
messages dropped by the channel in every iteration (``ChannelConfig.loss``: 0 ... 100 %),
plus the run without any communication (``comm_range = 0``) for reference.

    python -m experiments.fig4           # 10 seeds, 200 (left) and 300 (right) iterations
    python -m experiments.fig4 --quick   # left N=16 T=10, right N=16 T=20, 2 seeds
    python -m experiments.fig4 --omega 1.2

In process only (the emulator has no batch schedule). Runs are cached under OUT/runs/.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.baselines.gauss_seidel import GS_OMEGA, SOR_OMEGA, GSSettings, solve_block
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import Swarm
from coordinator.world.simulated import World
from experiments import common as C

NAME = "fig4"
LOSSES = [0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0]
FULL = {
    "seeds": 10,
    "robots": 16,
    "steps_left": 10,
    "iters_left": 200,
    "steps_right": 50,
    "iters_right": 300,
}
QUICK = {
    "seeds": 2,
    "robots": 16,
    "steps_left": 10,
    "iters_left": 60,
    "steps_right": 20,
    "iters_right": 100,
}
BLOCK_SOLVERS = {  # name: (over-relaxed, re-linearised at every block update, blocks)
    "gs": (False, True, "robot"),
    "sor": (True, True, "robot"),
    "gs_lin": (False, False, "robot"),
    "sor_lin": (True, False, "robot"),
    "gs_var": (False, False, "variable"),
    "sor_var": (True, False, "variable"),
}
"""``gs``/``sor``: a damped Gauss-Newton step per robot block at the current estimates.
``*_lin``: Choudhary et al.'s scheme, the whole graph linearised once at the initial guess and
the linear system swept block by block (it converges to one Gauss-Newton step). ``*_var``: the
same linear system, one block per variable (Bertsekas and Tsitsiklis' block Gauss-Seidel at
the factor graph's granularity), robot after robot."""
ROBOT_BLOCKS = [k for k, v in BLOCK_SOLVERS.items() if v[2] == "robot"]
VARIABLE_BLOCKS = [k for k, v in BLOCK_SOLVERS.items() if v[2] == "variable"]


def label_of(name: str) -> str:
    """A curve's name in the figure: ``gbp`` -> GBP, ``gs_lin`` -> GS-lin."""
    head, _, tail = name.partition("_")
    return head.upper() + (f"-{tail}" if tail else "")


def gs_run(  # noqa: ANN001
    cfg,
    omega: float,
    sweeps: int,
    runs,
    bar: C.Bar,
    label: str,
    relinearise: bool = True,
    blocks: str = "robot",
) -> dict[str, Any]:
    s = GSSettings(omega=omega, robust=cfg.gbp.robust, relinearise=relinearise, blocks=blocks)
    kind = ("gs" if omega == 1.0 else "sor") + ("" if relinearise else "lin")
    kind += "" if blocks == "robot" else blocks
    key = f"{kind}{omega:g}_" + C.run_key(cfg, "block") + f"_sw{sweeps}"
    # the graph carries the calibration factors of cfg.gbp (calib, calib_sigma)
    want = {
        "world": asdict(cfg.world),
        "gbp": cfg.gbp.model_dump(),
        "settings": asdict(s),
        "sweeps": sweeps,
    }
    want = json.loads(json.dumps(want))  # as stored: tuples as lists

    def compute() -> dict[str, Any]:
        swarm = Swarm.of(World(cfg.world), cfg.gbp).sense_all()
        r = solve_block(swarm, sweeps, s, on_sweep=lambda k, _p: bar.iteration(k, sweeps))
        keep = ("history", "accepted", "rejected", "omega", "wall_s")
        return {k: r[k] for k in keep} | {"config": want}

    return C.cached_json(runs / key, want, compute, bar, label)


def gbp_curve(cfg: RunConfig, runs: Path, bar: C.Bar, iters: int, label: str) -> dict[str, Any]:
    """Whole-graph GBP from the start for ``iters`` iterations (cached), with the metrics
    after every iteration (``per_iteration``)."""
    kw = {"batch": True, "batch_iters": iters, "per_iteration": True, "label": label}
    return C.gbp_run(cfg, runs, bar, **kw)[0]


def all_curves(series: list) -> dict[str, list]:
    """``{"var.field": (seeds, K) curve}`` of every metric of per-iteration histories."""
    return {f"{v}.{f}": C.curves(series, v, f).tolist() for v, f in C.METRICS}


def first_below(curve: np.ndarray, level: float) -> int | None:
    hit = np.flatnonzero(curve <= level)
    return int(hit[0]) if len(hit) else None


def run_left(args: Any, bar: C.Bar) -> dict[str, Any]:
    runs = C.out_dir(args) / "runs"
    n, T, K = args.robots, args.steps_left, args.iters_left
    gbp, lm = [], []
    block: dict[str, list] = {name: [] for name in BLOCK_SOLVERS}
    walls: dict[str, list[float]] = {"gbp": [], **{name: [] for name in BLOCK_SOLVERS}, "lm": []}
    for s in range(args.seeds):
        cfg = C.make_config(n, T, s, robust=False)
        g = gbp_curve(cfg, runs, bar, K, f"left seed {s}: GBP")
        gbp.append(g["per_iteration"])
        walls["gbp"].append(g["wall_s"])
        for nm, (sor, relin, blocks) in BLOCK_SOLVERS.items():
            om = args.omega if sor else GS_OMEGA
            lab = f"left seed {s}: {nm} omega={om:g}"
            r = gs_run(cfg, om, K, runs, bar, lab, relin, blocks)
            block[nm].append(r["history"])
            walls[nm].append(r["wall_s"])
        lmr, _ = C.lm_run(cfg, runs, bar, label=f"left seed {s}: LM")
        lm.append(lmr["final"])
        walls["lm"].append(lmr["wall_s"])
    out: dict[str, Any] = {
        "robots": n,
        "steps": T,
        "iterations": K,
        "omega_sor": args.omega,
        "lm_final": C.aggregate(lm),
        "curves": {},
        "reach": {},
    }
    lm_ate = C.mean_std(m["T_WB"]["ate_m"] for m in lm)[0]
    level = 1.1 * lm_ate
    for name, series in (("gbp", gbp), *block.items()):
        out["curves"][name] = all_curves(series)
        mean = C.curves(series, "T_WB", "ate_m").mean(0)
        out["reach"][name] = first_below(mean, level)
    out["reach_level_m"] = level
    out["wall_s"] = {k: C.mean_std(v) for k, v in walls.items()}
    return out


def run_right(args: Any, bar: C.Bar) -> dict[str, Any]:
    runs = C.out_dir(args) / "runs"
    n, T, K = args.robots, args.steps_right, args.iters_right
    curves: dict[str, dict[str, list]] = {}
    finals: dict[str, list[dict]] = {}
    walls: dict[str, list[float]] = {}
    cases = [(f"{int(round(100 * p))}%", {"loss": p}) for p in args.losses]
    cases.append(("no comm.", {"comm_range": 0.0}))
    for name, kw in cases:
        series = []
        finals[name], walls[name] = [], []
        for s in range(args.seeds):
            cfg = C.make_config(n, T, s, robust=True, **kw)
            g = gbp_curve(cfg, runs, bar, K, f"right {name} seed {s}")
            series.append(g["per_iteration"])
            finals[name].append(g["final"])
            walls[name].append(g["wall_s"])
        curves[name] = all_curves(series)
    return {
        "robots": n,
        "steps": T,
        "iterations": K,
        "losses": args.losses,
        "curves": curves,
        "final": {k: C.aggregate(v) for k, v in finals.items()},
        "final_per_seed": finals,
        "wall_s": {k: C.mean_std(v) for k, v in walls.items()},
    }


def checks(left: dict[str, Any], right: dict[str, Any]) -> list[C.Check]:
    out = []
    r = left["reach"]

    def it(x: int | None) -> float:
        return float("inf") if x is None else float(x)

    for kind, names in (("variable", VARIABLE_BLOCKS), ("robot", ROBOT_BLOCKS)):
        others = [name for name in names if name in r]
        if not others:
            continue
        out.append(
            C.Check(
                "GBP reaches LM's final T_WB ATE + 10 % in fewer iterations than GS and SOR"
                f" ({kind} blocks: " + ", ".join(label_of(name) for name in others) + ")",
                all(it(r["gbp"]) < it(r[name]) for name in others),
                f"level {left['reach_level_m']:.4f} m; first iteration: "
                + ", ".join(f"{label_of(name)} {r[name]}" for name in ["gbp", *others])
                + " (None: not within the run)",
            )
        )
    f = right["final"]
    if "0%" in f and "80%" in f:
        a0, a80 = f["0%"]["T_WB"]["ate_m"]["mean"], f["80%"]["T_WB"]["ate_m"]["mean"]
        out.append(
            C.Check(
                "80 % inter-robot loss: final T_WB ATE within 1.2x of 0 %",
                a80 <= 1.2 * a0,
                f"{a80:.4f} vs {a0:.4f} m (ratio {a80 / a0:.3f})",
            )
        )
    if "100%" in f:
        fs100, fsn = right["final_per_seed"]["100%"], right["final_per_seed"]["no comm."]
        diff = max(
            abs(a[v][k] - b[v][k]) for a, b in zip(fs100, fsn, strict=True) for v in a for k in a[v]
        )
        out.append(
            C.Check(
                "100 % loss equals the run without communication",
                diff <= 1e-9,
                f"largest difference of any final metric {diff:.1e}",
            )
        )
    return out


def plot(left: dict[str, Any], right: dict[str, Any], path) -> None:  # noqa: ANN001
    plt = C.plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex="col")
    for row, (v, f) in enumerate(C.PANELS):
        ax = axes[row, 0]
        for name in left["curves"]:
            lab = label_of(name) + (f" (omega={left['omega_sor']:g})" if "sor" in name else "")
            ys = np.array(left["curves"][name][f"{v}.{f}"])
            C.band(ax, np.arange(ys.shape[1]), ys, lab)
        ax.axhline(left["lm_final"][v][f]["mean"], color="k", ls="--", lw=1, label="LM (final)")
        ax.set_ylabel(C.LABELS[(v, f)])
        ax.grid(alpha=0.3)
        ax = axes[row, 1]
        cmap = plt.get_cmap("viridis")
        keys = [k for k in right["curves"] if k != "no comm."]
        for j, name in enumerate(keys):
            ys = np.array(right["curves"][name][f"{v}.{f}"])
            C.band(ax, np.arange(ys.shape[1]), ys, name, color=cmap(j / max(1, len(keys) - 1)))
        ys = np.array(right["curves"]["no comm."][f"{v}.{f}"])
        ax.plot(np.arange(ys.shape[1]), ys.mean(0), "k:", lw=1.5, label="no comm.")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(f"N={left['robots']}, T={left['steps']}, whole graph, robust off")
    axes[0, 1].set_title(f"N={right['robots']}, T={right['steps']}, inter-robot messages dropped")
    axes[0, 0].legend(fontsize=8)
    axes[0, 1].legend(fontsize=7, ncol=2)
    axes[2, 0].set_xlabel("iteration (GS/SOR: ordered sweep)")
    axes[2, 1].set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _rounds(left: dict[str, Any]) -> str:
    """The same in sequential communication rounds: a GBP iteration is one parallel round,
    a GS/SOR sweep is N robot updates, each waiting for its predecessor."""
    r, n = left["reach"], left["robots"]

    def rounds(k: str, x: int | None) -> str:
        return "not reached" if x is None else str(x if k == "gbp" else x * n)

    return (
        " In sequential communication rounds (a GBP iteration is one parallel round, a sweep "
        f"N = {n} rounds, robot after robot): "
        + ", ".join(f"{label_of(k)} {rounds(k, x)}" for k, x in r.items())
        + "."
    )


def body_md(left: dict[str, Any], right: dict[str, Any], args: Any) -> str:
    lines = [
        f"Left: N = {left['robots']}, T = {left['steps']}, robust off, whole graph from the "
        f"start, {left['iterations']} iterations; GS: omega = {GS_OMEGA:g}, SOR: omega = "
        f"{left['omega_sor']:g} (default {SOR_OMEGA:g}, see coordinator/baselines/"
        f"gauss_seidel.py). Right: N = {right['robots']}, T = {right['steps']}, robust on, "
        f"{right['iterations']} iterations. {args.seeds} seeds; mean ± sample std.",
        "",
        "![Fig. 4](fig4.png)",
        "",
        "### Left: RMSE after k iterations (mean over seeds)",
        "",
    ]
    K = left["iterations"]
    ks = [k for k in (0, 1, 2, 5, 10, 20, 50, 100, 200, 300) if k <= K]
    rows = []
    for name in left["curves"]:
        for v, f in C.PANELS:
            ys = np.array(left["curves"][name][f"{v}.{f}"]).mean(0)
            rows.append([label_of(name), v] + [f"{ys[k]:.4f}" for k in ks])
    for v, f in C.PANELS:
        rows.append(["LM final", v] + [C.pm(left["lm_final"][v][f], 4)] + [""] * (len(ks) - 1))
    lines.append(C.md_table(["", "", *[f"k={k}" for k in ks]], rows))
    lines += [
        "",
        f"First iteration whose mean T_WB ATE is within LM + 10 % ({left['reach_level_m']:.4f} m):"
        + ", ".join(f" {label_of(k)} {x}" for k, x in left["reach"].items())
        + "."
        + _rounds(left),
        "",
        "GS, SOR: a damped Gauss-Newton step per robot block at the current estimates (the"
        " non-linear generalisation). GS-lin, SOR-lin: Choudhary et al.'s scheme, the whole"
        " graph linearised once at the initial guess and the linear system swept robot by"
        " robot. GS-var, SOR-var: the same linear system with one block per variable (a pose"
        " or a point), each robot in turn updating its own variables one by one: the stiff"
        " calibration factors between T_WB, T_WS and t_WM (sigma = calib_sigma) couple"
        " neighbouring blocks so strongly that these sweeps creep (see"
        " tests/test_experiments.py), while robot blocks solve those couplings exactly.",
        "",
        walls(left),
        "",
        "### Right: final RMSE against the inter-robot message loss",
        "",
        C.md_table(
            ["loss", *C.LABELS.values()],
            [[name, *C.metric_cells(a)] for name, a in right["final"].items()],
        ),
        "",
        walls(right),
    ]
    return "\n".join(lines) + "\n"


def walls(side: dict[str, Any]) -> str:
    return "Mean wall time per run [s]: " + ", ".join(
        f"{k} {v[0]:.1f}" for k, v in side["wall_s"].items()
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = C.parser(NAME, __doc__, backend=False)
    p.add_argument("--robots", type=int, default=None)
    p.add_argument("--steps-left", type=int, default=None)
    p.add_argument("--iters-left", type=int, default=None)
    p.add_argument("--steps-right", type=int, default=None)
    p.add_argument("--iters-right", type=int, default=None)
    p.add_argument("--omega", type=float, default=SOR_OMEGA, help="SOR relaxation factor")
    p.add_argument("--losses", type=lambda s: [float(x) for x in s.split(",")], default=LOSSES)
    args = C.parse(p, argv, QUICK, FULL)
    out = C.out_dir(args)
    cmd = C.command_line(NAME, argv)
    t0 = C.start()
    n_runs = args.seeds * (2 + len(BLOCK_SOLVERS)) + args.seeds * (len(args.losses) + 1)
    with C.Bar(n_runs, "Fig. 4 runs") as bar:
        left = run_left(args, bar)
        right = run_right(args, bar)
    chk = checks(left, right)
    plot(left, right, out / f"{NAME}.png")
    title = "Fig. 4: convergence (left) and communication failure (right)"
    body, data = body_md(left, right, args), {"left": left, "right": right}
    return C.finish(out, NAME, title, cmd, body, data, chk, t0)


if __name__ == "__main__":
    raise SystemExit(main())
