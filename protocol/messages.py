"""Message schemas of the swarm protocol (pydantic v2, frozen, ``extra="forbid"``).

Every top-level message has a literal ``kind`` (the discriminator of :data:`Message`) and a
``v`` that must equal :data:`~protocol.version.PROTOCOL_VERSION` (both have defaults, so
``Step(step=3)`` is a complete message). Scalars are strict: ints must be ints (numpy
integers are accepted and converted; bools and floats are not), robot ids, steps,
iterations and counters are non-negative int64s. Array fields are float64 ndarrays of fixed
shapes with finite values (see :mod:`protocol.arrays`) and are stored read-only. Planar runs
use SE(2) (3, 3) poses, (3,) pose sigmas and 2-D points/measurements; a message never mixes
the two. Equality (``==``) compares arrays bit-exactly.

On the wire (see :mod:`protocol.codec`) a model is the list of its field values in
:func:`wire_fields` order; the validation context ``{"wire": True}`` makes models accept
exactly that list and nothing else.

Each top-level message declares the key it travels on (:class:`MessageBase`'s ``key``,
``key_robot`` and ``key_sender``); :mod:`protocol.routing` builds and checks keys from these
declarations alone, and :data:`MESSAGE_TYPES` and :data:`Message` are derived from the
subclasses, so a new message is one class here (and its export in ``protocol``).
"""

from __future__ import annotations

from functools import cache
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationInfo,
    field_validator,
    model_validator,
)

from protocol.arrays import (
    AnyArray,
    ArraySpec,
    Int64Vec,
    Marker,
    MatStack,
    PointSigma,
    PointStack,
    Pose,
    PoseSigma,
    Vec2,
    VecStack,
    describe,
)
from protocol.version import PROTOCOL_VERSION

__all__ = [
    "Bye",
    "FaultReply",
    "FaultRequest",
    "GbpBatch",
    "GbpBlock",
    "Impairment",
    "IterationStats",
    "Iterate",
    "JoinReply",
    "JoinRequest",
    "LandmarkObservation",
    "LinkState",
    "MESSAGE_TYPES",
    "Message",
    "MessageBase",
    "Observation",
    "Odometry",
    "Prior",
    "Sense",
    "StateReport",
    "Step",
    "Stop",
    "WireModel",
    "message_adapter",
    "wire_fields",
]

INT64_MIN, INT64_MAX, UINT64_MAX = -(2**63), 2**63 - 1, 2**64 - 1
#: Relative tolerance of the symmetry check of a GBP message's information matrix.
LAM_SYM_RTOL = 1e-9
#: Deepest nesting accepted in ``JoinReply.settings``.
SETTINGS_MAX_DEPTH = 16


def _np_scalar(value: Any) -> Any:
    if isinstance(value, np.integer | np.floating | np.bool_):
        return value.item()
    return value


_Int = Annotated[int, BeforeValidator(_np_scalar), Strict()]
Int64 = Annotated[_Int, Field(ge=INT64_MIN, le=INT64_MAX)]
#: Non-negative int64: robot ids, steps, iterations, counters.
NonNeg = Annotated[_Int, Field(ge=0, le=INT64_MAX)]
Seed = Annotated[_Int, Field(ge=0, le=UINT64_MAX)]
Float = Annotated[float, BeforeValidator(_np_scalar), Strict()]
Bool = Annotated[bool, BeforeValidator(_np_scalar), Strict()]
Str = Annotated[str, Strict()]
RunName = Annotated[str, Strict(), Field(pattern=r"^[A-Za-z0-9_-]+$")]


