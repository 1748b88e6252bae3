"""The wire contract: keys, schemas, codec round trips, and decode's robustness.

Keys: built and parsed by :mod:`protocol.keys`; which message travels on which key is derived
from each message class's declaration (``key``, ``key_robot``, ``key_sender``) and checked
here against a table written out by hand (:data:`EXPECTED_KEYS`)."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import ValidationError

import protocol
from protocol import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    GbpBatch,
    GbpBlock,
    Iterate,
    JoinReply,
    JoinRequest,
    KeyExprError,
    LandmarkObservation,
    LinkState,
    Observation,
    Odometry,
    ParsedKey,
    Prior,
    ProtocolError,
    Sense,
    StateReport,
    Step,
    Stop,
    check_key,
    check_sender,
    decode,
    encode,
    key_for,
    keys,
    message_adapter,
    parse,
)
from protocol.codec import EXT_NDARRAY, encode_gbp_batch, pack_array, unpack_array
from protocol.messages import MessageBase

# Any warning (e.g. numpy overflow while validating garbage) is a failure: receivers must
# reject quietly, with a ProtocolError only.
pytestmark = pytest.mark.filterwarnings("error")

# ----------------------------------------------------------------------------- helpers


def rotation(rng: np.random.Generator, n: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(n, n)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def pose(rng: np.random.Generator, planar: bool = False) -> np.ndarray:
    n = 2 if planar else 3
    T = np.eye(n + 1)
    T[:n, :n] = rotation(rng, n)
    T[:n, n] = rng.normal(size=n)
    return T


def stats() -> protocol.IterationStats:
    return protocol.IterationStats(
        energy=12.5,
        max_lambda=10.0,
        n_factors=7,
        n_vars=5,
        sent_msgs=3,
        sent_bytes=1234,
        recv_msgs=2,
        dropped_msgs=1,
    )


def block(rng: np.random.Generator, edges: list[int], d: int = 3, lie: bool = False) -> GbpBlock:
    """A valid block: one message per edge, direction f2v for odd keys."""
    n = len(edges)
    a = rng.normal(size=(n, d, d))
    point = np.stack([pose(rng, planar=d == 3) for _ in edges]) if lie else rng.normal(size=(n, d))
    return GbpBlock(
        edge=np.array(edges, dtype=np.int64),
        direction=np.array([0 if e % 2 else 1 for e in edges], dtype=np.int64),
        point=point,
        eta=rng.normal(size=(n, d)),
        lam=a @ np.swapaxes(a, -1, -2),
    )


def prior(rng: np.random.Generator, planar: bool) -> Prior:
    p, m = (3, 2) if planar else (6, 3)
    return Prior(
        start_pose=pose(rng, planar),
        start_sigma=np.full(p, 0.1),
        sensor_calib=pose(rng, planar),
        sensor_sigma=np.full(p, 0.05),
        marker_calib=rng.normal(size=m),
        marker_sigma=np.full(m, 0.01),
    )


def join_reply(rng: np.random.Generator, planar: bool) -> JoinReply:
    return JoinReply(
        run="run-1_a",
        robot_id=3,
        n_robots=8,
        seed=2**64 - 1,
        prior=prior(rng, planar),
        settings={
            "lambda0": 10.0,
            "cap": True,
            "iters": 30,
            "name": "gbp",
            "nested": {"a": [1, 2]},
        },
    )


def sense(rng: np.random.Generator, planar: bool, model: str = "range-bearing") -> Sense:
    p, m = (3, 2) if planar else (6, 3)
    m = 1 if model == "range-only" else m
    return Sense(
        robot=2,
        step=5,
        odometry=Odometry(T=pose(rng, planar), sigma=np.full(p, 0.01)),
        observations=[
            Observation(target=t, z=rng.normal(size=m), sigma=np.full(m, 0.02), model=model)
            for t in (0, 4, 7)
        ],
        observed_by=[0, 7],
        landmarks=[
            LandmarkObservation(
                landmark=j, xy=rng.normal(size=2), z=rng.normal(size=2), sigma=np.full(2, 0.08)
            )
            for j in ((6, 11) if planar else ())
        ],
    )


def sample_messages() -> list[Any]:
    """One or more valid instances of every message type."""
    rng = np.random.default_rng(7)
    special = np.array([-0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 1 / 3])
    return [
        JoinRequest(hostname="agent-3", pid=4242),
        JoinRequest(hostname="h", pid=1, want_id=5, planar=True),
        JoinRequest(hostname="0123456789ab", pid=7, want_id=3, resume_step=11),
        join_reply(rng, planar=False),
        join_reply(rng, planar=True),
        Step(step=0),
        Iterate.of(3, 29, {0: [1, 2], 3: [5], 4: []}),
        Iterate(step=0, iteration=0),
        Stop(reason="done"),
        sense(rng, planar=False),
        sense(rng, planar=True),
        Sense(robot=0, step=0),
        sense(rng, planar=False, model="range-only"),
        sense(rng, planar=True, model="range-only"),
        GbpBatch(sender=1, receiver=2, step=3, iteration=4),
        GbpBatch(
            sender=4,
            receiver=0,
            step=9,
            iteration=0,
            blocks=[
                block(rng, [2**62 + 1, 3, 8]),
                block(rng, [-(2**63), 2**63 - 1], d=6, lie=True),
                block(rng, [17], d=3, lie=True),
                GbpBlock(
                    edge=np.array([5], dtype=np.int64),
                    direction=np.array([1], dtype=np.int64),
                    point=special[None],
                    eta=special[None],
                    lam=np.diag(special)[None],
                ),
            ],
        ),
        StateReport(robot=1, step=2, iteration=3, stats=stats()),
        StateReport(
            robot=1,
            step=2,
            iteration=3,
            stats=stats(),
            estimates={
                "T_WB": np.stack([pose(rng) for _ in range(3)]),
                "T_BS": pose(rng),
                "t_BM": rng.normal(size=3),
                "extra": rng.normal(size=(2, 5, 1)),
            },
        ),
        LinkState(step=1, comm_range=12.5, loss=0.3, partitions=[[0, 1], [2, 3, 4]], seed=9),
        LinkState(step=0),
        LinkState(
            step=4,
            loss=0.1,
            impair=[
                protocol.Impairment(robot=2, loss=0.5),
                protocol.Impairment(robot=5, delay_ms=40.0, jitter_ms=10.0),
            ],
        ),
        protocol.Bye(robot=6, reason="SIGTERM"),
        protocol.FaultRequest(spec={"kill": 3, "at": 8}, requester="swarm fault"),
        protocol.FaultReply(ok=True, step=8),
        protocol.FaultReply(ok=False, message="robots: robot 9 does not exist"),
    ]


def assert_same(a: Any, b: Any) -> None:
    """Field-by-field equality with bit-exact arrays (independent of the models' __eq__)."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()
    elif hasattr(type(a), "model_fields"):
        assert type(a) is type(b)
        for name in type(a).model_fields:
            assert_same(getattr(a, name), getattr(b, name))
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    else:
        assert type(a) is type(b) and a == b


def raw(data: bytes) -> Any:
    """Unpack without interpreting arrays, to tamper with a valid message."""
    return msgpack.unpackb(data, ext_hook=msgpack.ExtType, raw=False)


# ----------------------------------------------------------------------------- keys


def test_keys_build_and_parse_round_trip() -> None:
    run = "exp_01-b"
    assert keys.join_key(run) == "swarm/exp_01-b/ctl/join"
    assert keys.ctl_key(run, "iterate") == "swarm/exp_01-b/ctl/iterate"
    assert keys.ctl_wildcard(run) == "swarm/exp_01-b/ctl/**"
    assert keys.sense_key(run, 3) == "swarm/exp_01-b/robot/3/sense"
    assert keys.gbp_key(run, 3, 12) == "swarm/exp_01-b/robot/3/gbp/12"
    assert keys.gbp_inbox(run, 3) == "swarm/exp_01-b/robot/3/gbp/*"
    assert keys.state_key(run, 0) == "swarm/exp_01-b/robot/0/state"
    assert keys.state_wildcard(run) == "swarm/exp_01-b/robot/*/state"
    assert keys.alive_key(run, 7) == "swarm/exp_01-b/alive/7"
    assert keys.alive_wildcard(run) == "swarm/exp_01-b/alive/*"
    assert keys.run_wildcard(run) == "swarm/exp_01-b/**"

    assert parse(keys.join_key(run)) == ParsedKey("join", run)
    assert keys.fault_key(run) == "swarm/exp_01-b/ctl/fault"
    assert parse(keys.fault_key(run)) == ParsedKey("fault", run)
    for kind in protocol.CTL_KINDS:
        assert parse(keys.ctl_key(run, kind)) == ParsedKey("ctl", run, topic=kind)
    assert parse(keys.sense_key(run, 3)) == ParsedKey("sense", run, robot=3)
    assert parse(keys.gbp_key(run, 3, 12)) == ParsedKey("gbp", run, robot=3, sender=12)
    assert parse(keys.state_key(run, 0)) == ParsedKey("state", run, robot=0)
    assert parse(keys.alive_key(run, 7)) == ParsedKey("alive", run, robot=7)
    assert keys.sense_key(run, np.int64(4)) == "swarm/exp_01-b/robot/4/sense"


@given(
    run=st.from_regex(r"[A-Za-z0-9_-]{1,20}", fullmatch=True),
    to=st.integers(0, 2**63 - 1),
    frm=st.integers(0, 2**63 - 1),
)
def test_keys_round_trip_property(run: str, to: int, frm: int) -> None:
    assert parse(keys.gbp_key(run, to, frm)) == ParsedKey("gbp", run, robot=to, sender=frm)
    assert parse(keys.state_key(run, to)) == ParsedKey("state", run, robot=to)
    assert parse(keys.alive_key(run, frm)) == ParsedKey("alive", run, robot=frm)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "a b", "ü", "a\n", None, 3])
