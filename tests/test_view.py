"""The live view (rerun): recordings of real runs, read back with rerun's own API
(:class:`rerun.chunk.RrdReader`), against the run's own results and the simulated world."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from agent.view import ellipsoid_axes, position_covariance  # noqa: E402
from coordinator.cli import main  # noqa: E402
from coordinator.runs.config import RunConfig  # noqa: E402
from coordinator.world.simulated import World, WorldConfig  # noqa: E402

N, STEPS, ITERS = 4, 5, 30
FAULTS = "faults:\n  - {at: 2, for: 2, loss: 0.5, robots: [0, 1]}\n"


def read(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every row of the recording's one recording store: entity path -> [(step, row)],
    in step order (static rows have step -1)."""
    reader = RrdReader(path)
    (store,) = reader.recordings()
    rows: dict[str, list[tuple[int, dict]]] = {}
    for chunk in reader.stream(store=store):
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n not in ("log_time", "rerun.controls.RowId")]
        cols = {n: rb.column(n).to_pylist() for n in names}
        for i in range(rb.num_rows):
            row = {n: cols[n][i] for n in names}
            rows.setdefault(chunk.entity_path, []).append((row.get("step", -1), row))
    for v in rows.values():
        v.sort(key=lambda sr: sr[0])
    return rows


