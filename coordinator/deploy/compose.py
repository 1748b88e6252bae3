"""The emulator in containers (``swarm compose-run``): the image, the compose project, the
coordinator's log followed, every container's peak memory, the run's files kept.

``swarm compose-run`` takes the options of ``swarm run`` plus ``--faults FILE``: it checks
every setting and the schedule first (failing at once, naming the bad one), builds the
image if needed (``docker/build-image.sh``), brings up a compose project of its own (router,
coordinator told to wait for N joins, N agents; with ``--sites 2`` two networks with a
router each, the routers connected), follows the coordinator's log, samples every
container's peak memory, waits for the end, keeps every log under ``--out DIR`` (the agents'
JSON lines, the coordinator's log, results.json, and the containers' output in
compose.log), prints the report of ``swarm run`` and tears the project down: on success,
on failure and on Ctrl-C.

``swarm fault KIND VALUE [--for N] [--at STEP] ...`` asks the coordinator of a running
swarm (a query on ``swarm/<run>/ctl/fault``) to apply one fault; it answers with the step
it will be applied at, or why not. Inside compose:
``docker compose -p PROJECT exec coordinator swarm fault kill 3``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_IMAGE = "gbp-swarm:latest"
COMPOSE_FILES = {1: "compose.yaml", 2: "compose.two-sites.yaml"}


class ComposeError(RuntimeError):
    pass


# ----------------------------------------------------------------------------- docker bits


def compose_command() -> list[str]:
    """``docker compose`` (the v2 plugin) if it works, else ``docker-compose`` (v1)."""
    try:
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if r.returncode == 0:
            return ["docker", "compose"]
    except (OSError, subprocess.TimeoutExpired):
        pass
    exe = shutil.which("docker-compose")
    if exe:
        return [exe]
    raise ComposeError("neither `docker compose` nor `docker-compose` is installed")


def docker_client() -> Any:
    import docker

    try:
        c = docker.from_env(timeout=120)
        c.ping()
        return c
    except Exception as e:  # noqa: BLE001
        raise ComposeError(f"the Docker Engine does not answer: {e}") from None


def image_sources_label(client: Any, image: str) -> str | None:
    try:
        return client.images.get(image).labels.get("gbp-swarm.sources")
    except Exception:  # noqa: BLE001 - missing image
        return None


def build_image(image: str, mode: str, client: Any, log: Callable[[str], None]) -> float:
    """Run docker/build-image.sh (cached: cheap when nothing changed); returns seconds."""
    if mode == "never":
        if image_sources_label(client, image) is None and not _image_exists(client, image):
            raise ComposeError(f"--build never: image {image} does not exist")
        return 0.0
    if mode == "auto" and _image_exists(client, image) and not _sources_changed(client, image):
        return 0.0
    script = ROOT / "docker" / "build-image.sh"
    if not script.exists():
        raise ComposeError(f"{script} not found: build the image {image} by hand")
    log(f"building {image} (docker/build-image.sh)")
    t0 = time.perf_counter()
    r = subprocess.run(["bash", str(script), "--tag", image], capture_output=True, text=True)
    if r.returncode != 0:
        raise ComposeError(f"docker/build-image.sh failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def _image_exists(client: Any, image: str) -> bool:
    try:
        client.images.get(image)
        return True
    except Exception:  # noqa: BLE001
        return False


def _sources_changed(client: Any, image: str) -> bool:
    """True if the project's sources differ from those the image was built from (the
    same stamp build-image.sh computes: the package files git knows, names and content)."""
    import hashlib

    label = image_sources_label(client, image)
    if label is None:
        return True
    try:
        files = subprocess.run(
            [
                "git",
                "ls-files",
                "-co",
                "--exclude-standard",
                "--",
                "pyproject.toml",
                "setup.cfg",
                "setup.py",
                "MANIFEST.in",
                "README.md",
                "README.rst",
                "LICENSE",
                "agent",
                "coordinator",
                "experiments",
                "protocol",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return True
    files = sorted({f for f in files if (ROOT / f).is_file()})
    h = hashlib.sha256()
    h.update("".join(f + "\n" for f in files).encode())
    for f in files:
        h.update((ROOT / f).read_bytes())
    return h.hexdigest() != label


def peak_memory_bytes(container: Any) -> int | None:
    """The container's peak memory so far: cgroup v1 ``memory.max_usage_in_bytes`` or v2
    ``memory.peak`` read on the host (cgroupfs or systemd driver), else the Engine API's
    ``memory_stats.max_usage``."""
    cid = container.id
    for p in (
        f"/sys/fs/cgroup/memory/docker/{cid}/memory.max_usage_in_bytes",
        f"/sys/fs/cgroup/memory/system.slice/docker-{cid}.scope/memory.max_usage_in_bytes",
        f"/sys/fs/cgroup/system.slice/docker-{cid}.scope/memory.peak",
        f"/sys/fs/cgroup/docker/{cid}/memory.peak",
    ):
        try:
            return int(Path(p).read_text().strip())
        except (OSError, ValueError):
            continue
    try:
        st = container.stats(stream=False)
        return int(st.get("memory_stats", {}).get("max_usage") or 0) or None
    except Exception:  # noqa: BLE001
        return None


class MemorySampler(threading.Thread):
    """Samples every container of a compose project every ``period`` seconds and keeps the
    largest peak seen per container (a container's cgroup vanishes when it exits)."""

    def __init__(self, client: Any, project: str, period: float = 2.0) -> None:
        super().__init__(name="memory-sampler", daemon=True)
        self.client, self.project, self.period = client, project, period
        self.peaks: dict[str, dict[str, Any]] = {}
        self._stop = threading.Event()

    def run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.period)

    def sample(self) -> None:
        try:
            cs = self.client.containers.list(
                filters={"label": f"com.docker.compose.project={self.project}"}
            )
        except Exception:  # noqa: BLE001
            return
        for c in cs:
            b = peak_memory_bytes(c)
            if b is None:
                continue
            rec = self.peaks.setdefault(
                c.name, {"service": c.labels.get("com.docker.compose.service", "?"), "peak": 0}
            )
            rec["peak"] = max(rec["peak"], b)

    def stop(self) -> None:
        self._stop.set()
        self.sample()


