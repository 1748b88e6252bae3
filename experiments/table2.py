"""Table II of the paper: localisation on real data (UTIAS MR.CLAM), with and without
artificial calibration noise, with and without auto-calibration.

    python -m experiments.table2 [--quick] [--out DIR] [--dataset PATH]

Four in-process runs on MR.CLAM dataset 6 (the paper used datasets 1-4, which are not
available here; dataset 6 has the same robots, arena and sensors) at the paper's settings:
SE(2), 1 s grid, sliding window of 30 timesteps, 30 GBP iterations per step, dropout 0.3,
DCS on, odometry sigma (0.05 m, 0.01 m, 5 deg) per step, range-bearing (0.08 m, 2 deg),
calibration noise (0.05 m, 10 deg) per robot from the seed; each leaving timestep
eliminated into one prior per robot (``--window-prior joint``). Each row beside the
centralised MAP of the same factors over the whole run (``run_map``) and the same MAP with
each pose reported at the window's lag (``run_map(lag=30)``). Writes ``table2.md`` and
``table2.json`` (with the command that produced them) next to the paper's numbers, in
``experiments/results/`` (``experiments/results/quick/`` with ``--quick``: the first 120 s).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console

from agent.gbp.settings import GBPSettings
from coordinator.baselines.batch_map import run_map
from coordinator.cli.options import progress_bar
from coordinator.runs.mrclam import run_inproc
from coordinator.runs.result import write_json
from coordinator.world.mrclam import MrclamConfig, default_dataset_path, load
from experiments import common as C

NAME = "table2"
#: Table II of the paper: RMSE ATE [m] on MR.CLAM datasets 1-4 and their average.
PAPER = {
    (False, False): [0.102, 0.0976, 0.0690, 0.0712, 0.0851],
    (False, True): [0.102, 0.0967, 0.0706, 0.0694, 0.0847],
    (True, False): [0.122, 0.121, 0.0974, 0.0855, 0.107],
    (True, True): [0.111, 0.120, 0.0825, 0.0809, 0.0984],
}
ROWS = [(False, False), (False, True), (True, False), (True, True)]  # (noise, auto-calib)
LAG_EVERY = 5  # the lag MAP's solve interval: each pose reported at lag W to W + 4 steps


def mark(b: bool) -> str:
    return "yes" if b else "no"


def accuracy(res: dict[str, Any]) -> dict[str, float]:
    """The final T_WB RMSE of a run's results: ``ate_m``, ``are_deg``."""
    return {k: res["final"]["T_WB"][k] for k in ("ate_m", "are_deg")}


