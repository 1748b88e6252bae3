"""``--mcap FILE``: the run's ROS 2 messages (:mod:`coordinator.outputs.ros2`) recorded in
an MCAP file, as ``ros2 bag record`` writes one (profile ``ros2``, ``ros2msg`` schemas,
``cdr`` messages), which Foxglove opens. Log time = publish time = the message's stamp; the
run's config is the metadata record ``gbp_swarm`` (``config``: JSON)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from coordinator.outputs.ros2 import INSTALL, LOG, ROOT, Message, Ros2Messages, Ros2Output

#: rcl_interfaces/msg/Log's levels of the log schema's (agent.jsonlog.LEVELS).
ROS_LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


class McapRecording(Ros2Output):
    """Writes ``path`` (replaced if it exists) from the run's start to its end."""

    def __init__(
        self,
        path: Path,
        times: Sequence[float] | None = None,
        names: Sequence[str] | None = None,
    ) -> None:
        try:
            from mcap.writer import Writer
        except ImportError as e:
            raise ImportError(f"--mcap needs the mcap package: {INSTALL}") from e
        super().__init__(times, names)
        self.path = Path(path)
        self._writer_cls = Writer
        self._file: Any = None
        self._writer: Any = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def open(self, config: dict[str, Any], n: int) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        self._writer = self._writer_cls(self._file)
        self._writer.start(profile="ros2", library="gbp-swarm")
        self._writer.add_metadata("gbp_swarm", {"config": json.dumps(config, default=str)})

    def _channel(self, m: Message) -> int:
        ch = self._channels.get(m.topic)
        if ch is None:
            sid = self._schemas.get(m.msgtype)
            if sid is None:
                text = self.msgs.msgdef(m.msgtype).encode()
                sid = self._writer.register_schema(name=m.msgtype, encoding="ros2msg", data=text)
                self._schemas[m.msgtype] = sid
            ch = self._writer.register_channel(m.topic, message_encoding="cdr", schema_id=sid)
            self._channels[m.topic] = ch
        return ch

    def write(self, m: Message) -> None:
        if self._writer is None:  # a run that never started: nothing to record
            return
        ch = self._channel(m)
        seq = self._seq.get(m.topic, 0)
        self._seq[m.topic] = seq + 1
        t = m.time_ns
        self._writer.add_message(ch, log_time=t, data=m.data, publish_time=t, sequence=seq)

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._file is not None:
            self._file.close()
            self._file = None


def write_logs(records: Sequence[dict[str, Any]], path: Path) -> int:
    """Log records (:mod:`agent.jsonlog`'s schema) as an MCAP file of
    ``rcl_interfaces/msg/Log`` on ``/gbp/log``, stamped with each record's time: ``name``
    the source, ``function`` the event, ``msg`` ``<event> <fields as JSON>``. Returns how
    many were written."""
    import numpy as np

    rec = McapRecording(path)
    rec.open({"logs": "swarm logs"}, 0)
    ros: Ros2Messages = rec.msgs
    try:
        for r in records:
            t = float(r["time"])
            sec, nsec = divmod(round(t * 1e9), 1_000_000_000)
            msg = ros.new(
                LOG,
                stamp=ros.new("builtin_interfaces/msg/Time", sec=int(sec), nanosec=int(nsec)),
                level=np.uint8(ROS_LEVELS[r["level"]]),
                name=str(r["source"]),
                msg=f"{r['event']} {json.dumps(r['fields'], default=str, sort_keys=True)}",
                function=str(r["event"]),
            )
            rec.write(
                Message(
                    f"{ROOT}/log",
                    LOG,
                    int(sec) * 1_000_000_000 + int(nsec),
                    bytes(ros.ts.serialize_cdr(msg, LOG)),
                )
            )
    finally:
        rec.finish()
    return len(records)
