"""The one error of the fault plane."""

from __future__ import annotations


class FaultError(ValueError):
    """A bad fault schedule or fault; the message names the entry, field and value."""
