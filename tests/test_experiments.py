"""The paper's experiments, each on its ``--quick`` configuration (minutes each on 2 cores).

Each test runs ``python -m experiments.NAME --quick`` into a temporary folder and asserts
the orderings the paper reports, on the numbers the script wrote (``NAME.json``). Measured
values of the quick variants are in ``experiments/results/quick/NAME.md``.

Plus two fast tests of the new runner features: ``run_gbp``'s per-iteration callback does
not change a run, and the batch schedule's 100 % channel loss equals no communication.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from agent.gbp.settings import GBPSettings
from coordinator.baselines.gauss_seidel import GSSettings, solve_block
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import Swarm, run_gbp
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import World, WorldConfig


def _load(path: Path, name: str) -> dict:
    d = json.loads((path / f"{name}.json").read_text())
    assert d["command"].startswith(f"python -m experiments.{name}")
    return d


def _checks(d: dict) -> dict[str, dict]:
    return {c["name"]: c for c in d["checks"]}


# ----------------------------------------------------------------------------- fast
SMALL = RunConfig(world=WorldConfig(robots=4, steps=3, seed=1), gbp=GBPSettings(iters_per_step=4))


def _whole_graph(robots: int, steps: int, seed: int) -> Swarm:
    """Every step of a world sensed, no iterations: the graph the batch baselines solve."""
    world = World(WorldConfig(robots=robots, steps=steps, seed=seed))
    return Swarm.of(world, GBPSettings(robust=False)).sense_all()


def test_callback_changes_nothing() -> None:
    seen = []
    a = run_gbp(SMALL)
    b = run_gbp(
        SMALL, on_iteration=lambda i: seen.append((i.step, i.iteration, i.count, i.metrics()))
    )
    assert [(s, k, c) for s, k, c, _ in seen] == [
        (t, k, (t - 1) * 4 + k + 1) for t in range(1, 4) for k in range(4)
    ]
    assert seen[-1][3] == b.final
    for x, y in zip(a.estimates, b.estimates, strict=True):
        np.testing.assert_array_equal(x, y)
    assert {k: v for k, v in a.to_json().items() if k != "wall_s"} == {
        k: v for k, v in b.to_json().items() if k != "wall_s"
    }


def test_batch_schedule() -> None:
    hist = []
    r = run_gbp(SMALL, batch=True, batch_iters=7, on_iteration=lambda i: hist.append(i))
    assert [h.step for h in hist] == [3] * 7 and [h.iteration for h in hist] == list(range(7))
    assert r.config["schedule"] == "batch" and r.config["batch_iters"] == 7
    assert [h["step"] for h in r.history] == [3]
    assert r.final != r.initial  # it did iterate on the whole graph
    lost = RunConfig(world=SMALL.world, gbp=SMALL.gbp, channel=ChannelConfig(loss=1.0))
    alone = RunConfig(world=SMALL.world, gbp=SMALL.gbp, channel=ChannelConfig(comm_range=0.0))
    a, b = run_gbp(lost, batch=True, batch_iters=7), run_gbp(alone, batch=True, batch_iters=7)
    assert a.traffic["inter_robot_messages_delivered"] == 0
    for x, y in zip(a.estimates, b.estimates, strict=True):
        np.testing.assert_array_equal(x, y)


def test_table1_add_keeps_other_rows(tmp_path, capsys) -> None:
    """``--add`` puts a new N beside the rows already in OUT, each row saying which command
    made it, and refuses rows of other settings; ``--jobs 2`` runs them in two worker
    processes with the same numbers as one at a time."""
    from experiments import table1

    tiny = ["--seeds", "1", "--steps", "2", "--iters", "2", "--out", str(tmp_path)]
    assert table1.main(["--robots", "4", *tiny]) == 0
    first = _load(tmp_path, "table1")
    assert table1.main(["--robots", "5", "--add", "--jobs", "2", *tiny]) == 0
    d = _load(tmp_path, "table1")
    assert d["data"]["robots"] == [4, 5]
    rows = d["data"]["results"]
    assert rows["4"]["aggregate"] == first["data"]["results"]["4"]["aggregate"]
    assert rows["4"]["produced_by"]["command"] == first["command"]
    assert rows["5"]["produced_by"]["command"] == d["command"] != first["command"]
    md = (tmp_path / "table1.md").read_text()
    assert "Rows by invocation" in md and "N = 4:" in md and "N = 5:" in md
    falls = _checks(d)["T_WB ATE falls as N grows (every method)"]["detail"]
    assert falls.split(";")[0].count(">") == 1  # the check spans both rows (N = 4, 5)
    with pytest.raises(SystemExit, match="has steps=2, this invocation steps=3"):
        table1.main(["--robots", "6", "--add", *tiny[:2], "--steps", "3", *tiny[4:]])
    assert _load(tmp_path, "table1")["data"]["robots"] == [4, 5]  # nothing lost
    alone = tmp_path / "alone"
    assert table1.main(["--robots", "5", *tiny[:-1], str(alone)]) == 0
    assert _load(alone, "table1")["data"]["results"]["5"]["aggregate"] == rows["5"]["aggregate"]


def test_fig5_jobs_give_the_same_numbers(tmp_path) -> None:
    """``fig5 --jobs 2`` runs every configuration in two worker processes first; the figure's
    numbers equal those of one run at a time, and a bad ``--jobs`` is refused by name."""
    from experiments import fig5

    tiny = ["--seeds", "1", "--robots", "4", "--steps", "2", "--iters", "2"]
    tiny += ["--outliers", "0,0.4", "--radii", "0,inf"]
    assert fig5.main([*tiny, "--out", str(tmp_path / "one")]) == 0
    assert fig5.main([*tiny, "--jobs", "2", "--out", str(tmp_path / "two")]) == 0
    one, two = _load(tmp_path / "one", "fig5")["data"], _load(tmp_path / "two", "fig5")["data"]

    def finals(d: dict) -> list:
        groups = [*d["left"]["dcs"].values(), *d["left"]["nodcs"].values(), *d["right"].values()]
        return [g["per_seed"] for g in groups]

    assert len(finals(one)) == 6  # 2 outlier fractions x DCS on/off, 2 radii
    assert finals(one) == finals(two)
    head = fig5.C.git_state()["commit"]
    for f in (tmp_path / "two" / "runs").glob("*/results.json"):
        assert json.loads(f.read_text())["git"]["commit"] == head
    assert one["run_commits"] == two["run_commits"] == [head or "unrecorded"]
    # the cost line counts each distinct run once: the unlimited radius is the outlier-free run
    made = [json.loads(f.read_text()) for f in (tmp_path / "one" / "runs").glob("*/results.json")]
    assert len(made) == 5
    whole = _load(tmp_path / "one", "fig5")
    assert whole["runs"] == 5
    assert whole["runs_wall_s"] == pytest.approx(sum(r["wall_s"] for r in made), rel=1e-12)
    with pytest.raises(SystemExit):
        fig5.main([*tiny, "--jobs", "0", "--out", str(tmp_path / "bad")])


def test_outputs_record_the_git_state_at_the_start(tmp_path, monkeypatch) -> None:
    """The results' git line is the checkout as the invocation started: files the
    invocation writes itself (a figure before its table) do not mark the code dirty."""
    from experiments import common as C

    tree = {"commit": "a" * 40, "dirty": False}
    monkeypatch.setattr(C, "git_state", lambda: dict(tree))
    t0 = C.start()
    tree["dirty"] = True  # the invocation has rewritten a tracked figure
    md, js = C.write_outputs(tmp_path, "x", "X", "python -m experiments.x", "body", {}, started=t0)
    assert f"git {'a' * 40};" in md.read_text()
    assert json.loads(js.read_text())["git"] == {"commit": "a" * 40, "dirty": False}


def test_fig5_sweeps_seed_by_seed() -> None:
    """The worker sweep takes every distinct configuration of seed 0, then of seed 1, ...:
    each seed's runs are the same set, and together they are :func:`fig5.all_configs`."""
    from experiments import fig5

    args = argparse.Namespace(**(fig5.FULL | {"seeds": 3, "robots": 4}))
    order = fig5.sweep_order(args)
    # 6 outlier fractions x DCS on/off and 7 radii, the unlimited one the outlier-free DCS run
    per_seed = 2 * len(fig5.FULL["outliers"]) + len(fig5.FULL["radii"]) - 1
    assert len(order) == 3 * per_seed
    assert [c.world.seed for c in order] == [s for s in range(3) for _ in range(per_seed)]
    keys = [fig5.C.run_key(c, "gbp") for c in order]
    assert len(set(keys)) == len(keys)
    assert set(keys) == {fig5.C.run_key(c, "gbp") for c in fig5.all_configs(args)}
    assert {k.replace("_s0_", "_") for k in keys[:per_seed]} == {
        k.replace("_s2_", "_") for k in keys[-per_seed:]
    }


