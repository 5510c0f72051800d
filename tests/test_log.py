"""The generic log format: round trips, merging streams into epochs, dt = 0 padding, white
control noise, every malformed input, and replay equal to the in-memory simulator path."""

import dataclasses
import json
import math
import os
import re

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.cli import main
from jaxslam.data import (
    Log,
    LogConfig,
    log_epochs,
    read_log,
    read_log_config,
    simulation_log,
    validate_log,
    write_log,
)
from jaxslam.jobs import replay

# -- a small hand-made log -------------------------------------------------------------------


def small_log(**cfg_changes) -> Log:
    kw = dict(
        motion="bicycle",
        motion_params={"wheelbase": 2.5},
        nominal_dt=0.1,
        control_std=(0.2, 0.05),
        obs_std=(0.1, 0.01),
        max_range=50.0,
        half_fov=math.pi / 2,
        bearing_offset=0.0,
        initial_pose=(1.0, 2.0, 0.5),
        initial_std=(0.1, 0.1, 0.01),
        initial_time=0.0,
    )
    cfg = LogConfig(**{**kw, **cfg_changes})
    return Log(
        config=cfg,
        # irregular control times; the first control comes after the first scan
        control_t=np.array([0.05, 0.15, 0.27, 0.40, 0.61, 0.70]),
        controls=np.array(
            [[1.0, 0.0], [1.1, 0.1], [1.2, -0.1], [1.3, 0.0], [1.4, 0.2], [1.5, 0.0]]
        ),
        # scans at 0.0 (before any control), 0.3 (two rows), 0.5 (empty scan), 0.9
        obs_t=np.array([0.0, 0.3, 0.3, 0.5, 0.9]),
        obs=np.array([[5.0, 0.1], [7.0, -0.2], [3.0, 0.3], [np.nan, np.nan], [4.0, 3.0]]),
        obs_ids=np.array([0, 1, -1, -1, 2]),
        groundtruth_t=np.array([0.0, 0.5, 1.0]),
        groundtruth=np.array([[1.0, 2.0, 0.5], [1.5, 2.2, 0.55], [2.0, 2.5, 0.6]]),
        landmarks=np.array([[5.0, 6.0], [7.0, 1.0], [3.0, 3.0]]),
        landmark_ids=np.array([0, 1, 2]),
        obs_extra={"diameter": np.array([0.3, 0.2, 0.25, np.nan, 0.4])},
    )


@pytest.fixture
def log_dir(tmp_path):
    d = tmp_path / "log"
    write_log(d, small_log())
    return d


