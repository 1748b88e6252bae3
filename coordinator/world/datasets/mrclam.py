"""Loader for the UTIAS MR.CLAM multi-robot dataset (Leung et al., IJRR 2011), text format.

Two stages:

- :func:`load_raw` parses and validates the original ``.dat`` files of one dataset folder
  (``Barcodes.dat``, ``Landmark_Groundtruth.dat`` and, per robot N, ``RobotN_Groundtruth.dat``,
  ``RobotN_Odometry.dat``, ``RobotN_Measurement.dat``). Every problem in a file raises
  :class:`DatasetError` naming the file and, where there is one, the 1-based line number.
  Measurement barcodes are mapped to subject numbers; rows with a barcode that is in no row
  of ``Barcodes.dat`` are dropped and counted.
- :func:`build` synchronises the raw streams onto a common time grid ``t_k = t0 + k dt``:
  ground-truth poses at the grid times, odometry as relative SE(2) motions between
  consecutive grid times, and range-bearing observations assigned to the nearest grid time
  (optionally re-expressed there by the observer's own odometry).

Odometry is integrated *exactly*: the velocity commands ``(v, w)`` are held constant from
one odometry sample to the next (zero-order hold) and each constant-velocity piece is a
unicycle arc, ``dx = v sin(w tau) / w``, ``dy = v (1 - cos(w tau)) / w``,
``dtheta = w tau`` in the body frame at the start of the piece; pieces are split at grid
times and composed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np

ROBOT_SUBJECTS = range(1, 6)
"""Subject numbers of the robots (README: subjects 1-5 are robots)."""
LANDMARK_SUBJECTS = range(6, 21)
"""Subject numbers of the landmarks (README: subjects 6-20)."""

BARCODES_FILE = "Barcodes.dat"
LANDMARKS_FILE = "Landmark_Groundtruth.dat"
ROBOT_KINDS = ("Groundtruth", "Odometry", "Measurement")
_ROBOT_FILE_RE = re.compile(r"^Robot(\d+)_(Groundtruth|Odometry|Measurement)\.dat$")
_NCOLS = {"Groundtruth": 4, "Odometry": 3, "Measurement": 4}


class DatasetError(ValueError):
    """A dataset file is missing or malformed.

    The message reads ``"<file> line <n>: <what>"`` (or ``"<file>: <what>"`` when the
    problem is not tied to one line); ``file`` is the file's base name, ``line`` the
    1-based line number or ``None``.
    """

    def __init__(self, file: str | Path, line: int | None, what: str) -> None:
        self.path = Path(file)
        self.file = self.path.name
        self.line = line
        self.what = what
        where = self.file if line is None else f"{self.file} line {line}"
        super().__init__(f"{where}: {what}")


# --------------------------------------------------------------------------- raw data


@dataclass(frozen=True, eq=False)
class RawRobot:
    """One robot's streams as read from its three files, in file order.

    Attributes:
        subject: robot subject number (1-5), the ``N`` of ``RobotN_*.dat``.
        groundtruth: (N, 4) rows ``time [s], x [m], y [m], theta [rad]``.
        odometry: (M, 3) rows ``time [s], v [m/s], w [rad/s]`` (velocity commands).
        measurements: (L, 4) rows ``time [s], subject, range [m], bearing [rad]``; the
            barcode column of the file is already mapped to the observed subject number.
        dropped_unknown_barcodes: measurement rows dropped because their barcode is in no
            row of ``Barcodes.dat``.
    """

    subject: int
    groundtruth: np.ndarray
    odometry: np.ndarray
    measurements: np.ndarray
    dropped_unknown_barcodes: int


@dataclass(frozen=True, eq=False)
class RawDataset:
    """A parsed, validated MR.CLAM dataset folder.

    Attributes:
        path: the folder.
        barcodes: barcode number -> subject number.
        landmarks: landmark subject -> (xy (2,) [m], std (2,) [m]) from
            ``Landmark_Groundtruth.dat``.
        robots: robot subject -> :class:`RawRobot`, in increasing subject order.
    """

    path: Path
    barcodes: dict[int, int]
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]]
    robots: dict[int, RawRobot]

    @property
    def dropped_unknown_barcodes(self) -> int:
        """Measurement rows dropped over all robots (barcode in no row of Barcodes.dat)."""
        return sum(r.dropped_unknown_barcodes for r in self.robots.values())


def _read_table(path: Path, ncols: int) -> tuple[np.ndarray, np.ndarray]:
    """Parse a whitespace-separated numeric table with '#' header/comment lines.

    Returns ``(data (N, ncols) float64, line (N,) int)`` where ``line`` holds the 1-based
    line number of each data row. Blank lines are skipped. Raises :class:`DatasetError`
    for a missing or unreadable file, a wrong column count, a non-numeric or a non-finite
    value, naming the first offending line.
    """
    if not path.is_file():
        raise DatasetError(path, None, "missing file" if not path.exists() else "not a file")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise DatasetError(path, line, "not UTF-8 text") from None
    lines = text.split("\n")
    idx = [i for i, s in enumerate(lines) if s.strip() and not s.lstrip().startswith("#")]
    line_no = np.asarray(idx, dtype=np.int64) + 1
    rows = [lines[i] for i in idx]
    if not rows:
        return np.empty((0, ncols)), line_no
    data: np.ndarray | None = None
    try:  # fast path, C parser
        data = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        data = None
    if data is None or data.shape != (len(rows), ncols):
        data = _parse_rows_slowly(path, rows, line_no, ncols)
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        tok = rows[r].split()[c]
        raise DatasetError(path, int(line_no[r]), f"non-finite value {tok!r} in column {c + 1}")
    return data, line_no


def _parse_rows_slowly(path: Path, rows: list[str], line_no: np.ndarray, ncols: int) -> np.ndarray:
    """Python-level parse that locates the first bad row (the fast path refused the table)."""
    toks = [s.split() for s in rows]
    counts = np.fromiter(map(len, toks), dtype=np.int64, count=len(toks))
    wrong = np.flatnonzero(counts != ncols)
    if wrong.size:
        r = int(wrong[0])
        raise DatasetError(path, int(line_no[r]), f"expected {ncols} columns, got {int(counts[r])}")
    try:
        return np.array(list(chain.from_iterable(toks)), dtype=np.float64).reshape(-1, ncols)
    except ValueError:
        pass
    for r, row in enumerate(toks):
        for c, tok in enumerate(row):
            try:
                float(tok)
            except ValueError:
                raise DatasetError(
                    path, int(line_no[r]), f"non-numeric value {tok!r} in column {c + 1}"
                ) from None
    raise DatasetError(path, None, "could not parse as a numeric table")  # pragma: no cover


def _integer_column(path: Path, data: np.ndarray, line_no: np.ndarray, col: int) -> np.ndarray:
    vals = data[:, col]
    ints = np.rint(vals)
    bad = np.flatnonzero(ints != vals)
    if bad.size:
        r = int(bad[0])
        raise DatasetError(
            path, int(line_no[r]), f"column {col + 1} must be an integer, got {float(vals[r])!r}"
        )
    return ints.astype(np.int64)


def _check_in(path: Path, vals: np.ndarray, line_no: np.ndarray, allowed: range, what: str) -> None:
    bad = np.flatnonzero((vals < allowed.start) | (vals >= allowed.stop))
    if bad.size:
        r = int(bad[0])
        raise DatasetError(
            path,
            int(line_no[r]),
            f"{what} {int(vals[r])} outside {allowed.start}-{allowed.stop - 1}",
        )


def _check_unique(path: Path, vals: np.ndarray, line_no: np.ndarray, what: str) -> None:
    seen: dict[int, int] = {}
    for v, n in zip(vals.tolist(), line_no.tolist(), strict=True):
        if v in seen:
            raise DatasetError(path, n, f"duplicate {what} {v} (first on line {seen[v]})")
        seen[v] = n


def _check_times(path: Path, t: np.ndarray, line_no: np.ndarray) -> None:
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        r = int(back[0]) + 1
        raise DatasetError(
            path,
            int(line_no[r]),
            f"time {float(t[r])!r} is before the previous row's time {float(t[r - 1])!r}",
        )


def _read_barcodes(path: Path) -> dict[int, int]:
    data, line_no = _read_table(path, 2)
    if data.shape[0] == 0:
        raise DatasetError(path, None, "no data rows")
    subj = _integer_column(path, data, line_no, 0)
    code = _integer_column(path, data, line_no, 1)
    _check_in(path, subj, line_no, range(ROBOT_SUBJECTS.start, LANDMARK_SUBJECTS.stop), "subject")
    _check_unique(path, subj, line_no, "subject")
    _check_unique(path, code, line_no, "barcode")
    return dict(zip(code.tolist(), subj.tolist(), strict=True))


def _read_landmarks(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    data, line_no = _read_table(path, 5)
    subj = _integer_column(path, data, line_no, 0)
    _check_in(path, subj, line_no, LANDMARK_SUBJECTS, "landmark subject")
    _check_unique(path, subj, line_no, "landmark subject")
    neg = np.flatnonzero((data[:, 3:5] < 0).any(axis=1))
    if neg.size:
        raise DatasetError(path, int(line_no[neg[0]]), "negative standard deviation")
    order = np.argsort(subj, kind="stable")
    return {int(subj[i]): (data[i, 1:3].copy(), data[i, 3:5].copy()) for i in order}


def _read_robot_file(path: Path, kind: str) -> tuple[np.ndarray, np.ndarray]:
    data, line_no = _read_table(path, _NCOLS[kind])
    if kind != "Measurement" and data.shape[0] == 0:
        raise DatasetError(path, None, "no data rows")
    _check_times(path, data[:, 0], line_no)
    return data, line_no


def load_raw(path: str | Path) -> RawDataset:
    """Parse and validate one MR.CLAM dataset folder.

    Robots are discovered from the ``RobotN_*.dat`` files present (N in 1-5); every robot
    found must have all three of its files, and ``Barcodes.dat`` and
    ``Landmark_Groundtruth.dat`` must exist. Times in each robot file must be
    non-decreasing. Measurement rows whose barcode is in no row of ``Barcodes.dat`` are
    dropped and counted in :attr:`RawRobot.dropped_unknown_barcodes`.

    Raises:
        DatasetError: naming the file (and the 1-based line) of the first problem found.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(root, None, "dataset folder not found")
    barcodes = _read_barcodes(root / BARCODES_FILE)
    landmarks = _read_landmarks(root / LANDMARKS_FILE)

    found: set[int] = set()
    for f in root.iterdir():
        m = _ROBOT_FILE_RE.match(f.name)
        if m:
            n = int(m.group(1))
            if n not in ROBOT_SUBJECTS:
                raise DatasetError(
                    f, None, f"robot number {n} outside {ROBOT_SUBJECTS[0]}-{ROBOT_SUBJECTS[-1]}"
                )
            found.add(n)
    if not found:
        raise DatasetError(root / "Robot1_Groundtruth.dat", None, "missing file (no robot files)")

    code_keys = np.array(sorted(barcodes), dtype=np.int64)
    code_vals = np.array([barcodes[c] for c in code_keys.tolist()], dtype=np.int64)
    robots: dict[int, RawRobot] = {}
    for n in sorted(found):
        files = {k: root / f"Robot{n}_{k}.dat" for k in ROBOT_KINDS}
        for f in files.values():
            if not f.exists():
                raise DatasetError(f, None, "missing file")
        gt, _ = _read_robot_file(files["Groundtruth"], "Groundtruth")
        odo, _ = _read_robot_file(files["Odometry"], "Odometry")
        meas, meas_lines = _read_robot_file(files["Measurement"], "Measurement")
        code = _integer_column(files["Measurement"], meas, meas_lines, 1)
        pos = np.clip(np.searchsorted(code_keys, code), 0, len(code_keys) - 1)
        known = code_keys[pos] == code
        meas = meas[known].copy()
        meas[:, 1] = code_vals[pos[known]]
        robots[n] = RawRobot(
            subject=n,
            groundtruth=gt,
            odometry=odo,
            measurements=meas,
            dropped_unknown_barcodes=int((~known).sum()),
        )
    return RawDataset(path=root, barcodes=barcodes, landmarks=landmarks, robots=robots)


