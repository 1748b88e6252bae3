"""Numbers recorded before the redesign: the same commands must still give them.

``tests/recorded/be6f231.json`` holds the metrics (initial, final and every step's) of a
handful of runs made on commit be6f231: ``swarm`` command lines, and the whole-graph GBP and
block Gauss-Seidel/SOR runs of Fig. 4 through the Python API. Each is run again here and
compared within 1e-9 relative (the engine's arithmetic is the same; only where it is summed
or multiplied in another order may the last bits differ). The compiled linearisations
(``agent/kernels/factors.py``, 1.2e-15 from numpy's per factor) round differently from the
numpy ones the runs were recorded with: measured, every run stays within 5e-13 but the
120 s MR.CLAM one, whose 120 steps with a window carry it to 2.4e-9 (:data:`TOLERANCE`);
with ``FactorGraph.compiled_linearise = False`` every GBP number is bitwise the recording,
numpy dispatching as on the recording machine (without AVX-512: :func:`numpy_as_recorded`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tests.conftest import dataset_path

RECORDED = json.loads((Path(__file__).parent / "recorded" / "be6f231.json").read_text())
REL = 1e-9
#: Runs with their own bound (measured difference, see the module docstring).
TOLERANCE = {"mrclam_120_calib_noise": 1e-8}
#: Runs that take more than a few seconds (the MR.CLAM 120 s one: about 20 s).
SLOW = {"mrclam_120_calib_noise"}


def assert_close(got, want, where: str = "", rel: float = REL) -> None:
    """Every number of ``want`` (nested dicts and lists) is in ``got`` within ``rel``."""
    if isinstance(want, dict):
        assert set(got) == set(want), f"{where}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_close(got[k], want[k], f"{where}.{k}", rel)
    elif isinstance(want, list):
        assert len(got) == len(want), f"{where}: {len(got)} entries, recorded {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_close(g, w, f"{where}[{i}]", rel)
    elif isinstance(want, float):
        assert math.isclose(got, want, rel_tol=rel, abs_tol=1e-15), f"{where}: {got!r} != {want!r}"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def _cli_cases():
    for name, rec in RECORDED["cli"].items():
        marks = [pytest.mark.slow] if name in SLOW else []
        yield pytest.param(name, rec, marks=marks, id=name)


@pytest.mark.parametrize(("name", "rec"), list(_cli_cases()))
def test_swarm_command_gives_the_recorded_metrics(name, rec, tmp_path):
    from coordinator import cli

    argv = list(rec["argv"])
    if "{dataset}" in argv:
        data = dataset_path()
        if not (data / "Barcodes.dat").exists():
            pytest.skip(f"MR.CLAM dataset 6 not found at {data}")
        argv[argv.index("{dataset}")] = str(data)
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    rel = TOLERANCE.get(name, REL)
    assert_close(res["initial"], rec["initial"], f"{name}.initial", rel)
    assert_close(res["final"], rec["final"], f"{name}.final", rel)
    assert_close([h["metrics"] for h in res["history"]], rec["history"], f"{name}.history", rel)


def test_whole_graph_gbp_gives_the_recorded_metrics():
    from coordinator.runs.inproc import run_gbp
    from experiments.common import make_config

    rec = RECORDED["python"]["gbp_batch_N6_T6_s0_40it"]
    res = run_gbp(make_config(6, 6, 0, 30, robust=False), batch=True, batch_iters=40)
    assert_close(res.final, rec["final"], "final")
    assert_close([h["metrics"] for h in res.history], rec["history"], "history")


BLOCK_CASES = {  # name: (GSSettings, make_config's seed and options)
    "gs_robot": ({"omega": 1.0}, {}),
    "sor_robot": ({"omega": 1.5}, {}),
    "gs_robot_linear": ({"omega": 1.0, "relinearise": False}, {}),
    "sor_variable_linear": ({"omega": 1.5, "relinearise": False, "blocks": "variable"}, {}),
    "gs_robot_nocalib_robust": (
        {"omega": 1.0, "robust": True},
        {"seed": 1, "calib": False, "outliers": 0.2},
    ),
}


@pytest.mark.parametrize("name", list(BLOCK_CASES))
def test_block_gauss_seidel_gives_the_recorded_metrics(name):
    from coordinator.baselines.gauss_seidel import GSSettings, solve_block
    from coordinator.runs.inproc import Swarm
    from coordinator.world.simulated import World
    from experiments.common import make_config

    settings, kw = BLOCK_CASES[name]
    kw = {"seed": 0, "robust": False} | kw
    cfg = make_config(6, 6, kw.pop("seed"), 30, **kw)
    swarm = Swarm.of(World(cfg.world), cfg.gbp).sense_all()
    res = solve_block(swarm, 4, GSSettings(**settings))
    rec = RECORDED["python"][name]
    assert_close(res["history"], rec["history"], f"{name}.history")
    assert (res["accepted"], res["rejected"]) == (rec["accepted"], rec["rejected"])


#: numpy's kernels for AVX-512 (``X86_V4`` and up): the recordings were made on a machine
#: without them, and numpy's own sums and products round otherwise with them (measured on
#: an AVX-512 machine: the recorded runs within 5e-13 relative, not bitwise).
AVX512 = ("X86_V4", "AVX512_ICL", "AVX512_SPR")


def numpy_as_recorded() -> dict[str, str]:
    """The environment under which numpy dispatches as on the recording machine (its
    AVX-512 kernels off where this machine has them; ``NPY_DISABLE_CPU_FEATURES``)."""
    import os

    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    off = [f for f in AVX512 if f in __cpu_dispatch__ and __cpu_features__.get(f)]
    env = dict(os.environ)
    if off:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(off)
    return env


@pytest.mark.parametrize("name", ["sim_calib", "sim_nocalib_outliers_range"])
def test_numpy_linearisation_gives_the_recordings_bitwise(name, tmp_path):
    """With the numpy linearisations the compiled phases are the recorded engine's
    arithmetic: every number equal to the last bit (numpy dispatching as on the recording
    machine: :func:`numpy_as_recorded`; a process of its own, since numpy reads that
    setting when it is imported)."""
    import subprocess
    import sys

    rec = RECORDED["cli"][name]
    code = (
        "import sys\n"
        "from agent.gbp.graph import FactorGraph\n"
        "from coordinator import cli\n"
        "FactorGraph.compiled_linearise = False\n"
        "sys.exit(cli.main(sys.argv[1:]))\n"
    )
    argv = [*rec["argv"], "--out", str(tmp_path)]
    r = subprocess.run(
        [sys.executable, "-c", code, *argv],
        cwd=Path(__file__).resolve().parents[1],
        env=numpy_as_recorded(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["final"] == rec["final"] and res["initial"] == rec["initial"]
    assert [h["metrics"] for h in res["history"]] == rec["history"]