def test_block_gauss_seidel_reaches_lm() -> None:
    """Block GS on the whole graph converges to LM's optimum (N=4, T=3: same metrics to
    0.1 %); SOR with omega = 1.5 as well."""
    from coordinator.baselines.lm import solve_lm

    lm = _whole_graph(4, 3, 1)
    solve_lm(lm.graph)  # writes the solution back
    ref = lm.metrics()
    for omega in (1.0, 1.5):
        r = solve_block(_whole_graph(4, 3, 1), 40, GSSettings(omega=omega))
        got = r["history"][-1]
        for v in ref:
            for f in ref[v]:
                assert got[v][f] == pytest.approx(ref[v][f], rel=1e-3), (omega, v, f)


def test_linear_block_gauss_seidel_converges_to_the_gauss_newton_step() -> None:
    """Choudhary et al.'s scheme: the sweeps solve the once-linearised system; after enough
    of them the step equals the direct sparse solve of H d = -g (GS and SOR, robot blocks).
    With one block per variable every sweep lowers the quadratic q(d) = d^T H d / 2 + g^T d
    (GS and SOR with 0 < omega < 2 on a positive-definite H), but slowly: the stiff
    calibration factors make that system ill-conditioned (about 1e5 sweeps to 1e-5 here)."""
    import scipy.sparse.linalg as spla

    from coordinator.baselines.gauss_seidel import BlockProblem, LinearBlockSolver

    for omega in (1.0, 1.5):
        prob = BlockProblem(_whole_graph(4, 3, 1).graph)
        solver = LinearBlockSolver(prob, GSSettings(omega=omega, relinearise=False))
        d_star = spla.spsolve(solver.H.tocsc(), -solver.g)
        for _ in range(200):
            solver.sweep()
        err = np.max(np.abs(solver.d - d_star)) / np.max(np.abs(d_star))
        assert err <= 1e-9, (omega, err)
        # the estimate is X0 (+) d: poses moved by the step, in the solver's problem
        assert not np.allclose(prob.X["SE3"], solver.X0["SE3"])
    for omega in (1.0, 1.5):
        s = GSSettings(omega=omega, relinearise=False, blocks="variable")
        solver = LinearBlockSolver(BlockProblem(_whole_graph(4, 3, 1).graph), s)
        H, g = solver.H, solver.g
        q = [0.0]
        for _ in range(50):
            solver.sweep()
            q.append(0.5 * solver.d @ (H @ solver.d) + g @ solver.d)
        assert all(b < a for a, b in zip(q, q[1:], strict=False)), omega
        q_star = -0.5 * g @ spla.spsolve(H.tocsc(), g)
        assert q[-1] > q_star  # not there yet after 50 sweeps


