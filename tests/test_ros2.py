"""A run as ROS 2 messages (coordinator/outputs/ros2.py, mcapfile.py, ros2bridge.py), read
back by the reference libraries, not by our code: the MCAP recording by mcap-ros2-support,
the bridge's Zenoh payloads by rosbags (with another ROS 2 distribution's type store); the
covariance convention against a Jacobian taken with scipy's rotations."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from agent.gbp.settings import GBPSettings
from agent.lie import SE2, SE3
from agent.session import zenoh_config
from coordinator import cli
from coordinator.outputs.mcapfile import McapRecording
from coordinator.outputs.ros2 import ros_covariance
from coordinator.outputs.ros2bridge import key_expr
from coordinator.outputs.tum import TumFiles
from coordinator.runs.config import RunConfig
from coordinator.runs.observe import Observer, Observers
from coordinator.runtime.faults import parse_schedule
from coordinator.runtime.launcher import free_port, run_emulator
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import WorldConfig
from tests.test_trajectories import evo_ape


class Recorder(Observer):
    """What the run showed its observers: every step's view and every event."""

    def __init__(self) -> None:
        self.steps, self.events = [], []

    def step(self, view):  # noqa: ANN001
        self.steps.append(view)

    def event(self, step, kind, fields):  # noqa: ANN001
        self.events.append((step, kind))


def matrix(pose) -> np.ndarray:  # noqa: ANN001 - a decoded geometry_msgs/Pose
    """4x4 of a decoded pose (scipy reads the quaternion)."""
    o, p = pose.orientation, pose.position
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def lift(T: np.ndarray) -> np.ndarray:
    if T.shape == (4, 4):
        return T
    out = np.eye(4)
    out[:2, :2], out[:2, 3] = T[:2, :2], T[:2, 2]
    return out


