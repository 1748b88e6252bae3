"""The command-line conventions of every program of the swarm (:class:`ArgumentParser`:
no prefix matching, each option's help with its default) and the ``SWARM_*`` environment
variables, the settings of containers (compose, stack).

Only the container entry points read ``SWARM_*``: ``swarm coordinator`` and ``swarm-agent``
take every command-line option from the environment as well (``--comm-loss 0.5`` is
``SWARM_COMM_LOSS=0.5``); a variable that names no option of any process of the swarm fails
at start, naming the variable and its value, and so does a value that does not parse. The
other commands do not read them (``swarm fault`` only ``SWARM_RUN`` and ``SWARM_ROUTER``, for
use in the coordinator's container).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from typing import Any


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to the help of every option that takes a value or is a
    switch, unless its help already says its default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (
            not action.option_strings
            or action.default is argparse.SUPPRESS
            or action.nargs == 0
            and not isinstance(action.default, bool)
            or "(default" in text
        ):
            return action.help
        return f"{text} (default: {show_default(action.default)})".lstrip()


def show_default(value: Any) -> str:
    """A default as the help shows it (``%`` escaped for argparse)."""
    if value is None or value == [] or value == ():
        shown = "none"
    elif isinstance(value, list | tuple):
        shown = ",".join(str(v) for v in value)
    else:
        shown = str(value)
    return shown.replace("%", "%%")


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with the swarm's conventions: no prefix matching of long
    options (``--robot 8`` is an error, not ``--robots 8``) and the :class:`HelpFormatter`;
    its subcommands' parsers are of this class too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def version() -> str:
    """The installed gbp-swarm's version."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("gbp-swarm")
    except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        return "unknown"


#: Every SWARM_* variable some process of the swarm reads.
KNOWN = {
    # agent
    "SWARM_RUN",
    "SWARM_ROUTER",
    "SWARM_CONNECT",
    "SWARM_MODE",
    "SWARM_LOG_DIR",
    "SWARM_WANT_ID",
    "SWARM_JOIN_TIMEOUT",
    "SWARM_BATCH_TIMEOUT",
    "SWARM_JOURNAL_DIR",
    "SWARM_OUT",
    "SWARM_ROUTER_TIMEOUT",
    "SWARM_HEALTH_FILE",
    "SWARM_CREDENTIALS",  # also the coordinator's
    "SWARM_CREDENTIALS_WAIT",
    "SWARM_BELIEF_CHECKS",
    "SWARM_PROCESSES",
    # coordinator (every run option)
    "SWARM_ROBOTS",
    "SWARM_PLACEMENT",
    "SWARM_STEPS",
    "SWARM_ITERS",
    "SWARM_SEED",
    "SWARM_CALIB",
    "SWARM_ROBUST",
    "SWARM_DROPOUT",
    "SWARM_OUTLIERS",
    "SWARM_LAMBDA_MAX",
    "SWARM_PAPER_LAMBDA",
    "SWARM_COMM_RANGE",
    "SWARM_COMM_LOSS",
    "SWARM_PARTITIONS",
    "SWARM_PATH_LOSS",
    "SWARM_SENSOR",
    "SWARM_WINDOW",
    "SWARM_WINDOW_PRIOR",
    "SWARM_FAULTS",
    "SWARM_RUN_MODE",
    "SWARM_RATE",
    "SWARM_REPORT_TIMEOUT",
    "SWARM_FAULT_BACKEND",
    "SWARM_CONFIG",
    "SWARM_RESUME",
}


#: Environment that keeps numpy's BLAS and numba's parallel kernels to one thread (set before
#: numpy and numba load): one agent per process, many processes per core, and a fork server
#: that never starts a thread pool before it forks.
ONE_THREAD = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


class EnvError(ValueError):
    pass


def check_unknown(env: Mapping[str, str] | None = None) -> None:
    env = os.environ if env is None else env
    for k, v in sorted(env.items()):
        if k.startswith("SWARM_") and k not in KNOWN:
            raise EnvError(f"{k}={v!r}: unknown setting (known: {', '.join(sorted(KNOWN))})")


def apply_env_defaults(
    parser: argparse.ArgumentParser,
    env: Mapping[str, str] | None = None,
    rename: dict[str, str] | None = None,
) -> dict[str, tuple[str, str, object]]:
    """Use ``SWARM_<DEST>`` as the default of each option of ``parser``.

    Returns, for every option set from the environment, ``dest -> (variable, raw value,
    parsed value)``, so that a later check can name the variable (see :func:`source`)."""
    env = os.environ if env is None else env
    rename = rename or {}
    applied: dict[str, tuple[str, str, object]] = {}
    for action in parser._actions:  # noqa: SLF001 - argparse has no public iterator
        if not action.option_strings or action.dest == "help":
            continue
        name = rename.get(action.dest, "SWARM_" + action.dest.upper())
        if name not in env:
            continue
        raw = env[name]
        try:
            if isinstance(action, argparse.BooleanOptionalAction) or action.nargs == 0:
                low = raw.strip().lower()
                if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                    raise ValueError("expected a boolean")
                value: object = low in ("1", "true", "yes", "on")
            elif action.type is not None:
                value = action.type(raw)
            else:
                value = raw
            if action.choices is not None and value not in action.choices:
                raise ValueError(f"expected one of {list(action.choices)}")
        except (TypeError, ValueError) as e:
            raise EnvError(f"{name}={raw!r}: invalid value ({e})") from None
        parser.set_defaults(**{action.dest: value})
        applied[action.dest] = (name, raw, value)
    return applied


def source(
    flag: str,
    dest: str,
    value: object,
    applied: Mapping[str, tuple[str, str | None, object]] | None,
) -> str:
    """How to name a setting in an error message: ``SWARM_X='raw' (--x)`` when its value
    came from the environment, ``--config 'f.yaml': x: value (--x)`` when it came from a
    scenario file (an entry whose raw value is None), else ``--x``."""
    if applied and dest in applied:
        name, raw, parsed = applied[dest]
        if parsed == value:
            return f"{name} ({flag})" if raw is None else f"{name}={raw!r} ({flag})"
    return flag
