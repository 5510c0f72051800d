"""Victoria Park: the acfr_ute model, the converter on the shared data (row counts, time base,
units, bearing convention), a replay of the first minute, and (slow) the full run."""

import importlib.util
import json
import math
import os
import pathlib
import sys

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.data import read_log, victoria_park_log
from jaxslam.data._victoria import dead_reckoning, load_victoria_park_raw
from jaxslam.jobs import replay

try:
    from evo_check import evo_metric
except ImportError:  # e.g. --import-mode=importlib: the tests folder is not on sys.path
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from evo_check import evo_metric

VP = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "victoria_park"

# -- the model (no data needed) ------------------------------------------------------------------

rng = np.random.default_rng(0)
POSES = [np.array([*rng.uniform(-50, 50, 2), rng.uniform(-3, 3)]) for _ in range(4)]
CONTROLS = [
    np.array([3.0, 0.2]),
    np.array([6.5, -0.55]),
    np.array([0.0, 0.3]),
    np.array([1.0, 0.0]),
]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("u", CONTROLS)
def test_acfr_ute_jacobians_match_autodiff(pose, u):
    m = js.models.AcfrUte()
    args = (jnp.asarray(pose), jnp.asarray(u), jnp.asarray(0.025))
    Fx, Fu = m.jacobians(*args)
    Ax, Au = jax.jacfwd(m.__call__, argnums=(0, 1))(*args)
    np.testing.assert_allclose(Fx, Ax, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Fu, Au, rtol=1e-12, atol=1e-14)
    Rx, Ru = jax.jacrev(m.__call__, argnums=(0, 1))(*args)
    np.testing.assert_allclose(Fu, Ru, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Fx, Rx, rtol=1e-12, atol=1e-14)


def test_acfr_ute_kinematics():
    """Straight: the laser moves like the rear axle; turning: the rear axle centre moves on a
    circle of radius L / tan(alpha) and the encoder (H to the left) reads the inner speed."""
    m = js.models.AcfrUte()
    L, H, a, b = 2.83, 0.76, 0.95, 0.5
    p = m(jnp.array([1.0, 2.0, 0.3]), jnp.array([2.0, 0.0]), 0.5)
    np.testing.assert_allclose(p, [1 + math.cos(0.3), 2 + math.sin(0.3), 0.3], atol=1e-14)
    alpha, ve, dt = 0.2, 3.0, 1e-3
    vc = ve / (1 - H / L * math.tan(alpha))
    w = vc * math.tan(alpha) / L
    assert vc * (1 - w * H / vc) == pytest.approx(ve)  # encoder speed = vc - omega H
    # integrate the laser point: it circles the instantaneous centre at its own radius
    pose = jnp.array([a + L, b, 0.0])  # rear axle centre at the origin
    for _ in range(500):
        pose = m(pose, jnp.array([ve, alpha]), dt)
    centre = np.array([0.0, L / math.tan(alpha)])
    r0 = np.hypot(a + L, b - centre[1])
    assert np.hypot(pose[0] - centre[0], pose[1] - centre[1]) == pytest.approx(r0, rel=1e-3)
    assert float(pose[2]) == pytest.approx(500 * dt * w, rel=1e-12)


def test_dead_reckoning_matches_the_model():
    t = np.array([0.0, 0.025, 0.05, 0.1, 0.2])
    u = np.array([[2.0, 0.1], [2.5, -0.2], [3.0, 0.3], [1.0, 0.0], [0.0, 0.0]])
    poses, arc = dead_reckoning(t, u[:, 0], u[:, 1], (1.0, -2.0, 0.4))
    m = js.models.AcfrUte()
    x = jnp.array([1.0, -2.0, 0.4])
    for k in range(len(t) - 1):
        x = m(x, jnp.asarray(u[k]), t[k + 1] - t[k])
        np.testing.assert_allclose(poses[k + 1, :2], x[:2], atol=1e-12)
        np.testing.assert_allclose(js.wrap_angle(poses[k + 1, 2] - x[2]), 0.0, atol=1e-12)
    assert np.all(np.diff(arc) >= 0)


