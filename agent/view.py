"""A robot's own belief in the run's live view (rerun): the agent side.

The coordinator switches it on in the JoinReply's ``settings["view"]`` (see
:func:`rerun_settings`): ``{"rerun": {"application_id", "recording_id", "connect", "save_dir"}}``.
Every process of a run logs into one recording (one application and recording id): to a
viewer's gRPC server at ``connect`` (the viewer merges the streams), or each to its own file in
``save_dir`` (``agent-<id>-<pid>.rrd``, then ``.done`` once complete), which the coordinator
merges into one ``.rrd`` (:mod:`coordinator.outputs.rerun`).

The entity paths, timelines and drawing helpers below are shared with the coordinator's
observer, so an in-process run and the emulator draw the same picture; the layout is in
``docs/design/view.md``. rerun-sdk is optional (the ``view`` extra): without it
:func:`open_view` returns a view that logs nothing and says so in the agent's log.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

import numpy as np

APP_ID = "gbp-swarm"
#: Half-axes of a covariance ellipsoid, in standard deviations.
SIGMAS = 3.0
#: The timelines: ``step`` (sequence 0..T) and ``iteration`` (the run's iteration count).
STEP, ITERATION = "step", "iteration"
WORLD = "world"
EVENTS = "events"
#: Time series: ``<ENERGY>/swarm`` (the swarm's summed energy, every iteration),
#: ``<ENERGY>/<robot>`` (a robot's, logged by its agent), ``<ATE>/swarm`` and
#: ``<ATE>/<robot>`` (T_WB ATE of the steps so far [m], every step).
ENERGY = "metrics/energy"
ATE = "metrics/ate_m"
AXIS_M = 0.5  # length of a drawn frame's axes

#: One colour per robot (cycled): Tableau 10.
PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)


def robot_path(robot: int) -> str:
    return f"{WORLD}/robots/{robot}"


def belief_path(robot: int) -> str:
    """What robot ``robot`` believes (its agent logs it in the emulator)."""
    return f"{robot_path(robot)}/belief"


def truth_path(robot: int) -> str:
    return f"{robot_path(robot)}/truth"


def color(robot: int, alpha: int = 255) -> list[int]:
    return [*(int(c) for c in PALETTE[robot % len(PALETTE)]), alpha]


def iteration_index(step: int, iteration: int, iters_per_step: int) -> int:
    """The ``iteration`` timeline's value of iteration ``iteration`` of step ``step``."""
    return max(0, step - 1) * iters_per_step + iteration


def end_of_step(step: int, iters_per_step: int) -> int:
    """The ``iteration`` timeline's value at the end of step ``step``."""
    return iteration_index(step, iters_per_step - 1, iters_per_step) if step > 0 else 0


def lift(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (..., 3, 3) and translations (..., 3) of SE(3) (..., 4, 4) or SE(2)
    (..., 3, 3) poses (the plane z = 0)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-1] == 4:
        return T[..., :3, :3], T[..., :3, 3]
    R = np.zeros(T.shape[:-2] + (3, 3))
    R[..., :2, :2] = T[..., :2, :2]
    R[..., 2, 2] = 1.0
    t = np.zeros(T.shape[:-2] + (3,))
    t[..., :2] = T[..., :2, 2]
    return R, t


def lift_point(p: np.ndarray) -> np.ndarray:
    """Points (..., 3) of points (..., 3) or (..., 2) (z = 0)."""
    p = np.asarray(p, dtype=np.float64)
    if p.shape[-1] == 3:
        return p
    return np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)


def position_covariance(info: np.ndarray) -> np.ndarray | None:
    """The (3, 3) covariance of a pose's position in its own (base) frame, from the pose's
    information in its tangent space [translation, rotation] (right perturbations: the
    translation part is in the base frame); planar poses get a flat third axis. None if
    the information is not positive definite."""
    info = np.asarray(info, dtype=np.float64)
    try:
        np.linalg.cholesky(info)
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return None
    d = 3 if info.shape[-1] == 6 else 2
    out = np.zeros((3, 3))
    out[:d, :d] = cov[:d, :d]
    return out


