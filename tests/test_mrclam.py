"""UTIAS MR.CLAM loader: real dataset 6 (skipped if absent) and small synthetic folders."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from coordinator.world.datasets.mrclam import (
    DatasetError,
    PlanarDataset,
    RawDataset,
    build,
    load_raw,
)

DATASET = "MRCLAM_Dataset6"


def _wrap(a):
    return np.pi - np.mod(np.pi - np.asarray(a), 2.0 * np.pi)


@pytest.fixture(scope="module")
def raw(real_path: Path) -> RawDataset:
    return load_raw(real_path)


@pytest.fixture(scope="module")
def ds(raw: RawDataset) -> PlanarDataset:
    return build(raw, dt=1.0)


# ------------------------------------------------------------------------ real dataset 6


def test_real_load_time(real_path: Path) -> None:
    t = time.perf_counter()
    load_raw(real_path)
    assert time.perf_counter() - t < 3.0  # measured ~0.35 s


def test_real_shape(raw: RawDataset, ds: PlanarDataset) -> None:
    assert sorted(raw.robots) == [1, 2, 3, 4, 5]
    assert len(raw.barcodes) == 20
    assert sorted(ds.landmarks) == list(range(6, 21))
    for xy, std in ds.landmarks.values():
        assert xy.shape == (2,) and std.shape == (2,) and (std < 1e-3).all()
    # barcodes 43 (robot 1, once), 34 (robot 3, twice), 50 (robot 4, three times)
    assert ds.dropped_unknown_barcodes == 6
    assert [r.dropped_unknown_barcodes for r in raw.robots.values()] == [1, 0, 2, 3, 0]

    K = ds.times.shape[0]
    assert K == 756  # robot 1's ground truth ends ~128 s before the others'
    np.testing.assert_allclose(np.diff(ds.times), 1.0, atol=1e-6)
    assert [r.subject for r in ds.robots] == [1, 2, 3, 4, 5]
    for r in ds.robots:
        assert r.gt.shape == (K, 3) and r.odometry.shape == (K - 1, 3)
        assert np.isfinite(r.gt).all() and np.isfinite(r.odometry).all()
        assert (np.abs(r.gt[:, 2]) <= np.pi).all()
        keys = [(o.k, o.subject) for o in r.observations]
        assert keys == sorted(set(keys))  # sorted, one per (k, subject)
        assert all(o.subject != r.subject for o in r.observations)
        assert all(o.is_robot == (o.subject <= 5) for o in r.observations)
    n_rr = sum(len(r.robot_observations) for r in ds.robots)
    n_rl = sum(len(r.landmark_observations) for r in ds.robots)
    assert (n_rr, n_rl) == (1550, 6226)  # measured at dt = 1 s


def _compose(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([p[0] + c * u[0] - s * u[1], p[1] + s * u[0] + c * u[1], _wrap(p[2] + u[2])])


def test_real_dead_reckoning_drift(ds: PlanarDataset) -> None:
    """Odometry integrated from the first ground-truth pose stays close to ground truth.

    Measured over the first 30 s: 0.06-0.29 m and 0.015-0.26 rad depending on the robot,
    for 1.9-2.0 m travelled; over all 30 s windows (every 5 s) at most 0.88 m, 0.72 rad.
    """
    for r in ds.robots:
        p = r.gt[0].copy()
        for k in range(30):
            p = _compose(p, r.odometry[k])
        err = np.hypot(*(p[:2] - r.gt[30, :2]))
        travelled = np.hypot(r.odometry[:30, 0], r.odometry[:30, 1]).sum()
        assert travelled > 1.0
        assert err < 0.5 and err < 0.3 * travelled, (r.subject, err)
        assert abs(_wrap(p[2] - r.gt[30, 2])) < 0.4, r.subject

        worst = 0.0
        for k0 in range(0, len(ds.times) - 30, 5):
            p = r.gt[k0].copy()
            for k in range(k0, k0 + 30):
                p = _compose(p, r.odometry[k])
            worst = max(worst, float(np.hypot(*(p[:2] - r.gt[k0 + 30, :2]))))
        assert worst < 1.2, (r.subject, worst)


def test_real_odometry_matches_fine_euler(raw: RawDataset, ds: PlanarDataset) -> None:
    """Exact arc integration agrees with a midpoint-Euler integration at 1 ms steps."""
    T0, T1 = ds.times[0], ds.times[-1]
    h = 1e-3
    for r in ds.robots:
        odo = raw.robots[r.subject].odometry
        ts = (np.arange(int(round((T1 - T0) / h))) + 0.5) * h
        i = np.searchsorted(odo[:, 0] - T0, ts, side="right") - 1
        v, w = odo[i, 1], odo[i, 2]
        th = np.concatenate([[0.0], np.cumsum(w * h)])
        thm = th[:-1] + 0.5 * w * h
        x = np.concatenate([[0.0], np.cumsum(v * np.cos(thm) * h)])
        y = np.concatenate([[0.0], np.cumsum(v * np.sin(thm) * h)])
        g = np.rint((ds.times - T0) / h).astype(int)
        c, s = np.cos(th[g[:-1]]), np.sin(th[g[:-1]])
        DX, DY = x[g[1:]] - x[g[:-1]], y[g[1:]] - y[g[:-1]]
        ref = np.stack([c * DX + s * DY, -s * DX + c * DY, th[g[1:]] - th[g[:-1]]], -1)
        np.testing.assert_allclose(r.odometry, ref, atol=1e-5)


@pytest.mark.parametrize("robots", [True, False], ids=["robot-robot", "robot-landmark"])
def test_real_observations_match_geometry(ds: PlanarDataset, robots: bool) -> None:
    """Ranges and bearings agree with ground truth at the grid time.

    Measured (dt = 1 s, so up to 0.5 s of motion is in the residual): median |range
    residual| 0.083 m robot-robot, 0.099 m robot-landmark; median |bearing residual|
    0.0065 rad and 0.0078 rad.
    """
    gt = {r.subject: r.gt for r in ds.robots}
    dr, db = [], []
    for r in ds.robots:
        for o in r.observations:
            if o.is_robot != robots:
                continue
            p = r.gt[o.k]
            q = gt[o.subject][o.k, :2] if robots else ds.landmarks[o.subject][0]
            d = q - p[:2]
            dr.append(o.range - np.hypot(d[0], d[1]))
            db.append(_wrap(o.bearing - (np.arctan2(d[1], d[0]) - p[2])))
    dr, db = np.abs(dr), np.abs(db)
    assert len(dr) > 1000
    assert np.median(dr) < 0.2
    assert np.median(db) < 0.05
    assert np.percentile(dr, 90) < 0.5


def test_real_readings_fit_the_identity_extrinsic_on_the_true_poses(ds: PlanarDataset) -> None:
    """On the ground-truth poses, each robot's readings (landmarks and robots, robust fit,
    range sigma max(0.08 m, 0.045 x range), bearing 2 deg) put its camera at the body origin,
    aligned with the body: the sensor extrinsic the estimator should recover is the
    identity. Measured: rotations -0.21, +0.28, -0.27, -0.11, -0.14 deg, translations within
    0.05 m."""
    from scipy.optimize import least_squares

    gts = {r.subject: r.gt for r in ds.robots}
    for r in ds.robots:
        A = np.array(
            [
                (
                    *r.gt[o.k],
                    *(gts[o.subject][o.k][:2] if o.is_robot else ds.landmarks[o.subject][0]),
                    o.range,
                    o.bearing,
                )
                for o in r.observations
            ]
        )

        def residuals(q: np.ndarray, A: np.ndarray = A) -> np.ndarray:
            x, y, th = A[:, 0], A[:, 1], A[:, 2]
            sx = x + np.cos(th) * q[0] - np.sin(th) * q[1]
            sy = y + np.sin(th) * q[0] + np.cos(th) * q[1]
            dx, dy = A[:, 3] - sx, A[:, 4] - sy
            er = (A[:, 5] - np.hypot(dx, dy)) / np.maximum(0.08, 0.045 * A[:, 5])
            eb = _wrap(A[:, 6] - np.arctan2(dy, dx) + th + q[2]) / np.radians(2.0)
            return np.concatenate([er, eb])

        q = least_squares(residuals, np.zeros(3), loss="huber", f_scale=3.0).x
        assert abs(np.degrees(q[2])) < 0.5, (r.subject, q)
        assert np.hypot(q[0], q[1]) < 0.06, (r.subject, q)


def test_real_build_window(raw: RawDataset, ds: PlanarDataset) -> None:
    sub = build(raw, dt=0.5, t_start=ds.times[10], duration=30.0)
    assert sub.times.shape == (61,)
    assert sub.times[0] == ds.times[10]
    np.testing.assert_allclose(sub.robots[0].gt[::2], ds.robots[0].gt[10:41], atol=1e-6)
    with pytest.raises(ValueError):
        build(raw, t_start=ds.times[0] - 1.0)
    with pytest.raises(ValueError):
        build(raw, duration=1e4)
    with pytest.raises(ValueError):
        build(raw, dt=0.0)


# --------------------------------------------------------------------- synthetic folders

HEADER = "# synthetic MR.CLAM\n# Time [s]  ...\n"
BARCODES = {1: 5, 2: 14, 6: 63, 7: 81}  # subject -> barcode


def _write(folder: Path, name: str, rows: list[str]) -> None:
    (folder / name).write_text(HEADER + "".join(r + "\n" for r in rows))


def _make(folder: Path, v: float = 0.2, w: float = 0.3) -> Path:
    """Two robots over [100, 110] s, constant commands (v, w), 0.1 s odometry samples,
    ground truth every 0.3 s from 99.9 s (x = n + 0.1 (t - 100), y = -n, theta linear)."""
    folder.mkdir(parents=True, exist_ok=True)
    _write(folder, "Barcodes.dat", [f"{s}\t{b}" for s, b in BARCODES.items()])
    _write(
        folder,
        "Landmark_Groundtruth.dat",
        ["6 1.0 2.0 0.001 0.002", "7 -1.0 0.5 0.001 0.001"],
    )
    for n in (1, 2):
        ts = 99.9 + 0.3 * np.arange(35)  # 99.9 .. 110.1, off the 1 s grid
        th = 2.6 + 0.1 * (ts - 100.0)  # crosses +-pi at t = 105.4
        _write(
            folder,
            f"Robot{n}_Groundtruth.dat",
            [
                f"{t:.3f} {n + 0.1 * (t - 100):.6f} {-n:.6f} {_wrap(a):.6f}"
                for t, a in zip(ts, th, strict=True)
            ],
        )
        _write(
            folder,
            f"Robot{n}_Odometry.dat",
            [f"{t:.3f} {v} {w}" for t in np.arange(100.0, 110.0 + 1e-9, 0.1)],
        )
    _write(
        folder,
        "Robot1_Measurement.dat",
        [
            "100.700 14 1.50 0.10",  # robot 2, k=1 (0.3 s off)
            "101.100 14 1.40 0.20",  # robot 2, k=1, closer: kept
            "101.100 63 2.00 -0.30",  # landmark 6, k=1
            "101.200 5 0.10 0.00",  # itself: left out
            "101.200 99 3.00 0.00",  # unknown barcode: dropped
            "102.600 81 2.50 0.40",  # landmark 7, k=3 (nearest to 103)
            "102.600 77 2.50 0.40",  # unknown barcode: dropped
        ],
    )
    _write(folder, "Robot2_Measurement.dat", ["105.000 5 1.0 3.0"])
    return folder


def test_synthetic_build(tmp_path: Path) -> None:
    v, w = 0.2, 0.3
    raw = load_raw(_make(tmp_path / "d", v, w))
    assert raw.dropped_unknown_barcodes == 2
    assert raw.robots[1].dropped_unknown_barcodes == 2
    assert raw.barcodes == {b: s for s, b in BARCODES.items()}
    ds = build(raw, dt=1.0, compensate=False)
    assert ds.dropped_unknown_barcodes == 2
    np.testing.assert_allclose(ds.times, np.arange(100.0, 111.0))
    np.testing.assert_allclose(ds.landmarks[6][0], [1.0, 2.0])
    np.testing.assert_allclose(ds.landmarks[6][1], [0.001, 0.002])

    r1 = ds.robot(1)
    # theta interpolated on the circle: wraps through +-pi instead of sweeping back
    np.testing.assert_allclose(r1.gt[:, 2], _wrap(2.6 + 0.1 * np.arange(11)), atol=2e-6)
    np.testing.assert_allclose(r1.gt[:, 0], 1.0 + 0.1 * np.arange(11), atol=1e-6)
    # exact unicycle arc for constant (v, w) over 1 s
    d = w * 1.0
    arc = [v * np.sin(d) / w, v * (1 - np.cos(d)) / w, d]
    np.testing.assert_allclose(r1.odometry, np.tile(arc, (10, 1)), atol=1e-12)

    obs = [(o.k, o.subject, o.range, o.bearing, o.is_robot) for o in r1.observations]
    assert obs == [(1, 2, 1.40, 0.20, True), (1, 6, 2.00, -0.30, False), (3, 7, 2.5, 0.4, False)]
    assert [o.subject for o in r1.robot_observations] == [2]
    assert [o.subject for o in ds.robot(2).observations] == [1]


def test_observations_are_compensated_to_the_grid_time(tmp_path: Path) -> None:
    """Robot 1 turns at w = 0.3 rad/s while moving at v = 0.2 m/s; its reading of landmark 6
    at 101.1 s goes to the grid time 101 s, re-expressed by its own 0.1 s arc; the one of
    landmark 7 at 102.6 s to 103 s, by the inverse of the 0.4 s arc."""
    v, w = 0.2, 0.3
    ds = build(load_raw(_make(tmp_path / "d", v, w)), dt=1.0, compensate=True)
    got = {o.subject: (o.range, o.bearing) for o in ds.robot(1).observations}
    for subject, r, b, tau in ((6, 2.00, -0.30, 0.1), (7, 2.5, 0.4, -0.4)):
        # pose of the reading's frame in the grid-time frame: the arc over tau (< 0: back)
        d = w * tau
        x, y = v * np.sin(d) / w, v * (1 - np.cos(d)) / w
        p = np.array([r * np.cos(b), r * np.sin(b)])
        q = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]]) @ p + [x, y]
        assert got[subject][0] == pytest.approx(np.hypot(*q), abs=1e-12)
        assert got[subject][1] == pytest.approx(np.arctan2(q[1], q[0]), abs=1e-12)
        assert abs(got[subject][1] - b) > 0.02  # a visible correction
    raw_ds = build(load_raw(tmp_path / "d"), dt=1.0)
    assert {o.subject: o.range for o in raw_ds.robot(1).observations}[6] == 2.0


def test_synthetic_straight_and_zero_w(tmp_path: Path) -> None:
    ds = build(load_raw(_make(tmp_path / "d", v=0.5, w=0.0)), dt=2.0)
    np.testing.assert_allclose(ds.robot(2).odometry, np.tile([1.0, 0.0, 0.0], (5, 1)), atol=1e-12)


@pytest.mark.parametrize(
    "name",
    [
        "Barcodes.dat",
        "Landmark_Groundtruth.dat",
        "Robot1_Groundtruth.dat",
        "Robot2_Odometry.dat",
        "Robot2_Measurement.dat",
    ],
)
def test_missing_file(tmp_path: Path, name: str) -> None:
    folder = _make(tmp_path / "d")
    (folder / name).unlink()
    with pytest.raises(DatasetError, match=name) as e:
        load_raw(folder)
    assert e.value.file == name


def test_missing_folder_and_no_robots(tmp_path: Path) -> None:
    with pytest.raises(DatasetError):
        load_raw(tmp_path / "nope")
    folder = _make(tmp_path / "d")
    for f in folder.glob("Robot*"):
        f.unlink()
    with pytest.raises(DatasetError, match="Robot1_Groundtruth.dat"):
        load_raw(folder)


def _corrupt(folder: Path, name: str, line: int, text: str) -> None:
    """Replace 1-based ``line`` of ``name`` with ``text``."""
    lines = (folder / name).read_text().split("\n")
    lines[line - 1] = text
    (folder / name).write_text("\n".join(lines))


@pytest.mark.parametrize(
    ("name", "line", "text", "what"),
    [
        ("Robot2_Odometry.dat", 57, "105.400 0.2", "expected 3 columns, got 2"),
        ("Robot2_Odometry.dat", 3, "100.000 0.2 0.3 7", "expected 3 columns, got 4"),
        ("Robot1_Groundtruth.dat", 12, "102.600 1.26 -1.0 abc", "non-numeric value 'abc'"),
        ("Robot1_Measurement.dat", 5, "101.100 x63 2.00 -0.30", "non-numeric value 'x63'"),
        ("Robot1_Groundtruth.dat", 8, "101.400 nan -1.0 2.74", "non-finite value 'nan'"),
        ("Robot1_Odometry.dat", 40, "101.000 0.2 0.3", "before the previous row"),
        ("Robot1_Measurement.dat", 4, "101.100 14.5 1.4 0.2", "must be an integer"),
        ("Barcodes.dat", 4, "2 5", "duplicate barcode 5"),
        ("Barcodes.dat", 6, "21 99", "subject 21 outside 1-20"),
        ("Landmark_Groundtruth.dat", 3, "3 0 0 0 0", "landmark subject 3 outside 6-20"),
    ],
)
def test_malformed_line(tmp_path: Path, name: str, line: int, text: str, what: str) -> None:
    folder = _make(tmp_path / "d")
    _corrupt(folder, name, line, text)
    with pytest.raises(DatasetError) as e:
        load_raw(folder)
    assert str(e.value).startswith(f"{name} line {line}: ")
    assert what in str(e.value)
    assert (e.value.file, e.value.line) == (name, line)


def test_blank_lines_count_toward_line_numbers(tmp_path: Path) -> None:
    folder = _make(tmp_path / "d")
    p = folder / "Robot1_Odometry.dat"
    lines = p.read_text().split("\n")
    lines.insert(5, "   ")
    lines.insert(6, "# a comment")
    lines[20] = "oops 1 2"
    p.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"^Robot1_Odometry\.dat line 21: non-numeric"):
        load_raw(folder)
