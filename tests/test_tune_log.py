"""Tuning on a log (`jaxslam tune LOG`): the calibration models and their ``log.json``
section, the ground-truth loss, the held-out check and what the CLI prints."""

import dataclasses
import json
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import evaluation, tuning as jt
from jaxslam.cli import main
from jaxslam.data import read_log, read_log_config, simulation_log, write_log
from jaxslam.jobs import tune as tune_mod

SPEED_SCALE = 1.03  # the simulated odometry reads 3 % fast


def test_speed_calibration_undoes_the_logged_scale_and_offset():
    base = js.Bicycle(wheelbase=4.0)
    cal = js.SpeedCalibration(base, 1.05, 0.2)
    pose, u, dt = jnp.array([1.0, 2.0, 0.3]), jnp.array([3.0, 0.1]), jnp.asarray(0.025)
    logged = u.at[0].set(1.05 * u[0] + 0.2)
    np.testing.assert_allclose(cal(pose, logged, dt), base(pose, u, dt), rtol=1e-14)
    Fx, Fu = cal.jacobians(pose, logged, dt)
    ax, au = jax.jacfwd(cal.__call__, argnums=(0, 1))(pose, logged, dt)
    np.testing.assert_allclose(Fx, ax, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Fu, au, rtol=1e-12, atol=1e-14)
    assert cal.rigid == base.rigid
    with pytest.raises(ValueError, match="must take 2 controls"):
        js.SpeedCalibration(_Three())


class _Three(js.models.AbstractMotionModel):
    control_dim: ClassVar[int] = 3

    def __call__(self, pose, control, dt):
        return pose


def test_log_json_calibration_section_round_trips_and_is_checked(tmp_path):
    cfg = read_log_config(_write_sim_log(tmp_path / "log", jr.key(0)))
    assert not cfg.calibrated and "calibration" not in cfg.to_dict()
    cal = cfg.replace(speed_scale=1.02, speed_bias=-0.1, steering_bias=0.01, range_bias=0.3)
    d = cal.to_dict()
    assert d["calibration"] == {
        "speed_scale": 1.02,
        "speed_bias": -0.1,
        "steering_bias": 0.01,
        "range_bias": 0.3,
    }
    js.io.write_json(tmp_path / "cal.json", d)
    back = read_log_config(tmp_path / "cal.json")
    assert back == cal
    # the models undo it: the wrapped speed and range reproduce the base models
    motion, sensor = back.motion_model(), back.sensor()
    pose, u, dt = jnp.array([0.0, 0.0, 0.2]), jnp.array([2.0, 0.05]), jnp.asarray(0.025)
    logged = jnp.array([1.02 * 2.0 - 0.1, 0.05 + 0.01])
    np.testing.assert_allclose(
        motion(pose, logged, dt), cfg.motion_model()(pose, u, dt), rtol=1e-14
    )
    lm = jnp.array([5.0, 1.0])
    np.testing.assert_allclose(
        sensor(pose, lm), cfg.sensor()(pose, lm) + jnp.array([0.3, 0.0]), rtol=1e-14
    )
    bad = dict(d, calibration={**d["calibration"], "speed_scale": 0.0})
    js.io.write_json(tmp_path / "bad.json", bad)
    with pytest.raises(ValueError, match=r"calibration\.speed_scale: must be > 0"):
        read_log_config(tmp_path / "bad.json")
    js.io.write_json(tmp_path / "bad2.json", dict(d, calibration={"scale": 1.0}))
    with pytest.raises(ValueError, match=r"calibration\.scale: unknown key"):
        read_log_config(tmp_path / "bad2.json")


def test_align_se2_is_the_evaluation_modules_alignment():
    rng = np.random.default_rng(1)
    est = rng.normal(0, 10, (40, 2))
    th, t = 0.7, np.array([3.0, -2.0])
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    ref = est @ rot.T + t + rng.normal(0, 0.3, est.shape)
    got = np.asarray(jt.align_se2(jnp.asarray(ref), jnp.asarray(est)))
    want = evaluation.align(ref, est, "se2").apply_xy(est)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("tunelog") / "log"
    _write_sim_log(d, jr.key(3), speed_scale=SPEED_SCALE)
    return d