# ----------------------------------------------------------------------------- compose-run


def run_name_of(out: Path) -> str:
    name = out.resolve().name
    if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise ComposeError(
            f"--out={str(out)!r}: the folder's name {name!r} is the run's name and must match "
            "[A-Za-z0-9_-]+"
        )
    return name


def swarm_env(a: argparse.Namespace, run: str, faults_in_container: str | None) -> dict[str, str]:
    """The SWARM_* settings of the coordinator, from compose-run's options."""

    def b(v: bool) -> str:
        return "true" if v else "false"

    env = {
        "SWARM_RUN": run,
        "SWARM_ROBOTS": str(a.robots),
        "SWARM_STEPS": str(a.steps),
        "SWARM_ITERS": str(a.iters),
        "SWARM_SEED": str(a.seed),
        "SWARM_CALIB": b(a.calib),
        "SWARM_ROBUST": b(a.robust),
        "SWARM_DROPOUT": repr(a.dropout),
        "SWARM_OUTLIERS": repr(a.outliers),
        "SWARM_LAMBDA_MAX": repr(a.lambda_max),
        "SWARM_PAPER_LAMBDA": b(a.paper_lambda),
        "SWARM_COMM_LOSS": repr(a.comm_loss),
        "SWARM_SENSOR": a.sensor,
        "SWARM_RUN_MODE": a.mode,
        "SWARM_RATE": repr(a.rate),
        "SWARM_JOIN_TIMEOUT": repr(a.join_timeout),
        "SWARM_FAULT_BACKEND": "docker" if faults_in_container else "auto",
    }
    if a.comm_range is not None:
        env["SWARM_COMM_RANGE"] = repr(a.comm_range)
    if a.partitions:
        env["SWARM_PARTITIONS"] = a.partitions
    if faults_in_container:
        env["SWARM_FAULTS"] = faults_in_container
    return env


def follow_log(path: Path, pos: int) -> tuple[list[dict[str, Any]], int]:
    """New complete JSON lines of ``path`` from byte ``pos``."""
    try:
        with open(path, "rb") as f:
            f.seek(pos)
            data = f.read()
    except OSError:
        return [], pos
    end = data.rfind(b"\n") + 1
    recs = []
    for line in data[:end].splitlines():
        with contextlib.suppress(ValueError):
            recs.append(json.loads(line))
    return recs, pos + end


def _service_container(client: Any, project: str, service: str, timeout: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        cs = client.containers.list(
            all=True,
            filters={
                "label": [
                    f"com.docker.compose.project={project}",
                    f"com.docker.compose.service={service}",
                ]
            },
        )
        if cs:
            return cs[0]
        if time.monotonic() > deadline:
            raise ComposeError(f"no {service} container in project {project}")
        time.sleep(0.5)


def _wait_services_exit(
    client: Any, project: str, services: tuple[str, ...], timeout: float
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        cs = client.containers.list(filters={"label": f"com.docker.compose.project={project}"})
        if not [c for c in cs if c.labels.get("com.docker.compose.service") in services]:
            return
        time.sleep(0.5)


def _agent_rss(log_dir: Path) -> dict[str, float]:
    """The agents' own peak resident memory (ru_maxrss, from their bye events)."""
    from coordinator.runtime.launcher import agent_peak_memory

    return {k: round(v, 1) for k, v in agent_peak_memory(log_dir).items()}


def _memory_summary(peaks: dict[str, dict[str, Any]]) -> dict[str, Any]:
    import statistics

    by: dict[str, list[float]] = {}
    per = {}
    for name, rec in sorted(peaks.items()):
        mb = rec["peak"] / 2**20
        per[name] = round(mb, 1)
        svc = rec["service"]
        by.setdefault("agent" if svc.startswith("agent") else svc, []).append(mb)
    summary = {
        svc: {
            "containers": len(v),
            "median_mb": round(statistics.median(v), 1),
            "max_mb": round(max(v), 1),
            "total_mb": round(sum(v), 1),
        }
        for svc, v in by.items()
    }
    return {
        "by_service": summary,
        "per_container_mb": per,
        "source": "cgroup memory peak (v1 max_usage_in_bytes / v2 memory.peak), sampled",
    }


def _print_memory(console: Any, Table: Any, mem: dict[str, Any]) -> None:
    t = Table(title="peak memory per container (MB)")
    for col in ("service", "containers", "median", "max", "total"):
        t.add_column(col, justify="right")
    for svc, s in mem["by_service"].items():
        t.add_row(
            svc,
            str(s["containers"]),
            f"{s['median_mb']:.0f}",
            f"{s['max_mb']:.0f}",
            f"{s['total_mb']:.0f}",
        )
    console.print(t)
    rss = mem.get("agent_process_rss_mb") or {}
    if rss:
        console.print(
            f"(cgroup peaks include page cache) agent process peak RSS: median "
            f"{rss['median']:.0f} MB, max {rss['max']:.0f} MB over {rss['agents']:.0f} agents"
        )
