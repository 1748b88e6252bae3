"""The ``swarm`` command line: one module per command (:mod:`coordinator.cli.sim`, ...); the
options they share are in :mod:`coordinator.cli.options`, scenario files (``--config``) in
:mod:`coordinator.cli.configfile`, the optional dependencies' checks in
:mod:`coordinator.cli.extras`."""

from __future__ import annotations

import os
import sys

from agent.envsettings import ArgumentParser, EnvError, apply_env_defaults, check_unknown, version
from coordinator.cli import compose, configfile, extras, logs, mrclam, run, sim
from coordinator.cli.options import ConfigError

DESCRIPTION = (
    "gbp-swarm: distributed multi-robot localisation and extrinsic calibration by Gaussian "
    "Belief Propagation, run in this process, as an emulator (one OS process per robot over "
    "Zenoh), in containers, or on the UTIAS MR.CLAM dataset."
)
EPILOG = (
    "`swarm COMMAND --help` lists a command's options. Settings: flags, or a scenario file "
    "(--config FILE, YAML or TOML, or a run's results.json) that flags override. SWARM_* "
    "environment variables are read only by the container entry points (swarm coordinator, "
    "swarm-agent)."
)
#: The commands that run a swarm here, which a SWARM_* variable in the shell does not set.
RUNS = ("sim", "run", "compose-run", "mrclam")
ENV_RENAME = {"connect": "SWARM_ROUTER", "zenoh_mode": "SWARM_MODE"}


def parser() -> tuple[ArgumentParser, dict[str, ArgumentParser]]:
    """The ``swarm`` parser, and each command's parser by name."""
    p = ArgumentParser(prog="swarm", description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--version", action="version", version=f"swarm (gbp-swarm) {version()}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    sim.add(sub)
    run.add(sub)
    mrclam.add(sub)
    compose.add(sub)
    logs.add(sub)
    return p, sub.choices


def command_of(argv: list[str]) -> str | None:
    """The command named in ``argv`` (the top-level parser has only switches)."""
    return next((x for x in argv if not x.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p, commands = parser()
    cmd = command_of(argv)
    applied: dict = {}
    try:
        if cmd == "coordinator":  # a container entry point: SWARM_* are its settings
            check_unknown()
            applied = apply_env_defaults(commands[cmd], rename=ENV_RENAME)
        a = p.parse_args(argv)
        if getattr(a, "config", None) is not None:
            sp = commands[a.cmd]
            scenario = configfile.settings(a.cmd, sp, a.config)
            sp.set_defaults(**scenario.values)
            if a.cmd == "coordinator":  # the environment overrides the file
                applied = apply_env_defaults(sp, rename=ENV_RENAME)
            applied = scenario.sources() | applied
            a = p.parse_args(argv)
    except (EnvError, ConfigError) as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    if a.cmd in RUNS:
        ignored = sorted(k for k in os.environ if k.startswith("SWARM_"))
        if ignored:
            print(
                f"swarm {a.cmd}: not read: {', '.join(ignored)} (SWARM_* variables set only "
                "the container entry points swarm coordinator and swarm-agent; use the "
                "options or --config)",
                file=sys.stderr,
            )
    a.env_sources = applied
    a.connect_from_env = None
    if getattr(a, "connect", "absent") is None:
        a.connect = ["tcp/127.0.0.1:7447"]
    elif isinstance(getattr(a, "connect", None), str):
        if "connect" in applied and applied["connect"][2] == a.connect:
            a.connect_from_env = applied["connect"][0]
        a.connect = [e for e in a.connect.split(",") if e]
    from coordinator.runtime.faults import FaultError

    try:
        extras.check(a)
        return int(a.func(a) or 0)
    except (ConfigError, FaultError) as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"swarm: invalid setting: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