def test_bad_run_names_are_rejected(run: Any) -> None:
    with pytest.raises(KeyExprError, match="run"):
        keys.sense_key(run, 1)


@pytest.mark.parametrize("rid", [-1, True, 1.0, "3", 2**63, None])
def test_bad_robot_ids_are_rejected(rid: Any) -> None:
    with pytest.raises(KeyExprError):
        keys.state_key("r", rid)
    with pytest.raises(ValueError):
        keys.gbp_key("r", 1, rid)


def test_bad_ctl_kind_is_rejected() -> None:
    with pytest.raises(KeyExprError, match="control kind"):
        keys.ctl_key("r", "join")


@pytest.mark.parametrize(
    "key",
    [
        "",
        "swarm",
        "other/r/ctl/step",
        "swarm/r",
        "swarm/r/ctl",
        "swarm/r/ctl/dance",
        "swarm/r/ctl/step/x",
        "swarm/r/robot/1",
        "swarm/r/robot/01/sense",
        "swarm/r/robot/-1/sense",
        "swarm/r/robot/+1/sense",
        "swarm/r/robot/x/state",
        "swarm/r/robot/1/gbp",
        "swarm/r/robot/1/gbp/*",
        "swarm/r/robot/1/gbp/2/3",
        "swarm/r/robot/1/odd",
        "swarm/r/alive/1/2",
        "swarm/r/alive/99999999999999999999",
        "swarm/r r/alive/1",
        "swarm/r/ctl/**",
        "swarm/r/robot/1/sense/",
    ],
)
def test_parse_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(KeyExprError) as info:
        parse(key)
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
    assert isinstance(info.value, ProtocolError)


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: m.kind)
def test_round_trip_is_bit_exact(msg: Any) -> None:
    data = encode(msg)
    assert isinstance(data, bytes)
    back = decode(data)
    assert type(back) is type(msg)
    assert back == msg
    assert_same(back, msg)
    assert encode(back) == data
    assert decode(bytearray(data)) == msg and decode(memoryview(data)) == msg