# ---------------------------------------------------------------------- synchronised data


@dataclass(frozen=True)
class PlanarObservation:
    """A range-bearing observation by a robot, assigned to a grid time.

    Attributes:
        k: grid index (the observation's time is within ``dt/2`` of ``times[k]``).
        subject: observed subject (1-5 a robot, 6-20 a landmark).
        range: distance [m] from the observer's camera (= body origin) to the subject.
        bearing: angle [rad] of the subject in the observer's body frame, CCW from +x.
        is_robot: the subject is a robot (else a landmark).
    """

    k: int
    subject: int
    range: float
    bearing: float
    is_robot: bool


@dataclass(frozen=True, eq=False)
class RobotStream:
    """One robot on the common time grid.

    Attributes:
        subject: robot subject number (1-5).
        gt: (K, 3) ground-truth pose ``x [m], y [m], theta [rad]`` (theta in (-pi, pi]) at
            each grid time.
        odometry: (K-1, 3) row ``k-1`` is the relative motion ``dx, dy, dtheta`` from grid
            time ``k-1`` to ``k``, in the body frame at ``t_{k-1}`` (dtheta in (-pi, pi]),
            integrated from the velocity commands.
        observations: sorted by ``(k, subject)``; at most one per subject and grid index.
    """

    subject: int
    gt: np.ndarray
    odometry: np.ndarray
    observations: list[PlanarObservation]

    @property
    def robot_observations(self) -> list[PlanarObservation]:
        """Observations of other robots."""
        return [o for o in self.observations if o.is_robot]

    @property
    def landmark_observations(self) -> list[PlanarObservation]:
        """Observations of landmarks."""
        return [o for o in self.observations if not o.is_robot]


