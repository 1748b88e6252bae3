"""Credentials of a run: one user name and password per identity of :mod:`protocol.access`,
made fresh for every run and kept in files only their owner can read.

A run's credential folder (``<out>/credentials``, mode 0700) holds::

    users.txt            the router's dictionary (``user:password`` per line, Zenoh's format)
    access.json          the router's access rules (:func:`protocol.access.access_control`)
    coordinator.json     {"user": "coordinator", "password": ...}
    operator.json        the same for ``swarm fault``
    robot-<i>.json       robot i's
    router-<s>.json      with several sites: site s's router, towards the others
    tls/                 with several sites: the run's authority and each router's
                         certificate and key (:mod:`agent.certificates`)

every file mode 0600. Passwords are 32 random bytes from :mod:`secrets` (URL-safe base64).
They live only there: never in an image, an environment variable or the repository.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from agent import certificates
from agent.atomic import write_private
from protocol.access import (
    COORDINATOR,
    OPERATOR,
    access_control,
    robot_of_user,
    robot_user,
    router_user,
)

USERS_FILE = "users.txt"
ACCESS_FILE = "access.json"
_MAX_BYTES = 4096


class CredentialsError(ValueError):
    """A credentials file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Credentials:
    """One identity: its Zenoh user name and password."""

    user: str
    password: str

    @property
    def robot(self) -> int | None:
        """The robot these credentials speak for (None: coordinator or operator)."""
        return robot_of_user(self.user)

    def usrpwd(self) -> dict[str, str]:
        """Zenoh's ``transport.auth.usrpwd`` block for a client."""
        return {"user": self.user, "password": self.password}


def save(path: Path, cred: Credentials) -> Path:
    write_private(path, json.dumps({"user": cred.user, "password": cred.password}) + "\n")
    return path


def load(path: str | Path) -> Credentials:
    """Read a credentials file; CredentialsError naming the file and the field if it is
    unreadable, readable by others than its owner, or not ``{"user": ..., "password": ...}``."""
    p = Path(path)
    try:
        st = p.stat()
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise CredentialsError(
                f"credentials {p}: mode {stat.S_IMODE(st.st_mode):o} lets others read it "
                "(must be 600)"
            )
        if st.st_size > _MAX_BYTES:
            raise CredentialsError(f"credentials {p}: {st.st_size} bytes, not a credentials file")
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CredentialsError(f"credentials {p}: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise CredentialsError(f"credentials {p}: not JSON ({e.msg})") from None
    if not isinstance(doc, dict):
        raise CredentialsError(f"credentials {p}: expected an object, got {type(doc).__name__}")
    for field in ("user", "password"):
        v = doc.get(field)
        if not isinstance(v, str) or not v or ":" in v or "\n" in v:
            raise CredentialsError(f"credentials {p}: {field}: expected a non-empty string")
    return Credentials(doc["user"], doc["password"])


@dataclass(frozen=True)
class RunCredentials:
    """A run's credential folder (see the module's docstring)."""

    folder: Path

    @property
    def users_file(self) -> Path:
        return self.folder / USERS_FILE

    @property
    def access_file(self) -> Path:
        return self.folder / ACCESS_FILE

    def path(self, user: str) -> Path:
        return self.folder / f"{user}.json"

    def robot(self, rid: int) -> Path:
        return self.path(robot_user(rid))

    @property
    def coordinator(self) -> Path:
        return self.path(COORDINATOR)

    @property
    def operator(self) -> Path:
        return self.path(OPERATOR)

    def router(self, site: int) -> Path:
        return self.path(router_user(site))

    def tls(self, site: int) -> certificates.TlsFiles:
        """Site ``site``'s router's authority, certificate and key."""
        d, name = self.folder / "tls", router_user(site)
        return certificates.TlsFiles(d / certificates.CA_FILE, d / f"{name}.pem", d / f"{name}.key")


def make(folder: Path, n_robots: int, run: str | None = None, sites: int = 1) -> RunCredentials:
    """Fresh credentials for a run of ``n_robots`` in ``folder`` (made mode 0700; files
    of an earlier run there are replaced); with ``run``, its access rules too. With
    ``sites`` > 1, an identity and a TLS certificate for each site's router, whose
    certificate names it (``router-a``) as host as well as ``localhost`` and 127.0.0.1."""
    if sites < 1:
        raise ValueError(f"sites: must be at least 1, got {sites}")
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    routers = [router_user(s) for s in range(sites)] if sites > 1 else []
    users = [COORDINATOR, OPERATOR, *(robot_user(i) for i in range(n_robots)), *routers]
    out = RunCredentials(folder)
    lines = []
    for user in users:
        cred = Credentials(user, secrets.token_urlsafe(32))
        save(out.path(user), cred)
        lines.append(f"{cred.user}:{cred.password}\n")
    write_private(out.users_file, "".join(lines))
    if run is not None:
        acl = access_control(run, n_robots, sites)
        write_private(out.access_file, json.dumps(acl, indent=1))
    if routers:
        tls = folder / "tls"
        tls.mkdir(mode=0o700, exist_ok=True)
        certificates.make(tls, {r: [r, "localhost", "127.0.0.1"] for r in routers})
    return out