def at_step(rows, path: str, step: int, col: str):  # noqa: ANN001, ANN201
    """``col`` of ``path``'s last row at ``step``."""
    vals = [r[col] for s, r in rows[path] if s == step and r.get(col) is not None]
    assert vals, f"{path}: no {col} at step {step}"
    return vals[-1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def grpc_server(tmp_path):  # noqa: ANN201
    """A headless rerun gRPC server on loopback that saves all it receives (its usage
    analytics off, in a config folder of its own); yields (url, file)."""
    exe = Path(sys.executable).with_name("rerun")
    if not exe.exists():
        pytest.skip("no rerun command beside this Python")
    home = tmp_path / "rerun-home"
    env = os.environ | {"XDG_CONFIG_HOME": str(home / "config"), "XDG_DATA_HOME": str(home)}
    subprocess.run([exe, "analytics", "disable"], env=env, check=True, capture_output=True)
    port, out = free_port(), tmp_path / "server.rrd"
    cmd = [exe, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    yield f"rerun+http://127.0.0.1:{port}/proxy", out
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_a_saved_emulator_run_holds_every_robots_belief_truth_links_and_faults(
    tmp_path, grpc_server
):
    """``swarm run --robots 4 --steps 5`` with a loss fault, recorded to a file and streamed
    to a gRPC server at once: each agent's own belief, the truth, the links and the fault
    events, in both."""
    url, served = grpc_server
    faults, rrd, out = tmp_path / "faults.yaml", tmp_path / "run.rrd", tmp_path / "run"
    faults.write_text(FAULTS)
    argv = ["run", "--robots", str(N), "--steps", str(STEPS), "--faults", str(faults)]
    code = main([*argv, "--out", str(out), "--rerun-save", str(rrd), "--rerun-connect", url])
    assert code == 0
    rows = read(rrd)
    est = np.load(out / "estimates.npz")
    world = World(WorldConfig(robots=N, steps=STEPS))
    for _ in range(STEPS):
        world.advance()
    gT = world.truth().T_WB
    for r in range(N):
        # the agent's own belief: its trajectory at the end equals what it reported
        belief = np.array(
            at_step(rows, f"/world/robots/{r}/belief/trajectory", STEPS, "LineStrips3D:strips")[0]
        )
        np.testing.assert_allclose(belief, est[f"T_WB_{r}"][:, :3, 3], atol=1e-5)
        truth = np.array(
            at_step(rows, f"/world/robots/{r}/truth/trajectory", STEPS, "LineStrips3D:strips")[0]
        )
        np.testing.assert_allclose(truth, gT[r, :, :3, 3], atol=1e-5)
        for t in range(1, STEPS + 1):  # every step, from the agent and from the coordinator
            assert at_step(rows, f"/world/robots/{r}/belief/trajectory", t, "LineStrips3D:strips")
            half = at_step(
                rows, f"/world/robots/{r}/belief/base/covariance", t, "Ellipsoids3D:half_sizes"
            )
            assert np.all(np.isfinite(half)) and np.all(np.array(half) > 0)
        energy = [x for s, x in rows[f"/metrics/energy/{r}"]]
        assert len(energy) == STEPS * ITERS  # the agent's energy at every iteration
        assert sorted(x["iteration"] for x in energy) == list(range(STEPS * ITERS))
    # the links: 6 pairs a step; the 50 % loss on robots 0 and 1 at steps 2 and 3 only
    for t in range(1, STEPS + 1):
        pairs = at_step(rows, "/world/links", t, "pair")
        state = dict(zip(pairs, at_step(rows, "/world/links", t, "state"), strict=True))
        share = dict(zip(pairs, at_step(rows, "/world/links", t, "delivered_share"), strict=True))
        assert sorted(pairs) == ["0-1", "0-2", "0-3", "1-2", "1-3", "2-3"]
        for p in pairs:
            impaired = len({0, 1} & {int(x) for x in p.split("-")})
            if t in (2, 3) and impaired:
                assert state[p] == "lossy"
                # one end at 50 %: half the batches; both: a quarter (60 batches a step)
                lo, hi = (0.3, 0.7) if impaired == 1 else (0.08, 0.45)
                assert lo < share[p] < hi, (t, p, share[p])
            else:
                assert (state[p], share[p]) == ("delivered", 1.0), (t, p)
    events = [(s, r["TextLog:text"][0]) for s, r in rows["/events"]]
    applied = [(s, x) for s, x in events if x.startswith("fault_applied")]
    lifted = [(s, x) for s, x in events if x.startswith("fault_lifted")]
    assert [s for s, _ in applied] == [2] and [s for s, _ in lifted] == [4]
    fault = json.loads(applied[0][1].split(" ", 1)[1])
    assert (fault["fault"], fault["robots"]) == ("loss", [0, 1])
    (rec,) = json.loads((out / "results.json").read_text())["faults"]  # the run's own record
    assert (fault["id"], rec["kind"], rec["robots"]) == (rec["id"], "loss", [0, 1])
    assert (rec["from_step"], rec["to_step"]) == (2, 3)
    # the same recording reached the gRPC server, from the coordinator and every agent
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        seen = read(served) if served.exists() and served.stat().st_size else {}
        if all(f"/world/robots/{r}/belief/trajectory" in seen for r in range(N)):
            break
        time.sleep(0.5)
    for r in range(N):
        got = np.array(
            at_step(seen, f"/world/robots/{r}/belief/trajectory", STEPS, "LineStrips3D:strips")[0]
        )
        np.testing.assert_allclose(got, est[f"T_WB_{r}"][:, :3, 3], atol=1e-5)
    assert "/world/links" in seen and "/events" in seen


def test_covariance_ellipsoid_is_the_position_block_of_the_inverse_information():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    cov = np.linalg.inv(info)[:3, :3]
    V, half = ellipsoid_axes(position_covariance(info), sigmas=3.0)
    np.testing.assert_allclose(V @ np.diag((half / 3.0) ** 2) @ V.T, cov, atol=1e-12)
    assert np.isclose(np.linalg.det(V), 1.0)
    planar = position_covariance(info[:3, :3])
    np.testing.assert_allclose(planar[:2, :2], np.linalg.inv(info[:3, :3])[:2, :2], atol=1e-12)
    assert np.all(planar[2] == 0)
    assert position_covariance(-np.eye(6)) is None  # not positive definite: no ellipsoid


def test_an_in_process_recording_holds_the_beliefs_and_their_covariance(tmp_path):
    """In process the observer logs the beliefs itself: the run's estimates and, for the
    ellipsoid, the inverse of the belief's information."""
    from agent.gbp.settings import GBPSettings
    from coordinator.outputs.rerun import RerunObserver, RerunTarget
    from coordinator.runs.inproc import run_gbp
    from coordinator.runs.observe import Observer, Observers

    class Infos(Observer):
        def step(self, view):  # noqa: ANN001
            self.last = view.info

    rrd, infos = tmp_path / "sim.rrd", Infos()
    cfg = RunConfig(world=WorldConfig(robots=3, steps=2), gbp=GBPSettings(iters_per_step=3))
    res = run_gbp(cfg, observer=Observers([RerunObserver(RerunTarget(save=rrd)), infos]))
    rows = read(rrd)
    for r in range(3):
        traj = at_step(rows, f"/world/robots/{r}/belief/trajectory", 2, "LineStrips3D:strips")
        np.testing.assert_allclose(np.array(traj[0]), res.estimates.T_WB[r, :, :3, 3], atol=1e-5)
        path = f"/world/robots/{r}/belief/base/covariance"
        half = np.array(at_step(rows, path, 2, "Ellipsoids3D:half_sizes")[0])
        V = np.array(at_step(rows, path, 2, "Transform3D:mat3x3")).reshape(3, 3).T  # columns
        cov = np.linalg.inv(infos.last[r])[:3, :3]
        np.testing.assert_allclose(V @ np.diag((half / 3.0) ** 2) @ V.T, cov, rtol=1e-4, atol=1e-9)
    assert len(rows["/metrics/energy/swarm"]) == 2 * 3
    assert "/metrics/energy/0" not in rows  # per-robot energy: the agents' (emulator)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--rerun-save", "x.txt"], "--rerun-save: 'x.txt' is not a .rrd file name"),
        (["--rerun-connect", "nowhere"], "--rerun-connect: 'nowhere': not a rerun URL"),
        (["--rerun-connect", "rerun+http://h:1/x"], "a rerun URL ends in /proxy"),
        (["--rerun", "--rerun-connect", "9876"], "--rerun and --rerun-connect: choose one"),
    ],
)
def test_bad_view_options_are_refused_before_the_run(tmp_path, capsys, args, message):
    code = main(["sim", "--robots", "2", "--steps", "1", "--out", str(tmp_path), *args])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "results.json").exists()


