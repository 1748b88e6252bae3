"""Fig. 5 of the paper: robustness to outliers (left) and a limited communication range (right).

Incremental GBP with the paper's defaults (N = 64 robots, 50 motions, 30 iterations per step,
30 % message dropout, capped regulariser), final RMSE of T_WB, T_BS and t_BM:

- left: a fraction of the range-bearing readings replaced by uniform noise over the
  sensor's measurement space (``WorldConfig.outliers``: 0 ... 50 %), with the DCS robust
  kernel (Phi = 10) on, and off for comparison;
- right: robots talk only to peers within a radius (0, 4, 6, 8, 10, 20 m, unlimited) of
  their true positions (the channel's range gate, DCS on), with the share of ordered robot
  pairs that were ever in range (``traffic.pairs_ever_in_range``).

    python -m experiments.fig5                     # N = 64, T = 50, 10 seeds
    python -m experiments.fig5 --quick             # N = 16, T = 20, 15 iterations, 2 seeds
    python -m experiments.fig5 --backend zenoh     # one process per robot over Zenoh

Runs are cached under OUT/runs/; an interrupted run resumes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from experiments import common as C

NAME = "fig5"
FULL = {
    "seeds": 10,
    "robots": 64,
    "steps": 50,
    "iters": 30,
    "outliers": [0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
    "radii": [0.0, 4.0, 6.0, 8.0, 10.0, 20.0, math.inf],
}
QUICK = {
    "seeds": 2,
    "robots": 16,
    "steps": 20,
    "iters": 15,
    "outliers": [0.0, 0.2, 0.4],
    "radii": [0.0, 4.0, 8.0, 20.0, math.inf],
}


def _floats(s: str) -> list[float]:
    return [math.inf if x.strip().lower() in ("inf", "none") else float(x) for x in s.split(",")]


def rlabel(r: float) -> str:
    return "Inf" if math.isinf(r) else f"{r:g} m"


def outlier_config(args: Any, seed: int, robust: bool, frac: float) -> Any:
    return C.make_config(args.robots, args.steps, seed, args.iters, robust=robust, outliers=frac)


def radius_config(args: Any, seed: int, rad: float) -> Any:
    r = None if math.isinf(rad) else rad
    return C.make_config(args.robots, args.steps, seed, args.iters, robust=True, comm_range=r)


def all_configs(args: Any) -> list[Any]:
    """Every run of the figure, in the order :func:`run` reads them."""
    out = [
        outlier_config(args, s, robust, frac)
        for robust in (True, False)
        for frac in args.outliers
        for s in range(args.seeds)
    ]
    return out + [radius_config(args, s, rad) for rad in args.radii for s in range(args.seeds)]


def sweep_order(args: Any) -> list[Any]:
    """Every distinct run, seed by seed: a sweep stopped part-way leaves whole seeds in the
    cache, so ``--seeds K`` for the seeds done builds the figure from it without a new run.
    (The unlimited radius is the outlier-free DCS run: one run serves both panels.)"""
    distinct = {C.run_key(cfg, "gbp"): cfg for cfg in all_configs(args)}
    return sorted(distinct.values(), key=lambda cfg: cfg.world.seed)


def made_by(res: dict[str, Any]) -> str:
    """The commit recorded in a run's results (runs cached before it was recorded: none)."""
    return (res.get("git") or {}).get("commit") or "unrecorded"


def run(args: Any, bar: C.Bar) -> dict[str, Any]:
    runs = C.out_dir(args) / "runs"
    if args.jobs > 1:
        calls = [(C.gbp_run, (cfg, runs), {"backend": args.backend}) for cfg in sweep_order(args)]
        C.prefetch(calls, args.jobs, bar)
    commits: set[str] = set()

    def point(config: Callable[[int], Any], label: str, pairs: bool = False) -> dict[str, Any]:
        """One point of the figure: the runs ``config(seed)`` of every seed, over seeds."""
        rs = []
        for s in range(args.seeds):
            r, _ = C.gbp_run(config(s), runs, bar, backend=args.backend, label=f"{label} seed {s}")
            commits.add(made_by(r))
            rs.append(r)
        fin = [r["final"] for r in rs]
        out: dict[str, Any] = {"final": C.aggregate(fin), "per_seed": fin}
        if pairs:
            ever = [r["traffic"]["pairs_ever_in_range"] for r in rs]
            out["pairs_ever_in_range"] = C.mean_std(ever)
        out["wall_s"] = C.mean_std(r["wall_s"] for r in rs)
        return out

    left: dict[str, Any] = {"dcs": {}, "nodcs": {}}
    for robust, key in ((True, "dcs"), (False, "nodcs")):
        for frac in args.outliers:
            left[key][f"{frac:g}"] = point(
                lambda s, robust=robust, frac=frac: outlier_config(args, s, robust, frac),
                f"outliers {frac:.0%} {'DCS' if robust else 'no DCS'}",
            )
    right: dict[str, Any] = {}
    for rad in args.radii:
        right[rlabel(rad)] = {"radius_m": None if math.isinf(rad) else rad} | point(
            lambda s, rad=rad: radius_config(args, s, rad), f"radius {rlabel(rad)}", pairs=True
        )
    return {
        "robots": args.robots,
        "steps": args.steps,
        "iters": args.iters,
        "seeds": args.seeds,
        "outliers": args.outliers,
        "run_commits": sorted(commits),
        "left": left,
        "right": right,
    }