def ellipsoid_axes(cov: np.ndarray, sigmas: float = SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """A rotation (3, 3) (columns: principal axes, det +1) and half-sizes (3,) of the
    ``sigmas``-sigma ellipsoid of ``cov``."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return V, sigmas * np.sqrt(np.clip(w, 0.0, None))


def log_pose(rec: Any, path: str, T: np.ndarray) -> None:
    """A pose as ``path``'s transform from its parent (the world), with axes."""
    import rerun as rr

    R, t = lift(T)
    rec.log(path, rr.Transform3D(translation=t, mat3x3=R), rr.TransformAxes3D(AXIS_M))


def log_frames(
    rec: Any,
    path: str,
    robot: int,
    T_WB: np.ndarray,
    T_BS: np.ndarray,
    t_BM: np.ndarray,
    info: np.ndarray | None = None,
    alpha: int = 255,
) -> None:
    """A robot as ``path`` holds it: ``trajectory`` (the poses T_WB (t+1, k, k)), ``base``
    (the current pose), ``base/sensor`` (T_BS), ``base/marker`` (t_BM) and, from the current
    pose's information ``info`` (d, d), ``base/covariance`` (its position's ellipsoid)."""
    import rerun as rr

    c = color(robot, alpha)
    _, traj = lift(T_WB)
    rec.log(f"{path}/trajectory", rr.LineStrips3D([traj], colors=[c], radii=[0.03]))
    log_pose(rec, f"{path}/base", T_WB[-1])
    log_pose(rec, f"{path}/base/sensor", T_BS)
    rec.log(
        f"{path}/base/marker",
        rr.Points3D([lift_point(t_BM)], colors=[c], radii=[0.08], labels=[str(robot)]),
    )
    cov = position_covariance(info) if info is not None else None
    if cov is not None:
        V, half = ellipsoid_axes(cov)
        rec.log(
            f"{path}/base/covariance",
            rr.Transform3D(mat3x3=V),
            rr.Ellipsoids3D(half_sizes=[np.maximum(half, 1e-3)], colors=[c]),
            rr.AnyValues(sigma_m=np.sqrt(np.diag(cov))),
        )


def rerun_settings(
    recording_id: str, connect: str | None = None, save_dir: str | Path | None = None
) -> dict[str, Any]:
    """The JoinReply's ``settings["view"]`` that makes every agent log its belief."""
    return {
        "rerun": {
            "application_id": APP_ID,
            "recording_id": recording_id,
            "connect": connect,
            "save_dir": None if save_dir is None else str(save_dir),
        }
    }


def part_name(robot: int, pid: int | None = None) -> str:
    """An agent's file in ``save_dir`` (a restarted agent writes a new one)."""
    return f"agent-{robot:03d}-{os.getpid() if pid is None else pid}.rrd"


def done_marker(part: Path) -> Path:
    """Written once ``part`` is complete (its footer written)."""
    return part.with_suffix(".done")


def recording(spec: dict[str, Any], save: Path | None) -> Any:
    """A recording stream of the run's recording (``spec``: the settings' ``rerun``) with
    a sink to the viewer at ``spec["connect"]`` and/or the file ``save``."""
    import rerun as rr

    rec = rr.RecordingStream(
        str(spec.get("application_id") or APP_ID), recording_id=str(spec["recording_id"])
    )
    sinks: list[Any] = []
    if spec.get("connect"):
        sinks.append(rr.GrpcSink(str(spec["connect"])))
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if sinks:
        rec.set_sinks(*sinks)
    return rec


class View:
    """No view: every call does nothing."""

    def report(self, robot: Any, step: int, iteration: int, stats: Any, final: bool) -> None:
        """After iteration ``(step, iteration)`` (``stats`` None: none ran)."""

    def close(self) -> None:
        """At the agent's end."""


class Series:
    """Scalars gathered per iteration and sent as one column (one call per step, not one per
    iteration: a logging call costs about 0.2 ms)."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple[int, int, float]]] = {}

    def add(self, path: str, step: int, index: int, value: float) -> None:
        self.rows.setdefault(path, []).append((step, index, float(value)))

    def send(self, rec: Any) -> None:
        import rerun as rr

        for path, rows in self.rows.items():
            if rows:
                steps, index, values = zip(*rows, strict=True)
                rec.send_columns(
                    path,
                    indexes=[
                        rr.TimeColumn(STEP, sequence=steps),
                        rr.TimeColumn(ITERATION, sequence=index),
                    ],
                    columns=rr.Scalars.columns(scalars=values),
                )
        self.rows.clear()


class RerunView(View):
    """An agent's belief, logged into the run's recording: its estimated trajectory, current
    pose with its covariance, sensor and marker frames at each step's end, and its energy
    at every iteration (sent at the step's end)."""

    def __init__(self, spec: dict[str, Any], robot: int, iters_per_step: int) -> None:
        save_dir = spec.get("save_dir")
        self.part = Path(save_dir) / part_name(robot) if save_dir else None
        self.rec = recording(spec, self.part)
        self.robot = robot
        self.iters = iters_per_step
        self.energy = Series()

    def report(self, robot: Any, step: int, iteration: int, stats: Any, final: bool) -> None:
        rid, idx = self.robot, iteration_index(step, iteration, self.iters)
        if stats is not None:
            self.energy.add(f"{ENERGY}/{rid}", step, idx, stats.energy)
        if final:
            rec = self.rec
            self.energy.send(rec)
            rec.set_time(STEP, sequence=step)
            rec.set_time(ITERATION, sequence=idx)
            info = robot.pose_info()
            log_frames(rec, belief_path(rid), rid, robot.T_WB(), robot.T_BS(), robot.t_BM(), info)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.energy.send(self.rec)
            self.rec.flush(timeout_sec=10.0)
            self.rec.disconnect()
        if self.part is not None:
            done_marker(self.part).touch()


def open_view(settings: dict[str, Any] | None, robot: int, iters_per_step: int, log: Any) -> View:
    """The view the coordinator asked for in ``settings`` (the JoinReply's ``view``); a
    :class:`View` that logs nothing when none was asked for, or (logged as
    ``view_unavailable``) when rerun-sdk is missing or the settings are bad."""
    spec = (settings or {}).get("rerun")
    if not spec:
        return View()
    try:
        return RerunView(dict(spec), robot, iters_per_step)
    except ImportError as e:
        log.event(
            "view_unavailable",
            level="warning",
            robot=robot,
            reason=f"{e} (pip install 'gbp-swarm[view]')",
        )
    except (KeyError, TypeError, ValueError, OSError) as e:
        log.event("view_unavailable", level="warning", robot=robot, reason=f"settings['view']: {e}")
    return View()
