"""Which message goes on which key, and checks that a received one came on the right key.

Derived from the declarations of the messages themselves (``MessageBase.key``,
``key_robot``, ``key_sender``), not from lists here. A receiver does
``msg = decode(payload); check_key(msg, parse(key))`` and drops the sample on
:class:`~protocol.errors.ProtocolError`. The key names its robot and, for GBP batches, its
sender; a message whose fields claim another is caught here (the router's access control
decides who may publish on a key at all).
"""

from __future__ import annotations

from pydantic import BaseModel

from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import JoinReply, MessageBase

__all__ = ["check_key", "check_sender", "key_for"]


def _declared(msg: BaseModel) -> type[MessageBase]:
    if not isinstance(msg, MessageBase):
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    return type(msg)


def check_sender(msg: BaseModel, key_sender: int) -> None:
    """Raise ProtocolError if the field ``msg`` declares as its sender (a GbpBatch's
    ``sender``, a StateReport's or Bye's ``robot``) is not ``key_sender``; other messages
    pass."""
    field = _declared(msg).key_sender
    if field is not None and getattr(msg, field) != key_sender:
        raise ProtocolError(
            f"{msg.kind}.{field}: claims {getattr(msg, field)} but came on the key of {key_sender}"
        )


def check_key(msg: BaseModel, key: keys.ParsedKey | str) -> None:
    """Raise ProtocolError unless ``msg`` belongs on ``key`` (kind, topic and robot ids)."""
    pk = keys.parse(key) if isinstance(key, str) else key
    cls = _declared(msg)

    def fail(why: str) -> ProtocolError:
        return ProtocolError(f"{msg.kind}: {why} (key kind {pk.kind!r}, robot {pk.robot})")

    if pk.kind == "alive":
        raise fail("liveliness keys carry no messages")
    if cls.key != pk.kind:
        raise fail(f"travels on {cls.key} keys")
    if pk.kind == "ctl" and pk.topic != msg.kind:
        raise fail(f"ctl/{pk.topic} carries {pk.topic} messages only")
    if cls.key_robot is not None and getattr(msg, cls.key_robot) != pk.robot:
        raise fail(f"{cls.key_robot} {getattr(msg, cls.key_robot)} is not the key's robot")
    if cls.key_sender is not None and cls.key_sender != cls.key_robot:
        check_sender(msg, pk.sender if pk.sender is not None else -1)
    if isinstance(msg, JoinReply) and msg.run != pk.run:
        raise fail(f"run {msg.run!r} differs from the key's run {pk.run!r}")
    if pk.kind == "join" and pk.robot is not None:  # a robot's own join key
        rid = msg.robot_id if isinstance(msg, JoinReply) else getattr(msg, "want_id", None)
        if rid != pk.robot:
            field = "robot_id" if isinstance(msg, JoinReply) else "want_id"
            raise fail(f"{field} {rid} is not the key's robot")


def key_for(run: str, msg: BaseModel) -> str:
    """The key ``msg`` is published (or, for join and fault messages, queried) on."""
    cls = _declared(msg)
    return keys.build(
        cls.key,
        run,
        robot=getattr(msg, cls.key_robot) if cls.key_robot else None,
        sender=getattr(msg, cls.key_sender) if cls.key_sender else None,
        topic=msg.kind if cls.key == "ctl" else None,
    )