def test_round_trip_is_exact(log_dir):
    a, b = small_log(), read_log(log_dir)
    assert b.config == a.config
    for name in ("control_t", "controls", "obs_t", "groundtruth_t", "groundtruth", "landmarks"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    np.testing.assert_array_equal(b.obs, a.obs)  # NaN rows (the empty scan) included
    np.testing.assert_array_equal(b.obs_ids, a.obs_ids)
    np.testing.assert_array_equal(b.landmark_ids, a.landmark_ids)
    header = (log_dir / "observations.csv").read_text().splitlines()[0]
    assert header == "t,range,bearing,id,diameter"
    assert (log_dir / "observations.csv").read_text().splitlines()[4] == "0.5,,,,"


def test_epochs_merge_streams_with_the_actual_dt():
    ep = log_epochs(small_log())
    m = ep.measurements
    np.testing.assert_array_equal(ep.t, [0.0, 0.3, 0.5, 0.9])
    assert ep.is_scan.all()
    dt = np.asarray(m.dt)
    u = np.asarray(m.controls)
    # epoch 0: the scan at t0 = 0, no steps; epoch 1: (0, 0.3]: nothing before the first control
    # at 0.05, then pieces 0.05-0.15, 0.15-0.27 and 0.27-0.3 (the last control interval is cut)
    np.testing.assert_array_equal(dt[0], 0.0)
    np.testing.assert_allclose(dt[1, :3], [0.10, 0.12, 0.03], atol=1e-15)
    np.testing.assert_array_equal(u[1, :3, 0], [1.0, 1.1, 1.2])
    # epoch 2: 0.3-0.4 (control 0.27 still holds), 0.4-0.5
    np.testing.assert_allclose(dt[2, :2], [0.1, 0.1], atol=1e-15)
    np.testing.assert_array_equal(u[2, :2, 0], [1.2, 1.3])
    # epoch 3: 0.5-0.61, 0.61-0.70, 0.70-0.9 (the last control holds to the last scan)
    np.testing.assert_allclose(dt[3, :3], [0.11, 0.09, 0.2], atol=1e-15)
    np.testing.assert_array_equal(u[3, :3, 0], [1.3, 1.4, 1.5])
    assert m.dt.shape == (4, 3)
    # every interval after the first control is covered exactly once
    np.testing.assert_allclose(dt.sum(), 0.9 - 0.05, atol=1e-14)
    # padding: dt = 0 and zero controls
    assert dt[2, 2] == 0.0 and np.all(u[2, 2] == 0.0)
    # observations: slots in file order, the empty scan has none, bearings wrapped
    v = np.asarray(m.valid)
    np.testing.assert_array_equal(v, [[1, 0], [1, 1], [0, 0], [1, 0]])
    z = np.asarray(m.z)
    np.testing.assert_array_equal(z[1], [[7.0, -0.2], [3.0, 0.3]])
    np.testing.assert_array_equal(np.asarray(m.ids)[1], [1, -1])
    np.testing.assert_allclose(z[3, 0], [4.0, 3.0])


def test_bearing_offset_is_subtracted_and_wrapped():
    log = small_log(bearing_offset=math.pi / 2)
    z = np.asarray(log_epochs(log).measurements.z)
    np.testing.assert_allclose(z[0, 0, 1], 0.1 - math.pi / 2)
    np.testing.assert_allclose(z[3, 0, 1], 3.0 - math.pi / 2)
    log = small_log(bearing_offset=-1.0)  # 3.0 + 1.0 wraps to 4 - 2 pi
    np.testing.assert_allclose(np.asarray(log_epochs(log).measurements.z)[3, 0, 1], 4 - 2 * math.pi)


def test_max_steps_splits_long_intervals_into_observation_free_epochs():
    ep = log_epochs(small_log(), max_steps=2)
    m = ep.measurements
    assert m.dt.shape[1] == 2
    # the 3-step epochs become a 2-step prediction-only epoch plus the scan epoch
    np.testing.assert_array_equal(ep.is_scan, [True, False, True, True, False, True])
    np.testing.assert_allclose(ep.t, [0.0, 0.27, 0.3, 0.5, 0.70, 0.9], atol=1e-15)
    v = np.asarray(m.valid)
    assert not v[1].any() and not v[4].any()
    np.testing.assert_allclose(np.asarray(m.dt).sum(), 0.85, atol=1e-14)


def test_range_limits_drop_observations():
    ep = log_epochs(small_log(), min_range=3.5, max_range=6.0)
    assert ep.dropped_obs == 2
    np.testing.assert_array_equal(np.asarray(ep.measurements.valid).sum(axis=1), [1, 0, 0, 1])
    cfg = small_log().config.replace(filter={"max_range": 4.5})
    assert log_epochs(Log(**{**small_log().__dict__, "config": cfg})).dropped_obs == 2


def test_validate_log_summary(log_dir):
    s = validate_log(log_dir)
    assert s["controls"] == 6 and s["observations"] == 4 and s["scans"] == 4
    assert s["epochs"] == 4 and s["steps_per_epoch"] == 3 and s["max_obs_per_scan"] == 2
    assert s["groundtruth"] == 3 and s["landmarks"] == 3 and s["known_ids"]
    assert s["duration"] == pytest.approx(0.9)


# -- dt = 0 steps and white control noise ------------------------------------------------------

MODELS = [js.Bicycle(2.83), js.models.AcfrUte(), js.Unicycle()]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: type(m).__name__)
def test_zero_dt_step_is_a_no_op(model):
    pose = jnp.array([3.0, -1.0, 2.5])
    u = jnp.array([4.0, 0.3])
    w = js.models.WhiteControlNoise(model, 0.025)
    out = w(pose, u, jnp.asarray(0.0))
    if isinstance(model, js.models.AcfrUte):
        np.testing.assert_array_equal(out, pose)  # bit for bit
    else:  # the heading goes through wrap_angle: equal to round-off
        np.testing.assert_allclose(out, pose, rtol=0, atol=4 * np.finfo(float).eps * math.pi)
    Fx, Fu = w.jacobians(pose, u, jnp.asarray(0.0))
    np.testing.assert_array_equal(Fx, np.eye(3))
    np.testing.assert_array_equal(Fu, np.zeros((3, 2)))
    g = jax.grad(lambda d: jnp.sum(w.jacobians(pose, u, d)[1]))(jnp.asarray(0.0))
    assert np.isfinite(g)


