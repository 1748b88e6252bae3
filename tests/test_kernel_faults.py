"""The kernel layer of the fault plane, live: two containers of the project's image on a
network of their own, the fault backend of compose (`DockerBackend`) setting a robot's
kernel, and the bytes that then get through, counted by the receiver.

Needs a Docker Engine; selected on purpose (pyproject's default `-m` excludes them):

    .venv/bin/python -m pytest -m "docker and slow" tests/test_kernel_faults.py
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from typing import Any

import pytest

from tests.test_compose import requires_docker

pytestmark = [pytest.mark.docker, pytest.mark.slow]

PORT = 5001
#: The receiver: one connection, read to its end; prints the bytes and the seconds from the
#: first byte to the last.
SINK = f"""
import socket, time
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("0.0.0.0", {PORT})); s.listen(1)
c, _ = s.accept(); n = 0; t0 = t1 = None
while True:
    b = c.recv(1 << 16)
    if not b:
        break
    t1 = time.monotonic(); t0 = t0 or t1; n += len(b)
print(n, (t1 or 0.0) - (t0 or 0.0))
"""
#: The sender: as fast as it may, for a number of seconds.
SOURCE = """
import socket, sys, time
host, port, secs = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
for _ in range(100):
    try:
        c = socket.create_connection((host, port), timeout=5); break
    except OSError:
        time.sleep(0.1)
buf, end = b"x" * 65536, time.monotonic() + secs
while time.monotonic() < end:
    c.sendall(buf)
c.shutdown(socket.SHUT_WR); c.recv(1); c.close()
"""


def measure(sender: Any, receiver: Any, secs: float) -> float:
    """The goodput [bit/s] of one TCP stream from ``sender`` to ``receiver`` (containers),
    as the receiver counts it."""
    got: dict[str, bytes] = {}
    sink = threading.Thread(
        target=lambda: got.update(out=receiver.exec_run(["python", "-c", SINK]).output)
    )
    sink.start()
    code, out = sender.exec_run(
        ["python", "-c", SOURCE, receiver.name, str(PORT), str(secs)], user="root"
    )
    sink.join(60.0)
    assert code == 0, out
    n, dt = got["out"].split()
    assert float(dt) > 0.5 * secs, got
    return 8.0 * int(n) / float(dt)


@pytest.fixture
def two_containers() -> Iterator[tuple[Any, Any]]:
    from coordinator.deploy.compose import DEFAULT_IMAGE, build_image, docker_client

    client = docker_client()
    try:  # any build of the image has tc, iptables and python: no rebuild for new sources
        client.images.get(DEFAULT_IMAGE)
    except Exception:  # noqa: BLE001 - missing
        build_image(DEFAULT_IMAGE, "auto", client, print)
    net = client.networks.create(f"gbp-kernel-test-{os.getpid()}", driver="bridge")
    made = []
    try:
        for name in ("a", "b"):
            made.append(
                client.containers.run(
                    DEFAULT_IMAGE,
                    ["python", "-c", "import time; time.sleep(600)"],
                    name=f"gbp-kernel-test-{os.getpid()}-{name}",
                    network=net.name,
                    cap_add=["NET_ADMIN"],
                    detach=True,
                )
            )
        yield made[0], made[1]
    finally:
        for c in made:
            c.remove(force=True)
        net.remove()


@requires_docker
def test_a_rate_fault_caps_one_robots_egress_at_its_rate(two_containers) -> None:
    """`rate:` through the backend that compose's coordinator uses: with a cap on A, A's
    stream to B is measured within 10 % of the cap (1 and 8 Mbit/s, 4 s each; TCP/IP headers
    take about 4.5 % of what the bucket counts), B's stream to A is not slowed (egress
    only), and once lifted A sends far faster again."""
    from coordinator.deploy.dockerfaults import DockerBackend

    a, b = two_containers
    backend = DockerBackend()
    ident = (a.name, 0)
    assert backend.probe(ident, 0)["rate"] in ("tbf", "netem")
    for rate in (1e6, 8e6):
        how = backend.set_kernel(0, ident, 0.0, 0.0, 0.0, rate)
        assert f"in {a.name}" in how and f"{rate:g}" in how, how
        got = measure(a, b, 4.0)
        print(f"cap {rate:g} bit/s: measured {got:.4g} bit/s ({got / rate:.3f})")
        assert 0.9 * rate <= got <= 1.05 * rate, (rate, got)
        back = measure(b, a, 1.0)
        assert back > 5 * rate, (rate, back)  # the other direction: no cap
    backend.set_kernel(0, ident, 0.0, 0.0, 0.0, 0.0)
    assert "qdisc tbf" not in a.exec_run(["tc", "qdisc", "show"]).output.decode()
    assert measure(a, b, 1.0) > 5 * 8e6