def test_every_message_type_is_sampled() -> None:
    assert {m.kind for m in sample_messages()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: m.kind)
def test_json_round_trip(msg: Any) -> None:
    assert message_adapter.validate_json(msg.model_dump_json()) == msg
    assert message_adapter.validate_python(msg.model_dump()) == msg


def test_arrays_are_read_only_views() -> None:
    point = np.zeros((1, 3))
    e = GbpBlock(**(valid_block_kwargs() | {"point": point}))
    assert not e.point.flags.writeable and point.flags.writeable
    with pytest.raises(ValueError):
        e.point[0, 0] = 1.0
    back = decode(encode(GbpBatch(sender=0, receiver=1, step=0, iteration=0, blocks=[e])))
    assert not back.blocks[0].lam.flags.writeable and not back.blocks[0].edge.flags.writeable
    with pytest.raises(ValidationError):
        e.edge = np.array([3])  # type: ignore[misc]


def test_array_codec_handles_int64_any_strides_and_big_shapes() -> None:
    a = np.arange(24, dtype=">i8").reshape(2, 3, 4)[:, ::2, 1:]
    back = unpack_array(pack_array(a).data)
    assert back.dtype == np.dtype("<i8") and np.array_equal(back, a)
    big = np.zeros((300, 2))  # dimensions over 127 take two varint bytes
    assert unpack_array(pack_array(big).data).shape == (300, 2)
    assert unpack_array(pack_array(np.float64(2.5).reshape(())).data)[()] == 2.5
    with pytest.raises(ProtocolError, match="float64 and int64"):
        pack_array(np.zeros(3, dtype=np.float32))


def test_gbp_batch_wire_size_is_close_to_payload() -> None:
    """Ten R^3 messages: 1200 bytes of Gaussians, 160 of edge keys and directions, and a
    fixed header (measured: 1412 bytes on the wire, 1.18x)."""
    rng = np.random.default_rng(1)
    blocks = [block(rng, [(1 << 40) + i for i in range(10)])]
    batch = GbpBatch(sender=12, receiver=40, step=50, iteration=29, blocks=blocks)
    payload = sum(b.point.nbytes + b.eta.nbytes + b.lam.nbytes for b in blocks)
    assert payload == 10 * (3 + 3 + 9) * 8
    assert len(encode(batch)) <= 1.2 * payload


# ----------------------------------------------------------------------------- validation


def valid_block_kwargs(n: int = 1) -> dict[str, Any]:
    return {
        "edge": np.arange(1, n + 1, dtype=np.int64),
        "direction": np.zeros(n, dtype=np.int64),
        "point": np.zeros((n, 3)),
        "eta": np.zeros((n, 3)),
        "lam": np.tile(np.eye(3), (n, 1, 1)),
    }


