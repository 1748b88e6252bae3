"""Credentials for a compose run, and which container is which robot.

``swarm compose-run`` makes a run's credentials (:mod:`agent.credentials`) in a private
folder outside every folder a container mounts, and splits it by who needs what::

    <secrets>/router/        users.txt, access.json   mounted read-only into the router
    <secrets>/router_a/ ...  two sites: the same for each site's router, with the run's
                             authority (ca.pem), its certificate and key, and (b) the
                             identity it connects to router_a with
    <secrets>/coordinator/   coordinator.json         mounted read-only into the coordinator
    <secrets>/operator.json                           for ``swarm fault`` on this host
    <secrets>/robots/        robot-<i>.json           never mounted: handed to one container each

After ``up`` it copies robot i's file into the i-th agent container (by compose's container
number) with the Docker API (``put_archive``, a tar of one folder mode 700 and one file mode
600), where the agent waits for it (``--credentials-wait``), and writes the placement
``{robot id: container name}`` into the run's folder. The coordinator's fault backend takes
containers from that placement, never from what a joiner declares. The folder is removed
when the run ends.
"""

from __future__ import annotations

import io
import json
import shutil
import tarfile
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent import credentials as creds
from agent.atomic import write_atomic
from agent.siblings import sibling_credentials
from coordinator.deploy.engines import COMPOSE, Engine
from protocol.access import router_user

#: Where an agent container finds its credentials (compose.secure.yaml's SWARM_CREDENTIALS).
IN_CONTAINER = Path("/tmp/gbp-credentials/robot.json")
PLACEMENT = "placement.json"


@dataclass(frozen=True)
class ComposeSecrets:
    folder: Path
    sites: int = 1

    @property
    def router(self) -> Path:
        return self.folder / "router"

    def site_router(self, site: int) -> Path:
        """The folder mounted into site ``site``'s router (``router`` with one site,
        ``router_a``, ``router_b``, ... with several: compose's service names)."""
        if self.sites == 1:
            return self.router
        return self.folder / router_user(site).replace("-", "_")

    @property
    def coordinator(self) -> Path:
        return self.folder / "coordinator"

    @property
    def operator(self) -> Path:
        return self.folder / "operator.json"

    def robot(self, rid: int) -> Path:
        return self.folder / "robots" / f"robot-{rid}.json"

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def make_secrets(run: str, n_robots: int, sites: int = 1) -> ComposeSecrets:
    """Fresh credentials of a compose run of ``n_robots`` over ``sites`` routers, split as
    the module says."""
    root = Path(tempfile.mkdtemp(prefix=f"gbp-swarm-{run}-"))  # mode 700
    rc = creds.make(root / "all", n_robots, run=run, sites=sites)
    out = ComposeSecrets(root, sites)
    routers = [out.site_router(k) for k in range(sites)]
    for sub in (*routers, out.coordinator, out.folder / "robots"):
        sub.mkdir(mode=0o700)
    for k, folder in enumerate(routers):
        for f in (rc.users_file, rc.access_file):
            shutil.copy2(f, folder / f.name)
        if sites > 1:
            tls = rc.tls(k)
            for f in (tls.ca, tls.cert, tls.key):
                shutil.copy2(f, folder / f.name)
            if k > 0:  # it connects to router_a
                shutil.copy2(rc.router(k), folder / rc.router(k).name)
    shutil.move(rc.coordinator, out.coordinator / rc.coordinator.name)
    shutil.move(rc.operator, out.operator)
    for i in range(n_robots):
        shutil.move(rc.robot(i), out.robot(i))
    shutil.rmtree(rc.folder)
    return out


def credentials_tar(path: Path, inside: Path = IN_CONTAINER) -> bytes:
    """A tar of ``inside``'s folder (mode 700) holding ``path``'s bytes as ``inside``'s
    file (mode 600, root's), to extract at ``/``'s level of ``inside.parent.parent``."""
    buf = io.BytesIO()
    data = path.read_bytes()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        d = tarfile.TarInfo(inside.parent.name)
        d.type, d.mode, d.mtime = tarfile.DIRTYPE, 0o700, int(time.time())
        tar.addfile(d)
        f = tarfile.TarInfo(f"{inside.parent.name}/{inside.name}")
        f.size, f.mode, f.mtime = len(data), 0o600, int(time.time())
        tar.addfile(f, io.BytesIO(data))
    return buf.getvalue()


def agent_containers(
    client: Any, project: str, n: int, timeout: float = 120.0, engine: Engine = COMPOSE
) -> list[Any]:
    """The project's ``n`` running or exited agent containers in the order of their service
    (``agent``, ``agent_a``, ``agent_b``) and number within it; RuntimeError after
    ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        found = [
            c
            for c in client.containers.list(all=True, filters={"label": engine.label(project)})
            if engine.service(c, project).startswith("agent")
        ]
        if len(found) >= n:
            return sorted(found, key=lambda c: (engine.service(c, project), engine.number(c)))[:n]
        if time.monotonic() > deadline:
            raise RuntimeError(f"project {project}: {len(found)} of {n} agent containers")
        time.sleep(0.5)


def hand_out(
    client: Any,
    project: str,
    secrets: ComposeSecrets,
    n: int,
    engine: Engine = COMPOSE,
    per_container: int = 1,
) -> dict[int, str]:
    """Robot i's credentials into the i-th agent container, or with ``per_container`` K,
    into container i // K as its child i % K's file (:func:`agent.siblings.sibling_credentials`);
    the placement."""
    placement: dict[int, str] = {}
    containers = agent_containers(client, project, n // per_container, engine=engine)
    for rid in range(n):
        c = containers[rid // per_container]
        inside = IN_CONTAINER
        if per_container > 1:
            inside = sibling_credentials(IN_CONTAINER, rid % per_container)
        tar = credentials_tar(secrets.robot(rid), inside)
        if not c.put_archive(str(inside.parent.parent), tar):
            raise RuntimeError(f"container {c.name}: the credentials of robot {rid} not copied")
        placement[rid] = c.name
    return placement


def write_placement(out: Path, placement: dict[int, str]) -> Path:
    """``out/placement.json``, written whole (a temporary name, then renamed)."""
    doc = json.dumps({str(k): v for k, v in placement.items()}, indent=1) + "\n"
    return write_atomic(out / PLACEMENT, doc.encode())


def read_placement(path: Path) -> dict[int, str] | None:
    """The placement file's robots and containers; None while it does not exist."""
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    return {int(k): str(v) for k, v in doc.items()}