def checks(d: dict[str, Any]) -> list[C.Check]:
    out = []
    left = d["left"]["dcs"]
    if "0" in left and "0.4" in left:
        a0 = left["0"]["final"]["T_WB"]["ate_m"]["mean"]
        a4 = left["0.4"]["final"]["T_WB"]["ate_m"]["mean"]
        off = d["left"]["nodcs"]["0.4"]["final"]["T_WB"]["ate_m"]["mean"]
        out.append(
            C.Check(
                "40 % outliers, DCS on: final T_WB ATE at most 1.3x the outlier-free run",
                a4 <= 1.3 * a0,
                f"{a4:.4f} vs {a0:.4f} m (ratio {a4 / a0:.2f}); "
                f"DCS off: {off:.4f} m (ratio {off / a0:.2f})",
            )
        )
    v = [x["final"]["T_WB"]["ate_m"]["mean"] for x in d["right"].values()]
    out.append(
        C.Check(
            "final T_WB ATE falls as the communication radius grows",
            bool(np.all(np.diff(v) < 0)),
            " > ".join(f"{k} {x:.4f}" for k, x in zip(d["right"], v, strict=True)),
        )
    )
    return out


def plot(d: dict[str, Any], path) -> None:  # noqa: ANN001
    plt = C.plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 9))
    fr = [float(k) for k in d["left"]["dcs"]]
    radii = list(d["right"])
    xr = np.arange(len(radii))
    for row, (v, f) in enumerate(C.PANELS):
        ax = axes[row, 0]
        for key, lab, m in (("dcs", "DCS on", "o-"), ("nodcs", "DCS off", "s--")):
            mu = [d["left"][key][k]["final"][v][f]["mean"] for k in d["left"][key]]
            sd = [d["left"][key][k]["final"][v][f]["std"] for k in d["left"][key]]
            ax.errorbar(100 * np.array(fr), mu, yerr=sd, fmt=m, capsize=3, label=lab)
        ax.set_yscale("log")  # without DCS the error grows by orders of magnitude
        ax.set_ylabel(C.LABELS[(v, f)])
        ax.grid(alpha=0.3)
        ax = axes[row, 1]
        mu = [d["right"][k]["final"][v][f]["mean"] for k in radii]
        sd = [d["right"][k]["final"][v][f]["std"] for k in radii]
        ax.errorbar(xr, mu, yerr=sd, fmt="o-", capsize=3, color="C0", label="final RMSE")
        ax.set_xticks(xr, radii)
        ax.set_ylabel(C.LABELS[(v, f)])
        ax.grid(alpha=0.3)
        ax2 = ax.twinx()
        ax2.bar(
            xr,
            [100 * d["right"][k]["pairs_ever_in_range"][0] for k in radii],
            alpha=0.15,
            color="C2",
            label="pairs ever in range",
        )
        ax2.set_ylim(0, 105)
        ax2.set_ylabel("pairs ever in range [%]", color="C2")
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
    axes[0, 0].set_title(f"N={d['robots']}, T={d['steps']}: outlier fraction")
    axes[0, 1].set_title("communication radius (DCS on)")
    axes[0, 0].legend(fontsize=8)
    axes[2, 0].set_xlabel("outliers [%]")
    axes[2, 1].set_xlabel("communication radius")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def body_md(d: dict[str, Any], args: Any) -> str:
    cols = list(C.LABELS.values())
    lines = [
        f"N = {d['robots']}, T = {d['steps']}, {d['iters']} GBP iterations per step, "
        f"{d['seeds']} seeds, backend {args.backend}; final RMSE, mean ± sample std.",
        "",
        "![Fig. 5](fig5.png)",
        "",
        "### Left: outliers",
        "",
    ]
    rows = []
    for frac in d["left"]["dcs"]:
        for key, lab in (("dcs", "on"), ("nodcs", "off")):
            rows.append([f"{float(frac):.0%}", lab, *C.metric_cells(d["left"][key][frac]["final"])])
    lines.append(C.md_table(["outliers", "DCS", *cols], rows))
    lines += ["", "### Right: communication radius (DCS on)", ""]
    rows = []
    for k, x in d["right"].items():
        pm, ps = x["pairs_ever_in_range"]
        pr = f"{100 * pm:.1f} ± {100 * ps:.1f}" if d["seeds"] > 1 else f"{100 * pm:.1f}"
        rows.append([k, pr, *C.metric_cells(x["final"])])
    lines.append(C.md_table(["radius", "pairs ever in range [%]", *cols], rows))
    walls = [x["wall_s"][0] for x in d["right"].values()]
    lines += ["", f"Mean wall time per run of the radius sweep: {np.mean(walls):.0f} s."]
    made = ", ".join(c[:7] for c in d.get("run_commits", []))
    lines += ["", f"The runs were made by the code of commit(s) {made} (each run's results.json)."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = C.parser(NAME, __doc__)
    p.add_argument("--robots", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--iters", type=int, default=None, help="GBP iterations per step")
    p.add_argument("--outliers", type=_floats, default=None, help="fractions, e.g. 0,0.2,0.4")
    p.add_argument("--radii", type=_floats, default=None, help="metres, e.g. 0,4,8,inf")
    C.add_jobs_option(p)
    args = C.parse(p, argv, QUICK, FULL)
    out = C.out_dir(args)
    cmd = C.command_line(NAME, argv)
    t0 = C.start()
    n_runs = args.seeds * (2 * len(args.outliers) + len(args.radii))
    with C.Bar(n_runs, "Fig. 5 runs") as bar:
        d = run(args, bar)
    chk = checks(d)
    plot(d, out / f"{NAME}.png")
    title = "Fig. 5: outliers (left) and communication radius (right)"
    return C.finish(out, NAME, title, cmd, body_md(d, args), d, chk, t0)


if __name__ == "__main__":
    raise SystemExit(main())
