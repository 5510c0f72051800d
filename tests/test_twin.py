"""Twins of a real log: the course from its controls, its map, sensor and scan times; replicas
that round-trip through the log form; `jaxslam montecarlo --from-log`."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.cli import main
from jaxslam.data import read_log, simulation_log, write_log
from jaxslam.jobs.replay import replay, replay_job
from jaxslam.jobs.twin import log_twin, replica_log

jax.config.update("jax_enable_x64", True)

TINY = js.NoiseParams.from_std(control=[1e-12, 1e-12], obs=[1e-12, 1e-12])


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    """A unicycle circle, two turns, written as a log (controls with noise, true ids)."""
    d = tmp_path_factory.mktemp("twin") / "log"
    scn = js.scenarios.circle(loops=2)
    write_log(d, simulation_log(scn, js.simulate(jr.key(2), scn)))
    return d


def _numpy_unicycle(pose, t, u, t_end):
    """Dead reckoning in plain numpy: each control row held until the next (the last until
    `t_end`), Euler steps; the pose at every row time and at `t_end`."""
    out = [np.asarray(pose, float)]
    times = np.append(t, t_end)
    for i in range(len(t)):
        x, y, th = out[-1]
        h = times[i + 1] - times[i]
        v, w = u[i]
        out.append(np.array([x + v * h * math.cos(th), y + v * h * math.sin(th), th + w * h]))
    return times, np.array(out)


def test_a_noise_free_replica_is_the_logs_dead_reckoning(sim_log):
    log = read_log(sim_log)
    lt = log_twin(log, association="known", true_noise=TINY)
    tw = lt.twin
    assert lt.map_source == "landmarks.csv" and tw.num_landmarks == 20
    # The course is the log's controls integrated by plain numpy, at the scan times.
    times, dr = _numpy_unicycle(log.config.initial_pose, log.control_t, log.controls, tw.t[-1])
    at = np.searchsorted(times.round(9), np.asarray(tw.t).round(9))
    np.testing.assert_allclose(np.asarray(tw.poses)[:, :2], dr[at, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(js.wrap_angle(tw.poses[:, 2] - dr[at, 2]), 0.0, atol=1e-9)
    # A replica without noise: the log's controls and step lengths, and the exact ranges and
    # bearings of the map's landmarks in view.
    rep = js.simulate(jr.key(0), tw).measurements
    ep = log.epochs()
    np.testing.assert_allclose(rep.controls, ep.measurements.controls, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rep.dt, ep.measurements.dt)
    k, m = np.nonzero(np.asarray(rep.valid))
    lm = np.asarray(tw.landmarks)[np.asarray(rep.ids)[k, m]]
    P = np.asarray(tw.poses)[k]
    r = np.hypot(*(lm - P[:, :2]).T)
    np.testing.assert_allclose(np.asarray(rep.z)[k, m, 0], r, rtol=0, atol=1e-9)
    assert r.max() <= log.config.max_range
    # Every landmark in range at a scan is seen (the sensor is all-round).
    D = np.linalg.norm(np.asarray(tw.landmarks)[None] - np.asarray(tw.poses)[:, None, :2], axis=-1)
    inview = (D >= tw.min_range) & (D <= tw.max_range)
    assert (np.asarray(rep.valid).sum(1) == inview.sum(1)).all()


def test_a_replica_written_as_a_log_replays_like_the_in_memory_replica(sim_log, tmp_path):
    log = read_log(sim_log)
    lt = log_twin(log, association="nn", capacity=40)
    sim = js.simulate(jr.key(5), lt.twin)
    write_log(tmp_path / "replica", replica_log(log, lt.twin, sim))
    rep = read_log(tmp_path / "replica")
    ep = rep.epochs()
    np.testing.assert_array_equal(ep.measurements.controls, sim.measurements.controls)
    np.testing.assert_array_equal(ep.measurements.dt, sim.measurements.dt)
    np.testing.assert_allclose(ep.measurements.z, sim.measurements.z, rtol=0, atol=1e-12)
    res = replay(rep, association="nn", capacity=40)
    tr = js.run_filter(
        lt.filter,
        lt.params,
        sim.measurements,
        init_pose=lt.twin.start,
        init_cov=jnp.asarray(log.config.initial_cov),
    )
    assert res.result == "successful"
    np.testing.assert_allclose(res.pose, tr.pose, rtol=0, atol=1e-9)


def test_replica_control_errors_are_one_per_logged_control(sim_log):
    """The steps a control row is split into share one error, with the filter's variance for
    the time it is held (sigma^2 nominal_dt / held): checked on a log whose scans split rows."""
    log = read_log(sim_log)
    # Move the scans half a step: every control row of an epoch's edge is split in two.
    shifted = type(log)(**{**log.__dict__, "obs_t": log.obs_t + 0.05})
    lt = log_twin(shifted, association="known")
    tw = lt.twin
    sims = jax.vmap(lambda k: js.simulate(k, tw).measurements.controls)(jr.split(jr.key(1), 400))
    err = np.asarray(sims) - np.asarray(tw.controls)[None]
    row, dt = np.asarray(tw.row), np.asarray(tw.dt)
    split = [r for r in np.unique(row[row >= 0]) if (row == r).sum() == 2]
    assert len(split) > 100
    r = split[10]
    (a, b) = np.argwhere(row == r)
    np.testing.assert_array_equal(err[:, a[0], a[1]], err[:, b[0], b[1]])
    held = dt[row == r].sum()
    sd = np.std(err[:, a[0], a[1], 0])
    want = log.config.control_std[0] * math.sqrt(log.config.nominal_dt / held)
    assert abs(sd / want - 1) < 4 / math.sqrt(2 * 400)


def test_montecarlo_from_log_sets_the_twin_beside_the_real_log(sim_log, tmp_path):
    out = tmp_path / "mc"
    code = main(
        ["montecarlo", "--from-log", str(sim_log), "--association", "known", "--runs", "8",
         "--out", str(out), "--quiet"]
    )  # fmt: skip
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["from_log"] == str(sim_log) and s["twin"]["landmarks"] == 20
    assert s["twin"]["twin_of"]["map"] == "landmarks.csv"
    real = replay_job(sim_log, tmp_path / "replay", association="known", plots=False)
    assert s["real_log"]["ate_vs_groundtruth"] == pytest.approx(real["ate_vs_groundtruth"])
    assert s["runs"] == 8 and s["failed_runs"] == 0 and math.isfinite(s["anees_pose"])
    assert s["association"]["wrong"] == 0.0  # known association


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--scenario", "circle"], "--scenario and --from-log exclude each other"),
        (["--filter", "ekf-ideal"], "ekf-ideal does not go with --from-log"),
    ],
)
def test_montecarlo_from_log_refuses_what_a_log_cannot_have(sim_log, tmp_path, capsys, argv, match):
    code = main(["montecarlo", "--from-log", str(sim_log), "--out", str(tmp_path), *argv])
    assert code != 0 and match in capsys.readouterr().err


def test_log_config_needs_from_log(tmp_path, capsys):
    code = main(["montecarlo", "--log-config", "x.json", "--out", str(tmp_path)])
    assert code != 0 and "--log-config goes with --from-log" in capsys.readouterr().err


def test_a_map_out_of_view_is_refused(sim_log):
    with pytest.raises(ValueError, match="no landmark of the map is ever in the sensor's range"):
        log_twin(sim_log, association="nn", landmarks=[[500.0, 500.0]])


@pytest.mark.slow
def test_with_true_noise_the_fej_filter_is_consistent_on_the_twin(sim_log):
    """100 replicas of the circle log's twin with its own noise and known association: the FEJ
    EKF's average pose NEES stays in the 95 % band (in at least 80 % of the epochs; 98 %
    measured), and the standard EKF's leaves it more (the circle's published behaviour)."""
    inside = {}
    for name in ("ekf-fej", "ekf"):
        lt = log_twin(sim_log, association="known", filter=name)
        res = js.montecarlo(lt.filter, lt.params, lt.twin, runs=100, key=jr.key(0))
        inside[name] = res.summary()["fraction_inside_band"]
    assert inside["ekf-fej"] >= 0.8 and inside["ekf"] < inside["ekf-fej"] - 0.2