def test_without_rerun_sdk_the_message_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    code = main(["run", "--robots", "2", "--steps", "1", "--rerun-save", str(tmp_path / "a.rrd")])
    assert code == 2
    assert "pip install 'gbp-swarm[view]'" in capsys.readouterr().err


def test_an_agent_without_rerun_logs_why_and_runs_on(monkeypatch):
    from agent.view import View, open_view

    class Log:
        events: list = []

        def event(self, kind, **f):  # noqa: ANN001, ANN003
            self.events.append((kind, f))

    monkeypatch.setitem(sys.modules, "rerun", None)
    log = Log()
    v = open_view({"rerun": {"recording_id": "x", "connect": None, "save_dir": None}}, 3, 30, log)
    assert type(v) is View
    assert (
        log.events[0][0] == "view_unavailable" and "gbp-swarm[view]" in log.events[0][1]["reason"]
    )
    assert type(open_view(None, 3, 30, log)) is View and len(log.events) == 1


def test_the_links_delivered_share_counts_the_steps_bursts(tmp_path) -> None:
    """A burst on robot 0's batches to robot 1 and 2 (all lost in the bad state, half the
    time bad): the share of the step's batches the view gives each pair is the one the
    senders' own transports deliver (:class:`agent.transport.LinkView`, the agents' side of
    the same decision), and a pair outside the burst stays at 1."""
    import protocol as P
    from agent.transport import LinkView
    from coordinator.outputs.rerun import RerunObserver, RerunTarget
    from coordinator.runs.observe import StepView
    from coordinator.world.scenario import Estimates

    n, iters, seed, step = 3, 40, 5, 2
    burst = P.Burst(senders=[0], receivers=[1, 2], to_bad=0.25, to_good=0.25, bad_share=0.5)
    obs = RerunObserver(RerunTarget(save=tmp_path / "x.rrd"))
    obs.iters, obs.seed = iters, seed
    obs.truth_T = {r: np.eye(4) for r in range(n)}
    up = np.ones((n, n), dtype=bool)
    e = Estimates(np.zeros((n, 1, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 3)))
    view = StepView(step=step, robots=list(range(n)), estimates=e, truth=e, sensing=[],
                    up=up, metrics={}, loss=0.0, bursts=[burst])  # fmt: skip
    pairs, states, shares = obs.link_states(view)
    got = dict(zip(pairs, zip(states, shares, strict=True), strict=True))
    state = P.LinkState(step=step, loss=0.0, seed=seed, bursts=[burst])
    links = {s: LinkView.from_msg(state, s) for s in range(n)}

    def sent(s: int, r: int) -> float:
        return np.mean([links[s].delivered(s, r, step, k) for k in range(iters)])

    for i, j in [(0, 1), (0, 2)]:
        want = 0.5 * (sent(i, j) + sent(j, i))
        assert got[(i, j)] == ("lossy", pytest.approx(want, abs=1e-12)), (i, j, want)
        assert 0.55 < want < 0.95  # the robot 0 -> j half of the batches lost about half
    assert got[(1, 2)] == ("delivered", 1.0)
    view.bursts = []
    assert all(s == ("delivered", 1.0) for s in zip(*obs.link_states(view)[1:], strict=True))
