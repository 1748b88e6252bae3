"""The error of the fault plane, and the parsers of a schedule's field values; each names
``where`` (the entry and field) in its :class:`FaultError`."""

from __future__ import annotations

import re
from typing import Any

LAYERS = ("kernel", "channel", "both")


class FaultError(ValueError):
    """A bad fault schedule or fault; the message names the entry, field and value."""


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def robot_ids(text: str) -> Any:
    """Robot ids from the command line: ``3``, ``1,2`` or ``all``."""
    return "all" if text == "all" else [int(x) for x in text.split(",") if x.strip()]


def robot_list(v: Any, where: str, n: int, allow_all: bool = True) -> tuple[int, ...]:
    """Robot ids (an id, a list, ``"1,2"``; ``all`` or nothing: every robot), sorted."""
    if allow_all and (v is None or v == "all"):
        return tuple(range(n))
    if is_int(v):
        v = [v]
    elif isinstance(v, str):
        try:
            v = [int(x) for x in v.replace(" ", "").split(",") if x]
        except ValueError:
            raise FaultError(f"{where}: {v!r} is not a robot id, a list of ids or 'all'") from None
    if not isinstance(v, list | tuple) or not v:
        raise FaultError(f"{where}: {v!r} is not a robot id, a list of ids or 'all'")
    out = []
    for r in v:
        if not is_int(r):
            raise FaultError(f"{where}: {r!r} is not a robot id")
        if not 0 <= r < n:
            raise FaultError(f"{where}: robot {r} does not exist (robots 0..{n - 1})")
        if r in out:
            raise FaultError(f"{where}: robot {r} is named twice")
        out.append(r)
    return tuple(sorted(out))


_MS = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|s)?\s*$")


def millis(v: Any, where: str) -> float:
    """A duration >= 0 in milliseconds: a number, ``"50ms"`` or ``"0.05s"``."""
    if isinstance(v, bool):
        raise FaultError(f"{where}: {v!r} is not a duration in milliseconds")
    if isinstance(v, int | float):
        ms = float(v)
    elif isinstance(v, str) and (m := _MS.match(v.strip())) is not None:
        ms = float(m.group(1)) * (1000.0 if m.group(2) == "s" else 1.0)
    elif isinstance(v, str) and v.strip().startswith("-"):
        raise FaultError(f"{where}: must be >= 0, got {v!r}")
    else:
        raise FaultError(f"{where}: {v!r} is not a duration in milliseconds (e.g. 50 or '50ms')")
    if not ms >= 0.0 or ms == float("inf"):
        raise FaultError(f"{where}: must be a finite duration >= 0, got {v!r}")
    return ms


_RATE = re.compile(r"^([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*(bit|kbit|mbit|gbit)(?:/s)?$", re.I)
_RATE_UNITS = {"bit": 1.0, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9}
#: What tc's token bucket can hold to (its rate is a 32-bit byte count per second).
MIN_RATE_BPS, MAX_RATE_BPS = 8e3, 3.2e10


def bitrate(v: Any, where: str) -> float:
    """A rate in bit/s: a number of bit/s, or ``"500kbit"``, ``"2mbit"``, ``"1gbit"``
    (decimal prefixes, as tc's), between 8 kbit/s and 32 Gbit/s."""
    if isinstance(v, bool):
        raise FaultError(f"{where}: {v!r} is not a rate in bit/s")
    if isinstance(v, int | float):
        bps = float(v)
    elif isinstance(v, str) and (m := _RATE.match(v.strip())) is not None:
        bps = float(m.group(1)) * _RATE_UNITS[m.group(2).lower()]
    else:
        raise FaultError(f"{where}: {v!r} is not a rate (e.g. 500000, '500kbit' or '2mbit')")
    if not MIN_RATE_BPS <= bps <= MAX_RATE_BPS:
        raise FaultError(
            f"{where}: must be between {MIN_RATE_BPS:g} and {MAX_RATE_BPS:g} bit/s, got {v!r}"
        )
    return bps


def seconds(v: Any, where: str) -> float:
    """A ``timeout:`` of ``where``'s entry: a number of seconds > 0."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
        raise FaultError(f"{where}.timeout: must be a number of seconds > 0, got {v!r}")
    return float(v)


def fraction(v: Any, where: str) -> float:
    """A loss: a fraction 0..1, the one unit of every loss (``--comm-loss``, schedules,
    ``swarm fault``); a percentage (``"25%"``, or a number above 1) is refused."""
    raw = v
    text = v.strip() if isinstance(v, str) else None
    try:
        if isinstance(v, bool):
            raise ValueError
        p = float(text[:-1] if text is not None and text.endswith("%") else v)
    except (TypeError, ValueError):
        raise FaultError(f"{where}: {raw!r} is not a fraction 0..1") from None
    if text is not None and text.endswith("%"):
        raise FaultError(
            f"{where}: {raw!r}: a loss is a fraction 0..1, not a percentage "
            f"({p:g} % is {p / 100:g})"
        )
    if not 0.0 <= p <= 1.0:
        hint = f" ({p:g} % is {p / 100:g})" if 1.0 < p <= 100.0 else ""
        raise FaultError(f"{where}: must be a fraction 0..1, got {raw!r}{hint}")
    return p


def groups(v: Any, where: str, n: int) -> tuple[tuple[int, ...], ...]:
    """Disjoint groups of robots: ``[[0, 1], [2, 3]]`` or ``"0,1|2,3"``."""
    if isinstance(v, str):
        try:
            v = [[int(x) for x in g.split(",") if x.strip()] for g in v.split("|")]
        except ValueError:
            raise FaultError(f"{where}: cannot parse {v!r} (use e.g. '0,1,2|3,4')") from None
    if not isinstance(v, list | tuple) or not v:
        raise FaultError(f"{where}: {v!r} is not a list of groups of robots")
    seen: set[int] = set()
    out = []
    for i, g in enumerate(v):
        if not isinstance(g, list | tuple) or not g:
            raise FaultError(f"{where}[{i}]: {g!r} is not a non-empty list of robots")
        grp = robot_list(list(g), f"{where}[{i}]", n, allow_all=False)
        dup = seen & set(grp)
        if dup:
            raise FaultError(f"{where}[{i}]: robot {min(dup)} is in two groups")
        seen |= set(grp)
        out.append(grp)
    return tuple(out)


def layer(v: Any, where: str) -> str:
    """Where an impairment is made: ``kernel``, ``channel`` or ``both``."""
    if v not in LAYERS:
        raise FaultError(f"{where}: must be one of {', '.join(LAYERS)}, got {v!r}")
    return v
