"""The one exception type of the wire contract.

Everything in :mod:`protocol` that rejects input from the network (a payload that does not
decode, a message that breaks its schema, a key expression that is not ours, a message on
the wrong key) raises :class:`ProtocolError`, so a receiver needs a single ``except`` to log
and drop a malformed message without ever stopping.
"""

from __future__ import annotations

__all__ = ["KeyExprError", "ProtocolError"]


class ProtocolError(ValueError):
    """A message, payload or key that violates the wire contract.

    ``reason`` is a one-line human-readable explanation that names the offending field and
    value, e.g. ``"gbp.blocks.0: lam[2] is not symmetric (max |lam - lam.T| = 0.5)"``.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason

    def __str__(self) -> str:
        return self.reason


class KeyExprError(ProtocolError, KeyError):
    """A key expression (or a run name / robot id for one) that is not one of ours.

    It is a :class:`ProtocolError`, hence a :class:`ValueError`, and also a :class:`KeyError`.
    """
