"""Fault schedules: YAML to validated :class:`Fault` records (the format:
``docs/design/faults.md``). Every problem names the entry, the field and the value."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coordinator.runtime.faults.errors import FaultError
from coordinator.runtime.faults.fault import Fault
from coordinator.runtime.faults.kinds import ACTIONS, COMMON, EXTRA, FIELDS, KINDS
from coordinator.runtime.faults.values import is_int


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
    allowed = set(COMMON) | set(EXTRA[kind.name]) | {kind.name}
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
    end = None if dur is None else at + dur
    note = entry.get("note", "")
    if not isinstance(note, str):
        raise FaultError(f"{where}.note: must be text, got {note!r}")
    return Fault(index=index, kind=kind.name, start=at, end=end, note=note, source=source, **kw)


def check_schedule(faults: list[Fault]) -> None:
    """Cross-entry checks: two faults of a kind that is one at a time (partitions) must not
    overlap, they would be ambiguous."""
    for name in (name for name, k in KINDS.items() if k.exclusive):
        same = [f for f in faults if f.kind == name]
        for i, a in enumerate(same):
            for b in same[i + 1 :]:
                a_end = a.end if a.end is not None else float("inf")
                b_end = b.end if b.end is not None else float("inf")
                if a.start < b_end and b.start < a_end:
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

    p = Path(path)
    where = setting if "=" in setting else f"{setting}={str(path)!r}"
    try:
        text = p.read_text()
    except OSError as e:
        raise FaultError(f"{where}: cannot read the fault schedule ({e.strerror or e})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise FaultError(f"{where}: not valid YAML ({e})") from None
    try:
        return parse_schedule(doc, n, steps)
    except FaultError as e:
        raise FaultError(f"{where}: {e}") from None
