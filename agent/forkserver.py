"""Agents forked from one warmed parent: how ``swarm run`` starts its robots on Linux.

Starting ``python -m agent.node`` N times makes every process import numpy, scipy,
pydantic, numba and zenoh and load the cached kernels again (about 1.5 s of CPU each: 34 s
before the first step at N = 64 on 2 cores). Instead one fork server,
``python -m agent.forkserver``, imports all of it once (:mod:`agent.preload`) and forks
each agent from itself; the child runs :func:`agent.node.main` with the arguments of the
``swarm-agent`` command. Every agent is still its own OS process with its own Zenoh
session, opened after the fork (the server never opens one, so no Zenoh runtime thread is
forked), and shares with its siblings only the pages neither writes (code, loaded kernels).

The server speaks JSON lines. On its stdin, one request per agent::

    {"argv": [...], "stderr": "<file>", "env": {...}}

On its stdout, ``{"pid": P}`` answers each request in order (or ``{"error": "..."}``) and
``{"exit": P, "code": C}`` reports a child that ended (``C`` as
:attr:`subprocess.Popen.returncode`: negative for a signal). When its stdin closes (the
coordinator ended, however it ended) it sends SIGTERM to the children still running,
reaps them for up to 5 s and exits.

:class:`ForkServer` is the coordinator's side and :class:`ForkedAgent` gives one child the
part of :class:`subprocess.Popen`'s interface that the launcher and the fault injector use
(``pid``, ``poll``, ``wait``, ``send_signal``, ``terminate``, ``kill``), so the two ways of
starting agents are interchangeable.
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any


def available() -> bool:
    """Forking a process that has numpy loaded is safe on Linux (not on macOS)."""
    return sys.platform.startswith("linux")


# ----------------------------------------------------------------------------- server side


def _exit_code(status: int) -> int:
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def _run_child(req: dict[str, Any]) -> int:
    """In the forked child: own session (a terminal's Ctrl-C reaches the coordinator only,
    as with ``start_new_session``), the requested environment, stdin and stdout on
    /dev/null, stderr appended to the requested file; then ``swarm-agent``."""
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    os.environ.clear()
    os.environ.update(req["env"])
    devnull = os.open(os.devnull, os.O_RDWR)
    err = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)
    os.dup2(err, 2)
    os.close(devnull)
    os.close(err)
    sys.stdin = open(0, closefd=False)  # noqa: SIM115
    sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
    from agent.node import main

    return main(list(req["argv"]))


def _request(line: bytes) -> dict[str, Any] | str:
    """A parsed request, or the reason it is not one."""
    try:
        req = json.loads(line)
        if not isinstance(req, dict):
            raise ValueError("not an object")
        if not isinstance(req.get("argv"), list) or not isinstance(req.get("env"), dict):
            raise ValueError("argv must be a list and env an object")
        if not isinstance(req.get("stderr"), str):
            raise ValueError("stderr must be a file name")
        return req
    except ValueError as e:
        return f"bad request: {e}"


def _fork(req: dict[str, Any], children: set[int], say: Any) -> None:
    sys.stdout.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            code = _run_child(req)
        except SystemExit as e:  # argparse's errors, sys.exit in the agent
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:  # noqa: BLE001 - report, never return into the server loop
            traceback.print_exc()
        finally:
            sys.stderr.flush()
            os._exit(code)
    children.add(pid)
    say({"pid": pid})


def serve() -> None:
    """The fork server's loop (``python -m agent.forkserver``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the coordinator decides when we stop
    import agent.preload  # noqa: F401

    out = sys.stdout
    children: set[int] = set()

    def say(obj: dict[str, Any]) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    def reap() -> None:
        for pid in list(children):
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                children.discard(pid)
                say({"exit": pid, "code": _exit_code(status)})

    say({"ready": os.getpid()})
    fd = sys.stdin.fileno()
    buf = b""
    eof = False
    while not eof:
        readable, _, _ = select.select([fd], [], [], 0.05)
        reap()
        if not readable:
            continue
        chunk = os.read(fd, 1 << 16)
        eof = not chunk
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            req = _request(line)
            if isinstance(req, str):
                say({"error": req})
                continue
            _fork(req, children, say)
    for pid in children:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + 5.0
    while children and time.monotonic() < deadline:
        reap()
        time.sleep(0.05)
    for pid in children:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ----------------------------------------------------------------------------- client side