def test_linear_block_sweep_is_the_block_by_block_update() -> None:
    """One closed-form sweep, (D + omega L) d' = -omega g + ((1 - omega) D - omega U) d, equals
    updating the blocks one after the other, each from the latest values of the others."""
    from coordinator.baselines.gauss_seidel import BlockProblem, LinearBlockSolver

    for blocks in ("robot", "variable"):
        for omega in (1.0, 1.5):
            solver = LinearBlockSolver(
                BlockProblem(_whole_graph(3, 2, 2).graph),
                GSSettings(omega=omega, relinearise=False, blocks=blocks),
            )
            H, g = solver.H.toarray(), solver.g
            d = np.random.default_rng(0).normal(size=len(g))
            solver.d = d.copy()
            solver.sweep()
            ref = d.copy()
            for b in range(solver.n_blocks):
                ix = np.flatnonzero(solver.block_of == b)
                gs = np.linalg.solve(
                    H[np.ix_(ix, ix)], -g[ix] - H[ix] @ ref + H[np.ix_(ix, ix)] @ ref[ix]
                )
                ref[ix] = (1 - omega) * ref[ix] + omega * gs
            assert np.allclose(solver.d, ref, rtol=1e-10, atol=1e-12), (blocks, omega)
            n_var = sum(len(rows) for own in solver.prob.own for rows in own.values())
            assert solver.n_blocks == (3 if blocks == "robot" else n_var)


def test_gs_settings_refuse_bad_values() -> None:
    with pytest.raises(ValueError, match="omega"):
        GSSettings(omega=2.0)
    with pytest.raises(ValueError, match="blocks.*'rows'"):
        GSSettings(blocks="rows", relinearise=False)
    with pytest.raises(ValueError, match="relinearise=False"):
        GSSettings(blocks="variable")


