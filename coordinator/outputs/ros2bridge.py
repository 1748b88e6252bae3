"""``--ros2 ENDPOINT``: the run's ROS 2 messages (:mod:`coordinator.outputs.ros2`) published
on Zenoh the way zenoh-bridge-ros2dds routes ROS 2 topics, so that a bridge reached through
``ENDPOINT`` makes them ROS 2 topics (``ros2 topic echo /gbp/robot0/pose``, RViz).

The layout is the bridge's own (zenoh-plugin-ros2dds, ``src/ros2_utils.rs``
``ros2_name_to_key_expr`` and ``src/liveliness_mgt.rs``):

- the payload of a topic is the CDR serialization of the message (with its 4-byte
  encapsulation header), published on the topic's name without its leading ``/``, under
  the bridge's namespace if it has one: ``/gbp/robot0/pose`` -> ``gbp/robot0/pose``;
- each publisher is announced by a liveliness token
  ``@/<zenoh id>/@ros2_lv/MP/<key>/<type>/<qos>``, ``/`` written ``§`` in the key and in
  the ROS 2 type name (``geometry_msgs§msg§PoseStamped``), qos ``:::`` (keyless, the
  defaults) and, as the bridges of Iron and later forward it, ``:typehash=<RIHS01>;``.

The session is a Zenoh peer (:func:`agent.session.zenoh_config`) connecting to ``ENDPOINT``
(a bridge listens on ``tcp/0.0.0.0:7447`` by default); the run waits at most
``connect_wait_s`` for it at the start, then goes on with or without it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from coordinator.outputs.ros2 import Message, Ros2Output

SLASH = "§"


def key_expr(topic: str, namespace: str = "/") -> str:
    """The Zenoh key of a ROS 2 topic under a bridge's ``namespace``."""
    if not topic.startswith("/"):
        raise ValueError(f"topic {topic!r}: a ROS 2 name starts with '/'")
    if not namespace.startswith("/"):
        raise ValueError(f"namespace {namespace!r}: a ROS 2 namespace starts with '/'")
    ns = namespace.strip("/")
    return f"{ns}/{topic[1:]}" if ns else topic[1:]


def liveliness_key(zid: str, key: str, msgtype: str, type_hash: str | None = None) -> str:
    """The token announcing a publisher of ``msgtype`` on ``key``."""
    qos = ":::" + (f":typehash={type_hash};" if type_hash else "")
    return f"@/{zid}/@ros2_lv/MP/{key.replace('/', SLASH)}/{msgtype.replace('/', SLASH)}/{qos}"


class Ros2Bridge(Ros2Output):
    """Publishes every message of the run on its topic's key (see the module)."""

    def __init__(
        self,
        connect: Sequence[str],
        times: Sequence[float] | None = None,
        names: Sequence[str] | None = None,
        namespace: str = "/",
        connect_wait_s: float = 2.0,
    ) -> None:
        super().__init__(times, names)
        self.connect_wait_s = connect_wait_s
        key_expr("/x", namespace)  # checked now, before the run
        self.connect = tuple(connect)
        self.namespace = namespace
        self.session: Any = None
        self._pubs: dict[str, Any] = {}
        self._tokens: list[Any] = []
        self.keys: dict[str, str] = {}  # topic -> key

    def open(self, config: dict[str, Any], n: int) -> None:
        import zenoh

        from agent.session import zenoh_config

        self.session = s = zenoh.open(zenoh_config("peer", self.connect, ()))
        deadline = time.monotonic() + self.connect_wait_s  # a bridge that is up gets it all
        while not (s.info.routers_zid() or s.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        zid = str(s.info.zid())
        for topic, msgtype in self.msgs.topics(n).items():
            key = key_expr(topic, self.namespace)
            self.keys[topic] = key
            self._pubs[topic] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_CDR
            )
            token = liveliness_key(zid, key, msgtype, self.msgs.type_hash(msgtype))
            self._tokens.append(self.session.liveliness().declare_token(token))

    def write(self, m: Message) -> None:
        pub = self._pubs.get(m.topic)
        if pub is not None:
            pub.put(m.data)

    def finish(self) -> None:
        for h in [*self._tokens, *self._pubs.values()]:
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._tokens, self._pubs = [], {}
        if self.session is not None:
            self.session.close()
            self.session = None
