"""Fault schedules: YAML to validated :class:`Fault` records (the format:
``docs/design/faults.md``). Every problem names the entry, the field and the value."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from coordinator.runtime.faults.kinds import ACTIONS, KINDS, FaultKind
from coordinator.runtime.faults.values import FaultError, is_int

COMMON = ("at", "for", "robots", "note")  # every entry's fields (robots: where a kind takes it)
FIELDS = frozenset(COMMON).union(*(k.extra for k in KINDS.values()))  # some entry's fields


@dataclass(frozen=True)
class Fault:
    """One validated fault. ``start`` is the first step it is active, ``end`` the step it
    is lifted at (exclusive; None: never, or until an explicit unpause/restart)."""

    index: int
    kind: str
    start: int
    end: int | None
    robots: tuple[int, ...] = ()
    frm: tuple[int, ...] = ()  # a loss on the links from these robots (from:) ...
    to: tuple[int, ...] = ()  # ... to these (to:); both empty: every link of robots
    loss: float = 0.0  # fraction
    burst: float = 0.0  # mean burst length [iterations] of a bursty loss
    bad_share: float = 0.0  # its share of iterations in the bad state
    loss_bad: float = 1.0  # its loss in the bad state
    loss_good: float = 0.0  # ... and in the good one
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    rate_bps: float = 0.0  # a bandwidth cap [bit/s]
    layer: str = "both"
    groups: tuple[tuple[int, ...], ...] = ()
    wait: bool = True
    timeout_s: float = 120.0
    note: str = ""
    source: str = "schedule"  # schedule | manual

    @property
    def label(self) -> str:
        return f"faults[{self.index}]" if self.source == "schedule" else f"manual[{self.index}]"

    @property
    def action(self) -> FaultKind:
        """What its kind is and does."""
        return KINDS[self.kind]

    def active(self, t: int) -> bool:
        return self.start <= t and (self.end is None or t < self.end)

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"id": self.label, "fault": self.kind, "robots": list(self.robots)}
        d |= self.action.describe(self)
        if self.note:
            d["note"] = self.note
        return d


def parse_fault(
    entry: Any,
    index: int,
    n: int,
    steps: int | None,
    source: str = "schedule",
    default_at: int | None = None,
) -> Fault:
    """Validate one schedule entry (a mapping) into a :class:`Fault`."""
    where = f"faults[{index}]" if source == "schedule" else "fault"
    if not isinstance(entry, dict):
        raise FaultError(f"{where}: expected a mapping such as {{at: 8, kill: 3}}, got {entry!r}")
    keys = [str(k) for k in entry]
    acts = [k for k in keys if k in ACTIONS]
    if len(acts) != 1:
        raise FaultError(
            f"{where}: needs exactly one action of {', '.join(ACTIONS)}, got "
            f"{', '.join(acts) if acts else 'none'} (keys: {', '.join(keys)})"
        )
    kind = KINDS[acts[0]]
    allowed = set(COMMON) | set(kind.extra) | {kind.name}
    if not kind.takes_robots:
        allowed.discard("robots")
    for k in keys:
        if k not in allowed:
            why = "unknown key" if k not in FIELDS else f"not a field of {kind.name}"
            takes = ", ".join(sorted(allowed))
            raise FaultError(f"{where}.{k}: {why} (value {entry[k]!r}; {kind.name} takes: {takes})")
    kw = kind.parse(entry, where, n)
    at = entry.get("at", default_at)
    if at is None:
        raise FaultError(f"{where}.at: missing (the step the fault starts at)")
    if not is_int(at) or at < 1:
        raise FaultError(f"{where}.at: must be a step >= 1, got {at!r}")
    if steps is not None and at > steps:
        raise FaultError(f"{where}.at: step {at} is after the run's last step ({steps})")
    dur = entry.get("for")
    if dur is not None and (not is_int(dur) or dur < 1):
        raise FaultError(f"{where}.for: must be a number of steps >= 1, got {dur!r}")
    if kind.instantaneous and dur is not None:
        raise FaultError(f"{where}.for: {kind.name} is instantaneous, got for={dur!r}")
    note = entry.get("note", "")
    if not isinstance(note, str):
        raise FaultError(f"{where}.note: must be text, got {note!r}")
    end = None if dur is None else at + dur
    return Fault(index=index, kind=kind.name, start=at, end=end, note=note, source=source, **kw)


def check_schedule(faults: list[Fault]) -> None:
    """Cross-entry checks: two faults of a kind that is one at a time must not overlap."""
    inf = float("inf")
    for name in (name for name, k in KINDS.items() if k.exclusive):
        same = [f for f in faults if f.kind == name]
        for i, a in enumerate(same):
            for b in same[i + 1 :]:
                if a.start < (b.end or inf) and b.start < (a.end or inf):
                    raise FaultError(
                        f"{b.label}.{name}: overlaps {a.label} (steps {a.start}.."
                        f"{'end' if a.end is None else a.end - 1}); one {name} at a time"
                    )


def parse_schedule(doc: Any, n: int, steps: int | None) -> list[Fault]:
    """A parsed YAML document (``{faults: [...]}`` or a bare list) to validated faults."""
    if doc is None:
        return []
    if isinstance(doc, dict):
        extra = [k for k in doc if k != "faults"]
        if extra:
            raise FaultError(
                f"{extra[0]}: unknown key at the top of the schedule "
                f"(value {doc[extra[0]]!r}; expected 'faults')"
            )
        doc = doc.get("faults") or []
    if not isinstance(doc, list):
        raise FaultError(f"faults: expected a list of faults, got {doc!r}")
    out = [parse_fault(e, i, n, steps) for i, e in enumerate(doc)]
    check_schedule(out)
    return out


def load_schedule(
    path: Path | str, n: int, steps: int | None, setting: str = "--faults"
) -> list[Fault]:
    """Read and validate a YAML schedule; FaultError names ``setting`` and the file."""
    import yaml

    where = setting if "=" in setting else f"{setting}={str(path)!r}"
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise FaultError(f"{where}: cannot read the fault schedule ({e.strerror or e})") from None
    try:
        return parse_schedule(yaml.safe_load(text), n, steps)
    except yaml.YAMLError as e:
        raise FaultError(f"{where}: not valid YAML ({e})") from None
    except FaultError as e:
        raise FaultError(f"{where}: {e}") from None
