"""Optional dependencies (pyproject's extras): a command checks, before it starts, that the
extras its options need are installed, and names the command that installs them.

A new optional dependency: its extra in pyproject.toml, its modules in :data:`EXTRAS`, and
what needs it in :data:`NEEDS` (tests/test_cli.py checks :data:`EXTRAS` against pyproject).
"""

from __future__ import annotations

import argparse
import importlib.util
from collections.abc import Callable

from coordinator.cli.options import ConfigError

#: Each extra of pyproject.toml (but ``dev``): the top-level modules it provides.
EXTRAS: dict[str, tuple[str, ...]] = {
    "lm": ("gtsam",),
    "viz": ("matplotlib",),
    "ros2": ("rosbags", "mcap"),
    "view": ("rerun",),
}

#: What needs an extra: (what, whether the parsed command line needs it, the extra).
NEEDS: list[tuple[str, Callable[[argparse.Namespace], bool], str]] = [
    ("swarm sim --solver lm", lambda a: a.cmd == "sim" and a.solver == "lm", "lm"),
    ("swarm mrclam (trajectories.png)", lambda a: a.cmd == "mrclam", "viz"),
    ("--mcap", lambda a: getattr(a, "mcap", None) is not None, "ros2"),
    ("--ros2", lambda a: bool(getattr(a, "ros2", None)), "ros2"),
    ("--rerun", lambda a: bool(getattr(a, "rerun", False)), "view"),
    ("--rerun-connect", lambda a: getattr(a, "rerun_connect", None) is not None, "view"),
    ("--rerun-save", lambda a: getattr(a, "rerun_save", None) is not None, "view"),
]


class MissingExtraError(ConfigError):
    """An optional dependency is not installed; the message says how to install it."""


def missing(extra: str) -> list[str]:
    """The modules of ``extra`` that are not installed."""
    return [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]


def require(extra: str, what: str) -> None:
    """MissingExtraError unless every module of ``extra`` is installed."""
    gone = missing(extra)
    if gone:
        raise MissingExtraError(
            f"{what} needs {', '.join(gone)}, which is not installed: "
            f"pip install 'gbp-swarm[{extra}]'"
        )


def check(a: argparse.Namespace) -> None:
    """Every extra the parsed command line ``a`` needs (MissingExtraError for the first one
    missing)."""
    for what, needs, extra in NEEDS:
        if needs(a):
            require(extra, what)
