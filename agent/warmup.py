"""Compile and cache the estimator's kernels once (run at install and image build).

Calls every numba kernel of :mod:`agent.kernels` on tiny inputs, once per signature
the engine uses (``cache=True`` writes them to numba's cache, ``NUMBA_CACHE_DIR`` if set),
so that no process of a run pays the compile time.
"""

from __future__ import annotations

import time

import numpy as np

_done = False


def main(quiet: bool = False) -> None:
    """Run every kernel once (a no-op in a process that already did, e.g. a forked agent)."""
    global _done
    if _done:
        return
    t0 = time.perf_counter()
    from agent.gbp import gaussian as g
    from agent.kernels import lie, rng
    from agent.lie import GROUPS

    rs = np.random.default_rng(0)
    n = 2

    def spd(D: int) -> np.ndarray:
        A = rs.normal(size=(n, D, D))
        return A @ np.swapaxes(A, -1, -2) + np.eye(D)

    for sp in GROUPS.values():
        d = sp.dim
        P = sp.identity(n)
        X = sp.plus(P, 0.1 * rs.normal(size=(n, d)))
        lam, eta = spd(d), rs.normal(size=(n, d))
        g.transport(sp, P, eta, lam, X)
        step = 0.1 * rs.normal(size=(n, d))
        B = np.ascontiguousarray(sp.jr_inv(step))
        g.transport_by_step(sp, eta, lam, B, step)
        g.transport_by_step(sp, eta, lam, B, step, seg=np.arange(n))
        g.solve(lam, eta)
        if not sp.euclidean:
            lie.jr_inv(d, step)
            lie.minus(d, X, P)
            lie.plus(P, step)
    # factors: 1..3 slots of dims 2, 3 and 6, residuals of 2..6
    for dims in ((3,), (6, 3), (6, 6), (3, 2), (6, 6, 6), (3, 6, 3), (3, 3, 3)):
        offs = np.cumsum((0,) + dims)
        D, m = int(offs[-1]), min(dims)
        J = rs.normal(size=(n, m, D))
        L = spd(m)
        Lr = rs.normal(size=(n, m))
        in_lam = [spd(d) for d in dims]
        in_eta = [rs.normal(size=(n, d)) for d in dims]
        lam_j, eta_j = g.factor_joint(J, L, Lr, np.ones(n), np.ones(n), in_lam, in_eta, offs)
        g.factor_messages(lam_j, eta_j, in_lam, in_eta, offs)
        if len(dims) > 1:
            g.marginal(lam_j, eta_j, slice(0, dims[0]), np.r_[dims[0] : D])
    from agent.gbp.settings import GBPSettings

    for m in (2, 3):
        for robust in (False, True):
            g.energy_regulariser(
                spd(m), rs.normal(size=(n, m)), np.zeros(n), np.ones(n), GBPSettings(), robust
            )
    rng.uniform(0, np.arange(3, dtype=np.int64), 1, 2, 3)
    rng.uniform_edges(0, np.arange(3, dtype=np.int64), 1, 2, 3)
    _phases()
    from agent import exchange

    exchange.warm()  # the GBP batches' send and receive path (protocol.gbpwire)
    _done = True
    if not quiet:
        print(f"gbp-swarm: kernels ready ({time.perf_counter() - t0:.1f} s)")


def _phases() -> None:
    """The compiled factor and variable phases (:mod:`agent.kernels.phases`), serial and,
    when numba has more than one thread, parallel, and the compiled linearisations called
    one at a time: one robot, spatial and planar, with a prior, calibration priors,
    odometry and observations of a peer, iterated and sliding its window."""
    import numba

    import protocol as P
    from agent.gbp import phases
    from agent.gbp.settings import GBPSettings
    from agent.robot import Robot

    minima = [phases.PARALLEL_MIN] + ([1] if numba.get_num_threads() > 1 else [])
    saved = phases.PARALLEL_MIN
    try:
        for planar in (False, True):
            d, n = (3, 2) if planar else (6, 3)
            eye = np.eye(n + 1)
            prior = P.Prior(
                start_pose=eye,
                start_sigma=np.full(d, 0.1),
                sensor_calib=eye,
                sensor_sigma=np.full(d, 0.1),
                marker_calib=np.zeros(n),
                marker_sigma=np.full(n, 0.1),
            )
            # a window of 2 over 3 steps: one slide, whose marginalisation linearises
            # each factor type one instance at a time (agent.gbp.phases.linearise)
            r = Robot(0, prior, GBPSettings(seed=0), window=2)
            z = np.array([2.0, 0.1]) if planar else np.array([2.0, 0.1, 0.05])
            for t in (1, 2, 3):
                obs = [P.Observation(target=1, z=z, sigma=np.full(len(z), 0.1))]
                odo = P.Odometry(T=eye, sigma=np.full(d, 0.1))
                r.sense(P.Sense(robot=0, step=t, odometry=odo, observations=obs))
                for k, minimum in enumerate(minima):
                    phases.PARALLEL_MIN = minimum
                    r.iterate(t, k)
    finally:
        phases.PARALLEL_MIN = saved
    _linearise_each()


def _linearise_each() -> None:
    """Every factor type's compiled linearisation called from Python, one instance (as a
    window's marginalisation calls them, :func:`agent.gbp.phases.linearise`)."""
    from agent.factors import for_group
    from agent.gbp import phases
    from agent.lie import SE2, SE3
    from agent.measurements import MODELS

    for group in (SE3, SE2):
        F = for_group(group)
        types = [F.pose_prior, F.marker_prior, F.odometry, F.sensor_calib]
        types += [F.sensor_calib_fixed, F.marker_calib, F.marker_calib_fixed]
        types += [F.observes(m) for m in MODELS] + [F.landmark(m) for m in MODELS]
        for ft in types:
            X = [sp.identity(1) if not sp.euclidean else np.ones((1, sp.dim)) for sp in ft.slots]
            c = {}
            for name, shape in ft.consts.items():
                c[name] = np.eye(shape[0])[None] if len(shape) == 2 else np.ones((1, *shape))
            phases.linearise(ft, X, c)


if __name__ == "__main__":
    main()
