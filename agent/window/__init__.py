"""The sliding window: how a robot forgets its oldest timestep.

After step ``t``'s measurements, a robot with a window of ``W`` timesteps removes the
variables of timestep ``t - W`` (``T_WB``, and ``T_WS``/``t_WM`` where they exist), leaving
either one dense prior on its next pose and extrinsics (``joint``, :mod:`agent.window.joint`)
or a constant message on each variable that stays (``messages``,
:mod:`agent.window.messages`). The estimate of ``T_WB[k]`` is taken when it leaves and never
changes afterwards. Design and the measurements behind the default:
``docs/design/window.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from agent.factors.marginal_prior import marginal_prior_key
from agent.window.joint import add_marginal_prior, local_marginal
from agent.window.messages import MarginaliseStats, marginalise

if TYPE_CHECKING:
    from agent.robot import Robot

#: What a timestep leaving the window leaves behind.
WINDOW_PRIORS = ("joint", "messages")


def check(window: int | None, window_prior: str) -> None:
    """ValueError naming the setting unless the window is None or >= 2 timesteps (a factor
    across the window's edge must have sent its message once before it is removed) and the
    prior is one of :data:`WINDOW_PRIORS`."""
    if window is not None and window < 2:
        raise ValueError(f"window must be >= 2 timesteps (or None: no window), got {window}")
    if window_prior not in WINDOW_PRIORS:
        raise ValueError(f"window_prior must be one of {WINDOW_PRIORS}, got {window_prior!r}")


def slide(robots: list[Robot], k: int) -> MarginaliseStats:
    """Remove timestep ``k`` of ``robots``, which share one graph (one robot in its own
    process, or every robot in process): every robot's joint prior is computed before any
    timestep is removed, so each reads the same messages as in its own process."""
    graph = robots[0].graph
    joint = [
        local_marginal(graph, r.id, r.leaving_keys(k)) if r.window_prior == "joint" else None
        for r in robots
    ]
    for r in robots:
        r.exits[k] = r.pose(k)
    leaving = [key for r in robots for key in r.leaving_keys(k)]
    ms = marginalise(graph, leaving, keep_messages=all(m is None for m in joint))
    for r, m in zip(robots, joint, strict=True):
        if m is not None:
            add_marginal_prior(graph, marginal_prior_key(r.id, k + 1), m)
            ms.priors_new += 1
        r.last_marginalise = ms
    return ms


__all__ = ["WINDOW_PRIORS", "MarginaliseStats", "check", "slide"]