_ASYM = np.array([[[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], [[1.0, 2.0, 0], [0, 1, 0], [0, 0, 1]]])


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"point": np.array([[0.0, 0.0, 0.0], [0.0, np.nan, 0.0]])}, "point"),
        ({"eta": np.array([[0.0, 0.0, 0.0], [0.0, np.inf, 0.0]])}, "eta"),
        ({"lam": _ASYM}, r"lam\[1\] is not symmetric"),
        ({"lam": np.tile(np.eye(4), (2, 1, 1))}, "lam"),
        ({"lam": np.ones((2, 3, 2))}, "lam"),
        ({"lam": np.tile(np.eye(3, dtype=np.float32), (2, 1, 1))}, "lam"),
        ({"lam": np.eye(3)}, "lam"),
        ({"point": np.tile(np.eye(4), (2, 1, 1))}, "tangent dimension"),
        ({"point": np.zeros((2, 3, 2))}, "square"),
        ({"point": np.zeros((3, 3))}, "point"),
        ({"eta": np.zeros((2, 3, 1))}, "eta"),
        ({"eta": np.zeros((0, 3)), "edge": np.zeros(0, np.int64)}, "empty"),
        ({"direction": np.array([0, 2])}, r"direction\[1\] is 2"),
        ({"direction": np.array([0.0, 1.0])}, "int64"),
        ({"direction": np.array([0])}, "direction"),
        ({"edge": np.array([1, 2], dtype=np.int32)}, "int64"),
        ({"edge": [1, 2**63]}, "edge"),
        ({"edge": np.array([1.0, 2.0])}, "edge"),
        ({"extra": 1}, "extra"),
    ],
)
def test_gbp_block_rejects(change: dict[str, Any], field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        GbpBlock(**(valid_block_kwargs(2) | change))


def test_gbp_block_accepts_lists_outside_the_wire() -> None:
    b = GbpBlock(
        edge=[4, -5],
        direction=[1, 0],
        point=[[0.0] * 3] * 2,
        eta=[[1.0] * 3] * 2,
        lam=[np.eye(3)] * 2,
    )
    assert b.edge.dtype == np.int64 and b.n == 2 and b.lam.shape == (2, 3, 3)


def test_iterate_lists_round_trip() -> None:
    expect = {4: [0, 9, 2], 0: [], 7: [4]}
    msg = decode(encode(Iterate.of(5, 2, expect)))
    assert msg.expect() == expect
    assert msg.expected(4) == [0, 9, 2] and msg.expected(0) == [] and msg.expected(3) == []
    assert msg.includes(0) and msg.includes(7) and not msg.includes(3)


def test_an_iterate_plan_names_each_iterations_senders() -> None:
    """Several iterations in one message: per iteration and robot its own senders; a slice
    from a later iteration keeps those that follow; iterations outside it are refused."""
    plan = [{4: [0, 9], 0: [], 7: [4]}, {4: [9], 0: [4, 7], 7: []}, {4: [], 0: [7], 7: [0]}]
    msg = decode(encode(Iterate.plan(5, 2, plan)))
    assert (msg.iteration, msg.through, msg.last, msg.iterations) == (2, 4, 4, 3)
    assert [msg.expect(k) for k in (2, 3, 4)] == plan
    assert msg.expect() == plan[0] and msg.expected(0, 3) == [4, 7] and msg.expected(3, 4) == []
    later = msg.sliced(4)
    assert (later.iteration, later.last) == (4, 4) and later.expect() == plan[2]
    assert later.through is None  # one iteration: as Iterate.of writes it
    with pytest.raises(ValueError, match="asks for 2 to 4"):
        msg.expected(4, 5)
    with pytest.raises(ValueError, match=r"expects\[1\] names robots \[4, 0\]"):
        Iterate.plan(5, 2, [{4: [], 0: [], 7: []}, {4: [], 0: []}])
    with pytest.raises(ValidationError, match="through is 1, before iteration 2"):
        Iterate(step=5, iteration=2, through=1)
    with pytest.raises(ValidationError, match=r"duplicate id 9 \(iteration 3\)"):
        Iterate.plan(5, 2, [{4: [9]}, {4: [9, 9]}])
    with pytest.raises(ValidationError, match=r"sender_start has shape \(2,\), expected \(3,\)"):
        Iterate(step=5, iteration=2, through=3, robots=[4], sender_start=[0, 0], senders=[])


def test_wrong_version_names_v() -> None:
    with pytest.raises(ValidationError) as info:
        Step(step=1, v=PROTOCOL_VERSION + 1)
    assert info.value.errors()[0]["loc"] == ("v",)
    data = encode(Step(step=1))
    wire = raw(data)
    wire[1] = PROTOCOL_VERSION + 1
    with pytest.raises(
        ProtocolError, match=rf"step\.v: unsupported protocol version {PROTOCOL_VERSION + 1}"
    ):
        decode(msgpack.packb(wire))


def _landmark(j: int, **change: Any) -> LandmarkObservation:
    kw = {"landmark": j, "xy": np.zeros(2), "z": np.array([1.0, 0.1]), "sigma": np.ones(2)}
    return LandmarkObservation(**(kw | change))


def test_planar_sense_with_landmarks_round_trips() -> None:
    rng = np.random.default_rng(11)
    msg = sense(rng, planar=True)
    assert [o.landmark for o in msg.landmarks] == [6, 11]
    back = decode(encode(msg))
    assert back == msg
    assert back.landmarks[1].xy.tobytes() == msg.landmarks[1].xy.tobytes()
    assert Sense(robot=0, step=1).landmarks == []


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Step(step=-1), "step"),
        (lambda: Step(step=True), "step"),
        (
            lambda: Iterate.of(0, 0, {0: [2], 1: [0, 2, 0]}),
            "senders of robot 1 has a duplicate id 0",
        ),
        (lambda: Iterate.of(0, 0, {0: [-1]}), "negative"),
        (
            lambda: Iterate(step=0, iteration=0, robots=[1, 1], sender_start=[0, 0, 0], senders=[]),
            "robots has duplicate",
        ),
        (
            lambda: Iterate(step=0, iteration=0, robots=[1], sender_start=[0, 2], senders=[3]),
            "rise from 0 to 1",
        ),
        (
            lambda: Iterate(step=0, iteration=0, robots=[1], sender_start=[0], senders=[]),
            "sender_start has shape",
        ),
        (lambda: Odometry(T=np.eye(4), sigma=np.ones(3)), "planarity"),
        (lambda: Odometry(T=np.diag([1.0, 1, 1, 2]), sigma=np.ones(6)), "bottom row"),
        (lambda: Odometry(T=np.diag([2.0, 1, 1, 1]), sigma=np.ones(6)), "rotation"),
        (lambda: Odometry(T=np.diag([-1.0, 1, 1, 1]), sigma=np.ones(6)), "rotation"),
        (lambda: Odometry(T=np.eye(4), sigma=np.zeros(6)), "> 0"),
        (lambda: Observation(target=1, z=np.zeros(3), sigma=np.ones(2)), "shape"),
        (lambda: Sense(robot=1, step=1, observed_by=[1]), "itself"),
        (
            lambda: Sense(
                robot=1,
                step=1,
                odometry=Odometry(T=np.eye(4), sigma=np.ones(6)),
                landmarks=[_landmark(6)],
            ),
            "planar",
        ),
        (lambda: Sense(robot=1, step=1, landmarks=[_landmark(6), _landmark(6)]), "duplicate"),
        (lambda: _landmark(6, sigma=np.zeros(2)), "> 0"),
        (lambda: _landmark(6, xy=np.zeros(3)), "xy"),
        (lambda: _landmark(6, z=np.zeros(3)), r"z \(3,\) and sigma \(2,\) differ"),
        (lambda: _landmark(6, z=np.zeros(7), sigma=np.ones(7)), "z has 7 values"),
        (lambda: GbpBatch(sender=1, receiver=1, step=0, iteration=0), "both 1"),
        (
            lambda: GbpBatch(
                sender=1,
                receiver=2,
                step=0,
                iteration=0,
                blocks=[GbpBlock(**valid_block_kwargs(2)), GbpBlock(**valid_block_kwargs(1))],
            ),
            r"duplicate \(edge, direction\) \(1, 'f2v'\)",
        ),
        (lambda: LinkState(step=0, loss=1.5), "loss"),
        (lambda: LinkState(step=0, comm_range=-1.0), "comm_range"),
        (lambda: LinkState(step=0, partitions=[[0, 1], [1, 2]]), "duplicate"),
        (lambda: LinkState(step=0, partitions=[[]]), "empty"),
        (lambda: JoinRequest(hostname="h", pid=1, unknown=2), "unknown"),
        (lambda: JoinRequest(hostname=b"h", pid=1), "hostname"),
        (
            lambda: StateReport(
                robot=0, step=0, iteration=0, stats=stats(), estimates={"T_WB": np.eye(4)}
            ),
            "T_WB",
        ),
    ],
)
def test_schemas_reject(build: Any, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        build()


def test_join_reply_carries_the_prior() -> None:
    rng = np.random.default_rng(3)
    good = join_reply(rng, planar=True)
    assert good.prior.planar and not join_reply(rng, planar=False).prior.planar
    back = decode(encode(good))
    assert_same(back.prior, good.prior)
    fields = dict(good)
    # the prior as a plain dict (e.g. from a JSON log line) validates into a Prior
    assert JoinReply(**(fields | {"prior": dict(good.prior)})) == good
    mixed = dict(good.prior) | {"marker_calib": np.zeros(3), "marker_sigma": np.ones(3)}
    with pytest.raises(ValidationError, match="mixes planar") as info:
        JoinReply(**(fields | {"prior": mixed}))
    assert info.value.errors()[0]["loc"] == ("prior",)
    with pytest.raises(ValidationError, match="prior"):
        JoinReply(**{k: v for k, v in fields.items() if k != "prior"})
    with pytest.raises(ValidationError, match="start_pose"):  # the old flat fields are gone
        JoinReply(**(fields | {"start_pose": good.prior.start_pose}))
    with pytest.raises(ValidationError, match="n_robots"):
        JoinReply(**(fields | {"robot_id": 8}))
    with pytest.raises(ValidationError, match="run"):
        JoinReply(**(fields | {"run": "a/b"}))
    with pytest.raises(ValidationError, match="plain"):
        JoinReply(**(fields | {"settings": {"x": object()}}))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"marker_calib": np.zeros(3), "marker_sigma": np.ones(3)}, "mixes planar"),
        ({"start_pose": np.eye(4)}, "mixes planar"),
        ({"start_sigma": np.ones(6)}, "mixes planar"),
        ({"start_pose": np.diag([2.0, 1.0, 1.0])}, "start_pose"),
        ({"sensor_calib": np.zeros((3, 3))}, "sensor_calib"),
        ({"sensor_sigma": np.array([0.1, 0.0, 0.1])}, "sensor_sigma"),
        ({"marker_sigma": np.array([0.1, -1.0])}, "marker_sigma"),
        ({"marker_calib": np.array([0.0, np.inf])}, "marker_calib"),
        ({"marker_calib": np.zeros(4)}, "marker_calib"),
        ({"window": 3}, "window"),
    ],
)
def test_prior_rejects(change: dict[str, Any], match: str) -> None:
    fields = dict(prior(np.random.default_rng(4), planar=True))
    with pytest.raises(ValidationError, match=match):
        Prior(**(fields | change))