def _write_sim_log(folder, key, speed_scale=1.0):
    """The reference loop simulated once and written as a log without ids (its true poses as
    ground truth), its logged speeds x `speed_scale`."""
    scn = js.scenarios.loop()
    log = simulation_log(scn, js.simulate(key, scn), with_ids=False)
    c = np.array(log.controls)
    c[:, 0] *= speed_scale
    write_log(folder, dataclasses.replace(log, controls=c))
    return folder


def test_ate_loss_is_the_aligned_error_and_its_gradient_is_right(sim_log):
    """`ate_loss`: the mean squared error of `align_se2`'d, interpolated positions (numpy
    here), and its gradient w.r.t. the speed scale and sigmas against central differences."""
    from jaxslam.jobs.replay import ReplayOptions, _setup

    log = read_log(sim_log)
    _, filt, noise, ep, _, pose0, cov0, _ = _setup(log, ReplayOptions(blocks=0))
    K = 150
    meas = jax.tree.map(lambda a: a[:K], ep.measurements)
    t = np.asarray(ep.t)[:K]
    fixes = jt.GroundTruthFixes.at_epochs(t, log.groundtruth_t, log.groundtruth)
    assert float(fixes.t[0]) >= t[0] and float(fixes.t[-1]) <= t[-1]
    params = jt.ModelParams(noise, speed_scale=1.01)
    f, nz = params.apply(filt)
    tr = js.run_filter(f, nz, meas, init_pose=pose0, init_cov=cov0)
    pose = np.asarray(tr.pose)
    i, w = np.asarray(fixes.index), np.asarray(fixes.weight)
    est = (1 - w)[:, None] * pose[i, :2] + w[:, None] * pose[i + 1, :2]
    ref = np.asarray(fixes.xy)
    err = ref - evaluation.align(ref, est, "se2").apply_xy(est)
    want = np.mean(np.sum(err**2, axis=1))
    kw = dict(init_pose=pose0, init_cov=cov0, checkpoint_every=None)
    loss = jax.jit(lambda p: jt.ate_loss(filt, p, meas, fixes, **kw))
    np.testing.assert_allclose(float(loss(params)), want, rtol=1e-9)

    def of(x):
        n = js.NoiseParams(x[:2], x[2:4])
        return loss(jt.ModelParams(n, speed_scale=x[4]))

    x0 = jnp.r_[noise.log_control_std, noise.log_obs_std, 1.01]
    g = np.asarray(jax.jit(jax.grad(of))(x0))
    h = 1e-6
    fd = [(float(of(x0.at[k].add(h))) - float(of(x0.at[k].add(-h)))) / (2 * h) for k in range(5)]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="at least 3"):
        jt.GroundTruthFixes.at_epochs(t[:2], log.groundtruth_t[-2:], log.groundtruth[-2:])


def test_tune_logs_held_out_evaluation_is_the_replays(sim_log, tmp_path):
    """`tune_log`'s check replays the start and the fit over the whole log as `replay_job`
    does: its whole-run ATE and landmarks are those of `replay_job` with the written
    log.json, and the held-out ATE is the evaluation module's on the fixes after the split."""
    r = tune_mod.tune_log(sim_log, tmp_path / "t", seconds=30, max_steps=3, uncertainty=False)
    h = r["holdout"]
    assert r["fit_epochs"] == 150 and h["split_time"] == pytest.approx(30.0, abs=0.2)
    rep = js.jobs.replay.replay_job(
        sim_log, tmp_path / "r", config=tmp_path / "t" / "log.json", plots=False
    )
    assert rep["ate_vs_groundtruth"] == pytest.approx(h["fitted"]["ate_whole_run"], rel=1e-9)
    assert rep["landmarks"] == h["fitted"]["landmarks"]
    log = read_log(sim_log)
    res = js.jobs.replay.replay(log)  # the start: the log's own values
    held = log.groundtruth_t > h["split_time"]
    ev = evaluation.evaluate(
        res.estimates,
        motion=log.config.motion_model(),
        params=log.config.noise(),
        groundtruth_t=log.groundtruth_t[held],
        groundtruth=log.groundtruth[held],
    )
    assert ev.report["ate"]["rmse"] == pytest.approx(h["initial"]["heldout_ate"], rel=1e-9)
    assert h["initial"]["heldout_ate_pairs"] == int(held.sum())
    assert set(r["tuned"]) >= {"control_noise", "speed_scale"} and r["loss"] == "nll"


