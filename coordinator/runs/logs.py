"""A run's logs as one timeline: the coordinator's (``coordinator.jsonl``), every agent's
(``logs/agent-*.jsonl``) and the router's (its lines in ``compose.log``, when the run was a
compose run), in the schema of :mod:`agent.jsonlog`, merged in time order.

:func:`records` is the hook for every consumer of a run's logs (``swarm logs``, and the
recordings that take the logs along).
"""

from __future__ import annotations

import heapq
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agent.jsonlog import parse, read

#: ``docker compose logs --no-color``: ``<container>  | <line>``.
_COMPOSE_LINE = re.compile(r"^(?P<container>[A-Za-z0-9_.-]+)\s+\| (?P<line>.*)$")


def log_files(run_dir: Path) -> list[Path]:
    """The log files of the run in ``run_dir``: coordinator.jsonl, logs/agent-*.jsonl,
    compose.log (those that exist)."""
    files = [run_dir / "coordinator.jsonl", *sorted((run_dir / "logs").glob("agent-*.jsonl"))]
    files.append(run_dir / "compose.log")
    return [f for f in files if f.is_file()]


def compose_router_records(path: Path) -> Iterator[dict[str, Any]]:
    """The router's records among the containers' output in ``compose.log``, each with its
    container's name as ``source`` (``router-1``; two sites: ``router_a-1``, ...)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for text in f:
            m = _COMPOSE_LINE.match(text.rstrip("\n"))
            if m is None:
                continue
            for rec in parse([m.group("line")]):
                if rec["source"] == "router":
                    yield rec | {"source": _container(m.group("container"))}


def _container(name: str) -> str:
    """``gbp-run-router-1`` or ``router-1`` -> ``router-1`` (compose v1 and v2 names)."""
    m = re.search(r"(router[A-Za-z0-9_]*[-_]\d+)$", name)
    return m.group(1) if m else name


def records(run_dir: Path) -> Iterator[dict[str, Any]]:
    """Every record of the run's logs in ``run_dir`` (:func:`log_files`), in time order (each
    file is in time order; ties keep the order of the files)."""
    streams = []
    for i, path in enumerate(log_files(run_dir)):
        recs = compose_router_records(path) if path.name == "compose.log" else read(path)
        streams.append(((float(r["time"]), i, n, r) for n, r in enumerate(recs)))
    for _, _, _, rec in heapq.merge(*streams):
        yield rec