# -- the shared data ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def vp_dir():
    need = ["aa3_dr.mat", "aa3_gpsx.mat", "tree_detections_rfs_slam/measurements.dat"]
    missing = [f for f in need if not (VP / f).exists()]
    if missing:
        pytest.skip(f"Victoria Park data not found at {VP} (missing {missing}; shared data absent)")
    pytest.importorskip("scipy.io", reason="reading the .mat files needs scipy")
    return VP


@pytest.fixture(scope="module")
def vp_log(vp_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("vp_log")
    s = replay.convert_victoria_park(vp_dir, d)
    return d, read_log(d), s


def test_raw_streams(vp_dir):
    raw = load_victoria_park_raw(vp_dir)
    assert len(raw["dr_t"]) == 61945 and len(raw["gps_t"]) == 4466
    assert len(raw["tree_t"]) == 52974 and len(np.unique(raw["tree_t"])) == 7230
    assert np.unique(raw["tree_t"], return_counts=True)[1].max() == 18
    # common time base: seconds since the first GPS sample (20967 ms)
    assert raw["gps_t"][0] == 0.0
    assert raw["dr_t"][0] == pytest.approx(0.973) and raw["tree_t"][0] == pytest.approx(0.852)
    assert raw["dr_t"][-1] == pytest.approx(1549.573) and raw["tree_t"][-1] == pytest.approx(
        1549.241
    )
    np.testing.assert_allclose(np.diff(raw["dr_t"]), 0.025, atol=1e-9)  # 40 Hz
    # units: m/s, rad, m
    assert -0.1 < raw["speed"].min() and raw["speed"].max() < 7.0
    assert np.abs(raw["steering"]).max() < 0.6
    assert 1.4 < raw["tree_range"].min() and raw["tree_range"].max() < 76
    assert 0.0 < raw["tree_bearing"].min() and raw["tree_bearing"].max() < math.pi  # laser


def test_converted_log(vp_log):
    d, log, s = vp_log
    assert s["controls"] == 61945 and s["observations"] == 52974 and s["scans"] == 7230
    # the log's filter section leaves out trees beyond 40 m
    assert s["obs_outside_range_limits"] == int(np.sum(log.obs[:, 0] > 40.0)) > 0
    assert s["max_obs_per_scan"] <= 18 and s["known_ids"] is False
    assert s["duration"] == pytest.approx(1549.241 - 0.852)
    assert np.all(np.diff(log.control_t) > 0) and np.all(np.diff(log.obs_t) >= 0)
    assert np.all(np.diff(log.groundtruth_t) > 0)
    cfg = log.config
    assert cfg.motion == "acfr_ute"
    assert cfg.motion_params == {"L": 2.83, "H": 0.76, "a": 0.95, "b": 0.5}
    assert cfg.bearing_offset == 0.0 and cfg.nominal_dt == 0.025
    # GPS: jumps removed, most fixes kept
    meta = cfg.meta
    assert meta["gps_fixes"] == 4466 and 4000 < meta["gps_fixes_valid"] < 4466
    assert len(log.groundtruth_t) == meta["gps_fixes_valid"]
    step = np.hypot(*np.diff(log.groundtruth, axis=0).T) / np.diff(log.groundtruth_t)
    assert np.percentile(step, 99.9) < 15.0  # no teleporting fixes left
    assert (d / "observations.csv").read_text().splitlines()[0] == "t,range,bearing,diameter"
    for f in ("log.json", "controls.csv", "observations.csv", "groundtruth.csv"):
        assert (d / f).exists()
    assert not (d / "landmarks.csv").exists()


def test_bearing_convention(vp_log):
    """Bearings are conventional (0 ahead, positive left): laser bearing - pi/2. Checked
    geometrically: trees placed in the world from dead reckoning must stay put from one scan to
    a later one; with a mirrored or an unshifted bearing they move."""
    _, log, _ = vp_log
    b = log.obs[:, 1]
    assert -math.pi / 2 < b.min() < -1.4 and 1.4 < b.max() < math.pi / 2
    poses, _ = dead_reckoning(log.control_t, log.controls[:, 0], log.controls[:, 1])
    sel = log.obs_t < 60.0
    t, r, b = log.obs_t[sel], log.obs[sel, 0], b[sel]
    x, y = (np.interp(t, log.control_t, poses[:, i]) for i in (0, 1))
    ph = np.interp(t, log.control_t, poses[:, 2])
    scans = np.unique(t)

    def spread(bb):
        px, py = x + r * np.cos(ph + bb), y + r * np.sin(ph + bb)
        med = []
        for k in range(len(scans) - 5):
            a, c = t == scans[k], t == scans[k + 5]
            d = np.hypot(px[a][:, None] - px[c][None], py[a][:, None] - py[c][None]).min(1)
            med.append(np.median(d))
        return float(np.median(med))

    right = spread(b)
    assert right < 0.4
    assert spread(-b) > 4 * right  # mirrored (positive to the right)
    assert spread(b + math.pi / 2) > 10 * right  # the raw laser convention


def test_converter_reports_malformed_detections(vp_dir, tmp_path):
    d = tmp_path / "vp"
    (d / "tree_detections_rfs_slam").mkdir(parents=True)
    for f in ("aa3_dr.mat", "aa3_gpsx.mat"):
        os.symlink(vp_dir / f, d / f)
    lines = (vp_dir / "tree_detections_rfs_slam" / "measurements.dat").read_text().splitlines()
    bad = lines[:10] + ["  0.9  12.0  x  0.2"] + lines[10:20]
    (d / "tree_detections_rfs_slam" / "measurements.dat").write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=r"measurements.dat:11: not a number"):
        victoria_park_log(d)
    bad = lines[:10] + ["  0.9  12.0  1.0"] + lines[10:20]
    (d / "tree_detections_rfs_slam" / "measurements.dat").write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=r"measurements.dat:11: expected 4 fields"):
        victoria_park_log(d)
    bad = lines[20:30] + lines[:10]
    (d / "tree_detections_rfs_slam" / "measurements.dat").write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=r"measurements.dat:11: time .* before"):
        victoria_park_log(d)
    os.remove(d / "aa3_gpsx.mat")
    with pytest.raises(FileNotFoundError, match="aa3_gpsx.mat"):
        victoria_park_log(d)


