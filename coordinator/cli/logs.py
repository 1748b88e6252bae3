"""``swarm logs DIR``: a run's logs (coordinator, agents, router) merged into one timeline
(:func:`coordinator.runs.logs.records`), printed, or recorded with ``--mcap FILE``
(:func:`coordinator.outputs.mcapfile.write_logs`) or ``--rerun-save FILE.rrd``
(:func:`coordinator.outputs.rerun.write_logs`)."""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
import time
from pathlib import Path
from typing import Any

from coordinator.cli.options import ConfigError


def add(sub: Any) -> None:
    pl = sub.add_parser(
        "logs",
        help="a run's logs (coordinator, agents, router) merged into one timeline",
        description="The JSON-lines logs of the run in DIR (coordinator.jsonl, "
        "logs/agent-*.jsonl, and the router's lines in compose.log when present), merged in "
        "time order: one line per record, or the records themselves with --json.",
    )
    pl.add_argument("dir", metavar="DIR", type=Path, help="the run's folder (its --out)")
    pl.add_argument("--json", action="store_true", help="print the merged records as JSON lines")
    pl.add_argument(
        "--source",
        action="append",
        default=None,
        metavar="GLOB",
        help="only these sources, e.g. coordinator, 'agent-*', router (repeatable) (default: all)",
    )
    pl.add_argument(
        "--event",
        action="append",
        default=None,
        metavar="GLOB",
        help="only these events, e.g. 'fault_*' (repeatable) (default: all)",
    )
    pl.add_argument(
        "--level",
        choices=["debug", "info", "warning", "error"],
        default="debug",
        help="only records of this level and above",
    )
    pl.add_argument(
        "--mcap",
        type=Path,
        default=None,
        metavar="FILE",
        help="also record the selected records to FILE.mcap as rcl_interfaces/msg/Log on "
        "/gbp/log (open it beside the run's --mcap in Foxglove; pip install "
        "'gbp-swarm[ros2]')",
    )
    pl.add_argument(
        "--rerun-save",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="also record the selected records to FILE.rrd, one text log per source on the "
        "timeline 'time' (open it beside the run's: rerun RUN.rrd FILE.rrd; pip install "
        "'gbp-swarm[view]')",
    )
    pl.set_defaults(func=cmd_logs)


def line(rec: dict[str, Any], t0: float) -> str:
    """One record as a line of the timeline: clock time, seconds since the first record,
    source, level, event, fields."""
    t = float(rec["time"])
    clock = time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t * 1000) % 1000:03d}"
    fields = " ".join(
        f"{k}={json.dumps(v, separators=(',', ':'), default=str)}" for k, v in rec["fields"].items()
    )
    return (
        f"{clock} {t - t0:+10.3f}s {rec['source']:<12} {rec['level']:<7} {rec['event']:<16} "
        f"{fields}"
    ).rstrip()


def cmd_logs(a: argparse.Namespace) -> int:
    from agent.jsonlog import LEVELS
    from coordinator.runs.logs import log_files, records

    if not a.dir.is_dir():
        raise ConfigError(f"DIR: {str(a.dir)!r} is not a folder")
    if not log_files(a.dir):
        raise ConfigError(
            f"DIR: {str(a.dir)!r} holds no coordinator.jsonl, logs/agent-*.jsonl or compose.log"
        )
    least = LEVELS.index(a.level)
    t0 = None
    out = sys.stdout
    chosen = []
    for rec in records(a.dir):
        if a.source and not any(fnmatch.fnmatchcase(rec["source"], g) for g in a.source):
            continue
        if a.event and not any(fnmatch.fnmatchcase(rec["event"], g) for g in a.event):
            continue
        if LEVELS.index(rec["level"]) < least:
            continue
        if a.mcap is not None or a.rerun_save is not None:
            chosen.append(rec)
        if a.json:
            out.write(json.dumps(rec, default=str) + "\n")
        else:
            t0 = float(rec["time"]) if t0 is None else t0
            out.write(line(rec, t0) + "\n")
    out.flush()
    if a.mcap is not None:
        from coordinator.outputs.mcapfile import write_logs

        write_logs(chosen, a.mcap)
    if a.rerun_save is not None:
        from coordinator.outputs.rerun import write_logs as write_rrd

        write_rrd(chosen, a.rerun_save)
    return 0
