"""Scenarios for any motion model: waypoint controllers and control programs, the built-in
scenarios, their JSON form and CLI selection, and the published EKF/FEJ behaviour on the circle."""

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
from jaxslam.data import read_log, scenario_from_options, simulation_log, write_log
from jaxslam.sim import Scenario

jax.config.update("jax_enable_x64", True)

WP, LM = js.scenarios.loop_geometry()


def _steps_follow_the_model(scn):
    """Every course step is the scenario's motion model applied to the previous pose."""
    model, dt = scn.motion_model(), scn.params["dt"]
    P, U = np.asarray(scn.course_poses), np.asarray(scn.course_controls)
    nxt = np.asarray(jax.vmap(lambda p, u: model(p, u, dt))(jnp.asarray(P[:-1]), jnp.asarray(U)))
    np.testing.assert_allclose(nxt[:, :2], P[1:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(js.wrap_angle(nxt[:, 2] - P[1:, 2]), 0.0, atol=1e-9)


@pytest.mark.parametrize("motion", ["bicycle", "unicycle", "acfr_ute"])
def test_a_noise_free_waypoint_course_passes_every_waypoint_in_order(motion):
    scn = Scenario.create(LM, WP, motion=motion)
    assert (
        type(scn.motion_model()).__name__
        == {
            "bicycle": "Bicycle",
            "unicycle": "Unicycle",
            "acfr_ute": "AcfrUte",
        }[motion]
    )
    _steps_follow_the_model(scn)
    P = np.asarray(scn.course_poses)[:, :2]
    d = np.linalg.norm(P[:, None, :] - WP[None], axis=2)  # (T, w)
    d[:100] = np.inf  # the last waypoint is the start: count it when the vehicle comes back
    p = scn.params
    first = np.argmax(d[:, :-1] < p["switch_distance"], axis=0)
    assert np.all(d[:, :-1].min(axis=0) < p["switch_distance"]), d.min(axis=0)
    assert np.all(np.diff(first) > 0)  # in order
    # the last waypoint ends the course, which ends at a whole epoch: within one epoch of it
    assert d[:, -1].min() < p["switch_distance"] + p["speed"] * p["dt"] * p["obs_every"]
    if motion == "unicycle":  # the turn-rate controller's limit
        w = np.asarray(scn.course_controls)[:, 1]
        assert np.max(np.abs(w)) <= math.radians(scn.params["max_turn_rate_deg"]) + 1e-12


def test_a_control_program_is_integrated_by_the_model_and_repeated():
    """A unicycle program against numpy's Euler integration, two segments, two loops."""
    prog = [[2.0, 1.0, 0.2], [1.5, 0.5, -0.4]]
    scn = Scenario.create(
        LM, program=prog, motion="unicycle", dt=0.1, obs_every=5, loops=2, max_range=200.0
    )
    u = np.concatenate([np.tile([1.0, 0.2], (20, 1)), np.tile([0.5, -0.4], (15, 1))])
    u = np.concatenate([u, u])
    np.testing.assert_array_equal(np.asarray(scn.course_controls), u)
    pose = np.zeros(3)
    poses = [pose]
    for v, w in u:
        pose = pose + [v * 0.1 * math.cos(pose[2]), v * 0.1 * math.sin(pose[2]), w * 0.1]
        poses.append(pose)
    np.testing.assert_allclose(np.asarray(scn.course_poses), np.array(poses), atol=1e-12)
    assert scn.num_epochs == 70 // 5 and scn.waypoints.shape == (0, 2)
    _steps_follow_the_model(scn)


def test_the_built_in_circle_and_figure_eight():
    c = js.scenarios.circle()
    assert c.num_landmarks == 20 and type(c.motion_model()).__name__ == "Unicycle"
    r = np.linalg.norm(np.asarray(c.landmarks) - [0.0, 10.0], axis=1)
    np.testing.assert_allclose(np.sort(np.unique(r.round(9))), [7.0, 13.0])
    P = np.asarray(c.course_poses)
    np.testing.assert_allclose(np.linalg.norm(P[:, :2] - [0.0, 10.0], axis=1), 10.0, atol=0.5)
    turns = np.sum(np.asarray(c.course_controls)[:, 1]) * c.params["dt"] / (2 * math.pi)
    assert turns == pytest.approx(8.0, abs=1e-9)
    f = js.scenarios.figure_eight()
    F = np.asarray(f.course_poses)[:, :2]
    crossings = np.flatnonzero(np.diff(np.sign(F[:, 1])) != 0)
    assert len(crossings) >= 2  # the two lobes, on either side of the x axis
    assert np.min(np.linalg.norm(F[len(F) // 4 :], axis=1)) < 3.0  # back through the middle
    with pytest.raises(ValueError, match="unknown scenario 'spiral'"):
        js.scenarios.by_name("spiral")


def test_a_scenario_round_trips_through_its_json_form_and_the_cli_option(tmp_path):
    for scn in (js.scenarios.circle(loops=1), Scenario.create(LM, WP, motion="unicycle")):
        again = Scenario.from_dict(json.loads(json.dumps(scn.config)))
        np.testing.assert_array_equal(again.course_poses, scn.course_poses)
        assert again.params == scn.params
    path = tmp_path / "circle.json"
    path.write_text(json.dumps(js.scenarios.circle(loops=1).config))
    from_file = scenario_from_options(scenario=str(path))
    by_name = scenario_from_options(scenario="circle", loops=1)
    np.testing.assert_array_equal(from_file.course_poses, by_name.course_poses)
    # the CLI: a study of the named scenario is the API's study
    out = tmp_path / "mc"
    argv = ["montecarlo", "--scenario", "circle", "--loops", "1", "--runs", "4"]
    assert main([*argv, "--association", "known", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"]["motion"] == "unicycle"
    scn = js.scenarios.circle(loops=1)
    ekf = js.EKFSLAM.from_scenario(scn, association="known")
    res = js.montecarlo(ekf, scn.noise(), scn, runs=4, key=jr.key(0))
    assert summary["anees_pose"] == pytest.approx(res.summary()["anees_pose"], rel=1e-9)


def test_a_simulated_unicycle_log_replays_like_the_simulator(tmp_path):
    from jaxslam.jobs import replay

    scn = js.scenarios.circle(loops=1)
    sim = js.simulate(jr.key(2), scn)
    write_log(tmp_path / "log", simulation_log(scn, sim))
    log = read_log(tmp_path / "log")
    assert log.config.motion == "unicycle" and log.config.control_columns == ("v", "omega")
    np.testing.assert_array_equal(log.epochs().measurements.controls, sim.measurements.controls)
    ekf = js.EKFSLAM.from_scenario(scn, association="known", capacity=2 * scn.num_landmarks)
    ref = js.run_filter(ekf, scn.noise(), sim.measurements, init_pose=jnp.zeros(3))
    s = replay.replay_job(tmp_path / "log", tmp_path / "out", association="known")
    assert s["result"] == "successful"
    tum = np.loadtxt(tmp_path / "out" / "trajectory.tum")
    scan = np.isin(tum[:, 0].round(6), np.asarray(sim.truth.t).round(6))
    np.testing.assert_allclose(tum[scan, 1:3], ref.pose[:, :2], rtol=0, atol=2e-9)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"motion": "hovercraft"}, "unknown motion model 'hovercraft'"),
        ({"motion": "acfr_ute", "motion_params": {"wheels": 3.0}}, "unknown to 'acfr_ute'"),
        ({"motion": "acfr_ute", "motion_params": {"L": -1.0}}, "motion_params.L"),
        ({"motion_params": {"wheelbase": 3.0}}, "the bicycle takes `wheelbase`"),
        ({"motion_params": {"L": float("nan")}}, "finite numbers"),
        ({"program": [[1.0, 1.0, float("nan")]]}, "row 0 has NaN"),
        ({"program": [[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]}, "row 1 has a duration <= 0"),
        ({"program": [[1.0, 1.0]]}, r"shape \(p >= 1, 3\)"),
        ({"program": [[0.01, 1.0, 0.0]]}, "less than one step"),
        ({"program": [[10.0, 1.0, 0.0]], "waypoints": WP}, "not both"),
        ({"waypoints": np.zeros((0, 2))}, "not neither"),
        ({"program": [[0.1, 1.0, 0.0]]}, "shorter than one observation epoch"),
        ({"program": [[10.0, 0.0, 0.0]], "landmarks": [[500.0, 0.0]]}, "leaves no observation"),
        ({"start_std": [0.1, -0.1, 1.0]}, r"start_std must be 3 finite numbers >= 0"),
        ({"start_std": [0.1, 1.0]}, r"start_std must be 3 finite numbers >= 0"),
    ],
)
def test_bad_scenarios_are_refused_by_name(kwargs, match):
    kw = {"landmarks": LM, "waypoints": None if "program" in kwargs else WP, **kwargs}
    lm, wp = kw.pop("landmarks"), kw.pop("waypoints")
    with pytest.raises(ValueError, match=match):
        Scenario.create(lm, wp, **kw)


def test_the_cli_names_an_unknown_scenario(capsys, tmp_path):
    assert main(["montecarlo", "--scenario", "spiral", "--out", str(tmp_path / "x")]) == 2
    assert "unknown scenario 'spiral'" in capsys.readouterr().err


@pytest.mark.slow  # 200 runs x 1004 epochs, two filters: ~40 s
def test_on_the_circle_the_standard_ekf_leaves_the_nees_band_and_fej_stays():
    """Huang, Mourikis & Roumeliotis (2008): with true noise and known association the standard
    EKF's average pose NEES over 200 runs starts inside the 95 % band and leaves it over the
    turns (over-confidence from Jacobians at the current estimate); FEJ's stays near it."""
    scn = js.scenarios.circle()
    out = {}
    for lin in ("standard", "fej"):
        kw = {} if lin == "standard" else {"linearization": lin}
        f = js.EKFSLAM.from_scenario(scn, association="known", **kw)
        res = js.montecarlo(f, scn.noise(), scn, runs=200, key=jr.key(0))
        lo, hi = res.band(dof=3)
        a = np.asarray(res.anees_pose)
        out[lin] = (a, lo, hi)
    a, lo, hi = out["standard"]
    early, late = slice(0, len(a) // 10), slice(-len(a) // 5, None)
    assert np.mean((a[early] >= lo) & (a[early] <= hi)) > 0.6  # inside early on
    assert np.mean(a[late] > hi) > 0.9 and np.mean(a[late]) > 1.3 * hi  # out later
    a, lo, hi = out["fej"]
    assert np.mean((a >= lo) & (a <= hi)) > 0.9
    assert np.mean(a[late]) < hi


def test_each_run_starts_from_an_estimate_drawn_from_the_initial_covariance():
    """The stationary vehicle with a 1 s program: at the first epoch the 400 runs' average pose
    NEES lies in its 95 % band (the initial errors have the filter's covariance), and the runs
    start from different estimates."""
    scn = js.scenarios.stationary(duration=1.0)
    np.testing.assert_allclose(np.diag(scn.start_cov), [0.01, 0.01, math.radians(5.0) ** 2])
    f = js.EKFSLAM.from_scenario(scn, association="known")
    res = js.montecarlo(f, scn.noise(), scn, runs=400, key=jr.key(0))
    lo, hi = js.metrics.nees_band(400, 3)
    assert lo <= res.anees_pose[0] <= hi, res.anees_pose[0]
    assert np.abs(res.example["pose"][0] - np.asarray(scn.start_pose)).max() > 1e-3


@pytest.mark.slow
def test_the_stationary_vehicle_fools_the_standard_ekf_only():
    """Julier & Uhlmann's stationary vehicle, 100 runs, known association: the standard EKF's
    heading variance falls far below the initial one (8 % measured) and its NEES leaves the
    band; FEJ keeps the variance and stays in the band."""
    scn = js.scenarios.stationary()
    out = {}
    for name in ("ekf", "ekf-fej"):
        f = js.make_filter(name, scn, association="known")
        res = js.montecarlo(f, scn.noise(), scn, runs=100, key=jr.key(0))
        ratio = res.example["pose_cov"][-1][2, 2] / scn.start_cov[2, 2]
        out[name] = (ratio, res.summary()["fraction_inside_band"])
    assert out["ekf"][0] < 0.25 and out["ekf"][1] < 0.2
    assert abs(out["ekf-fej"][0] - 1) < 0.01 and out["ekf-fej"][1] > 0.9