def _first(log_dir, out, seconds):
    """A copy of the log cut after `seconds`."""
    out.mkdir()
    for name in ("log.json", "controls.csv", "observations.csv", "groundtruth.csv"):
        lines = (log_dir / name).read_text().splitlines()
        if name != "log.json":
            lines = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= seconds]
        (out / name).write_text("\n".join(lines) + "\n")
    return out


def test_first_minute_replay_is_consistent(vp_log, tmp_path):
    d, _, _ = vp_log
    short = _first(d, tmp_path / "minute", 60.0)
    s = replay.replay_job(short, tmp_path / "out", capacity=150, plots=False)
    assert s["result"] == "successful"
    assert s["log_seconds"] == pytest.approx(60.0 - 0.852, abs=0.3)
    assert 30 < s["landmarks"] < 150 and s["landmarks_dropped"] == 0
    # NIS in a sane range: no divergence (NIS >> 1, observations turning into new landmarks)
    # and not vanishing; the hand-chosen noise is conservative, so the mean sits below the
    # consistent value under the gate (1.37).
    assert 0.05 < s["nis_mean"] < 2.0
    assert s["updates"] > 0.7 * s["observations"] and s["updates"] > 1500
    assert s["ate_vs_groundtruth"] < 3.0 and s["ate_pairs"] > 150
    out = tmp_path / "out"
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape[1] == 8 and np.all(np.diff(tum[:, 0]) > 0)
    # full rate: a row at the start, every control row and every scan of the minute
    log = read_log(short)
    ct = log.control_t[(log.control_t > tum[0, 0]) & (log.control_t <= log.scan_times[-1])]
    assert s["estimate_rows"] == len(tum) == 1 + len(np.union1d(ct, log.scan_times[1:]))
    first = np.searchsorted(tum[:, 0], log.control_t[0])  # held still until the first control
    assert tum[first, 0] == log.control_t[0] and np.all(tum[first, 1:] == tum[0, 1:])
    # every GPS fix inside the minute is scored (none dropped for a gap), as evo scores them
    ev = json.loads((out / "evaluation.json").read_text())
    inside = (log.groundtruth_t >= tum[0, 0]) & (log.groundtruth_t <= tum[-1, 0])
    assert ev["ate"]["pairs"] == inside.sum() == s["ate_pairs"]
    assert ev["nees"]["dof"] == 2 and ev["rpe"][0]["relation"] == "point_distance"
    if importlib.util.find_spec("evo") is None:
        pytest.skip("evo is the ATE/RPE cross-check (pip install 'jaxslam[test]')")
    st = evo_metric(out / "groundtruth.tum", out / "trajectory_at_groundtruth.tum")
    for k in ("rmse", "mean", "median", "max"):
        assert ev["ate"][k] == pytest.approx(st[k], abs=1e-6), k
    for r in ev["rpe"]:
        if r["unit"] == "m":
            st = evo_metric(
                out / "groundtruth.tum",
                out / "trajectory_at_groundtruth.tum",
                rpe=r["delta"],
                relation="point_distance",
            )
            assert r["translation"]["rmse"] == pytest.approx(st["rmse"], abs=1e-6)
            assert r["translation"]["max"] == pytest.approx(st["max"], abs=1e-6)


