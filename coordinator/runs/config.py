"""The configuration of a run on the simulated world (``swarm sim``, ``swarm run``,
``swarm compose-run``), as the results record it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from agent.gbp.settings import GBPSettings
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import WorldConfig


@dataclass(frozen=True)
class RunConfig:
    world: WorldConfig = field(default_factory=WorldConfig)
    gbp: GBPSettings = field(default_factory=GBPSettings)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    solver: str = "gbp"  # gbp | lm
    mode: str = "lockstep"  # emulator only: lockstep | async
    rate_hz: float = 20.0  # emulator async mode: iterations per second per robot

    def to_dict(self) -> dict[str, Any]:
        """The settings as ``results.json`` records them (``path_loss`` only when set, as
        its ``--path-loss`` spec: the records of runs without it stay as they were)."""
        w = self.world
        out = {
            "robots": w.robots,
            "steps": w.steps,
            "seed": w.seed,
            "outliers": w.outliers,
            "sensor": w.sensor,
            "window": w.window,
            "window_prior": w.window_prior,
            "solver": self.solver,
            "mode": self.mode,
            "rate_hz": self.rate_hz,
            "gbp": self.gbp.model_dump(),
            "comm_range": self.channel.comm_range,
            "comm_loss": self.channel.loss,
            "partitions": [list(p) for p in self.channel.partitions],
        }
        if self.channel.path_loss is not None:
            out["path_loss"] = self.channel.path_loss.spec()
        return out
