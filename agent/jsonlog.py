"""The one log line schema of every process of the swarm (agent, coordinator, router): one
JSON object per line,

    {"time": 1734480000.123456, "source": "agent-3", "pid": 4242, "level": "info",
     "event": "iteration", "fields": {"robot": 3, "step": 2, "iteration": 7, ...}}

``time``: Unix time [s] when it was logged; ``source``: who (``coordinator``,
``agent-<id>``, ``agent`` before its id is known, ``router``); ``pid``: its process;
``level``: one of :data:`LEVELS` (an event's default: :data:`EVENT_LEVELS`, else info);
``event``: what happened (snake_case); ``fields``: the event's own fields. :func:`read`
reads a log back (and the lines of the schemas before this one, as this one).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

#: The levels, lowest first.
LEVELS = ("debug", "info", "warning", "error")
#: Events whose level is not info.
EVENT_LEVELS = {
    "error": "error",
    "fault_error": "error",
    "router_failed": "error",
    "transport_error": "error",
    "bad_input": "warning",
    "batch_rejected": "warning",
    "batch_dropped": "warning",
    "queue_drop": "warning",
    "payload_refused": "warning",
    "batch_timeout": "warning",
    "report_timeout": "warning",
    "journal_mismatch": "warning",
    "join_refused": "warning",
    "robot_lost": "warning",
    "view_unavailable": "warning",
}
KEYS = ("time", "source", "pid", "level", "event", "fields")


def record(
    source: str,
    event: str,
    fields: dict[str, Any],
    level: str | None = None,
    t: float | None = None,
) -> dict[str, Any]:
    """One line of the schema (as a dict)."""
    level = level or EVENT_LEVELS.get(event, "info")
    if level not in LEVELS:
        raise ValueError(f"level: {level!r} is not one of {', '.join(LEVELS)}")
    return {
        "time": time.time() if t is None else t,
        "source": source,
        "pid": os.getpid(),
        "level": level,
        "event": event,
        "fields": fields,
    }


class JsonLog:
    """Append-only JSON-lines writer; every line is flushed so a crash loses nothing."""

    def __init__(self, path: Path | None, source: str, echo: TextIO | None = None) -> None:
        self.source = source
        self.path = path
        self._lock = threading.Lock()
        self._f: TextIO | None = None
        self._echo = echo
        self.counts: dict[str, int] = {}
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(path, "a", encoding="utf-8")  # noqa: SIM115

    def event(self, event: str, level: str | None = None, **fields: Any) -> None:
        """Log ``event`` with ``fields`` (``level``: default :data:`EVENT_LEVELS`, else info)."""
        line = json.dumps(record(self.source, event, fields, level), default=_default)
        with self._lock:
            self.counts[event] = self.counts.get(event, 0) + 1
            if self._f is not None:
                self._f.write(line + "\n")
                self._f.flush()
            if self._echo is not None:
                self._echo.write(line + "\n")
                self._echo.flush()

    def close(self) -> None:
        with self._lock:
            if self._f is not None:
                self._f.close()
                self._f = None


def normalise(obj: Any) -> dict[str, Any] | None:
    """A parsed line as a record of the schema; lines of the earlier schemas (agents' and
    coordinator's ``t, src, pid, kind, ...``; the router's ``ts, proc, event, ...``)
    converted; None if it is none of them."""
    if not isinstance(obj, dict):
        return None
    if all(k in obj for k in ("time", "source", "level", "event", "fields")):
        return obj
    if "kind" in obj and "src" in obj and "t" in obj:
        rest = {k: v for k, v in obj.items() if k not in ("t", "src", "pid", "kind")}
        return record(obj["src"], obj["kind"], rest, t=float(obj["t"])) | {"pid": obj.get("pid")}
    if "event" in obj and "proc" in obj and "ts" in obj:
        rest = {k: v for k, v in obj.items() if k not in ("ts", "proc", "event")}
        event = str(obj["event"]).replace(" ", "_")
        return record(obj["proc"], event, rest, t=float(obj["ts"])) | {"pid": None}
    return None


def parse(lines: Iterable[str]) -> Iterator[dict[str, Any]]:
    """The records of some log lines; lines that are not records (a line cut short by a
    crash, other output) are skipped."""
    for text in lines:
        text = text.strip()
        if not text.startswith("{"):
            continue
        try:
            rec = normalise(json.loads(text))
        except ValueError:
            continue
        if rec is not None:
            yield rec


def read(path: Path) -> Iterator[dict[str, Any]]:
    """The records of the log at ``path``."""
    with open(path, encoding="utf-8", errors="replace") as f:
        yield from parse(f)


def _default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(o)