class ForkServerError(RuntimeError):
    """The fork server did not start, refused a request or went away."""


class ForkServer:
    """The coordinator's handle on one fork server process (started on first use)."""

    def __init__(self, start_timeout_s: float = 120.0) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "agent.forkserver"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lock = threading.Lock()  # one request at a time
        self._cond = threading.Condition()
        self._replies: list[dict[str, Any]] = []
        self._exits: dict[int, int] = {}
        self._ready = False
        self._reader = threading.Thread(target=self._read, name="forkserver", daemon=True)
        self._reader.start()
        with self._cond:
            ok = self._cond.wait_for(lambda: self._ready or self._gone(), start_timeout_s)
        if not ok or not self._ready:
            self.close()
            raise ForkServerError(f"the fork server did not start in {start_timeout_s:g} s")

    def _gone(self) -> bool:
        return self._proc.poll() is not None and not self._reader.is_alive()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            msg = json.loads(line)
            with self._cond:
                if "exit" in msg:
                    self._exits[int(msg["exit"])] = int(msg["code"])
                elif "ready" in msg:
                    self._ready = True
                else:
                    self._replies.append(msg)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def alive(self) -> bool:
        return self._proc.poll() is None

    def fork(self, argv: list[str], stderr_path: Path, env: dict[str, str]) -> int:
        """Fork one agent with these ``swarm-agent`` arguments; returns its pid."""
        return self.request({"argv": list(argv), "stderr": str(stderr_path), "env": dict(env)})

    def request(self, req: dict[str, Any]) -> int:
        """Send one request as it is; returns the new child's pid or raises
        :class:`ForkServerError` with the server's reason."""
        with self._lock:
            assert self._proc.stdin is not None
            try:
                self._proc.stdin.write(json.dumps(req) + "\n")
                self._proc.stdin.flush()
            except (BrokenPipeError, OSError) as e:
                raise ForkServerError(f"the fork server is gone: {e}") from e
            with self._cond:
                if not self._cond.wait_for(
                    lambda: self._replies or not self._reader.is_alive(), 30.0
                ):
                    raise ForkServerError("the fork server did not answer in 30 s")
                if not self._replies:
                    raise ForkServerError("the fork server is gone")
                msg = self._replies.pop(0)
        if "pid" not in msg:
            raise ForkServerError(str(msg.get("error", msg)))
        return int(msg["pid"])

    def exit_code(self, pid: int) -> int | None:
        with self._cond:
            return self._exits.get(pid)

    def wait_exit(self, pid: int, timeout: float | None) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: pid in self._exits or not self._reader.is_alive(), timeout)
            return self._exits.get(pid)

    def close(self) -> None:
        """Close the server's stdin: it stops its remaining children and exits."""
        try:
            if self._proc.stdin is not None:
                self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


_server: ForkServer | None = None
_server_lock = threading.Lock()


def server() -> ForkServer:
    """This process's fork server, started on first use and stopped at exit."""
    global _server
    with _server_lock:
        if _server is None or not _server.alive():
            _server = ForkServer()
            atexit.register(_server.close)
        return _server


class ForkedAgent:
    """One agent forked by the fork server, with the ``Popen`` methods the launcher uses."""

    def __init__(self, argv: list[str], stderr_path: Path, env: dict[str, str]) -> None:
        self._server = server()
        self.args = list(argv)
        self.pid = self._server.fork(self.args, stderr_path, env)

    def poll(self) -> int | None:
        return self._server.exit_code(self.pid)

    def wait(self, timeout: float | None = None) -> int:
        code = self._server.wait_exit(self.pid, timeout)
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        return code

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


if __name__ == "__main__":
    serve()