def run_rows(
    base: MrclamConfig,
    iters: int,
    console: Console,
    centralised: bool = True,
    lag_every: int | None = LAG_EVERY,
) -> tuple[list[dict[str, Any]], int]:
    """The four rows of ``base`` (the data, seed and window; each row sets ``calib``,
    ``calib_noise`` and ``iters`` GBP iterations per step); returns them and the number of
    steps. With ``centralised`` each row also gets the batch MAP of the same factors over
    the whole run (``run_map``) and, unless ``lag_every`` is None, the same MAP with each
    pose reported ``base.window`` steps after it was made (``run_map(lag=window)``, solved
    every ``lag_every`` steps)."""
    window = base.window
    ds = load(base)
    steps = ds.times.shape[0] - 1
    rows = []
    with progress_bar(console) as prog:

        def bar(label: str, total: int) -> Callable[[int, int], None]:
            task = prog.add_task(label, total=total)
            return lambda k, n: prog.update(task, completed=k)

        overall = prog.add_task("Table II rows", total=len(ROWS))
        for noise, calib in ROWS:
            cfg = dataclasses.replace(
                base, calib=calib, calib_noise=noise, gbp=GBPSettings(iters_per_step=iters)
            )
            label = f"noise {mark(noise)}, auto-calib {mark(calib)}"
            res = run_inproc(cfg, ds, bar(label, steps * iters)).to_json()
            cal = res["calibration"]
            rows.append(
                {
                    "noise": noise,
                    "autocalib": calib,
                    **accuracy(res),
                    "dead_reckoning_ate_m": res["initial"]["T_WB"]["ate_m"],
                    "T_BS_given_offset": cal["given_offset"],
                    "T_BS_estimated_offset": cal["estimated_offset"],
                    "T_BS_given_xy_deg": cal["given_T_BS_xy_deg"],
                    "T_BS_estimated_xy_deg": cal["estimated_T_BS_xy_deg"],
                    "t_BM_estimated": cal["estimated_t_BM"],
                    "T_BS_final": res["final"]["T_BS"],
                    "max_graph_vars": res["traffic"]["max_graph_vars"],
                    "wall_s": res["wall_s"],
                    "paper_datasets_1_4_and_avg": PAPER[(noise, calib)],
                }
            )
            if centralised:
                m = run_map(cfg, ds, progress=bar("  centralised MAP", steps)).to_json()
                rows[-1]["map"] = accuracy(m) | {
                    "T_BS_estimated_offset": m["calibration"]["estimated_offset"],
                    "T_BS_estimated_xy_deg": m["calibration"]["estimated_T_BS_xy_deg"],
                    "cost": m["map"][-1]["cost"],
                    "solves": len(m["map"]),
                    "stops": sorted({x["stop"] for x in m["map"]}),
                    "every": m["config"]["map_every"],
                    "wall_s": m["wall_s"],
                }
            if centralised and lag_every is not None:
                progress = bar(f"  centralised MAP, lag {window}", steps)
                m = run_map(cfg, ds, every=lag_every, lag=window, progress=progress).to_json()
                rows[-1]["map_lag"] = accuracy(m) | {
                    "T_BS_estimated_offset": m["calibration"]["estimated_offset"],
                    "lag": window,
                    "every": lag_every,
                    "wall_s": m["wall_s"],
                }
            prog.advance(overall)
    return rows, steps


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Table II: RMSE ATE on real data (UTIAS MR.CLAM)",
        "",
        f"Command: `{meta['command']}`",
        "",
        f"Ours: {meta['dataset_name']}, {meta['steps']} steps of {meta['dt']} s "
        f"({meta['robots']} robots), window {meta['window']}, {meta['iters']} iterations per "
        f"step, seed {meta['seed']}, in process, window prior "
        f"`{meta.get('window_prior', 'messages')}`. Estimates of each pose taken when it "
        "leaves the window. Paper: datasets 1-4 (not available here), for reference.",
        "",
        noise_model_md(meta.get("range_sigma_per_m", 0.0)),
        "",
    ]
    has_map = all("map" in r for r in rows)
    has_lag = all("map_lag" in r for r in rows)
    if has_map:
        lines += [MAP_MD.format(every=rows[0]["map"]["every"]), ""]
    if has_lag:
        ml = rows[0]["map_lag"]
        lines += [LAG_MD.format(lag=ml["lag"], every=ml["every"], last=ml["lag"] + ml["every"] - 1)]
        lines += [""]
    head = ["Noise", "Auto calib.", *[f"paper {k}" for k in (1, 2, 3, 4, "avg.")]]
    head += ["**ours ATE [m]**", "ours ARE [deg]"]
    head += ["T_BS offset given -> estimated (RMSE over robots)", "wall [s]"]
    head += ["centralised MAP: ATE [m]", "MAP T_BS offset"] if has_map else []
    head += ["MAP at the window's lag: ATE [m]"] if has_lag else []

    def offset(o: dict[str, float]) -> str:
        return f"{o['t_rmse_m']:.3f} m, {o['r_rmse_deg']:.2f} deg"

    table = []
    for r in rows:
        given, cal = offset(r["T_BS_given_offset"]), r["autocalib"]
        off = f"{given} -> {offset(r['T_BS_estimated_offset'])}" if cal else f"{given} (held fixed)"
        row = [mark(r["noise"]), mark(cal), *[f"{x:.4g}" for x in r["paper_datasets_1_4_and_avg"]]]
        row += [f"**{r['ate_m']:.4f}**", f"{r['are_deg']:.2f}", off, f"{r['wall_s']:.0f}"]
        if has_map:
            moff = offset(r["map"]["T_BS_estimated_offset"]) if cal else "-"
            row += [f"{r['map']['ate_m']:.4f}", moff]
        if has_lag:
            row.append(f"{r['map_lag']['ate_m']:.4f}")
        table.append(row)
    dr = rows[0]["dead_reckoning_ate_m"]
    lines += [
        C.md_table(head, table),
        "",
        f"Dead reckoning from the true start pose: RMSE ATE {dr:.3f} m.",
        "",
        "Sensor extrinsic per robot (x [m], y [m], theta [deg]; the truth is the identity), "
        "runs with auto-calibration:",
        "",
    ]

    def xy_deg(v: list[float]) -> str:
        return f"{v[0]:+.3f}, {v[1]:+.3f}, {v[2]:+.2f}"

    table, subjects = [], meta.get("subjects", list(range(1, 6)))
    for r in rows:
        if not r["autocalib"] or "T_BS_given_xy_deg" not in r:
            continue
        pairs = zip(r["T_BS_given_xy_deg"], r["T_BS_estimated_xy_deg"], strict=True)
        for i, (g, e) in enumerate(pairs):
            line = [mark(r["noise"]), subjects[i], xy_deg(g), xy_deg(e)]
            table.append(line + ([xy_deg(r["map"]["T_BS_estimated_xy_deg"][i])] if has_map else []))
    head = ["Noise", "robot", "given", "estimated"] + (["centralised MAP"] if has_map else [])
    lines += [C.md_table(head, table), ""]
    return "\n".join(lines)