@pytest.mark.slow  # 60-100 s: the default tier checks the held-out evaluation above
def test_tune_log_fits_the_speed_scale_and_checks_the_fit_on_the_rest(sim_log, tmp_path, capsys):
    """`jaxslam tune LOG --fit-speed-scale`: on a log whose speeds read 3 % fast, the fit on
    the first 60 s recovers the scale within three standard errors; the held-out replays of
    the start and of the fit are both in ``tune.json``, the fit is no worse there, the CLI
    prints every iteration and the check, and the written log.json replays with the
    calibration."""
    out = tmp_path / "tuned"
    argv = ["tune", str(sim_log), "--seconds", "60", "--fit-speed-scale", "--max-iterations"]
    rc = main([*argv, "25", "--out", str(out)])
    cap = capsys.readouterr()
    text = cap.out
    r = json.loads((out / "tune.json").read_text())
    assert rc == (0 if r["success"] else 1), r  # the check below passes: 1 only for the solver
    if not r["success"]:
        assert "the fit stopped without converging" in cap.err
    assert "iteration   1  loss" in text and "|grad|" in text and "held out" in text
    s, se = r["fitted"]["calibration"]["speed_scale"], r["standard_error"]["speed_scale"]
    assert 0 < se < 0.01 and abs(s - SPEED_SCALE) < 3 * se, (s, se)
    h = r["holdout"]
    assert h["verdict"] == "not worse" and h["reasons"] == []
    for k in ("initial", "fitted"):
        assert h[k]["result"] == "successful" and h[k]["heldout_ate_pairs"] > 100
    assert h["fitted"]["heldout_ate"] <= h["initial"]["heldout_ate"] * (
        1 + tune_mod.HOLDOUT_ATE_TOLERANCE
    )
    assert r["fit_epochs"] < read_log(sim_log).epochs().measurements.num_epochs
    fitted = read_log_config(out / "log.json")
    assert fitted.speed_scale == s and fitted.calibrated
    rep = js.jobs.replay.replay_job(sim_log, tmp_path / "rep", config=out / "log.json", plots=False)
    assert rep["result"] == "successful"
    assert rep["ate_vs_groundtruth"] == pytest.approx(h["fitted"]["ate_whole_run"], rel=1e-9)


def test_the_verdict_rules():
    ok = {"result": "successful", "landmarks": 100, "heldout_ate": 1.0}
    assert tune_mod._verdict(ok, dict(ok, heldout_ate=1.09)) == ("not worse", [])
    v, why = tune_mod._verdict(ok, dict(ok, heldout_ate=1.11))
    assert v == "worse" and "held-out ATE is higher" in why[0]
    v, why = tune_mod._verdict(ok, dict(ok, landmarks=106))
    assert v == "worse" and "more landmarks: 106 against 100" in why[0]
    assert tune_mod._verdict(ok, dict(ok, landmarks=105))[0] == "not worse"  # within 5 %
    small = dict(ok, landmarks=10)
    assert tune_mod._verdict(small, dict(small, landmarks=11))[0] == "not worse"  # fewer than 2
    v, why = tune_mod._verdict(ok, dict(ok, result="capacity_exceeded"))
    assert v == "worse" and "failed" in why[0]
    assert (
        tune_mod._verdict({**ok, "heldout_ate": None}, dict(ok, heldout_ate=None))[0] == "not worse"
    )


