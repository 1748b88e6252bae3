"""The ``swarm`` command line.

``swarm sim``     the whole swarm in this process (fast path; ``--solver gbp|lm``)
``swarm run``     the emulator: a coordinator and N ``swarm-agent`` processes over Zenoh
``swarm mrclam``  real data: UTIAS MR.CLAM in SE(2), sliding-window GBP (paper Table II)
``swarm compose-run``  the emulator in containers: router, coordinator, N agents, faults
``swarm fault``   inject a fault into a running swarm by hand

One module per command (:mod:`coordinator.cli.sim`, ...); the options they share are in
:mod:`coordinator.cli.options`.
"""

from __future__ import annotations

import argparse
import sys

from agent.envsettings import EnvError, apply_env_defaults, check_unknown
from coordinator.cli import compose, mrclam, run, sim
from coordinator.cli.options import ConfigError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sim.add(sub)
    pc = run.add(sub)
    mrclam.add(sub)
    compose.add(sub)
    try:
        check_unknown()
        applied = apply_env_defaults(
            pc, rename={"connect": "SWARM_ROUTER", "zenoh_mode": "SWARM_MODE"}
        )
    except EnvError as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    a = p.parse_args(argv)
    a.env_sources = applied if a.cmd == "coordinator" else {}
    a.connect_from_env = None
    if getattr(a, "connect", "absent") is None:
        a.connect = ["tcp/127.0.0.1:7447"]
    elif isinstance(getattr(a, "connect", None), str):
        if "connect" in applied and applied["connect"][2] == a.connect:
            a.connect_from_env = applied["connect"][0]
        a.connect = [e for e in a.connect.split(",") if e]
    from coordinator.runtime.faults import FaultError

    try:
        return int(a.func(a) or 0)
    except (ConfigError, FaultError) as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"swarm: invalid setting: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
