"""The emulator in containers, for ``swarm compose-run`` (:mod:`coordinator.cli.compose`,
``docs/compose.md``): :func:`build_image`, :func:`prepare_out` (the run's folder) and a
:class:`Project` through its life cycle."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from subprocess import CompletedProcess
from typing import Any

from coordinator.deploy.engines import COMPOSE, Engine
from coordinator.deploy.identities import (
    PLACEMENT,
    ComposeSecrets,
    hand_out,
    read_placement,
    write_placement,
)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_IMAGE = "gbp-swarm:latest"
COMPOSE_FILES = {1: "compose.yaml", 2: "compose.two-sites.yaml"}
#: Authentication and access control over compose.yaml (coordinator/deploy/identities.py).
#: Authentication and access control for each file of COMPOSE_FILES (``--sites``).
SECURE_OVERRIDES = {1: "compose.secure.yaml", 2: "compose.two-sites.secure.yaml"}
#: Where the coordinator's container finds the run's schedule (``GBP_SWARM_FAULTS``, mounted).
FAULTS_IN_CONTAINER = "/faults/schedule.yaml"
#: What build-image.sh stamps the image with (of the files git knows: names and content).
STAMPED = ["pyproject.toml", "setup.cfg", "setup.py", "MANIFEST.in", "README.md", "README.rst"]
STAMPED += ["LICENSE", "agent", "coordinator", "experiments", "protocol"]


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


def build_image(image: str, mode: str, client: Any, log: Callable[[str], None]) -> float:
    """Run docker/build-image.sh (cached: cheap when nothing changed); returns seconds."""
    try:
        found = client.images.get(image)
    except Exception:  # noqa: BLE001 - missing image
        found = None
    if mode == "never":
        if found is None:
            raise ComposeError(f"--build never: image {image} does not exist")
        return 0.0
    if mode == "auto" and found is not None and not _sources_changed(found):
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


def _sources_changed(image: Any) -> bool:
    """True if the project's sources differ from those the image was built from."""
    import hashlib

    label = image.labels.get("gbp-swarm.sources")
    if label is None:
        return True
    git = ["git", "ls-files", "-co", "--exclude-standard", "--", *STAMPED]
    try:
        r = subprocess.run(git, cwd=ROOT, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return True
    files = sorted({f for f in r.stdout.split() if (ROOT / f).is_file()})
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

    def __init__(
        self,
        client: Any,
        project: str,
        period: float = 2.0,
        engine: Engine = COMPOSE,
    ) -> None:
        super().__init__(name="memory-sampler", daemon=True)
        self.client, self.project, self.period = client, project, period
        self.engine = engine
        self.peaks: dict[str, dict[str, Any]] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(self.period)

    def sample(self) -> None:
        try:
            cs = self.client.containers.list(filters={"label": self.engine.label(self.project)})
        except Exception:  # noqa: BLE001
            return
        for c in cs:
            b = peak_memory_bytes(c)
            if b is None:
                continue
            svc = self.engine.service(c, self.project)
            rec = self.peaks.setdefault(c.name, {"service": svc, "peak": 0})
            rec["peak"] = max(rec["peak"], b)

    def stop(self) -> None:
        self._halt.set()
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
    env = {
        "SWARM_RUN": run,
        "SWARM_ROBOTS": str(a.robots),
        "SWARM_STEPS": str(a.steps),
        "SWARM_ITERS": str(a.iters),
        "SWARM_SEED": str(a.seed),
        "SWARM_CALIB": str(a.calib).lower(),
        "SWARM_ROBUST": str(a.robust).lower(),
        "SWARM_DROPOUT": repr(a.dropout),
        "SWARM_OUTLIERS": repr(a.outliers),
        "SWARM_LAMBDA_MAX": repr(a.lambda_max),
        "SWARM_PAPER_LAMBDA": str(a.paper_lambda).lower(),
        "SWARM_COMM_LOSS": repr(a.comm_loss),
        "SWARM_SENSOR": a.sensor,
        "SWARM_WINDOW_PRIOR": a.window_prior,
        "SWARM_RUN_MODE": a.mode,
        "SWARM_RATE": repr(a.rate),
        "SWARM_JOIN_TIMEOUT": repr(a.join_timeout),
        "SWARM_FAULT_BACKEND": "docker" if faults_in_container else "auto",
    }
    if getattr(a, "agents_per_container", 1) > 1:  # the agents' (compose.yaml passes it)
        env["SWARM_PROCESSES"] = str(a.agents_per_container)
    if a.comm_range is not None:
        env["SWARM_COMM_RANGE"] = repr(a.comm_range)
    if a.window is not None:
        env["SWARM_WINDOW"] = str(a.window)
    if a.partitions:
        env["SWARM_PARTITIONS"] = a.partitions
    if faults_in_container:
        env["SWARM_FAULTS"] = faults_in_container
    env |= view_env(a, run)
    return env


#: Where the containers record ``--rerun-save`` (the host's ``OUT/view.rrd``).
VIEW_IN_CONTAINER = "/runs/{run}/view.rrd"
#: The viewer that ``compose-run --rerun`` spawns on the host, as the containers reach it.
HOST_VIEWER = "rerun+http://host.docker.internal:{port}/proxy"


def view_env(a: argparse.Namespace, run: str) -> dict[str, str]:
    """The coordinator's SWARM_RERUN_* of compose-run's ``--rerun`` (a viewer on the host),
    ``--rerun-connect`` and ``--rerun-save`` (recorded in the run's folder)."""
    env: dict[str, str] = {}
    if getattr(a, "rerun", False):
        env["SWARM_RERUN_CONNECT"] = HOST_VIEWER.format(port=9876)
    elif getattr(a, "rerun_connect", None):
        env["SWARM_RERUN_CONNECT"] = a.rerun_connect
    if getattr(a, "rerun_save", None) is not None:
        env["SWARM_RERUN_SAVE"] = VIEW_IN_CONTAINER.format(run=run)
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


def _service_container(
    client: Any, project: str, service: str, timeout: float = 60.0, engine: Engine = COMPOSE
) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        cs = client.containers.list(all=True, filters={"label": engine.label(project)})
        cs = [c for c in cs if engine.service(c, project) == service]
        if cs:
            return cs[0]
        if time.monotonic() > deadline:
            raise ComposeError(f"no {service} container in project {project}")
        time.sleep(0.5)


def _wait_exit(
    client: Any,
    project: str,
    services: tuple[str, ...],
    timeout: float,
    engine: Engine = COMPOSE,
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        cs = client.containers.list(filters={"label": engine.label(project)})
        if not [c for c in cs if engine.service(c, project) in services]:
            return
        time.sleep(0.5)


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


# ----------------------------------------------------------------------------- a project


def site_shares(robots: int, sites: int) -> list[int]:
    """How many robots each site holds: all of them with one site; with two, half (rounded
    up) on site A, the first ids, the rest on site B."""
    if sites == 1:
        return [robots]
    na = (robots + 1) // 2
    return [na, robots - na]


def prepare_out(out: Path, schedule: Path | None) -> Path | None:
    """The run's folder, without the files of an earlier run in it; the schedule copied
    into its ``faults`` folder, which is returned (compose mounts it at ``/faults``)."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("results.json", "coordinator.jsonl", "estimates.npz", "compose.log"):
        (out / stale).unlink(missing_ok=True)
    if schedule is None:
        return None
    faults_dir = out / "faults"
    faults_dir.mkdir(exist_ok=True)
    shutil.copy(schedule, faults_dir / "schedule.yaml")
    return faults_dir


@dataclass
class Project:
    """The compose project of one run, through its life cycle: :meth:`up`, :meth:`follow`
    the coordinator's log to its end, :meth:`collect` the logs, results and memory peaks,
    :meth:`close` (down). Its clock starts when it is made."""

    command: list[str]  # compose_command()
    file: Path
    name: str
    client: Any
    out: Path
    swarm: dict[str, str]  # the programs' settings: swarm_env()
    faults_dir: Path | None  # prepare_out()'s
    sites: int
    robots: int
    image: str
    sample_period: float
    secrets: ComposeSecrets | None = None  # None: no authentication (--insecure)
    engine: Engine = COMPOSE
    per_container: int = 1  # robots per agent container (agent/siblings.py)

    def __post_init__(self) -> None:
        files = ["-f", str(self.file)]
        if self.secrets is not None:
            files += ["-f", str(ROOT / SECURE_OVERRIDES[self.sites])]
        self.base = [*self.command, *files, "-p", self.name]
        # SWARM_* for the programs, GBP_SWARM_* for compose
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
        self.env |= self.swarm | {
            "COMPOSE_PROJECT_NAME": self.name,
            "GBP_SWARM_IMAGE": self.image,
            "GBP_SWARM_RUNS": str(self.out.parent),
            "GBP_SWARM_FAULTS": str(self.faults_dir or (ROOT / "faults")),
        }
        if self.secrets is not None:
            self.env["GBP_SWARM_SECRETS"] = str(self.secrets.folder)
        self.sampler = MemorySampler(
            self.client, self.name, period=self.sample_period, engine=self.engine
        )
        self.coordinator: Any = None
        self.t0 = time.perf_counter()
        self.up_s = self.wall_s = 0.0

    def dc(self, *args: str, check: bool = True, timeout: float = 600) -> CompletedProcess:
        """``docker compose -f FILE -p NAME ARGS``; ComposeError if it fails and ``check``."""
        r = subprocess.run(
            [*self.base, *args], env=self.env, capture_output=True, text=True, timeout=timeout
        )
        if check and r.returncode != 0:
            raise ComposeError(
                f"{' '.join(self.base[:1] + list(args))} failed: {(r.stderr or '')[-3000:]}"
            )
        return r

    def scale(self) -> list[str]:
        """The agent containers of each site: all of them on one, half (rounded up) of the
        robots on site A of two; ``per_container`` robots in each."""
        shares = site_shares(self.robots, self.sites)
        services = ["agent"] if self.sites == 1 else ["agent_a", "agent_b"]
        out: list[str] = []
        for svc, n in zip(services, shares, strict=True):
            out += ["--scale", f"{svc}={n // self.per_container}"]
        return out

    def up(self) -> None:
        """Start every service; sample memory from now on."""
        self.dc("up", "-d", "--no-build", "--remove-orphans", *self.scale())
        if self.secrets is not None:
            self.hand_out()
        self.up_s = time.perf_counter() - self.t0
        self.sampler.start()
        self.coordinator = _service_container(
            self.client, self.name, "coordinator", engine=self.engine
        )

    def hand_out(self) -> None:
        """Each robot's credentials into its agent container; the placement written."""
        assert self.secrets is not None
        placement = hand_out(
            self.client, self.name, self.secrets, self.robots, self.engine, self.per_container
        )
        write_placement(self.out, placement)

    def follow(self, on_record: Callable[[dict[str, Any]], None], timeout: float) -> None:
        """Pass each new line of the coordinator's log to ``on_record`` until its container
        exits (ComposeError after ``timeout`` seconds)."""
        log_path = self.out / "coordinator.jsonl"
        pos = 0
        deadline = time.monotonic() + timeout
        while True:
            recs, pos = follow_log(log_path, pos)
            for r in recs:
                on_record(r)
            self.coordinator.reload()
            if self.coordinator.status in ("exited", "dead"):
                return
            if time.monotonic() > deadline:
                raise ComposeError(f"--timeout: the run did not end within {timeout:g} s")
            time.sleep(0.5)

    def collect(self, build_s: float) -> dict[str, Any]:
        """After the coordinator's end: every container's output in ``compose.log``, and
        ``results.json`` with a ``compose`` record (timings, memory), returned.
        ComposeError with the output's tail if the coordinator failed."""
        code = int(self.coordinator.attrs["State"]["ExitCode"])
        self.wall_s = time.perf_counter() - self.t0
        self.sampler.stop()
        # give the agents a moment to write their bye and exit
        _wait_exit(self.client, self.name, ("agent", "agent_a", "agent_b"), 20.0, self.engine)
        self.sampler.sample()
        output = self.output()
        (self.out / "compose.log").write_text(output)
        if code != 0 or not (self.out / "results.json").exists():
            tail = "\n".join(output.splitlines()[-40:])
            raise ComposeError(f"the coordinator exited with code {code}; last output:\n{tail}")
        from coordinator.runtime.launcher import agent_peak_memory

        res = json.loads((self.out / "results.json").read_text())
        mem = _memory_summary(self.sampler.peaks)
        agents = mem["by_service"].get("agent")
        if agents:  # the agent containers' peaks over the robots they held
            mem["per_robot_mb"] = round(agents["total_mb"] / self.robots, 1)
            mem["robots_per_container"] = self.per_container
        rss = agent_peak_memory(self.out / "logs")  # the agents' own ru_maxrss (bye events)
        mem["agent_process_rss_mb"] = {k: round(v, 1) for k, v in rss.items()}
        res["compose"] = {
            "engine": self.engine.name,
            "project": self.name,
            "sites": self.sites,
            "image": self.image,
            "build_s": build_s,
            "up_s": self.up_s,
            "wall_s": self.wall_s,
            "memory": mem,
            "security": {
                "authentication": "usrpwd" if self.secrets is not None else None,
                "access_control": self.secrets is not None,
                "tls": (
                    "mutual, between the site routers"
                    if self.secrets is not None and self.sites > 1
                    else None
                ),
                "placement": read_placement(self.out / PLACEMENT),
            },
        }
        (self.out / "results.json").write_text(json.dumps(res, indent=1))
        return res

    def output(self) -> str:
        """Every container's output (``docker compose logs``)."""
        return self.dc("logs", "--no-color", check=False, timeout=120).stdout or ""

    def close(self, keep: bool = False) -> None:
        """Stop sampling; unless ``keep``, take the project down with its volumes and
        remove the run's credentials."""
        self.sampler.stop()
        if not keep:
            self.dc("down", "-v", "--remove-orphans", "--timeout", "5", check=False, timeout=300)
            if self.secrets is not None:
                self.secrets.remove()