def _plain(value: Any, path: str, depth: int) -> Any:
    """Return a JSON-like copy of ``value`` (tuples to lists, numpy scalars to Python)."""
    if depth > SETTINGS_MAX_DEPTH:
        raise ValueError(f"{path}: nested deeper than {SETTINGS_MAX_DEPTH} levels")
    value = _np_scalar(value)
    if value is None or isinstance(value, bool | float | str):
        return value
    if isinstance(value, int):
        if not INT64_MIN <= value <= UINT64_MAX:
            raise ValueError(f"{path}: integer {value} does not fit in 64 bits")
        return value
    if isinstance(value, list | tuple):
        return [_plain(x, f"{path}[{i}]", depth + 1) for i, x in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, x in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{path}: key {describe(k)} is not a str")
            out[k] = _plain(x, f"{path}.{k}", depth + 1)
        return out
    raise ValueError(f"{path}: {describe(value)} is not a plain (JSON-like) value")


def _plain_dict(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"expected a dict, got {describe(value)}")
    return _plain(value, "settings", 0)


#: A JSON-like dict: str keys; values None, bool, int (64-bit), float, str, lists, dicts.
PlainDict = Annotated[dict[str, Any], BeforeValidator(_plain_dict)]


def _same(a: Any, b: Any) -> bool:
    """Structural equality with bit-exact arrays and nan == nan."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return type(a) is type(b) and a == b


@cache
def wire_fields(cls: type[BaseModel]) -> tuple[str, ...]:
    """Field names in wire order: ``kind`` and ``v`` first for messages, then declaration
    order."""
    names = tuple(cls.model_fields)
    if "kind" in names:
        return ("kind", "v", *(n for n in names if n not in ("kind", "v")))
    return names


class WireModel(BaseModel):
    """Base of every schema: frozen, no extra fields, positional on the wire."""

    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    @model_validator(mode="before")
    @classmethod
    def _from_wire(cls, data: Any, info: ValidationInfo) -> Any:
        if not (info.context and info.context.get("wire")):
            return data
        names = wire_fields(cls)
        if not isinstance(data, list) or len(data) != len(names):
            raise ValueError(
                f"expected a list of the {len(names)} fields {list(names)}, got {describe(data)}"
            )
        return dict(zip(names, data, strict=True))

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        return all(_same(getattr(self, f), getattr(other, f)) for f in type(self).model_fields)


class MessageBase(WireModel):
    """Base of the top-level messages: carries the protocol version ``v`` and declares its
    key: ``key`` is the key kind of :mod:`protocol.keys` (for ``ctl`` keys the topic is the
    message's ``kind``), ``key_robot`` the field that must equal the key's robot and
    ``key_sender`` the field that must equal the key's sender (None: the key has none)."""

    key: ClassVar[str]
    key_robot: ClassVar[str | None] = None
    key_sender: ClassVar[str | None] = None

    v: _Int = PROTOCOL_VERSION

    @field_validator("v")
    @classmethod
    def _check_version(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise ValueError(
                f"unsupported protocol version {v} (this build speaks {PROTOCOL_VERSION})"
            )
        return v


class JoinRequest(MessageBase):
    """Agent to coordinator (query on ``ctl/join``): let me in.

    ``want_id`` is a restarted robot's old id and ``resume_step`` the last step whose
    sensing its journal holds (the coordinator resends the steps after it); ``planar``
    asks for an SE(2) run. ``hostname`` is the container id under docker.
    """

    key = "join"
    kind: Literal["join_request"] = "join_request"
    hostname: Str
    pid: NonNeg
    want_id: NonNeg | None = None
    planar: Bool = False
    resume_step: NonNeg | None = None


class Prior(WireModel):
    """What a robot knows when it starts: its noisy start pose and the factory calibration of
    its sensor and marker, each with the standard deviations of its tangent. Poses are
    (4, 4) with (6,) sigmas and points (3,) with (3,) sigmas, or all planar: (3, 3), (3,),
    (2,), (2,)."""

    start_pose: Pose
    start_sigma: PoseSigma
    sensor_calib: Pose
    sensor_sigma: PoseSigma
    marker_calib: Marker
    marker_sigma: PointSigma

    @property
    def planar(self) -> bool:
        """True for an SE(2) robot."""
        return self.start_pose.shape == (3, 3)

    @model_validator(mode="after")
    def _check(self) -> Prior:
        dims = {
            "start_pose": (self.start_pose, (3, 3)),
            "start_sigma": (self.start_sigma, (3,)),
            "sensor_calib": (self.sensor_calib, (3, 3)),
            "sensor_sigma": (self.sensor_sigma, (3,)),
            "marker_calib": (self.marker_calib, (2,)),
            "marker_sigma": (self.marker_sigma, (2,)),
        }
        planar = {name: arr.shape == shape for name, (arr, shape) in dims.items()}
        if len(set(planar.values())) != 1:
            shapes = {name: arr.shape for name, (arr, _) in dims.items()}
            raise ValueError(f"mixes planar and 3-D shapes: {shapes}")
        return self


class JoinReply(MessageBase):
    """Coordinator to agent (reply on ``ctl/join``): the robot's id, its prior knowledge and
    the run's settings (a plain dict: ``gbp``, ``control``, ``robot``)."""

    key = "join"
    kind: Literal["join_reply"] = "join_reply"
    run: RunName
    robot_id: NonNeg
    n_robots: Annotated[NonNeg, Field(ge=1)]
    seed: Seed
    prior: Prior
    settings: PlainDict = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self) -> JoinReply:
        if self.robot_id >= self.n_robots:
            raise ValueError(f"robot_id {self.robot_id} is not below n_robots {self.n_robots}")
        return self


class Step(MessageBase):
    """Coordinator to everyone (``ctl/step``): the world moved to step ``step``."""

    key = "ctl"
    kind: Literal["step"] = "step"
    step: NonNeg


def _unique(ids: list[int], what: str) -> None:
    if len(set(ids)) != len(ids):
        raise ValueError(f"{what} has duplicate ids: {ids}")


class Reach(WireModel):
    """Robot ``robot`` can send to ``peers`` this step; ``loss`` (one per peer, with a
    path-loss model or faults on single links) the probability that the channel loses a
    batch on that link, one direction, on top of the other losses."""

    robot: NonNeg
    peers: list[NonNeg] = Field(default_factory=list)
    loss: list[Annotated[Float, Field(ge=0.0, le=1.0)]] | None = None

    @model_validator(mode="after")
    def _check(self) -> Reach:
        if self.loss is not None and len(self.loss) != len(self.peers):
            raise ValueError(f"loss has {len(self.loss)} entries for {len(self.peers)} peers")
        return self


class Iterate(MessageBase):
    """Coordinator to everyone (``ctl/iterate``): run GBP iterations ``iteration`` to
    ``through`` (None: ``iteration`` alone) of ``step``, one after the other.

    ``robots`` names every robot that takes part (a robot the coordinator left out, e.g.
    one that is paused or still catching up, sits them out). In lockstep robot
    ``robots[i]`` starts iteration ``iteration + j`` only once it holds the batches of the
    iteration before from every robot in ``senders[sender_start[r]:sender_start[r + 1]]``,
    ``r = i * n + j`` with ``n = through - iteration + 1`` (the senders whose batches the
    channel delivered), or a timeout turns a missing one into a logged loss; no message of
    the coordinator comes between the iterations. The lists are stored flat (compressed
    rows, robot-major) so that a swarm-wide broadcast decodes in O(1) Python work. Build
    one with :meth:`of` (one iteration) or :meth:`plan` (several).
    """

    key = "ctl"
    kind: Literal["iterate"] = "iterate"
    step: NonNeg
    iteration: NonNeg
    through: NonNeg | None = None
    robots: Int64Vec = Field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sender_start: Int64Vec = Field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    senders: Int64Vec = Field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @classmethod
    def of(cls, step: int, iteration: int, expect: dict[int, list[int]]) -> Iterate:
        """From ``{robot: senders it waits for}``."""
        return cls.plan(step, iteration, [expect])

    @classmethod
    def plan(cls, step: int, first: int, expects: list[dict[int, list[int]]]) -> Iterate:
        """Iterations ``first`` to ``first + len(expects) - 1`` of ``step``: per iteration
        ``{robot: senders it waits for}``, every one naming the same robots."""
        if not expects:
            raise ValueError("expects: at least one iteration")
        robots = list(expects[0])
        for j, e in enumerate(expects):
            if list(e) != robots:
                raise ValueError(f"expects[{j}] names robots {list(e)}, expected {robots}")
        rows = [e[r] for r in robots for e in expects]
        flat = [x for row in rows for x in row]
        starts = np.cumsum([0] + [len(row) for row in rows])
        return cls(
            step=step,
            iteration=first,
            through=first + len(expects) - 1 if len(expects) > 1 else None,
            robots=np.array(robots, dtype=np.int64),
            sender_start=starts.astype(np.int64),
            senders=np.array(flat, dtype=np.int64),
        )

    @property
    def last(self) -> int:
        """The last iteration this message asks for."""
        return self.iteration if self.through is None else self.through

    @property
    def iterations(self) -> int:
        return self.last - self.iteration + 1

    @model_validator(mode="after")
    def _check(self) -> Iterate:
        if self.through is not None and self.through < self.iteration:
            raise ValueError(f"through is {self.through}, before iteration {self.iteration}")
        m, n, k = len(self.robots), self.iterations, len(self.senders)
        start = self.sender_start
        if start.shape != (m * n + 1,):
            raise ValueError(f"sender_start has shape {start.shape}, expected ({m * n + 1},)")
        if start[0] != 0 or start[-1] != k or (np.diff(start) < 0).any():
            raise ValueError(f"sender_start must rise from 0 to {k}, got {describe(start)}")
        for name, ids in (("robots", self.robots), ("senders", self.senders)):
            if len(ids) and ids.min() < 0:
                raise ValueError(f"{name} has a negative id: {describe(ids)}")
        if len(np.unique(self.robots)) != m:
            raise ValueError(f"robots has duplicate ids: {self.robots.tolist()}")
        if k:
            row = np.repeat(np.arange(m * n), np.diff(start))
            order = np.lexsort((self.senders, row))
            r, snd = row[order], self.senders[order]
            dup = np.flatnonzero((r[1:] == r[:-1]) & (snd[1:] == snd[:-1]))
            if len(dup):
                who = int(self.robots[r[dup[0]] // n])
                at = self.iteration + int(r[dup[0]] % n)
                raise ValueError(
                    f"senders of robot {who} has a duplicate id {int(snd[dup[0]])} (iteration {at})"
                )
        return self

    def expected(self, robot: int, iteration: int | None = None) -> list[int]:
        """The senders robot ``robot`` must wait for before ``iteration`` (None: the
        first this message asks for)."""
        j = 0 if iteration is None else iteration - self.iteration
        if not 0 <= j < self.iterations:
            raise ValueError(
                f"iteration {iteration}: this Iterate asks for {self.iteration} to {self.last}"
            )
        i = np.flatnonzero(self.robots == robot)
        if len(i) == 0:
            return []
        r = int(i[0]) * self.iterations + j
        return self.senders[self.sender_start[r] : self.sender_start[r + 1]].tolist()

    def includes(self, robot: int) -> bool:
        """Whether robot ``robot`` takes part in these iterations."""
        return bool((self.robots == robot).any())

    def expect(self, iteration: int | None = None) -> dict[int, list[int]]:
        """``{robot: senders}`` of one iteration (None: the first), the inverse of
        :meth:`of`."""
        return {int(r): self.expected(int(r), iteration) for r in self.robots}

    def sliced(self, first: int) -> Iterate:
        """The same iterations from ``first`` on (asking again for the ones still open)."""
        its = range(first, self.last + 1)
        return Iterate.plan(self.step, first, [self.expect(k) for k in its])


class Stop(MessageBase):
    """Coordinator to everyone (``ctl/stop``): the run is over."""

    key = "ctl"
    kind: Literal["stop"] = "stop"
    reason: Str


class Odometry(WireModel):
    """Relative motion ``T`` from the previous step's base pose, with tangent sigmas."""

    T: Pose
    sigma: PoseSigma

    @model_validator(mode="after")
    def _check(self) -> Odometry:
        if (self.T.shape == (3, 3)) != (self.sigma.shape == (3,)):
            raise ValueError(f"T {self.T.shape} and sigma {self.sigma.shape} disagree on planarity")
        return self


#: A measurement model's name (``agent.measurements``): lower case words joined by "-".
ModelName = Annotated[str, Strict(), Field(pattern=r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")]
#: A measurement and its standard deviations: 1 to 6 values.
Measurement = Annotated[np.ndarray, ArraySpec("Measurement", ((None,),))]
MeasurementSigma = Annotated[np.ndarray, ArraySpec("MeasurementSigma", ((None,),), positive=True)]


class _Measured(WireModel):
    """A measurement ``z`` (1 to 6 values) with its standard deviations ``sigma``."""

    @model_validator(mode="after")
    def _check_measurement(self) -> _Measured:
        z, sigma = self.z, self.sigma  # type: ignore[attr-defined]
        if not 1 <= len(z) <= 6:
            raise ValueError(f"z has {len(z)} values (1 to 6)")
        if z.shape != sigma.shape:
            raise ValueError(f"z {z.shape} and sigma {sigma.shape} differ in shape")
        return self


class Observation(_Measured):
    """Measurement ``z`` of robot ``target``'s marker by this robot's sensor, with the
    measurement model ``model`` (``range-bearing``: (r, azimuth, elevation), or planar
    (r, bearing); ``range-only``: (r,)); ``sigma`` has the shape of ``z``."""

    target: NonNeg
    z: Measurement
    sigma: MeasurementSigma
    model: ModelName = "range-bearing"


class LandmarkObservation(_Measured):
    """Planar measurement ``z`` of landmark ``landmark``, whose world position ``xy`` the
    robot takes as known (real data: the landmarks' surveyed positions), with the model
    ``model`` (as :class:`Observation`)."""

    landmark: NonNeg
    xy: Vec2
    z: Measurement
    sigma: MeasurementSigma
    model: ModelName = "range-bearing"


class Sense(MessageBase):
    """Coordinator to one robot (``robot/<id>/sense``): its measurements at ``step``.

    ``odometry`` is None at step 0; ``observed_by`` lists the robots that observed this one
    (so it knows whose range-bearing factors will ask for its marker); ``landmarks``
    (planar runs only) its observations of known landmarks, at most one per landmark.
    """

    key = "sense"
    key_robot = "robot"
    kind: Literal["sense"] = "sense"
    robot: NonNeg
    step: NonNeg
    odometry: Odometry | None = None
    observations: list[Observation] = Field(default_factory=list)
    observed_by: list[NonNeg] = Field(default_factory=list)
    landmarks: list[LandmarkObservation] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> Sense:
        _unique(self.observed_by, "observed_by")
        _unique([o.landmark for o in self.landmarks], "landmarks")
        targets = [o.target for o in self.observations]
        if self.robot in targets or self.robot in self.observed_by:
            raise ValueError(f"robot {self.robot} cannot observe itself")
        if self.landmarks and self.odometry is not None and self.odometry.T.shape != (3, 3):
            raise ValueError("landmarks: planar runs only, but the odometry is 3-D")
        return self


#: Direction codes of a GBP message (``GbpBlock.direction``).
F2V, V2F = 0, 1
DIRECTION_NAMES = {F2V: "f2v", V2F: "v2f"}


def _asymmetric_row(lam: np.ndarray) -> tuple[int, float] | None:
    """The first row ``i`` of a (n, d, d) stack whose ``max |lam_i - lam_i^T|`` exceeds
    ``LAM_SYM_RTOL`` times its largest entry, with that asymmetry; None if every one passes
    (exactly symmetric stacks, the usual case, take one comparison)."""
    lt = np.swapaxes(lam, -1, -2)
    if np.array_equal(lam, lt):
        return None
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is inf: not symmetric
        asym = np.abs(lam - lt).max(axis=(1, 2))
        scale = np.abs(lam).max(axis=(1, 2))
    bad = np.flatnonzero(~(asym <= LAM_SYM_RTOL * scale))
    return (int(bad[0]), float(asym[bad[0]])) if len(bad) else None


class GbpBlock(WireModel):
    """``n >= 1`` GBP messages on edges of one variable space, as stacked arrays (row ``i``
    is one message): on edge ``edge[i]`` (an int64 key the two robots agree on), in direction
    ``direction[i]`` (0: factor to variable, 1: variable to factor), in information form
    ``(eta[i], lam[i])`` in the tangent space at ``point[i]``.

    ``point`` is (n, d) for a Euclidean variable or (n, k, k) for a matrix Lie group of
    dimension d = k (k - 1) / 2 (SE(3): k = 4, d = 6; SE(2): k = 3, d = 3); ``eta`` is (n, d),
    ``lam`` is (n, d, d), each matrix symmetric to ``LAM_SYM_RTOL`` relative to its largest
    entry.
    """

    edge: Int64Vec
    direction: Int64Vec
    point: PointStack
    eta: VecStack
    lam: MatStack

    @model_validator(mode="after")
    def _check(self) -> GbpBlock:
        n, d = self.eta.shape
        if n == 0 or d == 0:
            raise ValueError(f"eta {self.eta.shape} is empty")
        for name in ("edge", "direction"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} {getattr(self, name).shape} does not match eta {(n, d)}")
        if self.lam.shape != (n, d, d):
            raise ValueError(f"lam {self.lam.shape} does not match eta {(n, d)}")
        p = self.point.shape
        if p[0] != n:
            raise ValueError(f"point {p} does not match eta {(n, d)}")
        if len(p) == 3 and p[1] != p[2]:
            raise ValueError(f"point {p}: a group element must be square")
        point_dim = p[1] if len(p) == 2 else p[1] * (p[1] - 1) // 2
        if point_dim != d:
            raise ValueError(f"point {p} has tangent dimension {point_dim}, eta has {d}")
        bad_dir = np.flatnonzero((self.direction != F2V) & (self.direction != V2F))
        if len(bad_dir):
            i = int(bad_dir[0])
            raise ValueError(f"direction[{i}] is {int(self.direction[i])}, not 0 (f2v) or 1 (v2f)")
        asym = _asymmetric_row(self.lam)
        if asym is not None:
            raise ValueError(f"lam[{asym[0]}] is not symmetric (max |lam - lam.T| = {asym[1]:.3g})")
        return self

    @property
    def n(self) -> int:
        return int(self.edge.shape[0])


class GbpBatch(MessageBase):
    """Robot ``sender`` to robot ``receiver`` (``robot/<receiver>/gbp/<sender>``): all its
    GBP messages of one iteration in blocks of one variable space each, possibly none (an
    empty batch still says "done"). At most one message per (edge, direction) in the batch."""

    key = "gbp"
    key_robot = "receiver"
    key_sender = "sender"
    kind: Literal["gbp"] = "gbp"
    sender: NonNeg
    receiver: NonNeg
    step: NonNeg
    iteration: NonNeg
    blocks: list[GbpBlock] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> GbpBatch:
        if self.sender == self.receiver:
            raise ValueError(f"sender and receiver are both {self.sender}")
        if not self.blocks:
            return self
        seen: set[tuple[int, int]] = set()
        for b in self.blocks:
            for pair in zip(b.edge.tolist(), b.direction.tolist(), strict=True):
                if pair in seen:
                    raise ValueError(
                        f"duplicate (edge, direction) {(pair[0], DIRECTION_NAMES[pair[1]])}"
                    )
                seen.add(pair)
        return self

    @property
    def n_messages(self) -> int:
        return sum(b.n for b in self.blocks)


class IterationStats(WireModel):
    """A robot's counters for one iteration. ``energy`` and ``max_lambda`` may be inf or
    nan (a diverging solver must still be able to say so)."""

    energy: Float
    max_lambda: Float
    n_factors: NonNeg
    n_vars: NonNeg
    sent_msgs: NonNeg
    sent_bytes: NonNeg
    recv_msgs: NonNeg
    dropped_msgs: NonNeg
    sent_payload_bytes: NonNeg = 0  # float64 bytes of the Gaussians themselves


#: Shapes of the well-known estimate names; other names may carry any finite array.
KNOWN_ESTIMATES: dict[str, ArraySpec] = {
    "T_WB": ArraySpec("T_WB", ((None, 4, 4), (None, 3, 3)), pose=True),
    "T_BS": ArraySpec("T_BS", ((4, 4), (3, 3)), pose=True),
    "t_BM": ArraySpec("t_BM", ((3,), (2,))),
    # the belief's information of the current pose T_WB[t] in its tangent space
    "T_WB_info": ArraySpec("T_WB_info", ((6, 6), (3, 3))),
}


class StateReport(MessageBase):
    """Robot to coordinator (``robot/<id>/state``): iteration report, with estimates when
    asked for (``T_WB`` (T+1, 4, 4), ``T_BS`` (4, 4), ``t_BM`` (3,), or planar; and
    ``T_WB_info`` (6, 6), the belief's information of the current pose)."""

    key = "state"
    key_robot = "robot"
    key_sender = "robot"
    kind: Literal["state"] = "state"
    robot: NonNeg
    step: NonNeg
    iteration: NonNeg
    stats: IterationStats
    estimates: dict[Annotated[str, Strict(), Field(min_length=1)], AnyArray] | None = None

    @model_validator(mode="after")
    def _check(self) -> StateReport:
        for name, arr in (self.estimates or {}).items():
            spec = KNOWN_ESTIMATES.get(name)
            if spec is not None:
                try:
                    spec.check(arr)
                except Exception as exc:  # PydanticCustomError: re-raise with the field name
                    raise ValueError(f"estimates.{name}: {exc}") from None
        return self


class Impairment(WireModel):
    """A fault on robot ``robot``'s radio for this step: every batch it sends or receives is
    lost with probability ``loss`` (on top of the channel's ``loss``), and delayed by
    ``delay_ms`` plus a uniform jitter in ``[-jitter_ms, jitter_ms]`` (clipped at zero)."""

    robot: NonNeg
    loss: Annotated[Float, Field(ge=0.0, le=1.0)] = 0.0
    delay_ms: Annotated[Float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    jitter_ms: Annotated[Float, Field(ge=0.0, allow_inf_nan=False)] = 0.0


class Burst(WireModel):
    """Bursty loss (Gilbert-Elliott) on the links from ``senders`` to ``receivers`` this
    step: each link is in a good or a bad state, and loses a batch with probability
    ``loss_good`` or ``loss_bad`` on top of its other losses. A link starts a step in the
    bad state with probability ``bad_share`` (the chain's stationary share) and after each
    iteration goes from good to bad with probability ``to_bad``, from bad to good with
    ``to_good`` (a mean burst of ``1 / to_good`` iterations)."""

    senders: list[NonNeg]
    receivers: list[NonNeg]
    loss_good: Annotated[Float, Field(ge=0.0, le=1.0)] = 0.0
    loss_bad: Annotated[Float, Field(ge=0.0, le=1.0)] = 1.0
    to_bad: Annotated[Float, Field(ge=0.0, le=1.0)]
    to_good: Annotated[Float, Field(gt=0.0, le=1.0)]
    bad_share: Annotated[Float, Field(ge=0.0, le=1.0)]


class LinkState(MessageBase):
    """Coordinator to everyone (``ctl/links``): the channel model from ``step`` on.

    ``comm_range`` in metres (None: unlimited), ``loss`` the drop probability, ``partitions``
    disjoint groups of robots that can talk only within their group (empty: one network),
    ``seed`` of the deterministic drop decisions. ``up`` maps each sender to the robots it
    can reach this step (range gating and partitions, as decided by the coordinator from
    the true positions); None means every link is up. ``impair``: per-robot faults (loss,
    delay, jitter) of this step; a batch from ``s`` to ``r`` is lost with probability
    ``1 - (1 - loss)(1 - loss_s)(1 - loss_r)`` and delayed by the sum of both robots'
    delays.
    """

    key = "ctl"
    kind: Literal["links"] = "links"
    step: NonNeg
    up: list[Reach] | None = None
    comm_range: Annotated[Float, Field(ge=0, allow_inf_nan=False)] | None = None
    loss: Annotated[Float, Field(ge=0.0, le=1.0)] = 0.0
    partitions: list[list[NonNeg]] = Field(default_factory=list)
    seed: Seed = 0
    impair: list[Impairment] = Field(default_factory=list)
    bursts: list[Burst] = Field(default_factory=list)

    def reachable(self, robot: int) -> set[int] | None:
        """Peers ``robot`` can reach, or None when every link is up."""
        if self.up is None:
            return None
        return next((set(r.peers) for r in self.up if r.robot == robot), set())

    def own_loss(self, robot: int) -> dict[int, float]:
        """The own loss of each of ``robot``'s links (empty without one: :class:`Reach`)."""
        for r in self.up or ():
            if r.robot == robot and r.loss is not None:
                return dict(zip(r.peers, r.loss, strict=True))
        return {}

    @model_validator(mode="after")
    def _check(self) -> LinkState:
        flat = [r for group in self.partitions for r in group]
        if any(not group for group in self.partitions):
            raise ValueError("partitions has an empty group")
        _unique(flat, "partitions")
        _unique([i.robot for i in self.impair], "impair")
        return self


class Bye(MessageBase):
    """Robot to coordinator (``robot/<id>/state``): leaving the run."""

    key = "state"
    key_robot = "robot"
    key_sender = "robot"
    kind: Literal["bye"] = "bye"
    robot: NonNeg
    reason: Str


class FaultRequest(MessageBase):
    """Anyone to coordinator (query on ``ctl/fault``): inject one fault into the running
    swarm. ``spec`` is one entry of a fault schedule (see :mod:`coordinator.runtime.faults`), e.g.
    ``{"kill": 3}`` or ``{"loss": 50, "for": 5, "robots": [1, 2]}``; without ``at`` it is
    applied at the next step."""

    key = "fault"
    kind: Literal["fault_request"] = "fault_request"
    spec: PlainDict
    requester: Str = ""


class FaultReply(MessageBase):
    """Coordinator's answer to a :class:`FaultRequest`: ``ok`` and the step it will be
    applied at, or the reason it was refused (naming the field and value)."""

    key = "fault"
    kind: Literal["fault_reply"] = "fault_reply"
    ok: Bool
    step: NonNeg | None = None
    message: Str = ""


#: ``kind`` -> message class: every subclass of :class:`MessageBase` above.
MESSAGE_TYPES: dict[str, type[MessageBase]] = {
    cls.model_fields["kind"].default: cls for cls in MessageBase.__subclasses__()
}

#: Any message, discriminated by ``kind``.
Message = Annotated[Union[tuple(MESSAGE_TYPES.values())], Field(discriminator="kind")]  # noqa: UP007

#: Validates a dict (e.g. a JSON log line) into whichever message its ``kind`` names.
message_adapter: TypeAdapter[Message] = TypeAdapter(Message)
