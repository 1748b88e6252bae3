"""The wire contract of gbp-swarm: key expressions, message schemas, msgpack codec.

This package imports nothing else of ours (``agent`` and ``coordinator`` depend on it, never
the reverse). Typical receiver::

    msg = decode(bytes(sample.payload))       # ProtocolError on anything malformed
    check_key(msg, parse(str(sample.key_expr)))

Typical sender: ``session.put(key_for(run, msg), encode(msg))``.
"""

from protocol.codec import EXT_NDARRAY, MAX_MESSAGE_BYTES, decode, encode, encode_gbp_batch
from protocol.errors import KeyExprError, ProtocolError
from protocol.keys import (
    CTL_KINDS,
    ParsedKey,
    alive_key,
    alive_wildcard,
    ctl_key,
    ctl_wildcard,
    fault_key,
    gbp_inbox,
    gbp_key,
    join_key,
    join_wildcard,
    parse,
    run_wildcard,
    sense_key,
    state_key,
    state_wildcard,
)
from protocol.messages import (
    MESSAGE_TYPES,
    Burst,
    Bye,
    FaultReply,
    FaultRequest,
    GbpBatch,
    GbpBlock,
    Impairment,
    Iterate,
    IterationStats,
    JoinReply,
    JoinRequest,
    LandmarkObservation,
    LinkState,
    Message,
    Observation,
    Odometry,
    Prior,
    Reach,
    Sense,
    StateReport,
    Step,
    Stop,
    message_adapter,
)
from protocol.routing import check_key, check_sender, key_for
from protocol.version import PROTOCOL_VERSION

__all__ = [
    "CTL_KINDS",
    "EXT_NDARRAY",
    "MAX_MESSAGE_BYTES",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "Bye",
    "FaultReply",
    "FaultRequest",
    "Burst",
    "Impairment",
    "Reach",
    "GbpBatch",
    "GbpBlock",
    "IterationStats",
    "Iterate",
    "JoinReply",
    "JoinRequest",
    "KeyExprError",
    "LandmarkObservation",
    "LinkState",
    "Message",
    "Observation",
    "Odometry",
    "Prior",
    "ParsedKey",
    "ProtocolError",
    "Sense",
    "StateReport",
    "Step",
    "Stop",
    "alive_key",
    "alive_wildcard",
    "check_key",
    "check_sender",
    "ctl_key",
    "ctl_wildcard",
    "decode",
    "fault_key",
    "encode",
    "encode_gbp_batch",
    "gbp_inbox",
    "gbp_key",
    "join_key",
    "join_wildcard",
    "key_for",
    "message_adapter",
    "parse",
    "run_wildcard",
    "sense_key",
    "state_key",
    "state_wildcard",
]
