"""The live 3-D view of a run (rerun): :class:`RerunObserver`.

Per robot: the true and believed trajectory, the current pose with its belief's covariance
(a 3-sigma ellipsoid), sensor and marker frames; per step: the observations and every link
with its state (delivered, lossy: some batches dropped by loss, cut by range, cut by a
partition); faults and robots lost or back as events; energy and ATE as time series; the
timelines ``step`` and ``iteration``. Entity paths and drawing: :mod:`agent.view`; layout:
``docs/design/view.md``.

In process, this observer logs the beliefs too (from the run's views). In the emulator every
agent logs its own belief into the same recording (:func:`agent.view.rerun_settings`, handed
out in the JoinReply through :meth:`RerunObserver.agent_settings`): to the same viewer, or,
for ``save``, each process to its own file in ``<save>.parts/``, which :meth:`close` merges
into ``save`` (rerun's own :class:`rerun.chunk.LazyChunkStream` merge).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent import view as V
from coordinator.runs.metrics import pose_rmse
from coordinator.runs.observe import IterationView, Observer, StepView
from coordinator.world.channel import delivered, with_bursts
from coordinator.world.scenario import Estimates

DEFAULT_PORT = 9876
INSTALL = "pip install 'gbp-swarm[view]'"

#: Link states (``world/links``' ``state`` values) and their colours.
LINK_COLORS = {
    "delivered": [60, 200, 90, 200],
    "lossy": [255, 170, 0, 230],
    "cut: range": [120, 120, 120, 45],
    "cut: partition": [230, 40, 40, 200],
}
WARN_EVENTS = ("fault_applied", "fault_lifted", "robot_lost", "robot_up", "kernel_impairment")


def require_rerun(setting: str) -> None:
    """ImportError naming ``setting`` and the install command when rerun-sdk is missing."""
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ImportError(f"{setting} needs rerun-sdk: {INSTALL}") from None


def grpc_url(text: str) -> str:
    """A viewer's gRPC address: ``rerun+http://HOST:PORT/proxy`` (also ``rerun://`` and
    ``rerun+https://``), ``HOST:PORT`` or ``PORT``; ValueError naming the value otherwise."""
    t = text.strip()
    if t.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        if not t.rstrip("/").endswith("/proxy"):
            raise ValueError(f"{text!r}: a rerun URL ends in /proxy")
        return t
    host, _, port = t.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536 or "/" in t:
        raise ValueError(f"{text!r}: not a rerun URL, HOST:PORT or PORT")
    return f"rerun+http://{host or '127.0.0.1'}:{int(port)}/proxy"


@dataclass(frozen=True)
class RerunTarget:
    """Where the recording goes: a viewer spawned here (``spawn``, on ``port``), a viewer
    or gRPC server at ``connect``, and/or the file ``save``."""

    spawn: bool = False
    connect: str | None = None
    save: Path | None = None
    port: int = DEFAULT_PORT

    def __post_init__(self) -> None:
        if not (self.spawn or self.connect or self.save):
            raise ValueError("a rerun target needs spawn, connect or save")