@dataclass(frozen=True, eq=False)
class PlanarDataset:
    """MR.CLAM synchronised onto the grid ``times[k] = times[0] + k dt``.

    Attributes:
        times: (K,) grid times [s] (absolute, as in the files).
        robots: one stream per robot, in increasing subject order.
        landmarks: landmark subject -> (xy (2,) [m], std (2,) [m]).
        dropped_unknown_barcodes: measurement rows dropped because their barcode is in no
            row of ``Barcodes.dat`` (over all robots, whole files).
    """

    times: np.ndarray
    robots: list[RobotStream]
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]]
    dropped_unknown_barcodes: int

    def robot(self, subject: int) -> RobotStream:
        """The stream of robot ``subject``."""
        for r in self.robots:
            if r.subject == subject:
                return r
        raise KeyError(subject)


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _interp_pose(gt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Ground-truth pose at times ``t``: x, y linear, theta linear on the unwrapped circle."""
    tt = gt[:, 0]
    theta = np.unwrap(gt[:, 3])
    return np.stack(
        [np.interp(t, tt, gt[:, 1]), np.interp(t, tt, gt[:, 2]), _wrap(np.interp(t, tt, theta))],
        axis=-1,
    )


def _integrate_odometry(odo: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Relative body-frame motions between consecutive ``times`` (exact arc integration).

    ``odo`` rows are ``time, v, w``; sample i's command holds on ``[t_i, t_{i+1})``.
    Requires ``odo[0, 0] <= times[0]``.
    """
    K = times.shape[0]
    if K < 2:
        return np.zeros((0, 3))
    t_odo = odo[:, 0]
    inner = t_odo[(t_odo > times[0]) & (t_odo < times[-1])]
    b = np.union1d(times, inner)  # piece boundaries, sorted, unique, contains every grid time
    tau = np.diff(b)
    i = np.searchsorted(t_odo, b[:-1], side="right") - 1  # command in force on each piece
    v, w = odo[i, 1], odo[i, 2]
    dth = w * tau
    # Arc in the piece's start frame: v tau [sin(d)/d, (1 - cos d)/d], d = w tau.
    lx = v * tau * np.sinc(dth / np.pi)
    ly = v * tau * np.sin(dth / 2.0) * np.sinc(dth / (2.0 * np.pi))
    phi = np.concatenate([[0.0], np.cumsum(dth)])  # heading at each boundary (frame of b[0])
    c, s = np.cos(phi[:-1]), np.sin(phi[:-1])
    px = np.concatenate([[0.0], np.cumsum(c * lx - s * ly)])
    py = np.concatenate([[0.0], np.cumsum(s * lx + c * ly)])
    g = np.searchsorted(b, times)
    i0, i1 = g[:-1], g[1:]
    DX, DY, th0 = px[i1] - px[i0], py[i1] - py[i0], phi[i0]
    c0, s0 = np.cos(th0), np.sin(th0)
    return np.stack([c0 * DX + s0 * DY, -s0 * DX + c0 * DY, _wrap(phi[i1] - phi[i0])], axis=-1)


def _relative_motion(odo: np.ndarray, t_from: float, t_to: float) -> np.ndarray | None:
    """The body pose at ``t_to`` in the body frame at ``t_from`` (x, y, theta), from the
    odometry; None where the odometry does not cover both times."""
    a, b = min(t_from, t_to), max(t_from, t_to)
    if a < odo[0, 0] or b > odo[-1, 0]:
        return None
    if b == a:
        return np.zeros(3)
    dx, dy, dth = _integrate_odometry(odo, np.array([a, b]))[0]
    if t_to >= t_from:
        return np.array([dx, dy, dth])
    c, s = np.cos(dth), np.sin(dth)  # the inverse motion
    return np.array([-(c * dx + s * dy), s * dx - c * dy, -dth])


def _compensate(r: float, bearing: float, motion: np.ndarray) -> tuple[float, float]:
    """Range and bearing of a point seen at (r, bearing) from a body frame that lies at
    ``motion`` (x, y, theta) in the frame it is re-expressed in."""
    px, py = r * np.cos(bearing), r * np.sin(bearing)
    c, s = np.cos(motion[2]), np.sin(motion[2])
    qx, qy = c * px - s * py + motion[0], s * px + c * py + motion[1]
    return float(np.hypot(qx, qy)), float(np.arctan2(qy, qx))


def _assign_observations(
    meas: np.ndarray,
    times: np.ndarray,
    dt: float,
    self_subject: int,
    odo: np.ndarray | None = None,
) -> list[PlanarObservation]:
    """Nearest-grid-time assignment; per (k, subject) keep the one closest to ``times[k]``.

    With ``odo`` (the observer's odometry), each kept reading is re-expressed in the
    observer's body frame at the grid time by the observer's own motion between the two
    times (the sensor sits at the body origin, as on MR.CLAM's robots): a robot turning at
    0.5 rad/s would otherwise see a bearing off by up to 14 degrees half a step away. The
    observed robot's own motion in that interval is not compensated (its heading is what
    is being estimated)."""
    K = times.shape[0]
    if meas.shape[0] == 0 or K == 0:
        return []
    t, subj = meas[:, 0], meas[:, 1].astype(np.int64)
    k = np.rint((t - times[0]) / dt).astype(np.int64)
    inside = (k >= 0) & (k < K)
    kc = np.clip(k, 0, K - 1)
    off = np.abs(t - times[kc])
    keep = inside & (off <= dt / 2.0) & (subj != self_subject)
    rows = np.flatnonzero(keep)
    order = rows[np.lexsort((off[rows], subj[rows], k[rows]))]  # stable: file order on ties
    ks, ss = k[order], subj[order]
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = (ks[1:] != ks[:-1]) | (ss[1:] != ss[:-1])
    sel = order[first]
    out = []
    for kk, sj, r, be, t_obs in zip(
        k[sel].tolist(),
        subj[sel].tolist(),
        meas[sel, 2].tolist(),
        meas[sel, 3].tolist(),
        t[sel].tolist(),
        strict=True,
    ):
        if odo is not None:
            motion = _relative_motion(odo, float(times[kk]), t_obs)
            if motion is not None:
                r, be = _compensate(r, be, motion)
        out.append(
            PlanarObservation(
                k=int(kk), subject=int(sj), range=r, bearing=be, is_robot=sj in ROBOT_SUBJECTS
            )
        )
    return out


def build(
    raw: RawDataset,
    dt: float = 1.0,
    t_start: float | None = None,
    duration: float | None = None,
    compensate: bool = False,
) -> PlanarDataset:
    """Synchronise a :class:`RawDataset` onto the grid ``t_k = t0 + k dt``.

    Args:
        raw: from :func:`load_raw`.
        dt: grid step [s], > 0.
        t_start: ``t0``; by default the latest first-sample time over all robots' ground
            truth and odometry (the earliest time at which every stream is defined).
        duration: grid span [s]; the grid is ``t0 .. t0 + floor(duration / dt) dt``. By
            default it runs to the earliest last-sample time over all robots' ground truth
            and odometry.

    Ground truth is interpolated (x, y linearly, theta on the circle). Odometry is
    integrated exactly as unicycle arcs with the commands held constant between samples
    (see the module docstring). Each measurement goes to the nearest grid index (within
    ``dt/2``; measurements outside the grid are left out), self-observations are left out,
    and of several observations of one subject in one grid cell the one closest to the
    grid time is kept; with ``compensate`` it is re-expressed at the grid time by the
    observer's own odometry (see :func:`_assign_observations`; on dataset 6's first 120 s
    this changed the ATE by 1 %, so it is off by default).

    Raises:
        ValueError: bad ``dt``/``duration``, or a grid outside the span covered by every
            robot's ground truth and odometry.
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    if not raw.robots:
        raise ValueError("dataset has no robots")
    starts = [max(r.groundtruth[0, 0], r.odometry[0, 0]) for r in raw.robots.values()]
    ends = [min(r.groundtruth[-1, 0], r.odometry[-1, 0]) for r in raw.robots.values()]
    lo, hi = float(max(starts)), float(min(ends))
    t0 = lo if t_start is None else float(t_start)
    if not (np.isfinite(t0) and lo <= t0 <= hi):
        raise ValueError(f"t_start {t0!r} outside the span [{lo!r}, {hi!r}] covered by all robots")
    if duration is None:
        n = int(np.floor((hi - t0) / dt))
    else:
        if not (np.isfinite(duration) and duration >= 0):
            raise ValueError(f"duration must be finite and >= 0, got {duration!r}")
        n = int(np.floor(duration / dt + 1e-9))
        if t0 + n * dt > hi + 1e-6:
            raise ValueError(
                f"grid end {t0 + n * dt!r} after {hi!r}, the end of the span covered by all robots"
            )
    times = t0 + dt * np.arange(n + 1, dtype=np.float64)

    streams = [
        RobotStream(
            subject=r.subject,
            gt=_interp_pose(r.groundtruth, times),
            odometry=_integrate_odometry(r.odometry, times),
            observations=_assign_observations(
                r.measurements, times, dt, r.subject, r.odometry if compensate else None
            ),
        )
        for r in raw.robots.values()
    ]
    return PlanarDataset(
        times=times,
        robots=streams,
        landmarks={s: (xy.copy(), sd.copy()) for s, (xy, sd) in raw.landmarks.items()},
        dropped_unknown_barcodes=raw.dropped_unknown_barcodes,
    )
