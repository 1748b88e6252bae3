"""A run as ROS 2 messages (CDR, by rosbags' ROS 2 Jazzy type store), for the Zenoh bridge
(:mod:`coordinator.outputs.ros2bridge`) and the MCAP recording
(:mod:`coordinator.outputs.mcapfile`): :class:`Ros2Messages` makes them, :class:`Ros2Output`
is an observer handing them to a sink.

Topics (robot ``<name>``: ``robot<id>``, or MR.CLAM's ``robot<subject>``), all in frame
``world``, stamped with the step's time (step ``t``: ``t`` seconds; MR.CLAM: the grid time):

=============================  ======================================  =================
``/gbp/<name>/pose``           geometry_msgs/msg/PoseWithCovarianceStamped  every step: the
                                                                       current estimate
``/gbp/<name>/truth``          geometry_msgs/msg/PoseStamped            every step
``/gbp/<name>/path``           nav_msgs/msg/Path                        at the end: the
                                                                       final estimates
``/gbp/<name>/truth_path``     nav_msgs/msg/Path                        at the end
``/gbp/links``                 visualization_msgs/msg/MarkerArray       every step
``/gbp/events``                rcl_interfaces/msg/Log                   faults, robots
                                                                       lost or back
=============================  ======================================  =================

Poses: our T_WB (4x4, or planar 3x3 as z = 0 and a yaw) as position and unit quaternion
(x, y, z, w), w >= 0. Covariance: see :func:`ros_covariance`. Links: after a DELETEALL, one
LINE_LIST marker per pair ``i < j`` of reporting robots between their true positions, id
``i * N + j``, namespace ``up`` (green) when the channel passes both directions this step,
else ``cut`` (red). Events: level WARN for a fault applied or failed and a robot lost, INFO
otherwise; ``msg`` is ``<kind> <fields as JSON>``, ``function`` the kind.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from coordinator.outputs.tum import as_se3, quaternions
from coordinator.runs.observe import Observer, StepView
from coordinator.world.scenario import Estimates

INSTALL = "pip install 'gbp-swarm[ros2]'"
ROOT = "/gbp"
FRAME = "world"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
MARKERS = "visualization_msgs/msg/MarkerArray"
LOG = "rcl_interfaces/msg/Log"
WARN_EVENTS = {"fault_applied", "fault_error", "kernel_impairment", "robot_lost", "report_timeout"}


def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store (ImportError naming the extra without rosbags)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        raise ImportError(f"ROS 2 messages need rosbags: {INSTALL}") from e
    return get_typestore(Stores.ROS2_JAZZY)


def stamp(seconds: float) -> tuple[int, int]:
    """(sec, nanosec) of a time in seconds."""
    ns = round(float(seconds) * 1e9)
    return ns // 1_000_000_000, ns % 1_000_000_000


def ros_covariance(T: np.ndarray, info: np.ndarray) -> np.ndarray:
    """ROS's 6x6 pose covariance (x, y, z, then rotations about the fixed x, y, z axes) of a
    belief whose information ``info`` (d, d) is in our tangent space at ``T``.

    Ours is a right perturbation ``T Exp(xi)``, ``xi = [rho, theta]`` in the body frame. To
    first order the position moves by ``R rho`` and the orientation by ``Exp(R theta) R``
    (a rotation ``R theta`` about the fixed world axes), so ``Sigma_ros = J Sigma J^T`` with
    ``J = diag(R, R)``, ``Sigma = info^-1``. Planar poses: ``J = diag(R_2, 1)`` on (x, y,
    yaw); z, roll and pitch, which the plane fixes, get 0. A singular or non-finite
    ``info`` (no belief yet) gives all zeros."""
    T = np.asarray(T, dtype=np.float64)
    info = np.asarray(info, dtype=np.float64)
    out = np.zeros((6, 6))
    try:
        if not np.all(np.isfinite(info)):
            return out
        np.linalg.cholesky(info)
        S = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return out
    if T.shape == (4, 4) and info.shape == (6, 6):
        J = np.zeros((6, 6))
        J[:3, :3] = J[3:, 3:] = T[:3, :3]
        return J @ S @ J.T
    if T.shape == (3, 3) and info.shape == (3, 3):
        J = np.eye(3)
        J[:2, :2] = T[:2, :2]
        idx = np.array([0, 1, 5])
        out[np.ix_(idx, idx)] = J @ S @ J.T
        return out
    raise ValueError(f"info {info.shape} does not fit a pose {T.shape}")


@dataclass(frozen=True)
class Message:
    """One message: its topic, ROS 2 type name, time [ns] and CDR bytes."""

    topic: str
    msgtype: str
    time_ns: int
    data: bytes


class Ros2Messages:
    """Builds a run's ROS 2 messages (see the module's table) from the observer's calls.

    ``times[t]``: the time [s] of step ``t`` (default ``t``); ``names``: robot id -> name
    (default ``robot<id>``)."""

    def __init__(
        self, times: Sequence[float] | None = None, names: Sequence[str] | None = None
    ) -> None:
        self.ts = typestore()
        self.T = self.ts.types
        self.times = None if times is None else np.asarray(times, dtype=np.float64)
        self.names = None if names is None else list(names)
        self._last: StepView | None = None

    # ------------------------------------------------------------------ layout
    def name(self, robot: int) -> str:
        return self.names[robot] if self.names is not None else f"robot{robot}"

    def time(self, step: int) -> float:
        return float(self.times[step]) if self.times is not None else float(step)

    def topics(self, n: int) -> dict[str, str]:
        """Every topic of a run of ``n`` robots and its type."""
        out: dict[str, str] = {}
        for r in range(n):
            base = f"{ROOT}/{self.name(r)}"
            out |= {f"{base}/pose": POSE, f"{base}/truth": POSE_STAMPED}
            out |= {f"{base}/path": PATH, f"{base}/truth_path": PATH}
        return out | {f"{ROOT}/links": MARKERS, f"{ROOT}/events": LOG}

    def msgdef(self, msgtype: str) -> str:
        """The ROS 2 message definition (``ros2msg``, with its dependencies) of a type."""
        return self.ts.generate_msgdef(msgtype, ros_version=2)[0]

    def type_hash(self, msgtype: str) -> str:
        """Its REP-2011 type hash (``RIHS01_...``)."""
        return self.ts.hash_rihs01(msgtype)

    # ------------------------------------------------------------------ building
    def new(self, msgtype: str, **given: Any) -> Any:
        """A message of ``msgtype``, ``given`` fields set, every other one its zero value
        (quaternions: the identity)."""
        from rosbags.typesys.store import Nodetype

        def zero(desc: tuple) -> Any:
            kind, arg = desc
            if kind == Nodetype.NAME:
                return self.new(arg)
            if kind == Nodetype.BASE:
                t = arg[0]
                return "" if t == "string" else False if t == "bool" else np.dtype(t).type(0)
            sub, count = arg
            if sub[0] == Nodetype.BASE and sub[1][0] not in ("string", "bool"):
                return np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=sub[1][0])
            return [zero(sub) for _ in range(count if kind == Nodetype.ARRAY else 0)]

        if msgtype == "geometry_msgs/msg/Quaternion":
            given.setdefault("w", 1.0)  # the identity, not the invalid zero quaternion
        fields = self.ts.fielddefs[msgtype][1]
        kw = {f: given.pop(f) if f in given else zero(d) for f, d in fields}
        if given:
            raise TypeError(f"{msgtype} has no field {sorted(given)}")
        return self.T[msgtype](**kw)

    def header(self, t: float) -> Any:
        sec, nsec = stamp(t)
        time = self.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)
        return self.new("std_msgs/msg/Header", stamp=time, frame_id=FRAME)

    def point(self, p: np.ndarray) -> Any:
        x, y, z = (float(v) for v in p)
        return self.new("geometry_msgs/msg/Point", x=x, y=y, z=z)

    def color(self, r: float, g: float, b: float, a: float) -> Any:
        return self.new("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)

    def pose(self, T: np.ndarray) -> Any:
        T4 = as_se3(T)
        qx, qy, qz, qw = (float(v) for v in quaternions(T4[:3, :3]))
        return self.new(
            "geometry_msgs/msg/Pose",
            position=self.point(T4[:3, 3]),
            orientation=self.new("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
        )

    def encode(self, topic: str, msgtype: str, t: float, msg: Any) -> Message:
        sec, nsec = stamp(t)
        data = bytes(self.ts.serialize_cdr(msg, msgtype))
        return Message(topic, msgtype, sec * 1_000_000_000 + nsec, data)

    def path(self, T: np.ndarray, t_end: float) -> Any:
        poses = [
            self.new(POSE_STAMPED, header=self.header(self.time(k)), pose=self.pose(T[k]))
            for k in range(len(T))
        ]
        return self.new(PATH, header=self.header(t_end), poses=poses)

    def links(self, view: StepView, t: float) -> Any:
        markers = [self.new("visualization_msgs/msg/Marker", header=self.header(t), action=3)]
        n = view.up.shape[0]
        robots = view.robots
        pos = as_se3(view.truth.T_WB[:, -1])[:, :3, 3]
        for a in range(len(robots)):
            for b in range(a + 1, len(robots)):
                i, j = robots[a], robots[b]
                up = bool(view.up[i, j] and view.up[j, i])
                pts = [self.point(p) for p in (pos[a], pos[b])]
                rgba = (0.1, 0.8, 0.2, 0.8) if up else (0.9, 0.1, 0.1, 0.4)
                markers.append(
                    self.new(
                        "visualization_msgs/msg/Marker",
                        header=self.header(t),
                        ns="up" if up else "cut",
                        id=i * n + j,
                        type=5,  # LINE_LIST
                        pose=self.pose(np.eye(4)),
                        scale=self.new("geometry_msgs/msg/Vector3", x=0.05 if up else 0.02),
                        color=self.color(*rgba),
                        points=pts,
                    )
                )
        return self.new(MARKERS, markers=markers)

    # ------------------------------------------------------------------ the run's events
    def step(self, view: StepView) -> list[Message]:
        """The current pose and truth of every reporting robot, and the links."""
        self._last = view
        t = self.time(view.step)
        out, G = [], view.truth.T_WB
        for a, r in enumerate(view.robots):
            T = view.estimates.T_WB[a, -1]
            cov = ros_covariance(T, view.info[a]) if view.info is not None else np.zeros((6, 6))
            pwc = self.new(
                "geometry_msgs/msg/PoseWithCovariance", pose=self.pose(T), covariance=cov.ravel()
            )
            base = f"{ROOT}/{self.name(r)}"
            est = self.new(POSE, header=self.header(t), pose=pwc)
            out.append(self.encode(f"{base}/pose", POSE, t, est))
            truth = self.new(POSE_STAMPED, header=self.header(t), pose=self.pose(G[a, -1]))
            out.append(self.encode(f"{base}/truth", POSE_STAMPED, t, truth))
        out.append(self.encode(f"{ROOT}/links", MARKERS, t, self.links(view, t)))
        return out

    def event(self, step: int, kind: str, fields: dict[str, Any]) -> list[Message]:
        t = self.time(step)
        sec, nsec = stamp(t)
        level = 30 if kind in WARN_EVENTS else 20
        msg = self.new(
            LOG,
            stamp=self.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec),
            level=np.uint8(level),
            name="gbp_swarm.coordinator",
            msg=f"{kind} {json.dumps(fields, default=str, sort_keys=True)}",
            function=kind,
        )
        return [self.encode(f"{ROOT}/events", LOG, t, msg)]

    def close(self, result: Any, truth: Estimates | None) -> list[Message]:
        """Every robot's final estimated and true trajectory (as :class:`TumFiles` writes
        them: the final estimates, else those of the last step every reporter completed)."""
        est: Estimates | None = getattr(result, "estimates", None)
        if est is not None and truth is not None:
            robots = list(range(len(est.T_WB)))
            T, G = est.T_WB, truth.T_WB[:, : est.T_WB.shape[1]]
        elif self._last is not None:
            robots, T, G = self._last.robots, self._last.estimates.T_WB, self._last.truth.T_WB
        else:
            return []
        t_end = self.time(T.shape[1] - 1)
        out = []
        for a, r in enumerate(robots):
            base = f"{ROOT}/{self.name(r)}"
            out.append(self.encode(f"{base}/path", PATH, t_end, self.path(T[a], t_end)))
            out.append(self.encode(f"{base}/truth_path", PATH, t_end, self.path(G[a], t_end)))
        return out


class Ros2Output(Observer):
    """An observer that turns the run into :class:`Ros2Messages`' messages and hands each
    to :meth:`write`; subclasses open their sink in :meth:`open` and close it in
    :meth:`finish`."""

    def __init__(
        self, times: Sequence[float] | None = None, names: Sequence[str] | None = None
    ) -> None:
        self.msgs = Ros2Messages(times, names)

    def open(self, config: dict[str, Any], n: int) -> None:
        """The sink, before the first message."""

    def write(self, m: Message) -> None:
        raise NotImplementedError

    def finish(self) -> None:
        """The sink, after the last message."""

    def start(self, config: dict[str, Any], n: int) -> None:
        self.open(config, n)

    def step(self, view: StepView) -> None:
        self._write_all(self.msgs.step(view))

    def event(self, step: int, kind: str, fields: dict[str, Any]) -> None:
        self._write_all(self.msgs.event(step, kind, fields))

    def close(self, result: Any, truth: Estimates | None) -> None:
        try:
            self._write_all(self.msgs.close(result, truth))
        finally:
            self.finish()

    def _write_all(self, msgs: list[Message]) -> None:
        for m in msgs:
            self.write(m)