def test_padded_steps_do_not_change_the_ekf_prediction():
    cfg = small_log().config
    ekf = js.EKFSLAM(cfg.motion_model(), cfg.sensor(), 3)
    p = cfg.noise()
    s0 = ekf.init(p, jnp.asarray(cfg.initial_pose), jnp.asarray(cfg.initial_cov))
    u = jnp.array([[1.0, 0.1], [1.2, -0.05], [1.1, 0.0]])
    dt = jnp.array([0.1, 0.07, 0.12])
    predict = jax.jit(lambda s, u, dt: ekf.predict(s, p, u, dt))
    a = predict(s0, u, dt)
    b = predict(s0, jnp.concatenate([u, jnp.zeros((4, 2))]), jnp.r_[dt, jnp.zeros(4)])
    np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(b.cov, a.cov)


def test_white_control_noise_is_linear_in_dt_and_independent_of_the_split():
    pose, u = jnp.array([0.0, 0.0, 0.3]), jnp.array([3.0, 0.1])
    Q = jnp.diag(jnp.array([0.3, 0.05]) ** 2)
    for model in (js.Bicycle(4.0), js.models.AcfrUte()):
        w = js.models.WhiteControlNoise(model, 0.025)

        def growth(dt, w=w):
            Fu = w.jacobians(pose, u, jnp.asarray(dt))[1]
            return Fu @ Q @ Fu.T

        np.testing.assert_allclose(growth(0.04), 4 * growth(0.01), rtol=1e-12)

    # Over 0.2 s, 8 or 16 steps give nearly the same covariance; per-step noise would halve it.
    def cov_after(model, steps):
        P = jnp.zeros((3, 3))
        x = pose
        for _ in range(steps):
            Fx, Fu = model.jacobians(x, u, jnp.asarray(0.2 / steps))
            x = model(x, u, 0.2 / steps)
            P = Fx @ P @ Fx.T + Fu @ Q @ Fu.T
        return P

    white = js.models.WhiteControlNoise(js.Bicycle(4.0), 0.025)
    r_white = np.diag(cov_after(white, 16)) / np.diag(cov_after(white, 8))
    r_plain = np.diag(cov_after(js.Bicycle(4.0), 16)) / np.diag(cov_after(js.Bicycle(4.0), 8))
    np.testing.assert_allclose(r_white, 1.0, rtol=0.02)
    np.testing.assert_allclose(r_plain, 0.5, rtol=0.02)


# -- malformed input: every case names the file and the line -------------------------------------


def _edit(path, line_no, new):
    lines = path.read_text().splitlines()
    if new is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = new
    path.write_text("\n".join(lines) + "\n")


