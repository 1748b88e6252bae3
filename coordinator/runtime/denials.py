"""What the router refused, as log events: Zenoh's access-control decisions, read from its
own trace output and turned into ``access_denied`` events of the swarm's log schema.

Zenoh reports each decision of its access control only in its trace log (module
``zenoh::net::routing::interceptor::access_control``), one line per message, allowed or
not. With :class:`DenialLog` running, the router's Rust log (Zenoh writes it to fd 1)
goes through a pipe to a thread that passes every other line on and reads these:

    <zid> on Interface(lo)+Username(robot-5)+Transport(Tcp)+<zid> is unauthorized to Put
    (ingress) on swarm/run/robot/0/gbp/3

Only ingress refusals are attempts (something an identity sent or declared); egress
refusals are the router keeping a message from a session that did not ask for it, as it
does all the time. When Zenoh first meets a key expression it works out (and traces) the
decision for every kind of message on it (``caching permissions for`` the key, then one
line per kind, ``Declare/Undeclare ...``); those lines are not attempts and are skipped.

Each (user, action, key) is logged once, when first refused; :meth:`DenialLog.totals`
counts all of them. Tracing every decision costs the router time: it is a router option
(``--log-denials``), off unless asked for.
"""

from __future__ import annotations

import json
import os
import re
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The log filter that makes Zenoh trace its access-control decisions.
DENIAL_FILTER = "zenoh::net::routing::interceptor::access_control=trace"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_DECISION = re.compile(
    r"(?P<subject>\S+) is (?P<verdict>unauthorized|authorized) to (?P<action>.+?) "
    r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_CACHING = re.compile(r"caching permissions for `([^`]*)`")
_WHO = re.compile(r"(?:Username|CertCommonName)\(([^)]*)\)")


@dataclass(frozen=True)
class Denial:
    """One refused ingress message: who (user name or certificate name; ``None`` when the
    session proved neither), what kind of message, on which key."""

    user: str | None
    action: str
    key: str


class Reader:
    """Zenoh's log lines in, :class:`Denial` out (the parsing of :class:`DenialLog`)."""

    def __init__(self) -> None:
        self._working_out: dict[str, str] = {}  # thread -> key whose table it traces
        self._users: dict[str, str | None] = {}  # session id -> who (a cached line has no name)

    def feed(self, line: str) -> Denial | None:
        text = _ANSI.sub("", line)
        if "interceptor::access_control" not in text:
            return None
        t = _THREAD.search(text)
        thread = t.group(1) if t else ""
        c = _CACHING.search(text)
        if c is not None:
            self._working_out[thread] = c.group(1)
            return None
        m = _DECISION.search(text)
        if m is None:
            return None
        subject = m.group("subject")
        zid = subject.rsplit("+", 1)[-1]
        if "+" in subject:
            who = _WHO.search(subject)
            self._users[zid] = who.group(1) if who else None
        cached = "Using cached result" in text
        if not cached and (
            "/Undeclare" in m.group("action") or self._working_out.get(thread) == m.group("key")
        ):
            return None  # one line of the table for a new key, not a message
        self._working_out.pop(thread, None)
        if m.group("verdict") != "unauthorized" or m.group("flow") != "ingress":
            return None
        return Denial(self._users.get(zid), m.group("action"), m.group("key"))


class DenialLog:
    """While running: what is written to ``fd`` (Zenoh's log: 1) goes through a pipe;
    ``on_denial(denial)`` for a (user, action, key) refused the first time, the lines that
    are not access control's written on to where ``fd`` went before. :attr:`out` is a
    line-buffered file on that original place, for the process's own output."""

    def __init__(self, on_denial: Callable[[Denial], None], fd: int = 1) -> None:
        self.on_denial = on_denial
        self.fd = fd
        self.out: Any = None
        self._counts: dict[Denial, int] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._saved: int | None = None

    def start(self) -> DenialLog:
        """Redirect ``fd`` (before Zenoh's logging starts) and start reading."""
        sys.stdout.flush()
        sys.stderr.flush()
        r, w = os.pipe()
        self._saved = os.dup(self.fd)
        self.out = os.fdopen(os.dup(self._saved), "w", buffering=1, errors="replace")
        os.dup2(w, self.fd)
        os.close(w)
        self._thread = threading.Thread(target=self._read, args=(r,), daemon=True)
        self._thread.start()
        return self

    def _read(self, fd: int) -> None:
        reader = Reader()
        with os.fdopen(fd, "r", errors="replace") as lines:
            for line in lines:
                d = reader.feed(line)
                if d is None:
                    if "interceptor::access_control" not in line:
                        with self._lock:
                            self.out.write(line)
                    continue
                with self._lock:
                    n = self._counts.get(d, 0) + 1
                    self._counts[d] = n
                if n == 1:
                    self.on_denial(d)

    def totals(self) -> list[dict[str, Any]]:
        """Every refused (user, action, key) and how often, most frequent first."""
        with self._lock:
            items = sorted(self._counts.items(), key=lambda kv: -kv[1])
        return [{"user": d.user, "action": d.action, "key": d.key, "count": n} for d, n in items]

    def write(self, line: str) -> None:
        """One whole line of the process's own onto the original ``fd``."""
        with self._lock:
            self.out.write(line)

    def flush(self) -> None:
        with self._lock:
            self.out.flush()

    def stop(self) -> None:
        """Give ``fd`` back (the reader ends when the pipe has no writer left)."""
        if self._saved is not None:
            sys.stdout.flush()
            os.dup2(self._saved, self.fd)
            os.close(self._saved)
            self._saved = None
        if self._thread is not None:
            self._thread.join(2.0)
        if self.out is not None:
            self.out.flush()


def read_totals(router_log: Path) -> list[dict[str, Any]] | None:
    """The ``access_denied_total`` of a router's log (the last one: a restarted router
    logs its own); None if it has none (the router did not log denials, or was killed)."""
    found = None
    try:
        with router_log.open(errors="replace") as f:
            for line in f:
                if line.startswith("{") and '"access_denied_total"' in line:
                    found = json.loads(line)["fields"]["refused"]
    except OSError:
        return None
    return found