MAP_MD = (
    "Centralised MAP: the batch solution of the same factors over the whole run at once "
    "(Levenberg-Marquardt, `coordinator/baselines/batch_map.py`; no window, nothing "
    "marginalised; solved every {every} steps as the graph grows, each solve started from "
    "the previous one). It is the estimate this model gives with all data in one place; "
    "GBP's distance from it is what the sliding window and the distribution cost."
)

LAG_MD = (
    "MAP at the window's lag: the same centralised MAP, but each pose reported as the solve "
    "made {lag}-{last} steps after it had it (solved every {every} steps), as the window "
    "reports each pose when it leaves: what a window of {lag} steps could give at best if it "
    "marginalised nothing. The auto-calibration columns compare like with like only within "
    "one of the three estimators."
)

DATA_RANGE_NOISE = (
    "against the Vicon ground truth at the grid times, dataset 6's range errors grow with the "
    "range (standard deviation about 0.045 m per metre from 1 to 8 m)"
)


def noise_model_md(per_m: float) -> str:
    """The sentence of ``table2*.md`` that names the range-bearing noise model."""
    if per_m == 0.0:
        return (
            "Range-bearing sigma: the paper's constant (0.08 m, 2 deg); "
            f"{DATA_RANGE_NOISE}, which `--range-sigma-per-m 0.045` models."
        )
    return (
        f"Range-bearing sigma: range max(0.08 m, {per_m:g} x range), bearing 2 deg, in place "
        f"of the paper's constant 0.08 m; {DATA_RANGE_NOISE}."
    )


def output_stem(per_m: float) -> str:
    """``table2`` at the paper's noise model, ``table2-range<k>`` with a range-proportional one."""
    return "table2" if per_m == 0.0 else f"table2-range{per_m:g}"


def main(argv: list[str] | None = None) -> int:
    p = C.parser(NAME, __doc__, backend=False, seeds=False, quick="the first 120 s of data only")
    p.add_argument("--dataset", type=Path, default=None, help="default: the shared dataset 6")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--window", type=int, default=30)
    p.add_argument(
        "--motion-compensation",
        action="store_true",
        help="re-express each reading at its grid time by the observer's odometry (default: "
        "taken as made at the grid time)",
    )
    p.add_argument(
        "--range-sigma-per-m",
        type=float,
        default=0.0,
        help="range sigma max(0.08 m, this * range); 0 (default): the paper's constant. "
        "Writes table2-range<value>.md/.json instead of table2.md/.json",
    )
    p.add_argument(
        "--window-prior",
        choices=["messages", "joint"],
        default="joint",
        help="what a timestep leaving the window leaves (see agent/window/)",
    )
    p.add_argument(
        "--no-map",
        action="store_true",
        help="leave out the centralised MAPs of each row (about 5 minutes per row)",
    )
    p.add_argument(
        "--no-lag-map",
        action="store_true",
        help="leave out the MAP at the window's lag (about 4 minutes per row)",
    )
    a = C.parse(p, argv, {}, {})
    if not (0.0 <= a.range_sigma_per_m < float("inf")):
        p.error(f"--range-sigma-per-m: invalid value {a.range_sigma_per_m!r} (>= 0)")
    console = Console()
    dataset = a.dataset or default_dataset_path()
    if not (dataset / "Barcodes.dat").exists():
        print(
            f"table2: no MR.CLAM dataset at {dataset} (set --dataset or GBP_SWARM_DATA)",
            file=sys.stderr,
        )
        return 2
    base = MrclamConfig(
        dataset=dataset,
        duration=120.0 if a.quick else None,  # the first 120 s
        seed=a.seed,
        window=a.window,
        window_prior=a.window_prior,
        compensate=a.motion_compensation,
        range_sigma_per_m=a.range_sigma_per_m,
    )
    t0 = time.perf_counter()
    lag_every = None if a.no_lag_map else LAG_EVERY
    rows, steps = run_rows(base, a.iters, console, not a.no_map, lag_every)
    meta = {
        "command": C.command_line(NAME, argv),
        "dataset_name": dataset.name,
        "motion_compensation": a.motion_compensation,
        "range_sigma_per_m": a.range_sigma_per_m,
        "robots": 5,
        "steps": steps,
        "dt": 1.0,
        "window": a.window,
        "window_prior": a.window_prior,
        "iters": a.iters,
        "seed": a.seed,
        "quick": a.quick,
        "wall_s": time.perf_counter() - t0,
        "git": C.git_state(),
    }
    out, stem = C.out_dir(a), output_stem(a.range_sigma_per_m)
    write_json(out / f"{stem}.json", {"meta": meta, "rows": rows})
    md = markdown(rows, meta)
    (out / f"{stem}.md").write_text(md)
    console.print(md)
    console.print(f"wrote {out / f'{stem}.md'} and {out / f'{stem}.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
