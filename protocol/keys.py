"""Zenoh key expressions of a swarm run: the only place that builds or parses them.

Keys (``<run>`` matches ``[A-Za-z0-9_-]+``; robot ids are non-negative decimal integers
written without leading zeros)::

    swarm/<run>/ctl/join               queryable: an agent's JoinRequest, the JoinReply (the
                                       coordinator assigns the id; trusted benches only)
    swarm/<run>/ctl/join/<id>          queryable: the same for the holder of robot <id>'s
                                       credentials (the router's access control vouches)
    swarm/<run>/ctl/fault              queryable: a FaultRequest, the FaultReply
    swarm/<run>/ctl/<kind>             coordinator to everyone; kind in CTL_KINDS
    swarm/<run>/robot/<id>/sense       coordinator to robot <id>: Sense
    swarm/<run>/robot/<id>/gbp/<from>  robot <from> to robot <id>: GbpBatch
    swarm/<run>/robot/<id>/state       robot <id> to coordinator: StateReport, Bye
    swarm/<run>/alive/<id>             liveliness token of robot <id>

Builders validate their arguments and raise :class:`~protocol.errors.KeyExprError` (a
``ValueError`` and a ``KeyError``) on a bad run name, robot id or control kind. :func:`parse`
turns a concrete key back into a :class:`ParsedKey` and raises the same error, naming the
key, for anything that is not exactly one of the keys above.
"""

from __future__ import annotations

import operator
import re
from dataclasses import dataclass
from typing import Literal

from protocol.errors import KeyExprError

__all__ = [
    "CTL_KINDS",
    "KeyKind",
    "ParsedKey",
    "ROOT",
    "alive_key",
    "alive_wildcard",
    "build",
    "ctl_key",
    "ctl_wildcard",
    "fault_key",
    "gbp_inbox",
    "gbp_outbox",
    "gbp_key",
    "join_key",
    "join_wildcard",
    "parse",
    "run_wildcard",
    "sense_key",
    "sense_wildcard",
    "state_key",
    "state_wildcard",
    "validate_robot_id",
    "validate_run",
]

ROOT = "swarm"
#: Control topics published by the coordinator on ``swarm/<run>/ctl/<kind>``; each name is
#: also the ``kind`` of the message carried there (``links`` carries ``LinkState``).
CTL_KINDS: tuple[str, ...] = ("step", "iterate", "stop", "links")
#: What a key is for; ``ctl`` keys also carry their control topic in ``ParsedKey.topic``.
KeyKind = Literal["join", "fault", "ctl", "sense", "gbp", "state", "alive"]

_RUN_RE = re.compile(r"[A-Za-z0-9_-]+")
_ID_RE = re.compile(r"0|[1-9][0-9]*")
_MAX_ID = 2**63 - 1


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A parsed key expression.

    ``robot`` is the robot the key belongs to (the receiver for ``sense`` and ``gbp``, the
    reporter for ``state``, the token owner for ``alive``, the joiner for a robot's own
    ``join`` key); ``sender`` is set for ``gbp``
    keys only; ``topic`` is the control kind for ``ctl`` keys only.
    """

    kind: KeyKind
    run: str
    robot: int | None = None
    sender: int | None = None
    topic: str | None = None


def validate_run(run: str) -> str:
    """Return ``run`` if it is a valid run name (``[A-Za-z0-9_-]+``), else raise."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise KeyExprError(f"run: invalid run name {run!r} (expected [A-Za-z0-9_-]+)")
    return run


def validate_robot_id(rid: int, what: str = "robot id") -> int:
    """Return ``rid`` as an ``int`` if it is a non-negative int64 (not a bool), else raise."""
    if isinstance(rid, bool):
        raise KeyExprError(f"{what}: expected a non-negative integer, got {rid!r}")
    try:
        value = operator.index(rid)
    except TypeError:
        raise KeyExprError(f"{what}: expected a non-negative integer, got {rid!r}") from None
    if not 0 <= value <= _MAX_ID:
        raise KeyExprError(f"{what}: expected a non-negative int64, got {value!r}")
    return value


def _prefix(run: str) -> str:
    return f"{ROOT}/{validate_run(run)}"


def run_wildcard(run: str) -> str:
    """``swarm/<run>/**``: everything of one run (for monitors and recorders)."""
    return f"{_prefix(run)}/**"


def join_key(run: str, rid: int | None = None) -> str:
    """``swarm/<run>/ctl/join``: the coordinator's queryable for joining the run, where it
    assigns the id; ``swarm/<run>/ctl/join/<rid>`` for robot ``rid``, whose credentials
    alone may query it (:mod:`protocol.access`)."""
    if rid is None:
        return f"{_prefix(run)}/ctl/join"
    return f"{_prefix(run)}/ctl/join/{validate_robot_id(rid)}"


def join_wildcard(run: str) -> str:
    """``swarm/<run>/ctl/join/*``: every robot's own join key (the coordinator's queryable)."""
    return f"{_prefix(run)}/ctl/join/*"


def fault_key(run: str) -> str:
    """``swarm/<run>/ctl/fault``: the coordinator's queryable for faults injected by hand."""
    return f"{_prefix(run)}/ctl/fault"


def ctl_key(run: str, kind: str) -> str:
    """``swarm/<run>/ctl/<kind>`` for ``kind`` in :data:`CTL_KINDS`."""
    if kind not in CTL_KINDS:
        raise KeyExprError(f"ctl kind: unknown control kind {kind!r} (expected one of {CTL_KINDS})")
    return f"{_prefix(run)}/ctl/{kind}"


