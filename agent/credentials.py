"""Credentials of a run: one user name and password per identity of :mod:`protocol.access`,
made fresh for every run and kept in files only their owner can read.

A run's credential folder (``<out>/credentials``, mode 0700) holds::

    users.txt            the router's dictionary (``user:password`` per line, Zenoh's format)
    access.json          the router's access rules (:func:`protocol.access.access_control`)
    coordinator.json     {"user": "coordinator", "password": ...}
    operator.json        the same for ``swarm fault``
    robot-<i>.json       robot i's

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

from protocol.access import COORDINATOR, OPERATOR, access_control, robot_of_user, robot_user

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


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` created with mode 0600 (never readable by others, not
    even for a moment)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(path, 0o600)


def save(path: Path, cred: Credentials) -> Path:
    _write_private(path, json.dumps({"user": cred.user, "password": cred.password}) + "\n")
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


def make(folder: Path, n_robots: int, run: str | None = None) -> RunCredentials:
    """Fresh credentials for a run of ``n_robots`` in ``folder`` (made mode 0700; files
    of an earlier run there are replaced); with ``run``, its access rules too."""
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    users = [COORDINATOR, OPERATOR, *(robot_user(i) for i in range(n_robots))]
    out = RunCredentials(folder)
    lines = []
    for user in users:
        cred = Credentials(user, secrets.token_urlsafe(32))
        save(out.path(user), cred)
        lines.append(f"{cred.user}:{cred.password}\n")
    _write_private(out.users_file, "".join(lines))
    if run is not None:
        _write_private(out.access_file, json.dumps(access_control(run, n_robots), indent=1))
    return out