def test_the_cli_warns_and_fails_when_the_fit_is_worse_held_out(
    sim_log, tmp_path, monkeypatch, capsys
):
    def fake(*args, **kwargs):
        e = {"result": "successful", "landmarks": 40, "heldout_nis_per_dof": 0.9}
        e["heldout_ate"] = 1.0  # the log has ground truth: the advice names --loss ate
        vals = {"noise_std": {"control": {"v": 1.0}, "observation": {"range": 1.0}}}
        vals["calibration"] = {"speed_scale": 1.0}
        return {
            "initial": vals,
            "fitted": vals,
            "success": True,
            "iterations": 3,
            "loss": "nll",
            "holdout": {
                "split_time": 50.0,
                "initial": e,
                "fitted": dict(e, landmarks=60),
                "verdict": "worse",
                "reasons": ["it maps more landmarks: 60 against 40"],
            },
        }

    monkeypatch.setattr(tune_mod, "tune_log", fake)
    assert main(["tune", str(sim_log), "--out", str(tmp_path / "t")]) == 1
    err = capsys.readouterr().err
    assert "WARNING" in err and "WORSE" in err and "60 against 40" in err
    assert "--loss ate" in err
    assert main(["tune", str(sim_log), "--loss", "pose", "--out", str(tmp_path / "t")]) == 2
    assert "--loss must be one of nll, ate" in capsys.readouterr().err


def test_position_nees_loss_is_the_numpy_log_score_and_its_gradient_is_right(sim_log):
    """`position_nees_loss`: the mean over the fixes of NEES/2 + log det S/2 + log 2 pi, with the
    aligned error and the interpolated, rotated position covariance (+ the fixes' variance),
    numpy here; and its gradient against central differences. (Its minimum is not at the true
    noise: EKF-SLAM is overconfident over a run, so wider noise scores better on one run.)"""
    from jaxslam.jobs.replay import ReplayOptions, _setup

    log = read_log(sim_log)
    _, filt, noise, ep, _, pose0, cov0, _ = _setup(log, ReplayOptions(blocks=0))
    K = 300
    meas = jax.tree.map(lambda a: a[:K], ep.measurements)
    t = np.asarray(ep.t)[:K]
    fixes = jt.GroundTruthFixes.at_epochs(t, log.groundtruth_t, log.groundtruth)
    params = jt.ModelParams(noise, speed_scale=SPEED_SCALE)
    f, nz = params.apply(filt)
    tr = js.run_filter(f, nz, meas, init_pose=pose0, init_cov=cov0)
    pose, pcov = np.asarray(tr.pose), np.asarray(tr.pose_cov)[:, :2, :2]
    i, w = np.asarray(fixes.index), np.asarray(fixes.weight)
    est = (1 - w)[:, None] * pose[i, :2] + w[:, None] * pose[i + 1, :2]
    cov = (1 - w)[:, None, None] * pcov[i] + w[:, None, None] * pcov[i + 1]
    ref = np.asarray(fixes.xy)
    al = evaluation.align(ref, est, "se2")
    err = ref - al.apply_xy(est)
    c, s = math.cos(al.theta), math.sin(al.theta)
    rot = np.array([[c, -s], [s, c]])
    gt_std = 0.05
    S = rot @ cov @ rot.T + gt_std**2 * np.eye(2)
    nees = np.einsum("gi,gi->g", err, np.linalg.solve(S, err[..., None])[..., 0])
    want = np.mean(0.5 * nees + 0.5 * np.linalg.slogdet(S)[1]) + math.log(2 * math.pi)
    kw = dict(init_pose=pose0, init_cov=cov0, checkpoint_every=None, groundtruth_std=gt_std)
    loss = jax.jit(lambda p: jt.position_nees_loss(filt, p, meas, fixes, **kw))
    np.testing.assert_allclose(float(loss(params)), want, rtol=1e-9)

    def of(x):
        return loss(jt.ModelParams(js.NoiseParams(x[:2], x[2:4]), speed_scale=x[4]))

    x0 = jnp.r_[noise.log_control_std, noise.log_obs_std, SPEED_SCALE]
    g = np.asarray(jax.jit(jax.grad(of))(x0))
    h = 1e-6
    fd = [(float(of(x0.at[k].add(h))) - float(of(x0.at[k].add(-h)))) / (2 * h) for k in range(5)]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="groundtruth_std"):
        jt.position_nees_loss(filt, params, meas, fixes, groundtruth_std=-1.0)