@pytest.mark.parametrize("n", range(1, 7))
def test_measurements_of_one_to_six_values_round_trip(n: int) -> None:
    rng = np.random.default_rng(n)
    obs = Observation(target=1, z=rng.normal(size=n), sigma=np.full(n, 0.1), model="any-model")
    lm = _landmark(2, z=rng.normal(size=n), sigma=np.full(n, 0.2), model="range-only")
    msg = Sense(robot=0, step=1, observations=[obs], landmarks=[lm])
    back = decode(encode(msg))
    assert_same(back, msg)
    assert back.observations[0].model == "any-model" and back.landmarks[0].model == "range-only"


@pytest.mark.parametrize("n", [0, 7])
@pytest.mark.parametrize("cls", [Observation, LandmarkObservation])
def test_measurements_of_other_lengths_are_refused(cls: Any, n: int) -> None:
    kw = {"target": 1} if cls is Observation else {"landmark": 1, "xy": np.zeros(2)}
    with pytest.raises(ValidationError, match=f"z has {n} values \\(1 to 6\\)"):
        cls(z=np.zeros(n), sigma=np.ones(n), **kw)


def test_observation_model_defaults_to_range_bearing() -> None:
    assert Observation(target=1, z=np.zeros(3), sigma=np.ones(3)).model == "range-bearing"
    assert _landmark(1).model == "range-bearing"