def reference_covariance(T: np.ndarray, info: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """ROS's covariance (world-frame position, rotation about the fixed axes) of a belief
    ``info`` on right perturbations ``T Exp(xi)``, by central differences of the map from
    xi to (position change, rotation vector of R' R^T), with scipy's rotations."""
    T4, d = lift(T), info.shape[0]

    def g(xi: np.ndarray) -> np.ndarray:
        rho, th = (xi[:3], xi[3:]) if d == 6 else ([xi[0], xi[1], 0], [0, 0, xi[2]])
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = Rotation.from_rotvec(th).as_matrix(), rho
        P = T4 @ E
        rot = Rotation.from_matrix(P[:3, :3] @ T4[:3, :3].T).as_rotvec()
        return np.concatenate([P[:3, 3] - T4[:3, 3], rot])

    J = np.stack([(g(h * e) - g(-h * e)) / (2 * h) for e in np.eye(d)], axis=1)
    return J @ np.linalg.inv(info) @ J.T


def random_spd(rng: np.random.Generator, d: int) -> np.ndarray:
    A = rng.normal(size=(d, d))
    return A @ A.T + d * np.eye(d)


@pytest.mark.parametrize("group", ["SE3", "SE2"])
def test_covariance_is_world_position_and_fixed_axis_rotation(group: str) -> None:
    rng = np.random.default_rng(4)
    lie, d = (SE3, 6) if group == "SE3" else (SE2, 3)
    for _ in range(5):
        T = lie.exp(rng.normal(size=d) * 2.0)
        info = random_spd(rng, d) * 100.0
        ref = reference_covariance(T, info)
        np.testing.assert_allclose(ros_covariance(T, info), ref, rtol=1e-6, atol=1e-9)
    assert not ros_covariance(np.eye(4), np.zeros((6, 6))).any()  # no belief: zeros


@dataclass
class Decoded:
    schema: str
    log_time_ns: int
    ros_msg: Any


def by_topic(path: Path) -> dict[str, list[Decoded]]:
    """The MCAP file's messages by topic, decoded by mcap-ros2-support."""
    out: dict[str, list[Decoded]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(Decoded(schema.name, message.log_time, msg))
    return out


def test_mcap_of_an_emulator_run_decodes_into_the_reported_poses(tmp_path: Path) -> None:
    """4 robots in the emulator, a partition of {0, 1} from {2, 3} at step 2: the MCAP holds,
    per step and robot, the pose each reported (with the covariance of the belief its agent
    reported) and the truth; the links (the pairs across the partition cut at step 2 only);
    the fault events; at the end each robot's final trajectory. TUM files of the same run:
    evo's APE is its ATE."""
    n, steps = 4, 3
    cfg = RunConfig(
        world=WorldConfig(robots=n, steps=steps, seed=3),
        gbp=GBPSettings(seed=3, iters_per_step=4),
        channel=ChannelConfig(seed=3),
    )
    faults = parse_schedule({"faults": [{"at": 2, "for": 1, "partition": [[0, 1], [2, 3]]}]}, n, 3)
    out, rec = tmp_path / "run", Recorder()
    mcap = out / "run.mcap"
    res = run_emulator(
        cfg, out, faults=faults, observer=Observers([rec, TumFiles(out), McapRecording(mcap)])
    )
    got = by_topic(mcap)
    assert [v.step for v in rec.steps] == [1, 2, 3]
    for view in rec.steps:
        assert view.info is not None  # reported by the agents
        for a, r in enumerate(view.robots):
            (m,) = [m for m in got[f"/gbp/robot{r}/pose"] if m.log_time_ns == view.step * 10**9]
            msg = m.ros_msg
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (view.step, 0)
            assert msg.header.frame_id == "world"
            T = view.estimates.T_WB[a, -1]
            np.testing.assert_allclose(matrix(msg.pose.pose), T, atol=1e-12)
            cov = np.asarray(msg.pose.covariance).reshape(6, 6)
            ref = reference_covariance(T, view.info[a])
            np.testing.assert_allclose(cov, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
            (m,) = [m for m in got[f"/gbp/robot{r}/truth"] if m.log_time_ns == view.step * 10**9]
            np.testing.assert_allclose(matrix(m.ros_msg.pose), view.truth.T_WB[a, -1], atol=1e-12)
    for m in got["/gbp/links"]:
        t = m.log_time_ns // 10**9
        assert m.ros_msg.markers[0].action == 3  # DELETEALL, then one marker per pair
        state = {divmod(k.id, n): k.ns for k in m.ros_msg.markers[1:]}
        assert len(state) == n * (n - 1) // 2
        across = {(0, 2), (0, 3), (1, 2), (1, 3)}
        assert state == {p: "cut" if t == 2 and p in across else "up" for p in state}
    events = [(m.log_time_ns // 10**9, m.ros_msg.function) for m in got["/gbp/events"]]
    assert events == [(s, k) for s, k in rec.events]
    assert (2, "fault_applied") in events and (3, "fault_lifted") in events
    assert res.estimates is not None
    for r in range(n):
        (path,) = [m.ros_msg for m in got[f"/gbp/robot{r}/path"]]
        est = np.stack([matrix(p.pose) for p in path.poses])
        np.testing.assert_allclose(est, res.estimates.T_WB[r], atol=1e-12)
        assert [p.header.stamp.sec for p in path.poses] == list(range(steps + 1))
    ate, are, _ = evo_ape(out / "tum", [f"robot{r}" for r in range(n)])
    assert abs(ate - res.final["T_WB"]["ate_m"]) < 1e-6
    assert abs(are - res.final["T_WB"]["are_deg"]) < 1e-6


def test_bridge_payloads_decode_with_rosbags(tmp_path: Path) -> None:
    """``swarm sim --ros2 ENDPOINT --ros2-namespace /lab --mcap F``: a Zenoh router on
    loopback (as a zenoh-bridge-ros2dds would be) receives every message on
    ``lab/<topic without />``, each payload CDR that rosbags decodes (ROS 2 Humble's type
    store) into the message the MCAP recording holds; and a liveliness token per topic
    announcing it with its ROS 2 type as the bridge lays them out."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", (), (ep,)))
    payloads: list[tuple[str, bytes]] = []
    tokens: list[str] = []
    try:
        sub = router.declare_subscriber(
            "lab/gbp/**", lambda s: payloads.append((str(s.key_expr), s.payload.to_bytes()))
        )
        live = router.liveliness().declare_subscriber(
            "@/*/@ros2_lv/**", lambda s: tokens.append(str(s.key_expr)), history=True
        )
        mcap = tmp_path / "run.mcap"
        args = ["sim", "--robots", "3", "--steps", "2", "--iters", "3", "--out", str(tmp_path)]
        assert cli.main([*args, "--mcap", str(mcap), "--ros2", ep, "--ros2-namespace", "/lab"]) == 0
        expected = sum(len(v) for v in by_topic(mcap).values())
        deadline = time.monotonic() + 5.0
        while len(payloads) < expected and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        live.undeclare()
    finally:
        router.close()
    recorded = by_topic(mcap)
    assert len(payloads) == expected == 3 * (2 * 2 + 2) + 2
    humble = get_typestore(Stores.ROS2_HUMBLE)
    seen: dict[str, int] = {}
    for key, data in payloads:
        topic = "/" + key.removeprefix("lab/")
        m = recorded[topic][seen.get(topic, 0)]
        seen[topic] = seen.get(topic, 0) + 1
        msg = humble.deserialize_cdr(bytes(data), m.schema)
        if m.schema.endswith("PoseWithCovarianceStamped"):
            np.testing.assert_array_equal(matrix(msg.pose.pose), matrix(m.ros_msg.pose.pose))
            np.testing.assert_array_equal(msg.pose.covariance, m.ros_msg.pose.covariance)
            assert msg.header.stamp.sec == m.ros_msg.header.stamp.sec
        elif m.schema.endswith("PoseStamped"):
            np.testing.assert_array_equal(matrix(msg.pose), matrix(m.ros_msg.pose))
        elif m.schema == "nav_msgs/msg/Path":
            a = np.stack([matrix(p.pose) for p in msg.poses])
            b = np.stack([matrix(p.pose) for p in m.ros_msg.poses])
            np.testing.assert_array_equal(a, b)
    # @/<zenoh id>/@ros2_lv/MP/<key, / as §>/<type, / as §>/<qos>[:typehash=...;]
    announced = {}
    for tok in tokens:
        at, _zid, lv, kind, ke, typ, qos = tok.split("/")
        assert (at, lv, kind) == ("@", "@ros2_lv", "MP")
        elts = qos.split(":")
        assert len(elts) == 5 and elts[:4] == ["", "", "", ""]
        assert elts[4].startswith("typehash=RIHS01_") and elts[4].endswith(";")
        announced[ke.replace("§", "/")] = typ.replace("§", "/")
    want = {key_expr(t, "/lab"): m[0].schema for t, m in recorded.items()}
    assert announced == want | {"lab/gbp/events": "rcl_interfaces/msg/Log"}  # none in sim


def test_bad_ros2_settings_exit_2(tmp_path: Path, capsys) -> None:
    base = ["sim", "--robots", "2", "--steps", "1", "--out", str(tmp_path)]
    assert cli.main([*base, "--mcap", str(tmp_path / "x.bag")]) == 2
    assert "--mcap: " in capsys.readouterr().err
    assert cli.main([*base, "--ros2", "tcp/127.0.0.1:1", "--ros2-namespace", "lab"]) == 2
    assert "--ros2-namespace: " in capsys.readouterr().err
