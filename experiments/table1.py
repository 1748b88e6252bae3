"""Table I of the paper: accuracy at convergence against the number of robots.

For each N and seed: the initial guess (dead reckoning of the noisy odometry from the noisy
start, factory calibration), GTSAM Levenberg-Marquardt on the whole graph with calibration,
and incremental GBP (30 iterations after each of T = 50 motions) with and without
calibration; robust kernel off (paper Section V-A). RMSE ATE [m] and ARE [deg] of T_WB, T_BS
and t_BM, mean +- std (sample) over seeds, with the paper's numbers in brackets.

    python -m experiments.table1                 # N = 16, 32, 64, 128; 10 seeds
    python -m experiments.table1 --robots 16,32 --seeds 3
    python -m experiments.table1 --quick         # N = 8, 16; 10 iterations per step; 2 seeds
    python -m experiments.table1 --robots 64 --add   # add (or redo) N = 64 in OUT's table

Every run is cached under OUT/runs/ (one results.json each): an interrupted run resumes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments import common as C

NAME = "table1"

METHODS = ("initial", "lm", "gbp_calib", "gbp_nocalib")
#: The paper's Table I, a row per N and metric: the columns of :data:`METHODS` ("-": no number;
#: "Ours w/o calib." keeps the factory T_BS, t_BM).
PAPER_TABLE = """
16   T_WB ate_m    0.432  0.065  0.084  0.093
16   T_WB are_deg  7.422  1.858  1.970  2.313
16   T_BS ate_m    0.080  0.023  0.027  -
16   T_BS are_deg  8.852  1.156  1.268  -
16   t_BM ate_m    0.085  0.020  0.022  -
32   T_WB ate_m    0.434  0.051  0.062  0.075
32   T_WB are_deg  7.471  1.742  1.811  2.138
32   T_BS ate_m    0.082  0.021  0.025  -
32   T_BS are_deg  8.856  1.035  1.251  -
32   t_BM ate_m    0.087  0.019  0.022  -
64   T_WB ate_m    0.436  0.043  0.054  0.066
64   T_WB are_deg  7.402  1.684  1.761  2.082
64   T_BS ate_m    0.083  0.020  0.025  -
64   T_BS are_deg  8.810  0.969  1.214  -
64   t_BM ate_m    0.088  0.018  0.020  -
128  T_WB ate_m    0.434  0.039  0.049  0.060
128  T_WB are_deg  7.385  1.646  1.732  2.041
128  T_BS ate_m    0.085  0.018  0.022  -
128  T_BS are_deg  8.740  0.969  1.202  -
128  t_BM ate_m    0.087  0.017  0.020  -
"""


def _paper(table: str) -> dict[int, dict[str, dict[str, tuple[float | None, ...]]]]:
    """``{N: {var: {field: (one value per method)}}}`` of :data:`PAPER_TABLE`."""
    out: dict[int, dict[str, dict[str, tuple[float | None, ...]]]] = {}
    for line in table.strip().splitlines():
        n, var, field, *values = line.split()
        row = tuple(None if v == "-" else float(v) for v in values)
        out.setdefault(int(n), {}).setdefault(var, {})[field] = row
    return out


PAPER = _paper(PAPER_TABLE)
TITLES = {
    "initial": "Initial",
    "lm": "LM w/ calib.",
    "gbp_calib": "Ours w/ calib.",
    "gbp_nocalib": "Ours w/o calib.",
}
FULL = {"robots": [16, 32, 64, 128], "seeds": 10, "steps": 50, "iters": 30}
QUICK = {"robots": [8, 16], "seeds": 2, "steps": 50, "iters": 10}


def paper(n: int, var: str, field: str, method: str) -> float | None:
    row = PAPER.get(n, {}).get(var, {}).get(field)
    return None if row is None else row[METHODS.index(method)]


RUN_LABELS = {"lm": "LM", "gbp_calib": "GBP calib", "gbp_nocalib": "GBP no calib"}


def seed_runs(args: Any, n: int, s: int, runs) -> list[tuple[str, Any, tuple, dict]]:  # noqa: ANN001
    """The three cached runs of one (N, seed): ``(method, lm_run or gbp_run, args, kwargs)``."""
    base = C.make_config(n, args.steps, s, args.iters, robust=False)
    nocal = C.make_config(n, args.steps, s, args.iters, calib=False, robust=False)
    gbp = {"backend": args.backend}
    return [
        ("lm", C.lm_run, (base, runs), {}),
        ("gbp_calib", C.gbp_run, (base, runs), gbp),
        ("gbp_nocalib", C.gbp_run, (nocal, runs), gbp),
    ]


def run(args: Any, bar: C.Bar | None = None) -> dict[str, Any]:
    """Every run of the table; returns per-N, per-method aggregates and per-seed finals."""
    out = C.out_dir(args)
    runs = out / "runs"
    per: dict[str, Any] = {}
    if args.jobs > 1 and bar is not None:
        calls = [
            (fn, a, kw)
            for n in args.robots
            for s in range(args.seeds)
            for _, fn, a, kw in seed_runs(args, n, s, runs)
        ]
        C.prefetch(calls, args.jobs, bar)
    for n in args.robots:
        seeds: dict[str, list[dict]] = {m: [] for m in METHODS}
        wall: dict[str, list[float]] = {m: [] for m in METHODS if m != "initial"}
        for s in range(args.seeds):
            res = {
                m: fn(*a, bar, label=f"N={n} seed {s}: {RUN_LABELS[m]}", **kw)[0]
                for m, fn, a, kw in seed_runs(args, n, s, runs)
            }
            seeds["initial"].append(res["gbp_calib"]["initial"])
            for m, r in res.items():
                seeds[m].append(r["final"])
                wall[m].append(r["wall_s"])
        agg = {m: C.aggregate(v) for m, v in seeds.items()}
        agg["gbp_nocalib"] = {"T_WB": agg["gbp_nocalib"]["T_WB"]}  # its T_BS, t_BM: factory
        per[str(n)] = {
            "aggregate": agg,
            "per_seed": seeds,
            "wall_s": {m: C.mean_std(v) for m, v in wall.items()},
        }
    return per


def checks(per: dict[str, Any], robots: Sequence[int]) -> list[C.Check]:
    out: list[C.Check] = []
    # 1. initial guess within 20 % of the paper, on the rows the paper has (for other N the
    #    deviation from its N=16 row is reported, not checked: the initial error does not
    #    depend on N, but few robots and seeds make a small, noisy sample of it)
    worst, where, extra = 0.0, "", []
    for n in robots:
        for var, f in C.METRICS:
            ours = per[str(n)]["aggregate"]["initial"][var][f]["mean"]
            ref = paper(n if n in PAPER else 16, var, f, "initial")
            rel = abs(ours / ref - 1.0)
            if n not in PAPER:
                extra.append(rel)
            elif rel > worst:
                worst, where = rel, f"N={n} {var} {f}: {ours:.3f} vs {ref:.3f}"
    note = f"; N not in the paper: up to {max(extra):.1%} from its N=16 row" if extra else ""
    if where:
        out.append(
            C.Check(
                "Initial within 20 % of the paper",
                worst <= 0.2,
                f"worst {worst:.1%} ({where}){note}",
            )
        )
    # 2. GBP with calibration within 1.15x of our LM
    worst, where = 0.0, ""
    for n in robots:
        a = per[str(n)]["aggregate"]
        for var, f in C.METRICS:
            r = a["gbp_calib"][var][f]["mean"] / a["lm"][var][f]["mean"]
            if r > worst:
                worst, where = r, f"N={n} {var} {f}"
    out.append(
        C.Check(
            "GBP w/ calib within 1.15x of LM (every metric)",
            worst <= 1.15,
            f"worst ratio {worst:.3f} ({where})",
        )
    )
    # 3. GBP without calibration worse than with
    det, ok = [], True
    for n in robots:
        a = per[str(n)]["aggregate"]
        for f in ("ate_m", "are_deg"):
            w1, w0 = a["gbp_calib"]["T_WB"][f]["mean"], a["gbp_nocalib"]["T_WB"][f]["mean"]
            ok &= w0 > w1
            det.append(f"N={n} {f} {w0:.4f} vs {w1:.4f}")
    out.append(C.Check("GBP w/o calib worse than w/ calib (T_WB ATE, ARE)", ok, "; ".join(det)))
    # 4. accuracy improves with N (T_WB ATE of every method)
    if len(robots) > 1:
        det, ok = [], True
        for m in ("lm", "gbp_calib", "gbp_nocalib"):
            v = [per[str(n)]["aggregate"][m]["T_WB"]["ate_m"]["mean"] for n in robots]
            ok &= bool(np.all(np.diff(v) < 0))
            det.append(f"{m}: " + " > ".join(f"{x:.4f}" for x in v))
        out.append(C.Check("T_WB ATE falls as N grows (every method)", ok, "; ".join(det)))
    return out


def provenance_md(per: dict[str, Any]) -> str:
    """Which command made which rows (only when more than one did)."""
    by: dict[tuple[str, str], list[str]] = {}
    for n, row in per.items():
        pb = row.get("produced_by") or {}
        by.setdefault((pb.get("command", "?"), pb.get("created", "?")), []).append(n)
    if len(by) < 2:
        return ""
    lines = ["", "Rows by invocation (`--add` keeps the rows of earlier ones):", ""]
    for (cmd, created), ns in by.items():
        lines.append(f"- N = {', '.join(ns)}: `{cmd}` ({created})")
    return "\n".join(lines) + "\n"


def table_md(per: dict[str, Any], robots: Sequence[int]) -> str:
    head = ["N", "", *[f"{TITLES[m]} {u}" for m in METHODS for u in ("[m]", "[deg]")]]
    rows = []
    for n in robots:
        a = per[str(n)]["aggregate"]
        for var in C.VARS:
            row = [str(n) if var == "T_WB" else "", var]
            for m in METHODS:
                for f in ("ate_m", "are_deg"):
                    cell = a.get(m, {}).get(var, {}).get(f)
                    if cell is None:
                        row.append("-")
                        continue
                    ref = paper(n, var, f, m)
                    digits = 3 if f == "ate_m" else 2
                    row.append(
                        C.pm(cell, digits) + (f" ({ref:.{digits}f})" if ref is not None else "")
                    )
            rows.append(row)
    return C.md_table(head, rows)


def plot(per: dict[str, Any], robots: Sequence[int], path) -> None:  # noqa: ANN001
    plt = C.plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    x = np.array(robots)
    for ax, var in zip(axes, C.VARS, strict=True):
        for m, c in (("lm", "C0"), ("gbp_calib", "C1"), ("gbp_nocalib", "C2")):
            if var not in per[str(robots[0])]["aggregate"][m]:
                continue
            mu = np.array([per[str(n)]["aggregate"][m][var]["ate_m"]["mean"] for n in robots])
            sd = np.array([per[str(n)]["aggregate"][m][var]["ate_m"]["std"] for n in robots])
            ax.errorbar(x, mu, yerr=sd, marker="o", capsize=3, color=c, label=f"{TITLES[m]} (ours)")
            pn = [n for n in robots if paper(n, var, "ate_m", m) is not None]
            if pn:
                ax.plot(
                    pn,
                    [paper(n, var, "ate_m", m) for n in pn],
                    "--",
                    marker="x",
                    color=c,
                    alpha=0.6,
                    label=f"{TITLES[m]} (paper)",
                )
        ax.set_xscale("log", base=2)
        ax.set_xticks(x, [str(n) for n in robots])
        ax.set_xlabel("robots N")
        ax.set_ylabel(C.LABELS[(var, "ate_m")])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


SETTINGS = ("seeds", "steps", "iters", "backend")


def kept_rows(args: Any, out) -> dict[str, Any]:  # noqa: ANN001
    """With ``--add``: the rows of the table already in ``out`` for the N this invocation
    does not run, each with where it came from. Raises SystemExit naming the setting when
    the two invocations differ."""
    path = out / f"{NAME}.json"
    if not path.exists():
        return {}
    prev = json.loads(path.read_text())
    data = prev["data"]
    for k in SETTINGS:
        if data.get(k) != getattr(args, k):
            raise SystemExit(
                f"--add: {path} has {k}={data.get(k)!r}, this invocation {k}="
                f"{getattr(args, k)!r}; rows of different settings do not make one table"
            )
    origin = {
        "command": prev["command"],
        "git": prev["git"].get("commit"),
        "created": prev["created"],
    }
    rows = {}
    for n, row in data["results"].items():
        if int(n) not in args.robots:
            rows[n] = dict(row)
            rows[n].setdefault("produced_by", origin)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = C.parser(NAME, __doc__)
    p.add_argument(
        "--robots",
        type=lambda s: [int(x) for x in s.split(",")],
        default=None,
        help="comma-separated N (default 16,32,64,128; quick 8,16)",
    )
    p.add_argument("--steps", type=int, default=None, help="motions T (default 50)")
    p.add_argument("--iters", type=int, default=None, help="GBP iterations per step (default 30)")
    C.add_jobs_option(p)
    p.add_argument(
        "--add",
        action="store_true",
        help="keep the rows of the table already in OUT for other N (same seeds, T, "
        "iterations and backend) and add or replace the N of this invocation",
    )
    args = C.parse(p, argv, QUICK, FULL)
    out = C.out_dir(args)
    cmd = C.command_line(NAME, argv)
    kept = kept_rows(args, out) if args.add else {}
    t0 = C.start()
    with C.Bar(len(args.robots) * args.seeds * 3, "Table I runs") as bar:
        per = run(args, bar)
    git = C.INVOCATION["git"]
    for row in per.values():
        row["produced_by"] = {
            "command": cmd,
            "git": git.get("commit"),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
    per |= kept
    robots = sorted(int(n) for n in per)
    per = {str(n): per[str(n)] for n in robots}
    args.robots = robots
    chk = checks(per, args.robots)
    plot(per, args.robots, out / f"{NAME}.png")
    body = (
        f"N robots, T = {args.steps} motions, {args.iters} GBP iterations per step, robust "
        f"kernel off, {args.seeds} seeds (0..{args.seeds - 1}); backend {args.backend}. "
        "RMSE ATE [m] / ARE [deg], mean ± sample std over seeds; the paper's Table I in "
        "brackets. 'Ours w/o calib.' keeps the factory calibration (its T_BS, t_BM errors "
        "are the Initial ones).\n\n"
        + table_md(per, args.robots)
        + "\n\nMean wall time per run [s] (this machine, 2 shared cores):\n\n"
        + C.md_table(
            ["N", "LM", "GBP w/ calib", "GBP w/o calib"],
            [
                [n]
                + [f"{per[str(n)]['wall_s'][m][0]:.0f}" for m in ("lm", "gbp_calib", "gbp_nocalib")]
                for n in args.robots
            ],
        )
        + f"\n\n![T_WB, T_BS, t_BM ATE against N]({NAME}.png)\n"
        + provenance_md(per)
    )
    data = {
        "robots": args.robots,
        "seeds": args.seeds,
        "steps": args.steps,
        "iters": args.iters,
        "backend": args.backend,
        "results": per,
        "paper": {str(k): v for k, v in PAPER.items()},
    }
    title = "Table I: accuracy against the number of robots"
    return C.finish(out, NAME, title, cmd, body, data, chk, t0)


if __name__ == "__main__":
    raise SystemExit(main())
