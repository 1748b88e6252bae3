"""Whether a Zenoh session is cut off from its router, from the session's transport events.

Zenoh 1.x (observed with eclipse-zenoh 1.10): when the router of a client session dies, the
session's transport to it closes at once (a ``DELETE`` transport event), then the session
withdraws everything it learnt through it: every liveliness token of the other clients
goes ``DELETE`` just after, as if they had all left. The session reconnects by itself to
the endpoints it was configured with (``connect.endpoints``, retried every
``connect.retry.period_init_ms`` = 1 s, doubling up to ``period_max_ms`` = 4 s; with
``exit_on_failure`` false the session never gives up), re-declares its own subscribers,
queryables and liveliness tokens, and the tokens of the others come back as ``PUT`` as
they reconnect. What was published meanwhile is lost.

The transport event and the tokens' ``DELETE`` come on different threads, in no fixed
order (a token's callback may run before the session counts the router as gone). So a
token's ``DELETE`` is judged a moment later (:data:`SETTLE_S`): :meth:`RouterWatch.explains`
says whether this session's router went around then ("our router is gone", not "that
robot is gone"). A session in router mode (the embedded router of ``swarm run``) or in
peer mode without routers never has a router to lose (:attr:`RouterWatch.via_router`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

#: How long after a token's DELETE to judge it: the router's transport event is in by then.
SETTLE_S = 0.3
#: A change of the router link this close to a token's DELETE explains it [s].
WINDOW_S = 0.5


class RouterWatch:
    """Tracks the router transports of ``session`` (a transport events listener, with the
    transports already open as its history)."""

    def __init__(self, session: Any) -> None:
        import zenoh

        self._router = zenoh.WhatAmI.ROUTER
        self._lock = threading.Lock()
        self._routers: set[str] = set()
        self._ever = False
        #: Incremented at every router transport opened or closed.
        self.epoch = 0
        #: ``time.monotonic()`` of the last change (or of the start).
        self.changed_at = time.monotonic()
        self._listener = session.info.declare_transport_events_listener(
            self._on_event, history=True
        )

    def _on_event(self, event: Any) -> None:  # a Zenoh thread
        try:
            t = event.transport
            if t.whatami != self._router:
                return
            import zenoh

            up = event.kind == zenoh.SampleKind.PUT
            with self._lock:
                if up:
                    self._routers.add(str(t.zid))
                    self._ever = True
                else:
                    self._routers.discard(str(t.zid))
                self.epoch += 1
                self.changed_at = time.monotonic()
        except Exception:  # noqa: BLE001 - never let bookkeeping break a Zenoh thread
            pass

    @property
    def cut_off(self) -> bool:
        """True while the session had a router and has none now."""
        with self._lock:
            return self._ever and not self._routers

    @property
    def via_router(self) -> bool:
        """Whether the session reaches the others through a router (it has had one)."""
        with self._lock:
            return self._ever

    def explains(self, since: float) -> bool:
        """Whether a token that vanished at ``since`` (``time.monotonic()``) may have gone
        with this session's router: the session is cut off now, or its link to the router
        changed since ``WINDOW_S`` before. Ask it :data:`SETTLE_S` after ``since``."""
        with self._lock:
            return (self._ever and not self._routers) or self.changed_at >= since - WINDOW_S

    def close(self) -> None:
        try:
            self._listener.undeclare()
        except Exception:  # noqa: BLE001
            pass