@pytest.mark.parametrize(
    "name", ["", "Range", "range_only", "range only", "-range", "range-", "range--only", "3d", 3]
)
def test_bad_model_names_are_refused_naming_the_field(name: Any) -> None:
    for cls, kw in ((Observation, {"target": 1}), (LandmarkObservation, {"landmark": 1})):
        kw |= {"xy": np.zeros(2)} if cls is LandmarkObservation else {}
        with pytest.raises(ValidationError) as info:
            cls(z=np.zeros(1), sigma=np.ones(1), model=name, **kw)
        assert [e["loc"] for e in info.value.errors()] == [("model",)]
    # on the wire: a ProtocolError naming the field's path
    good = Sense(robot=0, step=1, observations=[Observation(target=1, z=[1.0], sigma=[1.0])])
    wire = raw(encode(good))
    wire[5][0][3] = name
    with pytest.raises(ProtocolError, match=r"^sense\.observations\.0\.model: "):
        decode(msgpack.packb(wire))


def test_protocol_error_names_field_and_value() -> None:
    msg = GbpBatch(
        sender=0, receiver=1, step=0, iteration=0, blocks=[GbpBlock(**valid_block_kwargs())]
    )
    wire = raw(encode(msg))
    wire[6][0][3] = pack_array(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb(wire))
    assert "gbp.blocks.0.eta" in info.value.reason and "non-finite" in info.value.reason
    wire = raw(encode(Step(step=2)))
    wire[2] = "two"
    with pytest.raises(ProtocolError, match=r"step\.step: .*'two'"):
        decode(msgpack.packb(wire))


# ----------------------------------------------------------------------------- routing


#: The key of each message kind (run "run-1_a"), written out: what the declarations
#: (``key``, ``key_robot``, ``key_sender``) must derive; ``{field}`` is that field of the
#: message.
EXPECTED_KEYS = {
    "join_request": "swarm/run-1_a/ctl/join",
    "join_reply": "swarm/run-1_a/ctl/join",
    "fault_request": "swarm/run-1_a/ctl/fault",
    "fault_reply": "swarm/run-1_a/ctl/fault",
    "step": "swarm/run-1_a/ctl/step",
    "iterate": "swarm/run-1_a/ctl/iterate",
    "stop": "swarm/run-1_a/ctl/stop",
    "links": "swarm/run-1_a/ctl/links",
    "sense": "swarm/run-1_a/robot/{robot}/sense",
    "gbp": "swarm/run-1_a/robot/{receiver}/gbp/{sender}",
    "state": "swarm/run-1_a/robot/{robot}/state",
    "bye": "swarm/run-1_a/robot/{robot}/state",
}


def _subclasses(cls: type) -> set[type]:
    return {c for s in cls.__subclasses__() for c in {s} | _subclasses(s)}


def test_message_types_list_every_message_class() -> None:
    classes = _subclasses(MessageBase)
    assert set(MESSAGE_TYPES.values()) == classes
    assert all(MESSAGE_TYPES[c.model_fields["kind"].default] is c for c in classes)
    assert set(MESSAGE_TYPES) == set(EXPECTED_KEYS)
    for c in classes:  # each is exported and declares a key kind
        assert getattr(protocol, c.__name__) is c and c.__name__ in protocol.__all__
        assert c.key in ("join", "fault", "ctl", "sense", "gbp", "state")
        for field in (c.key_robot, c.key_sender):
            assert field is None or field in c.model_fields


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: m.kind)
def test_key_for_and_check_key_follow_the_declarations(msg: Any) -> None:
    run = "run-1_a"
    key = key_for(run, msg)
    assert key == EXPECTED_KEYS[msg.kind].format(**dict(msg))
    cls = type(msg)
    pk = parse(key)
    assert pk.kind == cls.key and pk.run == run
    assert pk.topic == (msg.kind if cls.key == "ctl" else None)
    assert pk.robot == (getattr(msg, cls.key_robot) if cls.key_robot else None)
    if cls.key == "gbp":
        assert pk.sender == getattr(msg, cls.key_sender)
    check_key(msg, key)
    check_key(msg, pk)
    # every other kind of key is refused, and so is another robot's or sender's
    others = [
        keys.join_key(run),
        keys.fault_key(run),
        *(keys.ctl_key(run, k) for k in protocol.CTL_KINDS),
        keys.sense_key(run, 0),
        keys.gbp_key(run, 1, 0),
        keys.state_key(run, 0),
        keys.alive_key(run, 0),
    ]
    if cls.key_robot:
        rid = getattr(msg, cls.key_robot)
        sender = getattr(msg, cls.key_sender) if cls.key_sender else None
        others += [keys.build(cls.key, run, robot=rid + 1, sender=sender)]
        if cls.key == "gbp":
            others += [keys.build(cls.key, run, robot=rid, sender=sender + 100)]
    for wrong in others:
        if wrong != key:
            with pytest.raises(ProtocolError):
                check_key(msg, wrong)


