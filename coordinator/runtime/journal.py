"""The coordinator's journal: what a coordinator killed mid-run needs to resume the run.

A lockstep coordinator writes, in ``OUT/coordinator-journal/``,

``journal.jsonl``            the run (name, instance, config, scenario), its lockstep position
                             (``events_done``: how many events of the run's
                             :class:`~coordinator.runs.schedule.Schedule` are over), the
                             reporters of the last iteration, every robot slot (alive,
                             counters, process, last step sent), the ids assigned, the
                             robots paused or killed by faults, who left or rejoined, the
                             history of per-step metrics, the fault injector's state (each
                             window's steps, the faults added by hand), a digest of every
                             step's sensing, the wall time so far, and ``complete``
``estimates-<n>.npz``        the robots' latest estimates (rewritten when they change: at
                             the end of a step), named by the state

after the fault boundary and the sensing of every step, after every iteration whose reports
are all in, and after every step's end; each file is written to a temporary name and
renamed (no fsync: it survives a killed process, not a power cut).

The world is not written: it is a pure function of its config and seed, so a resumed
coordinator re-creates it and replays the schedule's events up to ``events_done`` without
publishing anything (the world advances, the channel takes each step's links, the
neighbours are recounted), checking each step's sensing against the digest. It then opens
its session, sees the agents' liveliness tokens (history), waits for the robots that were
alive (they keep their graphs: no join, no catch-up) and goes on with the next event. The
agents may be iterations of the step ahead of the journal (not a step): the step's
``Iterate`` from the journal's next iteration on makes them send the reports and batches
they put since again (:meth:`agent.node.Agent._repeated`), so the final estimates are those
of an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import protocol as P
from agent.atomic import write_atomic

FORMAT = 1
DIR = "coordinator-journal"


class JournalError(ValueError):
    """A journal that cannot be resumed from; the message says why."""


def _atomic_write(path: Path, data: bytes) -> None:
    write_atomic(path, data, mode=0o600)


def sensing_digest(sensing: list[P.Sense]) -> str:
    """A step's sensing, every robot's, as one hash of its wire bytes."""
    h = hashlib.sha256()
    for s in sensing:
        h.update(P.encode(s))
    return h.hexdigest()[:32]


def plain(obj: Any) -> Any:
    """``obj`` as JSON would give it back (tuples as lists, keys as strings)."""
    return json.loads(json.dumps(obj))


@dataclass
class Resume:
    """A journal read back: ``state`` (the last line of ``journal.jsonl``, with the lines of
    ``sensing.txt`` and ``history.jsonl`` it counts as ``sensing`` and ``history``) and each
    robot's estimates."""

    state: dict[str, Any]
    estimates: dict[int, dict[str, np.ndarray]]

    @property
    def events_done(self) -> int:
        return int(self.state["events_done"])