CSV_CASES = [
    # (file, line to replace (1-based), new content, expected message fragment)
    ("controls.csv", 1, "t,v", "missing ['steer']"),
    ("controls.csv", 1, "t,v,steer,v", "duplicate column"),
    ("controls.csv", 3, "0.15,1.1", "expected 3 fields"),
    ("controls.csv", 3, "0.15,fast,0.1", "`v` is not a number"),
    ("controls.csv", 3, "0.15,nan,0.1", "`v` is not finite"),
    ("controls.csv", 3, "0.15,1.1,inf", "`steer` is not finite"),
    ("controls.csv", 3, "0.01,1.1,0.1", "strictly increasing"),
    ("controls.csv", 3, "0.05,1.1,0.1", "strictly increasing"),
    ("observations.csv", 1, "t,range", "missing ['bearing']"),
    ("observations.csv", 3, "0.3,-7.0,-0.2,1,0.2", "negative range"),
    ("observations.csv", 3, "0.3,7.0,,1,0.2", "both be empty"),
    ("observations.csv", 3, "0.3,7.0,NaN,1,0.2", "`bearing` is not finite"),
    ("observations.csv", 3, "0.3,7.0,-0.2,1.5,0.2", "`id` is not an integer"),
    ("observations.csv", 3, "0.3,7.0,-0.2,-2,0.2", "`id` must be >= 0"),
    ("observations.csv", 4, "0.2,3.0,0.3,,0.25", "non-decreasing"),
    ("observations.csv", 5, "0.5,,,3,", "cannot carry an `id`"),
    ("groundtruth.csv", 3, "0.5,x,2.2,0.55", "`x` is not a number"),
    ("groundtruth.csv", 3, "0.0,1.5,2.2,0.55", "strictly increasing"),
    ("landmarks.csv", 3, "0,7.0,1.0", "duplicate landmark id"),
    ("landmarks.csv", 3, "-1,7.0,1.0", "`id` must be an integer >= 0"),
    ("landmarks.csv", 3, "1,7.0", "expected 3 fields"),
]


@pytest.mark.parametrize("fname,line,new,msg", CSV_CASES)
def test_malformed_csv_rows_name_file_and_line(log_dir, fname, line, new, msg):
    path = log_dir / fname
    _edit(path, line, new)
    with pytest.raises(ValueError, match=rf"{fname}:{line}: .*") as e:
        read_log(log_dir)
    assert msg in str(e.value)


def test_empty_and_missing_files(log_dir):
    (log_dir / "controls.csv").write_text("")
    with pytest.raises(ValueError, match="controls.csv: empty file"):
        read_log(log_dir)
    (log_dir / "controls.csv").write_text("t,v,steer\n# only a comment\n")
    with pytest.raises(ValueError, match="controls.csv: no data rows"):
        read_log(log_dir)
    os.remove(log_dir / "controls.csv")
    with pytest.raises(FileNotFoundError, match="controls.csv"):
        read_log(log_dir)
    with pytest.raises(FileNotFoundError, match="no such log folder"):
        read_log(log_dir / "nope")
    os.remove(log_dir / "log.json")
    with pytest.raises(FileNotFoundError, match="log.json"):
        read_log(log_dir)


def _json_edit(d, path, value):
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[k]
    if value is KeyError:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value


JSON_CASES = [
    ("motion.model", "tank", "motion.model: unknown motion model 'tank'"),
    ("motion.wheelbase", KeyError, "motion.wheelbase: missing"),
    ("motion.wheelbase", -1.0, "motion.wheelbase: must be > 0"),
    ("motion.track", 1.0, "motion.track: unknown parameter"),
    ("sensor.max_range", "far", "sensor.max_range: must be a number"),
    ("sensor.field_of_view", 3.0, "give either half_fov or field_of_view"),
    ("sensor.model", "lidar", "unknown sensor model"),
    ("noise.control.v", 0.0, "noise.control.v: must be > 0"),
    ("noise.control.omega", 0.1, "must have exactly the keys ['v', 'steer']"),
    ("noise.nominal_dt", KeyError, "noise.nominal_dt: missing"),
    ("noise.observation.range", float("nan"), "must be finite"),
    ("initial_pose.pose", [0, 0], "initial_pose.pose: must be a list of 3 numbers"),
    ("initial_pose.std", [0, -1, 0], "must be >= 0"),
    ("version", 2, "unsupported version"),
    ("format", "rosbag", "format: expected 'jaxslam-log'"),
    ("extra", 1, "extra: unknown key"),
    ("filter.capacity", 0, "filter.capacity: must be a positive integer"),
    ("filter.gate_new", 1.0, "filter.gate_new: must be >= gate_accept"),
]