def blueprint() -> Any:
    """The layout: the 3-D world beside the energy, the ATE and the events."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=V.WORLD, name="swarm"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=V.ENERGY, name="energy"),
                rrb.TimeSeriesView(origin=V.ATE, name="T_WB ATE [m]"),
                rrb.TextLogView(origin=V.EVENTS, name="events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=V.ITERATION),
        collapse_panels=True,
    )


def measured_point(z: np.ndarray, model: str, d: int) -> np.ndarray | None:
    """The point (d,) in the sensor frame that a range-bearing ``z`` puts the target at;
    None for models that measure no direction (range only)."""
    if model != "range-bearing":
        return None
    if d == 2:
        return z[0] * np.array([np.cos(z[1]), np.sin(z[1])])
    r, az, el = z[:3]
    return r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


class RerunObserver(Observer):
    """Logs a run into one rerun recording (see the module's docstring)."""

    def __init__(self, target: RerunTarget, merge_timeout_s: float = 30.0) -> None:
        require_rerun("--rerun")
        self.target = target
        self.merge_timeout_s = merge_timeout_s
        self.recording_id = uuid.uuid4().hex
        self.rec: Any = None
        # known before start(): a fast agent may join before the coordinator starts us
        self.url = f"rerun+http://127.0.0.1:{target.port}/proxy" if target.spawn else None
        self.url = grpc_url(target.connect) if target.connect else self.url
        save = target.save
        self.parts = save.with_name(save.name + ".parts") if save is not None else None
        if self.parts is not None:
            shutil.rmtree(self.parts, ignore_errors=True)
        self.emulator = False
        self.iters = 1
        self.n = 0
        self.truth_T: dict[int, np.ndarray] = {}  # each robot's true pose of the latest step
        self.truth_S: dict[int, np.ndarray] = {}
        self.truth_M: dict[int, np.ndarray] = {}
        self.landmarks: dict[int, np.ndarray] = {}
        self.merged: Path | None = None
        self.series = V.Series()  # the iterations' scalars, sent at each step's end

    # ---------------------------------------------------------------- the recording
    def start(self, config: dict[str, Any], n: int) -> None:
        import rerun as rr

        t = self.target
        self.n = n
        self.emulator = config.get("backend") == "zenoh"
        self.iters = int((config.get("gbp") or {}).get("iters_per_step", 1))
        self.comm_range = config.get("comm_range")
        self.comm_loss = float(config.get("comm_loss") or 0.0)
        self.seed = int(config.get("seed") or 0)
        if t.spawn:
            exe = Path(sys.executable).with_name("rerun")
            rr.spawn(
                port=t.port,
                connect=False,
                hide_welcome_screen=True,
                executable_path=str(exe) if exe.exists() else None,
            )
        save = t.save
        if self.parts is not None and self.emulator:  # every process its own part
            save = self.parts / "coordinator.rrd"
        spec = {"application_id": V.APP_ID, "recording_id": self.recording_id, "connect": self.url}
        self.rec = V.recording(spec, save)
        rec = self.rec
        rec.send_blueprint(blueprint())
        rec.send_recording_name(
            f"{'emulator' if self.emulator else 'in process'}: {n} robots, "
            f"{config.get('steps', '?')} steps"
        )
        rec.log(V.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(V.EVENTS, rr.TextLog(f"start: {json.dumps(config, default=str)}", level="INFO"))

    def agent_settings(self) -> dict[str, Any]:
        return {"view": V.rerun_settings(self.recording_id, self.url, self.parts)}

    def _at(self, step: int, iteration: int | None = None) -> None:
        self.rec.set_time(V.STEP, sequence=step)
        it = V.end_of_step(step, self.iters) if iteration is None else iteration
        self.rec.set_time(V.ITERATION, sequence=it)

    # ---------------------------------------------------------------- events of the run
    def iteration(self, view: IterationView) -> None:
        t, idx = view.step, V.iteration_index(view.step, view.iteration, self.iters)
        self.series.add(f"{V.ENERGY}/swarm", t, idx, view.energy)
        self.series.add("metrics/max_lambda", t, idx, view.max_lambda)

    def event(self, step: int, kind: str, fields: dict[str, Any]) -> None:
        import rerun as rr

        self._at(step, V.iteration_index(step, 0, self.iters))
        level = "ERROR" if kind.endswith("error") else "WARN" if kind in WARN_EVENTS else "INFO"
        if kind == "robot_up" and not fields.get("rejoin"):
            level = "INFO"  # a robot's first join is no fault
        text = f"{kind} {json.dumps(fields, default=str, sort_keys=True)}"
        self.rec.log(V.EVENTS, rr.TextLog(text, level=level))

    def step(self, view: StepView) -> None:
        import rerun as rr

        rec, t = self.rec, view.step
        self.series.send(rec)
        self._at(t)
        gT, gS, gM = view.truth
        est = view.estimates
        for i, r in enumerate(view.robots):
            self.truth_T[r], self.truth_S[r], self.truth_M[r] = gT[i, -1], gS[i], gM[i]
            V.log_frames(rec, V.truth_path(r), r, gT[i], gS[i], gM[i], alpha=110)
            if not self.emulator:  # in the emulator each agent logs its own belief
                info = view.info[i] if view.info is not None else None
                V.log_frames(rec, V.belief_path(r), r, est.T_WB[i], est.T_BS[i], est.t_BM[i], info)
            err = pose_rmse(est.T_WB[i], gT[i])
            rec.log(f"{V.ATE}/{r}", rr.Scalars(err["ate_m"]))
        m = view.metrics.get("T_WB") or {}
        if "ate_m" in m:
            rec.log(f"{V.ATE}/swarm", rr.Scalars(float(m["ate_m"])))
            rec.log("metrics/are_deg/swarm", rr.Scalars(float(m["are_deg"])))
        self._observations(view)
        self._links(view)

    def _observations(self, view: StepView) -> None:
        import rerun as rr

        for s in view.sensing:
            r = s.robot
            origins, vectors, labels = [], [], []
            if r not in self.truth_T:
                continue
            T_WS = self.truth_T[r] @ self.truth_S[r]
            R, p = V.lift(T_WS)
            d = T_WS.shape[-1] - 1
            for o in s.observations:
                q = measured_point(np.asarray(o.z), o.model, d)
                if q is None and o.target in self.truth_T:  # range only: toward the target
                    Rt, pt = V.lift(self.truth_T[o.target])
                    u = Rt @ V.lift_point(self.truth_M[o.target]) + pt - p
                    vec = float(o.z[0]) * u / max(np.linalg.norm(u), 1e-9)
                elif q is not None:
                    vec = R @ V.lift_point(q)
                else:
                    continue
                origins.append(p)
                vectors.append(vec)
                labels.append(f"{r}->{o.target}")
            for lm in s.landmarks:
                q = measured_point(np.asarray(lm.z), lm.model, d)
                if q is None:
                    continue
                self.landmarks[lm.landmark] = V.lift_point(np.asarray(lm.xy))
                origins.append(p)
                vectors.append(R @ V.lift_point(q))
                labels.append(f"{r}->L{lm.landmark}")
            rec = self.rec
            path = f"{V.WORLD}/observations/{r}"
            if origins:
                rec.log(
                    path,
                    rr.Arrows3D(
                        origins=origins,
                        vectors=vectors,
                        colors=[V.color(r, 160)],
                        radii=[0.015],
                        labels=labels,
                        show_labels=False,
                    ),
                    rr.AnyValues(target=labels),
                )
            else:
                rec.log(path, rr.Clear(recursive=False))
        if self.landmarks:
            ids = sorted(self.landmarks)
            self.rec.log(
                f"{V.WORLD}/landmarks",
                rr.Points3D(
                    [self.landmarks[k] for k in ids],
                    labels=[f"L{k}" for k in ids],
                    radii=[0.05],
                    colors=[[230, 230, 230]],
                ),
            )

    def link_states(self, view: StepView) -> tuple[list[tuple[int, int]], list[str], list[float]]:
        """Every pair of robots with known positions (i < j), its state at this step and the
        share of the step's batches (both ways, every iteration) the channel delivered, the
        step's bursts included."""
        up = np.asarray(view.up, dtype=bool)
        n = up.shape[0]
        loss = self.comm_loss if view.loss is None else view.loss
        known = [r for r in range(n) if r in self.truth_T]
        pairs, states, shares = [], [], []
        snd, rcv = np.array(known)[:, None], np.array(known)[None, :]
        ok = np.zeros((len(known), len(known)))
        if len(known) > 1:
            S, R = np.broadcast_arrays(snd, rcv)
            lo = loss if np.ndim(loss) == 0 else np.asarray(loss)[S, R]
            senders = np.array(known, dtype=np.int64)
            for k in range(self.iters):
                lo_k = lo
                if view.bursts:  # each receiver's column, as the coordinator's _expect does
                    lo_k = np.array(np.broadcast_to(lo, S.shape), dtype=np.float64)
                    for c, r in enumerate(known):
                        lo_k[:, c] = with_bursts(
                            lo_k[:, c], view.bursts, self.seed, senders, r, view.step, k
                        )
                ok += delivered(up, lo_k, self.seed, S, R, view.step, k)
            ok /= self.iters
        for a, i in enumerate(known):
            for b in range(a + 1, len(known)):
                j = known[b]
                if not up[i, j]:
                    dist = np.linalg.norm(V.lift(self.truth_T[i])[1] - V.lift(self.truth_T[j])[1])
                    by_range = self.comm_range is not None and dist > float(self.comm_range)
                    state, share = ("cut: range" if by_range else "cut: partition"), 0.0
                else:
                    share = 0.5 * (ok[a, b] + ok[b, a])
                    state = "delivered" if share >= 1.0 else "lossy"
                pairs.append((i, j))
                states.append(state)
                shares.append(float(share))
        return pairs, states, shares

    def _links(self, view: StepView) -> None:
        import rerun as rr

        pairs, states, shares = self.link_states(view)
        if not pairs:
            return
        pos = {r: V.lift(T)[1] for r, T in self.truth_T.items()}
        self.rec.log(
            f"{V.WORLD}/links",
            rr.LineStrips3D(
                [[pos[i], pos[j]] for i, j in pairs],
                colors=[LINK_COLORS[s] for s in states],
                radii=[0.012 if s == "cut: range" else 0.025 for s in states],
                labels=[
                    f"{i}-{j} {s} {sh:.0%}"
                    for (i, j), s, sh in zip(pairs, states, shares, strict=True)
                ],
                show_labels=False,
            ),
            rr.AnyValues(pair=[f"{i}-{j}" for i, j in pairs], state=states, delivered_share=shares),
        )

    # ---------------------------------------------------------------- the end
    def close(self, result: Any, truth: Estimates | None) -> None:
        import rerun as rr

        if self.rec is None:
            return
        self.series.send(self.rec)
        final = getattr(result, "final", {}) or {}
        self.rec.log(V.EVENTS, rr.TextLog(f"done: {json.dumps(final, default=str)}", level="INFO"))
        self.rec.flush(timeout_sec=30.0)
        self.rec.disconnect()
        if self.emulator and self.parts is not None and self.target.save is not None:
            per_robot = (getattr(result, "extra", None) or {}).get("per_robot_final")
            expect = {int(r) for r in per_robot} if per_robot else set(range(self.n))
            self.merged = merge_parts(
                self.parts, self.target.save, self.recording_id, expect, self.merge_timeout_s
            )


def merge_parts(
    parts: Path, out: Path, recording_id: str, robots: set[int], timeout_s: float
) -> Path:
    """Merge recording ``recording_id`` of every ``.rrd`` in ``parts`` (the coordinator's and
    the agents') into ``out``, with the layout (:func:`blueprint`), once each robot in
    ``robots`` has a complete file (or after ``timeout_s``: the files of agents that died
    are read up to their last complete message); removes ``parts``."""
    import rerun as rr
    from rerun.chunk import LazyChunkStream, RrdReader

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        done = {int(p.name.split("-")[1]) for p in parts.glob("agent-*.done")}
        if robots <= done:
            break
        time.sleep(0.1)
    tmp = out.with_name(out.name + ".tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a truncated part (an agent killed) warns
        streams = []
        for f in sorted(parts.glob("*.rrd")):
            rd = RrdReader(f)
            ours = [s for s in rd.recordings() if s.recording_id == recording_id]
            streams += [rd.stream(store=s) for s in ours]
        rec = rr.RecordingStream(V.APP_ID, recording_id=recording_id, send_properties=False)
        rec.save(tmp, default_blueprint=blueprint())
        rec.send_chunks(LazyChunkStream.merge(*streams))
        rec.flush(timeout_sec=30.0)
        rec.disconnect()
    tmp.replace(out)
    shutil.rmtree(parts, ignore_errors=True)
    return out


#: The log schema's levels (agent.jsonlog.LEVELS) as rerun's text-log levels.
RERUN_LEVELS = {"debug": "DEBUG", "info": "INFO", "warning": "WARN", "error": "ERROR"}
#: Where ``swarm logs --rerun-save`` puts each source's records: ``logs/<source>``.
LOGS = "logs"


def write_logs(records: list[dict[str, Any]], path: Path) -> int:
    """Log records (:mod:`agent.jsonlog`'s schema) into the recording ``path``: one text
    log per source (``logs/<source>``) on the timeline ``time`` (each record's Unix time).
    When ``path`` already holds a run's recording (``--rerun-save``), the records join
    that recording (its recording id, its chunks kept); else a new one. Returns how many
    were written."""
    import rerun as rr
    from rerun.chunk import RrdReader

    streams, recording_id = [], uuid.uuid4().hex
    if path.exists():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a file without footer warns
            rd = RrdReader(path)
            stores = [s for s in rd.recordings() if s.application_id == V.APP_ID]
            if stores:
                recording_id = stores[0].recording_id
                streams = [rd.stream(store=s) for s in stores]
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(V.APP_ID, recording_id=recording_id, send_properties=False)
    rec.save(tmp, default_blueprint=blueprint() if not streams else None)
    for s in streams:
        rec.send_chunks(s)
    for r in records:
        rec.set_time("time", timestamp=float(r["time"]))
        text = f"{r['event']} {json.dumps(r['fields'], default=str, sort_keys=True)}"
        level = RERUN_LEVELS[r["level"]]
        rec.log(f"{LOGS}/{r['source']}", rr.TextLog(text, level=level))
    rec.flush(timeout_sec=30.0)
    rec.disconnect()
    tmp.replace(path)
    return len(records)
