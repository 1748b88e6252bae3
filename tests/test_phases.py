"""The compiled phases (:mod:`agent.kernels.phases`) against the numpy reference phases
(:mod:`agent.gbp.reference`): bitwise with the factor types' numpy linearisations, to the
last bits with the compiled ones, bitwise between the serial and the parallel kernels, and
the segment sums bitwise numpy's ``add.reduceat``."""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.gbp import phases
from agent.gbp.graph import FactorGraph
from agent.gbp.settings import GBPSettings
from agent.kernels import phases as KP
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import run_gbp
from coordinator.runs.mrclam import run_inproc
from coordinator.world.channel import ChannelConfig
from coordinator.world.mrclam import MrclamConfig
from coordinator.world.simulated import WorldConfig
from tests.test_mrclam import _make

#: Each case covers factor types the others do not: calibration priors, odometry and
#: range-bearing observations with DCS, dropout and outliers (spatial); range-only with a
#: sliding window and its joint prior (marginal prior factors); planar with landmarks.
CASES = ("spatial", "range-only-window", "planar")


def _run(case: str, tmp_path: Path) -> tuple[np.ndarray, ...]:
    """Every estimate of the run and the per-step metrics, as arrays."""
    if case == "planar":
        folder = tmp_path / "d"
        if not folder.exists():
            _make(folder)
        cfg = MrclamConfig(
            dataset=folder, window=3, calib_noise=True, seed=5, gbp=GBPSettings(iters_per_step=6)
        )
        res = run_inproc(cfg)
    else:
        spatial = case == "spatial"
        world = WorldConfig(
            robots=5,
            steps=3 if spatial else 6,
            seed=4,
            sensor="range-bearing" if spatial else "range-only",
            window=None if spatial else 3,
            outliers=0.2 if spatial else 0.0,
        )
        gbp = GBPSettings(
            seed=4, iters_per_step=8, dropout_internal=0.2 if spatial else 0.0, robust=spatial
        )
        res = run_gbp(RunConfig(world=world, gbp=gbp, channel=ChannelConfig(seed=4)))
    metrics = [_numbers(row["metrics"]) for row in res.history]
    return (*(np.asarray(e) for e in res.estimates), np.asarray(metrics, float))


def _numbers(obj: object) -> list[float]:
    """Every number of a nested metrics record, in key order."""
    if isinstance(obj, dict):
        return [x for k in sorted(obj) for x in _numbers(obj[k])]
    if isinstance(obj, list | tuple):
        return [x for v in obj for x in _numbers(v)]
    if isinstance(obj, int | float) and not isinstance(obj, bool):
        return [float(obj)]
    return []


def _engine(monkeypatch, mode: str) -> None:
    """reference: the numpy phases; numpy-linearise: compiled phases, numpy linearisation;
    compiled: everything compiled; parallel: as compiled, every call on the parallel
    kernels."""
    monkeypatch.setattr(FactorGraph, "reference", mode == "reference")
    monkeypatch.setattr(FactorGraph, "compiled_linearise", mode in ("compiled", "parallel"))
    monkeypatch.setattr(phases, "PARALLEL_MIN", 1 if mode == "parallel" else 10**9)


@pytest.mark.parametrize("case", CASES)
def test_compiled_phases_are_the_reference_bitwise(case, tmp_path, monkeypatch) -> None:
    _engine(monkeypatch, "reference")
    ref = _run(case, tmp_path)
    _engine(monkeypatch, "numpy-linearise")
    got = _run(case, tmp_path)
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("case", ["spatial", "range-only-window"])
def test_compiled_linearisation_matches_numpys(case, tmp_path, monkeypatch) -> None:
    """The compiled linearisations round differently from numpy's in the last bits
    (``tests/test_factor_kernels.py``: 1.2e-15 at worst), and whole runs stay within 1e-10
    relative. Not the planar case: its two robots' run amplifies any last-bit change about
    tenfold per step (measured: 1.6e-13 after step 1, 1.6e-4 after step 10, with only the
    odometry factors linearised in compiled code)."""
    _engine(monkeypatch, "reference")
    ref = _run(case, tmp_path)
    _engine(monkeypatch, "compiled")
    got = _run(case, tmp_path)
    for a, b in zip(ref, got, strict=True):
        assert a.shape == b.shape
        scale = np.maximum(np.abs(a), 1.0)
        assert np.max(np.abs(a - b) / scale) < 1e-10


@pytest.mark.skipif(numba.get_num_threads() < 2, reason="one numba thread: no parallel kernel")
@pytest.mark.parametrize("case", ["spatial", "planar"])
def test_parallel_kernels_equal_the_serial_ones_bitwise(case, tmp_path, monkeypatch) -> None:
    """Results do not depend on the number of threads: each factor and each variable is
    computed by one thread, in the serial kernel's order of operations."""
    _engine(monkeypatch, "compiled")
    serial = _run(case, tmp_path)
    _engine(monkeypatch, "parallel")
    parallel = _run(case, tmp_path)
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a, b)


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 300), min_size=1, max_size=6),
    width=st.integers(1, 4),
    seed=st.integers(0, 2**32 - 1),
)
def test_segment_sum_is_numpys_reduceat_bitwise(lengths, width, seed) -> None:
    """Segments of 1 to 300 rows (numpy's pairwise summation unrolls by 8 and halves
    above 128)."""
    starts = np.cumsum([0, *lengths[:-1]])
    buf = np.random.default_rng(seed).normal(size=(sum(lengths), width)) * 10.0 ** np.arange(width)
    ref = np.add.reduceat(buf, starts, axis=0)
    out = np.empty(width)
    for s, n, want in zip(starts, lengths, ref, strict=True):
        KP.segment_sum(buf, s, s + n, out)
        np.testing.assert_array_equal(out, want)