@pytest.mark.parametrize("key,value,msg", JSON_CASES)
def test_malformed_log_json(log_dir, key, value, msg):
    p = log_dir / "log.json"
    d = json.loads(p.read_text())
    d.setdefault("filter", {}).update({"gate_accept": 4.0})
    _json_edit(d, key, value)
    p.write_text(json.dumps(d))  # NaN is written as the JSON extension NaN
    with pytest.raises(ValueError, match="log.json: ") as e:
        read_log(log_dir)
    assert msg in str(e.value)


def test_invalid_json_reports_line_and_column(log_dir):
    p = log_dir / "log.json"
    p.write_text(p.read_text().replace('"bicycle"', "bicycle", 1))
    with pytest.raises(ValueError, match=r"log.json:\d+:\d+: invalid JSON"):
        read_log(log_dir)


def test_observation_before_the_initial_time(log_dir):
    p = log_dir / "log.json"
    d = json.loads(p.read_text())
    d["initial_pose"]["t"] = 0.2
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="observations.csv: the first scan .* before"):
        read_log(log_dir)


def test_in_memory_logs_are_checked_before_writing(tmp_path):
    bad = Log(**{**small_log().__dict__, "control_t": np.array([0.0, 0.1, 0.1, 0.2, 0.3, 0.4])})
    with pytest.raises(ValueError, match="strictly increasing"):
        write_log(tmp_path / "x", bad)
    with pytest.raises(ValueError, match="unknown motion model"):
        small_log().config.replace(motion="hovercraft")


# -- a simulated run through the log format equals the in-memory path ---------------------------


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    scn = js.scenarios.loop()
    sim = js.simulate(jr.key(3), scn)
    d = tmp_path_factory.mktemp("simlog")
    write_log(d, simulation_log(scn, sim))
    return scn, sim, d