@pytest.mark.slow
def test_full_run(vp_log, tmp_path):
    """The whole 26-minute run with EKF-SLAM and nearest neighbour (slow tier)."""
    d, _, _ = vp_log
    out = tmp_path / "full"
    s = replay.replay_job(d, out)
    print(
        json.dumps(
            {
                k: s[k]
                for k in (
                    "seconds",
                    "realtime_factor",
                    "landmarks",
                    "nis_mean",
                    "fraction_nis_inside_band",
                    "ate_vs_groundtruth",
                )
            }
        )
    )
    assert s["result"] == "successful", s["result_message"]
    assert s["ate_vs_groundtruth"] < 10.0
    assert s["landmarks"] < s["capacity"]
    for f in ("trajectory.tum", "map.csv", "summary.json", "map.png", "nis.png"):
        assert (out / f).stat().st_size > 0


def test_the_ute_twin_of_victoria_park_is_its_dead_reckoning(vp_log):
    """The twin of the first minute: its course is the ute's dead reckoning of the logged
    controls (plain numpy, `dead_reckoning`, over the same pieces), its map the replay's
    anchored to that course, and a replica without noise has the log's controls."""
    from jaxslam.jobs.twin import log_twin

    _, log, _ = vp_log
    log = log.head(60.0)
    tiny = js.NoiseParams.from_std(control=[1e-12, 1e-12], obs=[1e-12, 1e-12])
    lt = log_twin(log, true_noise=tiny)
    tw = lt.twin
    assert lt.map_source == "replay" and 0 < tw.num_landmarks <= lt.replayed.map_active.sum()
    dt, start = np.asarray(tw.dt), np.asarray(tw.step_start)
    real = dt > 0
    u = np.asarray(tw.controls)[real]
    t = np.append(start[real], start[real][-1] + dt[real][-1])
    poses, _ = dead_reckoning(t, np.append(u[:, 0], 0.0), np.append(u[:, 1], 0.0), tw.start)
    ends = np.cumsum(real.sum(axis=1))  # the pose after each epoch's last piece
    np.testing.assert_allclose(np.asarray(tw.poses)[:, :2], poses[ends, :2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(js.wrap_angle(tw.poses[:, 2] - poses[ends, 2]), 0.0, atol=1e-9)
    rep = js.simulate(jr.key(0), tw).measurements
    np.testing.assert_allclose(np.asarray(rep.controls)[real], u, rtol=0, atol=1e-9)
    assert int(np.asarray(rep.valid).sum()) > 100


def test_the_numpy_replay_script_is_the_same_filter(vp_log):
    """experiments/numpy_replay.py (the small-jobs benchmark's baseline, with its own ute
    motion model and Jacobians) gives the replay's pose at every scan and its map."""
    try:
        from test_numpy_replay import agree_with_numpy_replay
    except ImportError:  # e.g. --import-mode=importlib: the tests folder is not on sys.path
        sys.path.insert(0, os.path.dirname(__file__))
        from test_numpy_replay import agree_with_numpy_replay
    agree_with_numpy_replay(os.fspath(vp_log[0]), 30.0)
