"""The protocol version (re-exported as ``protocol.PROTOCOL_VERSION``).

Every message carries it in its ``v`` field; a receiver rejects any other value. Bump it on
any change to a message's fields, their order (the wire format is positional), their
meaning, or to the codec.
"""

PROTOCOL_VERSION = 5
# 2: Sense.landmarks; 3: LinkState.impair, faults; 4: GbpBlock stacks;
# 5: JoinReply.prior, Observation.model and measurements of any length
