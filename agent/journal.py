"""A robot's journal: what it needs to come back after a crash or a restart, losing nothing.

An agent with a journal directory (``--journal-dir`` / ``SWARM_JOURNAL_DIR``; in compose an
anonymous volume of the agent's container, so a restarted container finds it) writes:

``journal.json``      run, run instance (the coordinator's id of this run), robot id, format
``sense/<step>.msgpack``  every Sense it applied, as it came on the wire (one file per step)
``state.npz``         at the end of each step: every column of its factor graph (variable
                      points and beliefs, every edge's messages, every factor's regulariser)
                      and the robot's own bookkeeping (its step, the planar window's exits)

Every file is written to a temporary name and renamed, so a kill at any moment leaves the
previous version intact (a killed process's writes are in the page cache already; the
journal is not meant to survive a power cut, so there is no fsync).

On start the agent reads the journal, asks the coordinator for its old id
(``JoinRequest.want_id``) and says how far it got (``resume_step``); if the coordinator's
reply is for the same run instance, it rebuilds its graph by replaying the journaled Sense
messages (the structure of the graph is a pure function of them), overwrites every column
with the saved state (the checkpoint's numbers, exactly), replays the Sense messages that
came after the checkpoint, and continues; the coordinator resends the sensing of the steps
it missed. A journal of another run or instance is wiped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import protocol as P
from agent.atomic import write_atomic

FORMAT = 2  # 2: one robot class (its window exits), factor constants renamed


@dataclass
class JournalState:
    """What a journal holds (see the module's docstring)."""

    run: str
    instance: str
    robot: int
    senses: list[P.Sense] = field(default_factory=list)  # in step order, 1..last
    state: dict[str, np.ndarray] | None = None  # the checkpoint's columns
    state_step: int = -1  # the step the checkpoint was taken at (-1: none)

    @property
    def last_step(self) -> int:
        return self.senses[-1].step if self.senses else 0


def _atomic_write(path: Path, data: bytes) -> None:
    write_atomic(path, data, mode=0o600)


# ----------------------------------------------------------------------------- graph state


def _tables(robot: Any) -> dict[str, Any]:
    """Every Table of the robot's graph, by a stable name."""
    g = robot.graph
    out: dict[str, Any] = {}
    for name, vs in g.vars.items():
        out[f"vars/{name}"] = vs.t
    for name, es in g.edges.items():
        out[f"edges/{name}"] = es.t
    for name, blk in g.blocks.items():
        out[f"blocks/{name}"] = blk.t
    return out


def snapshot(robot: Any) -> dict[str, np.ndarray]:
    """Every column of the robot's graph and its bookkeeping, as arrays."""
    arrays: dict[str, np.ndarray] = {"robot/t": np.array(robot.t)}
    for tname, table in _tables(robot).items():
        for col in table._spec:  # noqa: SLF001 - the journal knows Table's layout
            arrays[f"{tname}/{col}"] = np.array(table[col])
    exits = robot.exits
    if exits:
        ks = sorted(exits)
        arrays["robot/exits_k"] = np.array(ks, dtype=np.int64)
        arrays["robot/exits_T"] = np.stack([exits[k] for k in ks])
    return arrays


class RestoreError(ValueError):
    """The rebuilt graph does not have the structure of the checkpoint."""


def restore(robot: Any, arrays: dict[str, np.ndarray]) -> None:
    """Overwrite the robot's graph with a checkpoint of a graph of the same structure (the
    one replaying the same Sense messages builds). Raises RestoreError on any mismatch,
    before changing anything."""
    tables = _tables(robot)
    names = {k.rsplit("/", 1)[0] for k in arrays if not k.startswith("robot/")}
    if names != set(tables):
        raise RestoreError(f"tables differ: journal {sorted(names)}, graph {sorted(tables)}")
    for tname, table in tables.items():
        for col in table._spec:  # noqa: SLF001
            a = arrays.get(f"{tname}/{col}")
            if a is None or a.shape != table[col].shape:
                raise RestoreError(
                    f"{tname}/{col}: shape {None if a is None else a.shape}, "
                    f"graph {table[col].shape}"
                )
        if "key" in table._spec and not np.array_equal(arrays[f"{tname}/key"], table["key"]):  # noqa: SLF001
            raise RestoreError(f"{tname}: keys differ")
    if int(arrays["robot/t"]) != robot.t:
        raise RestoreError(f"robot step {int(arrays['robot/t'])} in the journal, {robot.t} rebuilt")
    for tname, table in tables.items():
        for col in table._spec:  # noqa: SLF001
            table[col][...] = arrays[f"{tname}/{col}"]
    for es in robot.graph.edges.values():
        es.invalidate()
    if "robot/exits_k" in arrays:
        robot.exits = {
            int(k): T.copy()
            for k, T in zip(arrays["robot/exits_k"], arrays["robot/exits_T"], strict=True)
        }


# ----------------------------------------------------------------------------- the journal


class Journal:
    """One robot's journal directory."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.meta: dict[str, Any] | None = None

    # -------------------------------------------------------------- reading
    def load(self, run: str) -> JournalState | None:
        """The journal's content if it belongs to run ``run`` and reads back whole, else
        None (a missing, foreign or damaged journal: the robot starts afresh)."""
        try:
            meta = json.loads((self.root / "journal.json").read_text())
            if meta.get("format") != FORMAT or meta.get("run") != run:
                return None
            st = JournalState(run=run, instance=str(meta["instance"]), robot=int(meta["robot"]))
            step = 1
            while (p := self._sense_path(step)).exists():
                try:  # a damaged file ends the replay there (the coordinator resends)
                    msg = P.decode(p.read_bytes())
                except P.ProtocolError:
                    break
                if not isinstance(msg, P.Sense) or msg.step != step or msg.robot != st.robot:
                    break
                st.senses.append(msg)
                step += 1
            sp = self.root / "state.npz"
            if sp.exists():
                with np.load(sp, allow_pickle=False) as z:
                    st.state = {k: z[k] for k in z.files}
                st.state_step = int(st.state["robot/t"])
                if st.state_step > st.last_step:  # a checkpoint beyond the sensing: unusable
                    st.state, st.state_step = None, -1
            return st
        except (OSError, ValueError, KeyError, P.ProtocolError):
            return None

    # -------------------------------------------------------------- writing
    def reset(self, run: str, instance: str, robot: int) -> None:
        """Start a new journal (wiping any other)."""
        for p in sorted(self.root.glob("sense/*.msgpack")):
            p.unlink()
        for name in ("state.npz", "journal.json"):
            (self.root / name).unlink(missing_ok=True)
        self.meta = {"format": FORMAT, "run": run, "instance": instance, "robot": robot}
        _atomic_write(self.root / "journal.json", json.dumps(self.meta).encode())

    def adopt(self, st: JournalState) -> None:
        """Continue writing an existing journal."""
        self.meta = {"format": FORMAT, "run": st.run, "instance": st.instance, "robot": st.robot}

    def add_sense(self, msg: P.Sense) -> None:
        _atomic_write(self._sense_path(msg.step), P.encode(msg))

    def save_state(self, robot: Any) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **snapshot(robot))
        _atomic_write(self.root / "state.npz", buf.getvalue())

    def _sense_path(self, step: int) -> Path:
        return self.root / "sense" / f"{step:06d}.msgpack"
