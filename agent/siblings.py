"""Several robots from one ``swarm-agent`` command (``--processes K``, ``SWARM_PROCESSES``):
one container can hold K robots, each still its own OS process with its own Zenoh session.

The command imports everything and loads the compiled kernels once (:mod:`agent.warmup`),
then forks K children, as :mod:`agent.forkserver` does for ``swarm
run``; they share the pages none of them writes. Child ``k`` (0..K-1) runs the agent with
its own paths: the credentials ``robot.json`` become ``robot-<k>.json`` in the same folder
(``swarm compose-run --agents-per-container K`` hands each container K robots' files by
those names) and the journal folder gets a subfolder ``<k>``. The parent opens no Zenoh
session; it passes SIGTERM and SIGINT on to its children, waits for all of them and exits
with the first non-zero exit code among theirs (0 if every one ended well)."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

Config = TypeVar("Config", bound=Any)  # agent.node.AgentConfig


def sibling_credentials(path: Path, k: int) -> Path:
    """Child ``k``'s credentials file beside ``path``: ``robot.json`` -> ``robot-<k>.json``."""
    return path.with_name(f"{path.stem}-{k}{path.suffix}")


def as_sibling(cfg: Config, k: int) -> Config:
    """``cfg`` for child ``k`` of a command that runs several robots."""
    changes: dict[str, object] = {"processes": 1}
    if cfg.credentials_file is not None:
        changes["credentials_file"] = sibling_credentials(cfg.credentials_file, k)
    if cfg.journal_dir is not None:
        changes["journal_dir"] = cfg.journal_dir / str(k)
    return dataclasses.replace(cfg, **changes)


def _exit_code(status: int) -> int:
    return 128 + os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def run(n: int, child: Callable[[int], int]) -> int:
    """Fork ``n`` children, child ``k`` running ``child(k)`` (its exit code), after the
    imports and kernels are loaded here once; wait for all of them."""
    from agent.warmup import main as warm  # the caller has imported everything else

    warm(quiet=True)  # the kernels, loaded once for all the children

    pids: list[int] = []
    for k in range(n):
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                code = child(k)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except BaseException:  # noqa: BLE001 - report, never return into the parent's loop
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        pids.append(pid)

    def forward(signum: int, _frame: object) -> None:
        for p in pids:
            try:
                os.kill(p, signum)
            except ProcessLookupError:
                pass

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    codes: dict[int, int] = {}
    while len(codes) < n:
        try:
            pid, status = os.wait()
        except ChildProcessError:
            break
        codes[pid] = _exit_code(status)
    bad = [codes[p] for p in pids if codes.get(p, 1) != 0]
    return bad[0] if bad else 0