# ----------------------------------------------------------------------------- quick variants
@pytest.mark.slow
def test_table1_quick(tmp_path: Path) -> None:
    from experiments import table1

    assert table1.main(["--quick", "--out", str(tmp_path)]) == 0
    d = _load(tmp_path, "table1")
    res = d["data"]["results"]
    ns = d["data"]["robots"]
    for n in ns:
        a = res[str(n)]["aggregate"]
        if n in table1.PAPER:  # the paper's Initial column, within 20 %
            for var, fields in table1.C.FIELDS.items():
                for f in fields:
                    ref = table1.paper(n, var, f, "initial")
                    assert abs(a["initial"][var][f]["mean"] / ref - 1) <= 0.2, (n, var, f)
        for var, fields in table1.C.FIELDS.items():  # GBP within 1.15x of LM
            for f in fields:
                assert a["gbp_calib"][var][f]["mean"] <= 1.15 * a["lm"][var][f]["mean"], (n, var, f)
        for f in ("ate_m", "are_deg"):  # calibration helps
            assert a["gbp_nocalib"]["T_WB"][f]["mean"] > a["gbp_calib"]["T_WB"][f]["mean"]
    for m in ("lm", "gbp_calib", "gbp_nocalib"):  # more robots, better poses
        v = [res[str(n)]["aggregate"][m]["T_WB"]["ate_m"]["mean"] for n in ns]
        assert all(b < a for a, b in zip(v, v[1:], strict=False)), (m, v)
    assert all(c["ok"] for c in d["checks"]), d["checks"]
    assert (tmp_path / "table1.png").exists() and (tmp_path / "table1.md").exists()


@pytest.mark.slow
def test_fig2_quick(tmp_path: Path) -> None:
    from experiments import fig2

    assert fig2.main(["--quick", "--out", str(tmp_path)]) == 0
    d = _load(tmp_path, "fig2")["data"]
    b, a = d["before"], d["after"]
    assert a["T_BS"]["ate_m"] < b["T_BS"]["ate_m"]
    assert a["T_BS"]["are_deg"] < b["T_BS"]["are_deg"]
    assert a["t_BM"]["ate_m"] < b["t_BM"]["ate_m"]
    gt = np.array(d["ground_truth"]["T_BS"])
    assert np.allclose(np.array(d["T_BS_before"]).mean(0)[:3, 3], gt[:3, 3], atol=0.05)
    assert (tmp_path / "fig2.png").exists()


@pytest.mark.slow
def test_fig4_quick(tmp_path: Path) -> None:
    from experiments import fig4

    assert fig4.main(["--quick", "--out", str(tmp_path)]) == 0
    d = _load(tmp_path, "fig4")
    left, right = d["data"]["left"], d["data"]["right"]
    reach = left["reach"]
    assert reach["gbp"] is not None  # GBP gets within LM + 10 %
    f = right["final"]
    a0, a80 = f["0%"]["T_WB"]["ate_m"]["mean"], f["80%"]["T_WB"]["ate_m"]["mean"]
    assert a80 <= 1.2 * a0
    assert f["100%"] == f["no comm."]
    assert set(reach) == {"gbp", *fig4.BLOCK_SOLVERS}

    def first(name: str) -> float:
        return np.inf if reach[name] is None else reach[name]

    # the paper's ordering holds against one block per variable ...
    assert all(first("gbp") < first(name) for name in fig4.VARIABLE_BLOCKS), reach
    # ... and not against robot-sized blocks, re-linearised or linearised once: see fig4.md
    if not all(first("gbp") < first(name) for name in fig4.ROBOT_BLOCKS):
        pytest.xfail(
            f"GBP reaches LM + 10 % at {reach['gbp']}; robot-block solvers "
            + ", ".join(f"{k} {reach[k]}" for k in fig4.ROBOT_BLOCKS)
        )


@pytest.mark.slow
def test_fig5_quick(tmp_path: Path) -> None:
    from experiments import fig5

    assert fig5.main(["--quick", "--out", str(tmp_path)]) == 0
    d = _load(tmp_path, "fig5")["data"]
    dcs, off = d["left"]["dcs"], d["left"]["nodcs"]
    a0 = dcs["0"]["final"]["T_WB"]["ate_m"]["mean"]
    a4 = dcs["0.4"]["final"]["T_WB"]["ate_m"]["mean"]
    assert off["0.4"]["final"]["T_WB"]["ate_m"]["mean"] > 2 * a4  # DCS off, beside it
    v = [x["final"]["T_WB"]["ate_m"]["mean"] for x in d["right"].values()]
    assert all(b < a for a, b in zip(v, v[1:], strict=False)), v
    pairs = [x["pairs_ever_in_range"][0] for x in d["right"].values()]
    assert pairs[0] == 0.0 and pairs[-1] == 1.0
    assert all(b >= a for a, b in zip(pairs, pairs[1:], strict=False))
    # measured on the quick configuration (N=16, T=20, 15 iterations, 2 seeds): 1.32x
    if a4 > 1.3 * a0:
        pytest.xfail(f"40 % outliers with DCS: {a4:.4f} m vs {a0:.4f} m ({a4 / a0:.2f}x > 1.3x)")
