"""Where a project's containers come from: Docker Compose or a Docker Swarm stack
(``swarm compose-run --engine``), told apart by their labels."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

PROJECT, SERVICE = "com.docker.compose.project", "com.docker.compose.service"  # compose's
STACK, SWARM_SERVICE = "com.docker.stack.namespace", "com.docker.swarm.service.name"  # swarm's
SWARM_TASK = "com.docker.swarm.task.name"  # "<stack>_<service>.<slot>.<task id>"


@dataclass(frozen=True)
class Engine:
    """How the containers of a project are labelled: compose's ``project`` and ``service``
    labels and container numbers, or a stack's namespace, its services' names
    (``<stack>_<service>``) and task slots."""

    name: str
    project_label: str
    service_label: str

    def label(self, project: str) -> str:
        """The label filter of every container of ``project``."""
        return f"{self.project_label}={project}"

    def service(self, container: Any, project: str) -> str:
        """The service of one of ``project``'s containers, as the compose file names it."""
        svc = str(container.labels.get(self.service_label, "?"))
        return svc.removeprefix(f"{project}_") if self.name == "swarm" else svc

    def number(self, container: Any) -> int:
        """The container's number within its service, from 1 (compose's container number,
        a swarm task's slot)."""
        if self.name == "swarm":
            parts = str(container.labels.get(SWARM_TASK, "")).split(".")
            return int(parts[1]) if len(parts) > 2 and parts[1].isdigit() else 0
        return int(container.labels.get("com.docker.compose.container-number", "0"))


COMPOSE = Engine("compose", PROJECT, SERVICE)
SWARM = Engine("swarm", STACK, SWARM_SERVICE)
