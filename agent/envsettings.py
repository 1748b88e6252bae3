"""``SWARM_*`` environment variables: the settings of containers (compose, stack).

Every process accepts its command-line options from the environment as well:
``--comm-loss 0.5`` is ``SWARM_COMM_LOSS=0.5``. A variable that names no option of any
process of the swarm fails at start, naming the variable and its value, and so does a
value that does not parse.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping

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
    # coordinator (every run option)
    "SWARM_ROBOTS",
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
    "SWARM_SENSOR",
    "SWARM_WINDOW",
    "SWARM_WINDOW_PRIOR",
    "SWARM_FAULTS",
    "SWARM_RUN_MODE",
    "SWARM_RATE",
    "SWARM_REPORT_TIMEOUT",
    "SWARM_FAULT_BACKEND",
}


#: Environment that keeps numpy's BLAS to one thread (set before numpy loads): one agent per
#: process, many processes per core.
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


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
    flag: str, dest: str, value: object, applied: Mapping[str, tuple[str, str, object]] | None
) -> str:
    """How to name a setting in an error message: ``SWARM_X='raw' (--x)`` when its value
    came from the environment, else ``--x``."""
    if applied and dest in applied:
        name, raw, parsed = applied[dest]
        if parsed == value:
            return f"{name}={raw!r} ({flag})"
    return flag
