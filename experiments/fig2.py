"""Fig. 2 of the paper: the calibration of 64 robots, overlaid in the body frame.

Every robot gets the same ground-truth extrinsics (``WorldConfig(same_extrinsics=True)``,
as the paper does "for visual clarity"), a noisy factory calibration (0.05 m, 5 deg for the
sensor; 0.05 m for the marker), then runs incremental GBP with the paper's defaults. Left:
the sensor frames ``T_BS`` (small axes triads) and marker positions ``t_BM`` of all robots
before (the factory values), right: after the run; the ground truth in black.

    python -m experiments.fig2            # N = 64, T = 50, 30 iterations per step
    python -m experiments.fig2 --quick    # N = 16, T = 20, 10 iterations per step
    python -m experiments.fig2 --backend zenoh
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from coordinator.runs.metrics import metrics
from coordinator.world.simulated import World
from experiments import common as C

NAME = "fig2"
FULL = {"seeds": 1, "robots": 64, "steps": 50, "iters": 30}
QUICK = {"seeds": 1, "robots": 16, "steps": 20, "iters": 10}
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")


def triad(ax, T: np.ndarray, length: float, alpha: float, lw: float) -> None:  # noqa: ANN001
    o = T[:3, 3]
    for k in range(3):
        e = o + length * T[:3, k]
        ax.plot([o[0], e[0]], [o[1], e[1]], [o[2], e[2]], color=AXIS_COLOURS[k], alpha=alpha, lw=lw)


def panel(
    ax,
    T_BS: np.ndarray,
    t_BM: np.ndarray,
    gt_S: np.ndarray,
    gt_M: np.ndarray,  # noqa: ANN001
    title: str,
    lim: tuple[np.ndarray, np.ndarray],
    length: float,
) -> None:
    for T in T_BS:
        triad(ax, T, length, 0.45, 0.8)
    ax.scatter(*t_BM.T, s=6, color="tab:purple", alpha=0.6, label="marker t_BM")
    triad(ax, gt_S, 1.6 * length, 1.0, 2.5)
    ax.scatter(*gt_M, s=60, color="k", marker="*", label="ground truth")
    triad(ax, np.eye(4), 1.6 * length, 0.9, 1.5)
    ax.scatter([0], [0], [0], s=30, color="k", marker="s", label="body frame B")
    lo, hi = lim
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)


def spread(T_BS: np.ndarray, t_BM: np.ndarray, gt_S: np.ndarray, gt_M: np.ndarray) -> dict:
    """RMSE of the robots' calibrations to the common ground truth (T_WB omitted)."""
    n = len(T_BS)
    m = metrics(
        np.broadcast_to(np.eye(4), (n, 1, 4, 4)),
        T_BS,
        t_BM,
        np.broadcast_to(np.eye(4), (n, 1, 4, 4)),
        np.broadcast_to(gt_S, T_BS.shape),
        np.broadcast_to(gt_M, t_BM.shape),
    )
    return {"T_BS": m["T_BS"], "t_BM": m["t_BM"]}


def main(argv: Sequence[str] | None = None) -> int:
    p = C.parser(NAME, __doc__)
    p.add_argument("--robots", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--iters", type=int, default=None, help="GBP iterations per step")
    p.add_argument("--seed", type=int, default=0)
    args = C.parse(p, argv, QUICK, FULL)
    out = C.out_dir(args)
    cmd = C.command_line(NAME, argv)
    t0 = C.start()
    cfg = C.make_config(args.robots, args.steps, args.seed, args.iters, same_extrinsics=True)
    with C.Bar(1, "Fig. 2 run") as bar:
        res, path = C.gbp_run(
            cfg,
            out / "runs",
            bar,
            backend=args.backend,
            estimates=True,
            label=f"N={args.robots} T={args.steps} same extrinsics",
        )
    est = C.load_estimates(path)
    world = World(cfg.world)
    gt_S, gt_M = world.T_BS[0], world.t_BM[0]
    before_S = np.stack([p.sensor_calib for p in world.priors])
    before_M = np.stack([p.marker_calib for p in world.priors])
    after_S, after_M = est["T_BS"], est["t_BM"]
    fixed = [gt_M, gt_S[:3, 3], np.zeros(3)]  # the ground truth and the body frame's origin
    pts = np.concatenate([before_S[:, :3, 3], before_M, after_S[:, :3, 3], after_M, fixed])
    c = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.55 * float((pts.max(0) - pts.min(0)).max()) + 0.03
    lim = (c - half, c + half)
    length = 0.12 * half
    plt = C.plt()
    fig = plt.figure(figsize=(12, 5.6))
    for k, (S, M, title) in enumerate(
        (
            (before_S, before_M, f"before: factory calibration of {args.robots} robots"),
            (after_S, after_M, f"after: GBP estimates (T = {args.steps})"),
        )
    ):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        panel(ax, S, M, gt_S, gt_M, title, lim, length)
        ax.view_init(elev=22, azim=-60)
    fig.axes[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{NAME}.png", dpi=130)
    plt.close(fig)
    b, a = spread(before_S, before_M, gt_S, gt_M), spread(after_S, after_M, gt_S, gt_M)
    cols = [("T_BS", "ate_m", 4), ("T_BS", "are_deg", 3), ("t_BM", "ate_m", 4)]
    rows = [
        [name, *[f"{m[v][f]:.{digits}f}" for v, f, digits in cols]]
        for name, m in (("before (factory)", b), ("after GBP", a))
    ]
    chk = [
        C.Check(
            "calibration error falls (T_BS ATE, ARE; t_BM ATE)",
            all(a[v][f] < b[v][f] for v, f, _ in cols),
            f"T_BS {b['T_BS']['ate_m']:.4f} -> {a['T_BS']['ate_m']:.4f} m, "
            f"{b['T_BS']['are_deg']:.2f} -> {a['T_BS']['are_deg']:.2f} deg; "
            f"t_BM {b['t_BM']['ate_m']:.4f} -> {a['t_BM']['ate_m']:.4f} m",
        ),
    ]
    body = (
        f"N = {args.robots} robots with one common ground-truth extrinsic, T = {args.steps} "
        f"motions, {args.iters} GBP iterations per step, paper defaults (DCS on, 30 % "
        f"dropout), seed {args.seed}, backend {args.backend}. Run wall time "
        f"{res['wall_s']:.0f} s.\n\n"
        f"![Fig. 2]({NAME}.png)\n\n"
        "RMSE of the robots' calibrations to the ground truth:\n\n"
        + C.md_table(["", "T_BS ATE [m]", "T_BS ARE [deg]", "t_BM ATE [m]"], rows)
        + f"\n\nFinal T_WB RMSE: {res['final']['T_WB']['ate_m']:.4f} m, "
        f"{res['final']['T_WB']['are_deg']:.3f} deg "
        f"(initial {res['initial']['T_WB']['ate_m']:.4f} m).\n"
    )
    data: dict[str, Any] = {
        "robots": args.robots,
        "steps": args.steps,
        "iters": args.iters,
        "seed": args.seed,
        "backend": args.backend,
        "before": b,
        "after": a,
        "ground_truth": {"T_BS": gt_S.tolist(), "t_BM": gt_M.tolist()},
        "T_BS_before": before_S.tolist(),
        "t_BM_before": before_M.tolist(),
        "T_BS_after": after_S.tolist(),
        "t_BM_after": after_M.tolist(),
        "run": res["config"],
    }
    title = "Fig. 2: calibration of many robots in the body frame"
    return C.finish(out, NAME, title, cmd, body, data, chk, t0)


if __name__ == "__main__":
    raise SystemExit(main())