def test_check_sender_and_key() -> None:
    rng = np.random.default_rng(5)
    batch = GbpBatch(sender=4, receiver=2, step=0, iteration=0, blocks=[block(rng, [3])])
    check_sender(batch, 4)
    with pytest.raises(ProtocolError, match="sender"):
        check_sender(batch, 5)
    report = StateReport(robot=1, step=0, iteration=0, stats=stats())
    check_sender(report, 1)
    with pytest.raises(ProtocolError, match="robot"):
        check_sender(report, 2)
    check_sender(protocol.Bye(robot=3, reason="x"), 3)
    with pytest.raises(ProtocolError, match=r"bye\.robot: claims 3"):
        check_sender(protocol.Bye(robot=3, reason="x"), 2)
    check_sender(Step(step=1), 99)
    check_sender(Sense(robot=1, step=0), 99)  # the coordinator's: no sender field

    check_key(batch, keys.gbp_key("r", 2, 4))
    for wrong in (keys.gbp_key("r", 2, 5), keys.gbp_key("r", 3, 4), keys.state_key("r", 4)):
        with pytest.raises(ProtocolError):
            check_key(batch, wrong)
    with pytest.raises(ProtocolError):
        check_key(Step(step=1), keys.ctl_key("r", "iterate"))
    with pytest.raises(ProtocolError):
        check_key(Step(step=1), keys.alive_key("r", 1))
    with pytest.raises(ProtocolError, match="run"):
        check_key(join_reply(rng, planar=False), keys.join_key("other"))


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(ProtocolError):
        encode(stats())
    with pytest.raises(ProtocolError):
        encode("step")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- robustness

HYP = settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

random_arrays = hnp.arrays(
    dtype=st.sampled_from([np.float64, np.int64]),
    shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    elements=None,
).map(pack_array)

ext_values = st.one_of(
    random_arrays,
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=40)),
    st.builds(msgpack.ExtType, st.just(EXT_NDARRAY), st.binary(max_size=40)),
)

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.binary(max_size=12),
    st.sampled_from(sorted(MESSAGE_TYPES) + ["f2v", "v2f", "T_WB"]),
    ext_values,
)

values = st.recursive(
    scalars,
    lambda kids: st.one_of(
        st.lists(kids, max_size=6), st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=25,
)

ENCODED = [encode(m) for m in sample_messages()]


def expect_message_or_protocol_error(data: Any) -> None:
    try:
        msg = decode(data)
    except ProtocolError as exc:
        assert isinstance(exc.reason, str) and exc.reason
        return
    assert type(msg) in MESSAGE_TYPES.values()
    assert decode(encode(msg)) == msg


def mutate(obj: Any, draw: Any) -> Any:
    """Replace one randomly chosen node of a raw message tree with a random value."""
    if isinstance(obj, list) and obj and draw(st.booleans()):
        i = draw(st.integers(0, len(obj) - 1))
        return [*obj[:i], mutate(obj[i], draw), *obj[i + 1 :]]
    if isinstance(obj, dict) and obj and draw(st.booleans()):
        k = draw(st.sampled_from(sorted(obj)))
        return obj | {k: mutate(obj[k], draw)}
    return draw(values)


@HYP
@given(st.binary(max_size=300))
def test_decode_random_bytes(data: bytes) -> None:
    expect_message_or_protocol_error(data)


@HYP
@given(values)
def test_decode_random_msgpack(value: Any) -> None:
    expect_message_or_protocol_error(msgpack.packb(value))


@HYP
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.integers(-3, 3), st.lists(values, max_size=14))
def test_decode_random_fields(kind: str, v: int, fields: list[Any]) -> None:
    expect_message_or_protocol_error(msgpack.packb([kind, PROTOCOL_VERSION + v % 2, *fields]))


@HYP
@given(st.sampled_from(ENCODED), st.data())
def test_decode_mutated_messages(data: bytes, draw: st.DataObject) -> None:
    expect_message_or_protocol_error(msgpack.packb(mutate(raw(data), draw.draw)))


@HYP
@given(st.sampled_from(ENCODED), st.data())
def test_decode_truncated_and_corrupted(data: bytes, draw: st.DataObject) -> None:
    cut = draw.draw(st.integers(0, len(data) - 1))
    expect_message_or_protocol_error(data[:cut])
    pos = draw.draw(st.integers(0, len(data) - 1))
    flipped = bytearray(data)
    flipped[pos] ^= draw.draw(st.integers(1, 255))
    expect_message_or_protocol_error(bytes(flipped))
    expect_message_or_protocol_error(data + draw.draw(st.binary(min_size=1, max_size=4)))