def ctl_wildcard(run: str) -> str:
    """``swarm/<run>/ctl/**``: what every agent subscribes to (queries to ``join`` are not
    delivered to subscribers)."""
    return f"{_prefix(run)}/ctl/**"


def sense_key(run: str, rid: int) -> str:
    """``swarm/<run>/robot/<rid>/sense``: the coordinator's measurements for one robot."""
    return f"{_prefix(run)}/robot/{validate_robot_id(rid)}/sense"


def gbp_key(run: str, to: int, frm: int) -> str:
    """``swarm/<run>/robot/<to>/gbp/<frm>``: one GBP batch from robot ``frm`` to ``to``."""
    to_id = validate_robot_id(to, "receiver")
    frm_id = validate_robot_id(frm, "sender")
    return f"{_prefix(run)}/robot/{to_id}/gbp/{frm_id}"


def gbp_inbox(run: str, rid: int) -> str:
    """``swarm/<run>/robot/<rid>/gbp/*``: every GBP batch addressed to robot ``rid``."""
    return f"{_prefix(run)}/robot/{validate_robot_id(rid)}/gbp/*"


def gbp_outbox(run: str, frm: int) -> str:
    """``swarm/<run>/robot/*/gbp/<frm>``: every GBP batch robot ``frm`` sends."""
    return f"{_prefix(run)}/robot/*/gbp/{validate_robot_id(frm, 'sender')}"


def sense_wildcard(run: str) -> str:
    """``swarm/<run>/robot/*/sense``: every robot's sensing (what the coordinator puts)."""
    return f"{_prefix(run)}/robot/*/sense"


def state_key(run: str, rid: int) -> str:
    """``swarm/<run>/robot/<rid>/state``: robot ``rid``'s reports to the coordinator."""
    return f"{_prefix(run)}/robot/{validate_robot_id(rid)}/state"


def state_wildcard(run: str) -> str:
    """``swarm/<run>/robot/*/state``: every robot's reports (the coordinator subscribes)."""
    return f"{_prefix(run)}/robot/*/state"


def alive_key(run: str, rid: int) -> str:
    """``swarm/<run>/alive/<rid>``: robot ``rid``'s liveliness token."""
    return f"{_prefix(run)}/alive/{validate_robot_id(rid)}"


def alive_wildcard(run: str) -> str:
    """``swarm/<run>/alive/*``: every robot's liveliness token."""
    return f"{_prefix(run)}/alive/*"


def build(
    kind: KeyKind,
    run: str,
    robot: int | None = None,
    sender: int | None = None,
    topic: str | None = None,
) -> str:
    """The concrete key of ``kind`` (what :func:`parse` reads back)."""
    if kind == "join":
        return join_key(run, robot)
    if kind == "fault":
        return fault_key(run)
    if kind == "ctl":
        return ctl_key(run, topic or "")
    if kind == "sense":
        return sense_key(run, robot)  # type: ignore[arg-type]
    if kind == "gbp":
        return gbp_key(run, robot, sender)  # type: ignore[arg-type]
    if kind == "state":
        return state_key(run, robot)  # type: ignore[arg-type]
    if kind == "alive":
        return alive_key(run, robot)  # type: ignore[arg-type]
    raise KeyExprError(f"kind: unknown key kind {kind!r}")


def _parse_id(chunk: str, key: str, what: str) -> int:
    if _ID_RE.fullmatch(chunk) is None or int(chunk) > _MAX_ID:
        raise KeyExprError(f"key {key!r}: {what} {chunk!r} is not a non-negative integer")
    return int(chunk)


def parse(key: str) -> ParsedKey:
    """Parse a concrete (wildcard-free) key expression of ours.

    Raises :class:`~protocol.errors.KeyExprError` naming the key if it is not exactly one of
    the keys listed in this module's docstring.
    """
    if not isinstance(key, str):
        raise KeyExprError(f"key: expected a str, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise KeyExprError(f"key {key!r}: not a swarm key (expected {ROOT}/<run>/...)")
    run = parts[1]
    if _RUN_RE.fullmatch(run) is None:
        raise KeyExprError(f"key {key!r}: invalid run name {run!r} (expected [A-Za-z0-9_-]+)")
    section, rest = parts[2], parts[3:]
    if section == "ctl" and len(rest) == 2 and rest[0] == "join":
        return ParsedKey("join", run, robot=_parse_id(rest[1], key, "robot id"))
    if section == "ctl" and len(rest) == 1:
        if rest[0] == "join":
            return ParsedKey("join", run)
        if rest[0] == "fault":
            return ParsedKey("fault", run)
        if rest[0] in CTL_KINDS:
            return ParsedKey("ctl", run, topic=rest[0])
        raise KeyExprError(f"key {key!r}: unknown control kind {rest[0]!r}")
    if section == "alive" and len(rest) == 1:
        return ParsedKey("alive", run, robot=_parse_id(rest[0], key, "robot id"))
    if section == "robot" and len(rest) >= 2:
        rid = _parse_id(rest[0], key, "robot id")
        if rest[1:] == ["sense"]:
            return ParsedKey("sense", run, robot=rid)
        if rest[1:] == ["state"]:
            return ParsedKey("state", run, robot=rid)
        if rest[1] == "gbp" and len(rest) == 3:
            return ParsedKey("gbp", run, robot=rid, sender=_parse_id(rest[2], key, "sender id"))
    raise KeyExprError(f"key {key!r}: not one of the swarm key expressions")
