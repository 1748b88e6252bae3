"""A run's results: :class:`RunResult`, ``results.json`` and the terminal report.

``results.json`` (a public contract)::

    {"complete": true, "config": {...}, "initial": M, "final": M,
     "history": [{"step": t, "metrics": M}, ...], "wall_s": 12.3, "traffic": {...}, ...}
    M = {"T_WB": {"ate_m": x, "are_deg": x}, "T_BS": {"ate_m": x, "are_deg": x},
         "t_BM": {"ate_m": x}}

after which come the fields of the kind of run (:attr:`RunResult.extra`: the emulator's
``left``, ``faults``, ...; LM's ``lm``; MR.CLAM's ``calibration`` and ``data``).

``complete`` is false in the partial results a coordinator writes after every step of a
run still under way (``final`` is then the metrics of the last step done, ``history`` the
steps so far), true once the run is over. Every write goes to a temporary file that is
renamed over ``results.json``, so a reader (or a kill -9 of the writer) never sees half a
file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from agent.atomic import write_atomic
from coordinator.world.scenario import Estimates

Metrics = dict[str, dict[str, float]]


@dataclass
class RunResult:
    config: dict[str, Any]
    initial: Metrics
    final: Metrics
    history: list[dict[str, Any]]
    wall_s: float
    traffic: dict[str, Any] = field(default_factory=dict)
    #: Further fields of ``results.json``, in order.
    extra: dict[str, Any] = field(default_factory=dict)
    #: The final estimates (not in ``results.json``).
    estimates: Estimates | None = None
    #: False: the partial results of a run still under way.
    complete: bool = True

    def to_json(self) -> dict[str, Any]:
        """The ``results.json`` object."""
        return {
            "complete": self.complete,
            "config": self.config,
            "initial": self.initial,
            "final": self.final,
            "history": self.history,
            "wall_s": self.wall_s,
            "traffic": self.traffic,
            **self.extra,
        }

    def write(self, out_dir: Path) -> Path:
        """``out_dir/results.json``, written to a temporary name and renamed."""
        return write_json(out_dir / "results.json", self.to_json())


def write_json(path: Path, obj: Any) -> Path:
    """``obj`` as indented JSON at ``path``, atomically (a reader never sees half a file,
    and a writer killed half-way leaves the previous version: :func:`agent.atomic.write_atomic`)."""
    return write_atomic(path, json.dumps(obj, indent=1).encode("utf-8"))


def accuracy_table(res: dict[str, Any], title: str = "RMSE") -> Table:
    t = Table(title=title)
    for col in ("", "initial ATE [m]", "initial ARE [deg]", "final ATE [m]", "final ARE [deg]"):
        t.add_column(col, justify="right")
    for var in ("T_WB", "T_BS", "t_BM"):
        i, f = res["initial"].get(var), res["final"].get(var)
        if i is None or f is None:
            continue

        def fmt(m: dict[str, float], k: str) -> str:
            return f"{m[k]:.4f}" if k in m else "-"

        t.add_row(var, fmt(i, "ate_m"), fmt(i, "are_deg"), fmt(f, "ate_m"), fmt(f, "are_deg"))
    return t


def print_report(res: RunResult | dict[str, Any], console: Console | None = None) -> None:
    """The accuracy table, the traffic counters and the wall time of a run."""
    res = res.to_json() if isinstance(res, RunResult) else res
    console = console or Console()
    console.print(accuracy_table(res))
    tr = res.get("traffic") or {}
    if tr:
        t = Table(title="traffic")
        t.add_column("")
        t.add_column("value", justify="right")
        for k, v in tr.items():
            if isinstance(v, int | float):
                t.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
        console.print(t)
    console.print(f"wall time {res['wall_s']:.1f} s")