def test_simulated_log_replays_like_the_simulator(sim_run, tmp_path):
    scn, sim, d = sim_run
    log = read_log(d)
    ep = log.epochs()
    m, m0 = ep.measurements, sim.measurements
    assert m.controls.shape == m0.controls.shape and m.z.shape == m0.z.shape
    np.testing.assert_array_equal(m.controls, m0.controls)
    np.testing.assert_allclose(m.dt, m0.dt, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(m.z, m0.z)
    np.testing.assert_array_equal(m.valid, m0.valid)
    np.testing.assert_array_equal(m.ids, m0.ids)
    np.testing.assert_allclose(ep.t, sim.truth.t, rtol=0, atol=1e-12)

    ekf = js.EKFSLAM.from_scenario(scn, capacity=2 * scn.num_landmarks)
    ref = js.run_filter(ekf, scn.noise(), m0, init_pose=jnp.asarray(scn.params["start_pose"]))
    out = tmp_path / "out"
    s = replay.replay_job(d, out)
    assert s["result"] == "successful" and s["capacity"] == 2 * scn.num_landmarks
    # trajectory.tum at full rate: the start, every control step, every scan's update
    tum = np.loadtxt(out / "trajectory.tum")
    K, S = m0.dt.shape
    assert tum.shape == (1 + K * S, 8) and s["estimate_rows"] == 1 + K * S
    scan = np.isin(tum[:, 0].round(6), np.asarray(sim.truth.t).round(6))
    assert scan.sum() == scn.num_epochs
    np.testing.assert_allclose(tum[scan, 0], sim.truth.t, atol=1e-9)
    np.testing.assert_allclose(tum[scan, 1:3], ref.pose[:, :2], rtol=0, atol=2e-9)
    heading = 2 * np.arctan2(tum[scan, 6], tum[scan, 7])
    np.testing.assert_allclose(js.wrap_angle(heading - ref.pose[:, 2]), 0.0, atol=1e-9)
    means, _, active, ids = ekf.map_estimate(ref.final_state)
    mp = np.genfromtxt(out / "map.csv", delimiter=",", names=True)
    assert len(mp) == int(active.sum())
    np.testing.assert_allclose(
        np.stack([mp["x"], mp["y"]], 1), np.asarray(means)[np.asarray(active)], atol=1e-6
    )
    np.testing.assert_array_equal(mp["true_id"], np.asarray(ids)[np.asarray(active)])
    ate = js.metrics.ate(sim.truth.pose, ref.pose)
    assert s["ate_vs_groundtruth"] == pytest.approx(float(ate), abs=1e-9)
    assert s["ate_pairs"] == scn.num_epochs
    assert s["landmark_rmse"] is not None and s["landmark_match"] == "ids"
    assert s["landmarks_matched"] + s["landmarks_missed"] == scn.num_landmarks
    assert 0.8 < s["nis_mean"] < 2.0 and s["fraction_nis_inside_band"] > 0.85
    # Nearest neighbour accepts NIS < gate only: the gated band holds ~95 % of the epochs
    # (measured 0.948), the plain chi2 band more (0.972: its upper end is out of reach).
    assert s["association"] == "nn"
    assert abs(s["fraction_nis_inside_gated_band"] - 0.95) < 0.015
    assert s["seconds"] > 0 and s["realtime_factor"] > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["landmarks"] == int(active.sum())
    for f in ("trajectory.tum", "estimates.npz", "map.csv", "summary.json", "map.png", "nis.png"):
        assert (out / f).stat().st_size > 0, f
    for f in ("evaluation.json", "errors.png", "groundtruth.tum", "trajectory_at_groundtruth.tum"):
        assert (out / f).stat().st_size > 0, f


def test_replay_rejects_bad_choices(log_dir, tmp_path):
    with pytest.raises(ValueError, match="association must be one of"):
        replay.replay_job(log_dir, tmp_path / "o", association="magic")
    with pytest.raises(ValueError, match="filter must be one of"):
        replay.replay_job(log_dir, tmp_path / "o", filter="ukf")
    no_ids = Log(**{**small_log().__dict__, "obs_ids": None})
    with pytest.raises(ValueError, match="needs an `id` column"):
        replay.replay(no_ids, association="known")


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_tune_on_a_log_recovers_the_noise_and_writes_a_replayable_log_json(sim_run, tmp_path):
    """`jaxslam tune LOG`: a simulated log whose log.json states every sigma x2; fitting on the
    first minute with known ids brings the sigmas back towards the simulator's, and the written
    log.json (same schema, fitted noise) replays."""
    scn, sim, d = sim_run
    wrong = tmp_path / "wrong"
    log = read_log(d)
    cfg = log.config
    true_c, true_o = np.array(cfg.control_std), np.array(cfg.obs_std)
    bad = Log(
        **{
            **log.__dict__,
            "config": cfg.replace(control_std=tuple(2 * true_c), obs_std=tuple(2 * true_o)),
        }
    )
    write_log(wrong, bad)
    out = tmp_path / "tuned"
    rc = main(["tune", str(wrong), "--seconds", "60", "--association", "known", "--out", str(out)])
    assert rc == 0
    r = json.loads((out / "tune.json").read_text())
    fitted = read_log_config(out / "log.json")
    np.testing.assert_allclose(
        list(r["fitted"]["noise_std"]["observation"].values()), fitted.obs_std, rtol=1e-12
    )
    err0 = np.abs(np.log(np.r_[2 * true_c, 2 * true_o] / np.r_[true_c, true_o]))
    err1 = np.abs(np.log(np.r_[fitted.control_std, fitted.obs_std] / np.r_[true_c, true_o]))
    assert np.all(err1[2:] < 0.1), err1  # the observation sigmas: many observations in a minute
    assert np.all(err1 < 0.5 * err0), err1  # every sigma at least halves its log error
    assert r["loss_final"] < r["loss_initial"]
    s = replay.replay_job(wrong, tmp_path / "rep", config=out / "log.json", plots=False)
    assert (
        s["result"] == "successful" and s["noise_std"]["observation"]["range"] == fitted.obs_std[0]
    )


def test_replay_reports_capacity_overflow_with_its_message(log_dir, tmp_path):
    s = replay.replay_job(log_dir, tmp_path / "o", capacity=1, plots=False)
    assert s["result"] == "capacity_exceeded" and s["landmarks_dropped"] > 0
    assert s["result_message"].startswith("Landmark capacity exceeded")
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["result"] == s["result"]
    assert (
        main(
            ["replay", str(log_dir), "--capacity", "1", "--no-plots", "--out", str(tmp_path / "c")]
        )
        == 1
    )


def test_replay_of_the_first_seconds_is_the_prefix_of_the_whole_replay(sim_run, tmp_path):
    """`replay --seconds T` (`Log.head`): the filter is causal, so the replayed prefix equals
    the first part of the whole replay, and no scan after T is used."""
    _, _, d = sim_run
    full = replay.replay_job(d, tmp_path / "full", plots=False)
    rc = main(["replay", str(d), "--seconds", "30", "--no-plots", "--out", str(tmp_path / "h")])
    assert rc == 0
    head = json.loads((tmp_path / "h" / "summary.json").read_text())
    a = np.loadtxt(tmp_path / "full" / "trajectory.tum")
    b = np.loadtxt(tmp_path / "h" / "trajectory.tum")
    assert 0 < len(b) < len(a) and b[-1, 0] - a[0, 0] <= 30
    np.testing.assert_allclose(b, a[: len(b)], rtol=0, atol=1e-9)
    assert head["log_seconds"] <= 30 < full["log_seconds"]
    log = read_log(d)
    with pytest.raises(ValueError, match="seconds must be > 0"):
        log.head(0)


@pytest.mark.slow  # 35 s: the default tier keeps the tune-on-a-log check above
def test_tune_on_a_log_can_hold_a_group_of_sigmas(sim_run, tmp_path, capsys):
    """`jaxslam tune LOG --fit-noise control`: only the control sigmas move; the observation
    sigmas are written back as given. `--log-config` starts from another log.json."""
    _, _, d = sim_run
    cfg = read_log(d).config
    start = tmp_path / "start.json"
    half_obs = tuple(0.5 * np.asarray(cfg.obs_std))
    js.io.write_json(start, cfg.replace(obs_std=half_obs).to_dict())
    out = tmp_path / "t"
    argv = ["tune", str(d), "--seconds", "20", "--association", "known", "--max-steps", "5"]
    rc = main(argv + ["--fit-noise", "control", "--log-config", str(start), "--out", str(out)])
    assert rc in (0, 1)
    fitted = read_log_config(out / "log.json")
    np.testing.assert_allclose(fitted.obs_std, half_obs, rtol=1e-12)
    assert not np.allclose(fitted.control_std, cfg.control_std, rtol=1e-6)
    assert json.loads((out / "tune.json").read_text())["fit_noise"] == "control"
    assert main(["tune", "--fit-noise", "control"]) == 2
    assert re.search("need a LOG", capsys.readouterr().err)


def test_known_association_maps_sparse_ids_to_dense_slots(tmp_path):
    """Known association takes slot = id: ids 7, 100007, 200007 need 3 slots, not 200008 (a
    covariance of 1.3 TB), and the map keeps the log's own ids."""
    dense = small_log()
    sparse = dataclasses.replace(
        dense,
        obs_ids=np.where(dense.obs_ids >= 0, dense.obs_ids * 100000 + 7, -1),
        landmark_ids=dense.landmark_ids * 100000 + 7,
    )
    write_log(tmp_path / "dense", dense)
    write_log(tmp_path / "sparse", sparse)
    a = replay.replay_job(tmp_path / "dense", tmp_path / "a", association="known", plots=False)
    b = replay.replay_job(tmp_path / "sparse", tmp_path / "b", association="known", plots=False)
    assert a["capacity"] == b["capacity"] == 3
    np.testing.assert_array_equal(
        np.loadtxt(tmp_path / "a" / "trajectory.tum"), np.loadtxt(tmp_path / "b" / "trajectory.tum")
    )
    ma = np.genfromtxt(tmp_path / "a" / "map.csv", delimiter=",", names=True)
    mb = np.genfromtxt(tmp_path / "b" / "map.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(mb["true_id"], ma["true_id"] * 100000 + 7)
    assert b["landmarks_matched"] == a["landmarks_matched"] and b["landmark_match"] == "ids"
    np.testing.assert_array_equal(
        js.filters.compact_ids(np.array([[5, -1], [9, 5]]))[0], [[0, -1], [1, 0]]
    )
    ids = np.array([0, 2, 1, -1])
    assert js.filters.compact_ids(ids)[1] is None  # already dense: left as they are


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_the_split_reader_is_the_csv_reader(tmp_path, newline):
    """A table without quotes is split by `_split_rows` and converted column by column; the
    same table with a quoted header cell goes through Python's CSV reader and the checked
    cell-by-cell path: the two give the same columns, dtypes and line numbers."""
    from jaxslam.data import _csv
    from jaxslam.data._csv import _read_table

    rng = np.random.default_rng(1)
    body = ["# a comment", "", "t,range,bearing,id"]
    for i in range(200):
        r = "" if i % 17 == 0 else f" {rng.uniform(0, 50)!r}"
        b = "" if i % 17 == 0 else f"{rng.uniform(-3, 3):.6e}\t"
        ident = "" if i % 5 == 0 else str(int(rng.integers(0, 2**31 - 1)))
        body.append(f"{i * 0.25},{r},{b},{ident}")
        if i % 50 == 0:
            body += ["  # note", " , , , "]
    plain = newline.join(body) + newline
    quoted = plain.replace("t,range,bearing,id", '"t",range,bearing,id')
    kw = dict(integer=("id",), may_be_empty=("range", "bearing"))
    got = []
    for name, text in (("plain.csv", plain), ("quoted.csv", quoted)):
        (tmp_path / name).write_bytes(text.encode())
        got.append(_read_table(str(tmp_path / name), ("t", "range", "bearing"), ("id",), **kw))
    (a, la), (b, lb) = got
    np.testing.assert_array_equal(la, lb)
    assert la[0] == 4 and len(la) == 200
    for k in ("t", "range", "bearing", "id"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a[k].dtype == b[k].dtype
    assert np.isnan(a["range"][0]) and a["id"][0] == -1 and a["id"][1] >= 0
    # the column converted at once (numpy) and cell by cell (`jaxslam._text`)
    rows = [
        r.split(",") for r in body[3:] if r and not r.lstrip().startswith("#") and r.strip(" ,")
    ]
    for j, (c, kind) in enumerate(
        (("t", "float"), ("range", "float?"), ("bearing", "float?"), ("id", "int"))
    ):
        cells = [r[j] for r in rows]
        fast = _csv._fast_column(cells, kind)
        checked = _csv._checked_column("x.csv", c, cells, list(range(len(cells))), kind)
        np.testing.assert_array_equal(fast, checked, err_msg=c)
        assert fast.dtype == checked.dtype