class CoordinatorJournal:
    """The journal folder of a coordinator (``out_dir/coordinator-journal``).

    Every save appends the whole state as one line to ``journal.jsonl`` (appending is
    cheap; renaming a file over another makes ext4 flush it, a millisecond or more, too
    much after every iteration): the last whole line is the journal, a torn one after it
    (a kill mid-write) is ignored and cut off on load; past :attr:`ROTATE_BYTES` the file
    starts again from its last line (written aside and renamed). What only grows (each
    step's sensing digest, each step's history entry) is appended, a line each, to
    ``sensing.txt`` and ``history.jsonl``; the state says how many of their lines are the
    journal's (a line written after it is dropped on load)."""

    #: ``journal.jsonl`` starts again from its last line past this size.
    ROTATE_BYTES = 4 << 20

    def __init__(self, out_dir: Path) -> None:
        self.root = Path(out_dir) / DIR
        self._est_version: int | None = None
        self._est_file: str | None = None
        self._lines = {"sensing": 0, "history": 0}
        self._f: Any = None  # journal.jsonl, open for appending
        self._size = 0

    @property
    def path(self) -> Path:
        return self.root / "journal.jsonl"

    def _restart(self, line: str) -> None:
        """``journal.jsonl`` holding only ``line`` (atomically), open for appending."""
        self.close()
        data = (line + "\n").encode() if line else b""
        _atomic_write(self.path, data)
        self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open
        self._size = len(data)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def _lines_path(self, what: str) -> Path:
        return self.root / ("sensing.txt" if what == "sensing" else "history.jsonl")

    def reset(self) -> None:
        """Start a new journal (a fresh run): whatever was here goes."""
        self.root.mkdir(parents=True, exist_ok=True)
        for p in self.root.glob("estimates-*.npz"):
            p.unlink(missing_ok=True)
        for what in self._lines:
            self._lines_path(what).write_text("")
            self._lines[what] = 0
        self._est_version = self._est_file = None
        self._restart("")

    def append(self, what: str, item: Any) -> None:
        """One more line of ``sensing`` (a step's digest) or ``history`` (a step's entry)."""
        with open(self._lines_path(what), "a", encoding="utf-8") as f:
            f.write(json.dumps(item) + "\n")
        self._lines[what] += 1

    def _read_lines(self, what: str, n: int) -> list[Any]:
        """The journal's first ``n`` lines of ``what``; the file is cut to them."""
        p = self._lines_path(what)
        lines = p.read_text(encoding="utf-8").splitlines()[:n] if n else []
        if len(lines) < n:
            raise JournalError(f"{p}: {len(lines)} lines, the journal counts {n}")
        items = [json.loads(x) for x in lines]
        _atomic_write(p, "".join(x + "\n" for x in lines).encode())
        self._lines[what] = n
        return items

    def save(
        self, state: dict[str, Any], estimates: dict[int, dict[str, np.ndarray]], version: int
    ) -> None:
        """Write ``state`` (and the estimates, if ``version`` changed since the last write)."""
        if version != self._est_version or self._est_file is None:
            name = f"estimates-{version:06d}.npz"
            buf = io.BytesIO()
            np.savez(buf, **{f"{k}_{r}": v for r, est in estimates.items() for k, v in est.items()})
            _atomic_write(self.root / name, buf.getvalue())
            old, self._est_file, self._est_version = self._est_file, name, version
        else:
            old = None
        state = dict(
            state,
            format=FORMAT,
            estimates_file=self._est_file,
            estimates_version=self._est_version,
            lines=dict(self._lines),
        )
        line = json.dumps(state)
        if self._f is None or self._size + len(line) > self.ROTATE_BYTES:
            self._restart(line)
        else:
            self._f.write(line + "\n")
            self._f.flush()  # in the kernel's hands: a killed process loses nothing
            self._size += len(line) + 1
        if old is not None and old != self._est_file:
            with contextlib.suppress(FileNotFoundError):
                (self.root / old).unlink()

    def load(self) -> Resume | None:
        """The journal, or None if there is none; JournalError if it cannot be read."""
        if not self.path.exists():
            return None
        try:
            state = None
            for line in reversed(self.path.read_text(encoding="utf-8").splitlines(True)):
                try:
                    if line.endswith("\n"):
                        state = json.loads(line)
                        break
                except ValueError:  # a torn line: the one before is the journal
                    continue
            if state is None:
                if self.path.stat().st_size == 0:
                    return None
                raise JournalError(f"{self.path}: no whole state in it")
            self._restart(json.dumps(state))  # the torn tail, if any, goes
            if state.get("format") != FORMAT:
                raise JournalError(f"format {state.get('format')!r}, not {FORMAT}")
            estimates: dict[int, dict[str, np.ndarray]] = {}
            name = state.get("estimates_file")
            if name:
                with np.load(self.root / name, allow_pickle=False) as z:
                    for key in z.files:
                        var, _, r = key.rpartition("_")
                        estimates.setdefault(int(r), {})[var] = z[key]
            self._est_file, self._est_version = name, state.get("estimates_version")
            for what, n in state["lines"].items():
                state[what] = self._read_lines(what, int(n))
            return Resume(state, estimates)
        except (OSError, ValueError, KeyError) as e:
            if isinstance(e, JournalError):
                raise
            raise JournalError(f"{self.path}: cannot read it ({e})") from None


def check(res: Resume, run: str, config: dict[str, Any], scenario: dict[str, Any]) -> str | None:
    """Why the journal is not one to resume this run from (None: it is)."""
    st = res.state
    if st.get("run") != run:
        return f"it is of run {st.get('run')!r}"
    if st.get("complete"):
        return "its run is complete"
    if st.get("config") != plain(config):
        return "its run has another config"
    if st.get("scenario") != plain(scenario):
        return f"its run plays another scenario ({st.get('scenario')})"
    if st.get("mode") != "lockstep":
        return "only a lockstep run resumes"
    return None


# ----------------------------------------------------------------------------- fault state


def faults_state(inj: Any) -> dict[str, Any]:
    """What a :class:`~coordinator.runtime.faults.FaultInjector` has done so far."""
    return {
        "windows": [
            {
                "label": w.fault.label,
                "applied_step": w.applied_step,
                "lifted_step": w.lifted_step,
                "how": w.how,
                "errors": w.errors,
            }
            for w in inj.windows
        ],
        "down": sorted(inj.down),
        "kernel_now": {str(r): list(v) for r, v in inj._kernel_now.items()},  # noqa: SLF001
        "probed": bool(inj._probed),  # noqa: SLF001
        "caps": inj.caps,
    }


def restore_faults(inj: Any, st: dict[str, Any]) -> list[str]:
    """Put a fault injector (with the schedule and the faults added by hand already in it)
    back in the journaled state; returns what did not fit (logged by the caller)."""
    problems = []
    windows = st.get("windows", [])
    if len(windows) != len(inj.windows):
        problems.append(f"{len(windows)} fault windows in the journal, {len(inj.windows)} here")
    for w, s in zip(inj.windows, windows, strict=False):
        if s.get("label") != w.fault.label:
            problems.append(f"fault {w.fault.label}: the journal has {s.get('label')}")
            continue
        w.applied_step, w.lifted_step = s["applied_step"], s["lifted_step"]
        w.how, w.errors = dict(s["how"]), list(s["errors"])
    inj.down = set(st.get("down", []))
    inj._kernel_now = {int(r): tuple(v) for r, v in st.get("kernel_now", {}).items()}  # noqa: SLF001
    inj._probed = bool(st.get("probed", inj._probed))  # noqa: SLF001
    if st.get("caps"):
        inj.caps = st["caps"]
    return problems