@HYP
@given(st.sampled_from(ENCODED), st.data())
def test_decode_rejects_non_finite_arrays(data: bytes, draw: st.DataObject) -> None:
    wire = raw(data)
    paths = list(_ext_paths(wire, ()))
    if not paths:
        return
    path = draw.draw(st.sampled_from(paths))
    arr = unpack_array(_get(wire, path).data).copy()
    if arr.size == 0 or arr.dtype.kind != "f":  # int64 arrays (edge keys) cannot hold nan
        return
    idx = draw.draw(st.integers(0, arr.size - 1))
    arr.flat[idx] = draw.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    _set(wire, path, pack_array(arr))
    with pytest.raises(ProtocolError, match="non-finite"):
        decode(msgpack.packb(wire))


def _ext_paths(obj: Any, path: tuple[Any, ...]) -> Any:
    if isinstance(obj, msgpack.ExtType):
        yield path
    elif isinstance(obj, list):
        for i, x in enumerate(obj):
            yield from _ext_paths(x, (*path, i))
    elif isinstance(obj, dict):
        for k, x in obj.items():
            yield from _ext_paths(x, (*path, k))


def _get(obj: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        obj = obj[p]
    return obj


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    _get(obj, path[:-1])[path[-1]] = value


@pytest.mark.parametrize("depth", [20, 1000, 5000, 200_000])
def test_decode_deep_nesting(depth: int) -> None:
    deep = b"\x91" * depth + b"\x01"
    with pytest.raises(ProtocolError):
        decode(deep)
    with pytest.raises(ProtocolError):
        decode(b"\x93\xa4stop\x01" + deep)
    settings_deep = raw(ENCODED[2])
    settings_deep[-1] = {"a": b"DEEP"}
    data = msgpack.packb(settings_deep).replace(b"\xc4\x04DEEP", deep[: min(depth, 900)] + b"\x01")
    with pytest.raises(ProtocolError):
        decode(data)


def test_decode_rejects_wrong_input_types_and_oversize() -> None:
    with pytest.raises(ProtocolError):
        decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="limit"):
        decode(ENCODED[0], max_bytes=4)
    with pytest.raises(ProtocolError, match="unknown message kind"):
        decode(msgpack.packb(["nope", 1]))
    with pytest.raises(ProtocolError, match="ext"):
        decode(msgpack.packb(["step", 1, msgpack.ExtType(5, b"x")]))
    with pytest.raises(ProtocolError, match="data bytes"):
        decode(msgpack.packb(["step", 1, msgpack.ExtType(EXT_NDARRAY, b"\x01\x03" + b"\0" * 8)]))


# ----------------------------------------------------------------------------- fast path

GBP_ENCODED = [d for d, m in zip(ENCODED, sample_messages(), strict=True) if m.kind == "gbp"]


def _schema_path(obj: Any) -> GbpBatch | None:
    try:
        return GbpBatch.model_validate(obj, context={"wire": True})
    except ValidationError:
        return None


def _unpacked(data: bytes) -> Any:
    from protocol.codec import _ext_hook

    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False)


def test_fast_path_takes_valid_batches() -> None:
    from protocol.fast import gbp_batch

    for data in GBP_ENCODED:
        obj = _unpacked(data)
        fast, schema = gbp_batch(obj), _schema_path(obj)
        assert fast is not None and fast == schema
        assert all(not a.flags.writeable for b in fast.blocks for a in (b.edge, b.lam))
        assert fast.model_fields_set == schema.model_fields_set
        assert repr(fast) == repr(schema) and encode(fast) == data


def test_encode_gbp_batch_is_encode_of_the_model() -> None:
    for data in GBP_ENCODED:
        msg = decode(data)
        assert encode_gbp_batch(msg.sender, msg.receiver, msg.step, msg.iteration, msg.blocks) == (
            encode(msg)
        )


def test_fast_path_refuses_a_non_string_kind() -> None:
    """An array in the kind's place is refused (hypothesis found an empty one raising from
    an element-wise comparison)."""
    from protocol.fast import gbp_batch

    for head in (np.array([]), np.array([1.0, 2.0]), 7, None):
        assert gbp_batch([head, PROTOCOL_VERSION, 1, 2, 3, 4, []]) is None


@HYP
@given(st.sampled_from(GBP_ENCODED), st.data())
def test_fast_path_accepts_only_what_the_schema_accepts(data: bytes, draw: st.DataObject) -> None:
    """Mutated batches (any node replaced by a random value, or one array entry set to a
    special value): whatever the fast path accepts, the schema accepts and builds equal."""
    from protocol.fast import gbp_batch

    wire = raw(data)
    if draw.draw(st.booleans()):
        wire = mutate(wire, draw.draw)
    elif paths := list(_ext_paths(wire, ())):
        path = draw.draw(st.sampled_from(paths))
        arr = unpack_array(_get(wire, path).data).copy()
        if arr.size:
            idx = draw.draw(st.integers(0, arr.size - 1))
            special = [2, -1, 0, 2**62] if arr.dtype.kind == "i" else [math.nan, 1e300, -0.5]
            arr.flat[idx] = draw.draw(st.sampled_from(special))
            _set(wire, path, pack_array(arr))
    try:
        obj = _unpacked(msgpack.packb(wire))
    except Exception:  # noqa: BLE001 - not decodable at all: nothing to compare
        return
    if not isinstance(obj, list):
        return
    fast = gbp_batch(obj)
    if fast is not None:
        assert fast == _schema_path(obj)
