"""Gradient-based tuning: recovery of known parameters, solver reporting, parameter selection,
the CLI job."""

import json
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optimistix as optx
import pytest

import jaxslam as js
from jaxslam import tuning as jt
from jaxslam._io import jsonable
from jaxslam.jobs.tune import tune_job
from jaxslam.tuning._params import _resolve_spec

RUNS, K = 8, 150
STEER_BIAS = math.radians(1.0)


@pytest.fixture(scope="module")
def problem():
    scn = js.scenarios.loop()
    data = jt.simulate_runs(jr.key(0), scn, RUNS, steering_bias=STEER_BIAS)
    data = jax.tree.map(lambda a: a[:, :K], data)
    filt = js.EKFSLAM.from_scenario(scn, association="known")
    true = jt.ModelParams.from_filter(filt, scn.noise(), steering_bias=STEER_BIAS)
    init = jt.ModelParams(
        js.NoiseParams(
            true.noise.log_control_std + math.log(3.0), true.noise.log_obs_std + math.log(3.0)
        ),
        wheelbase=true.wheelbase,
    )
    return scn, data, filt, true, init


def where_tuned(p):
    return p.noise, p.steering_bias


@pytest.fixture(scope="module")
def fitted(problem):
    _, data, filt, _, init = problem
    return jt.fit(filt, init, data, tune=where_tuned)


def test_fit_recovers_known_parameters(problem, fitted):
    """Four noise sigmas and a steering bias from a x3 (sigmas) / zero (bias) start, on 8 runs
    of 150 epochs: each sigma within 15 % of the truth, the bias within 0.1 degrees."""
    _, _, _, true, init = problem
    res = fitted
    assert res.success, res.message
    assert 3 <= res.num_steps < 100
    got, want = res.params, true
    rel = np.concatenate(
        [
            np.asarray(got.noise.control_std / want.noise.control_std),
            np.asarray(got.noise.obs_std / want.noise.obs_std),
        ]
    )
    assert np.all(np.abs(rel - 1) < 0.15), rel
    assert abs(float(got.steering_bias) - STEER_BIAS) < math.radians(0.1)
    # Frozen leaves are exactly as given.
    assert float(got.wheelbase) == float(init.wheelbase) and float(got.range_bias) == 0.0
    h = res.loss_history
    assert len(h) == res.num_steps and np.all(np.isfinite(h))
    assert np.all(np.diff(h) <= 1e-9 * np.abs(h[:-1]))  # accepted iterates only go down
    assert h[-1] < h[0] - 100
    # At the optimum the (per-observation) gradient the solver saw vanishes.
    grad = jax.tree.leaves(res.solution.state.f_info.grad)
    assert max(float(jnp.max(jnp.abs(g))) for g in grad) < 1e-3
    assert isinstance(res.solution, optx.Solution)


def test_fit_reports_failure_without_throwing(problem, fitted):
    """Out of steps: a result code, not an exception (same compiled step as above)."""
    _, data, filt, _, init = problem
    res = jt.fit(filt, init, data, tune=where_tuned, max_steps=2)
    assert not res.success
    assert res.result == optx.RESULTS.nonlinear_max_steps_reached
    assert "maximum number of steps" in res.message
    assert res.num_steps == 2 and len(res.loss_history) == 2
    np.testing.assert_allclose(res.loss_history[0], fitted.loss_history[0], rtol=1e-12)
    with pytest.raises(RuntimeError, match="maximum number of steps"):
        jt.fit(filt, init, data, tune=where_tuned, max_steps=1, throw=True)


def test_tune_spec_selects_leaves(problem):
    _, _, filt, true, _ = problem
    spec = jt.tune_spec(true, steering_bias=True)
    assert jax.tree.structure(spec) == jax.tree.structure(true)
    from_where = _resolve_spec(true, where_tuned)
    assert jax.tree.leaves(spec) == jax.tree.leaves(from_where)
    dyn, frozen = eqx.partition(true, spec)
    assert len(jax.tree.leaves(dyn)) == 3  # two log-sigma vectors and the bias
    with pytest.raises(ValueError, match="selects no parameters"):
        jt.fit(filt, true, None, tune=lambda p: ())  # checked before anything runs
    with pytest.raises(ValueError, match="no wheelbase"):
        jt.tune_spec(jt.ModelParams(true.noise), wheelbase=True)
    # A forward-mode solver cannot differentiate a run set up for reverse mode.
    lm = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="forward mode.*jac"):
        jt.fit(filt, true, None, solver=lm, checkpoint_every=10)
    with pytest.raises(ValueError, match="forward mode.*autodiff_mode"):
        jt.fit(filt, true, None, checkpoint_every=10, options={"autodiff_mode": "fwd"})


def test_bias_wrappers_are_the_data_conventions(problem):
    """`simulate_runs` adds the offsets to the data; `SteeringBias`/`RangeBias` undo them."""
    scn, _, filt, _, _ = problem
    key = jr.key(3)
    plain = jt.simulate_runs(key, scn, RUNS).measurements  # RUNS: the compiled simulator
    biased = jt.simulate_runs(key, scn, RUNS, steering_bias=0.02, range_bias=0.3).measurements
    np.testing.assert_allclose(biased.controls[..., 1] - 0.02, plain.controls[..., 1], atol=1e-12)
    np.testing.assert_array_equal(biased.controls[..., 0], plain.controls[..., 0])
    dz = np.where(plain.valid, biased.z[..., 0] - plain.z[..., 0], 0.3)
    np.testing.assert_allclose(dz, 0.3, atol=1e-12)
    np.testing.assert_array_equal(biased.z[..., 1], plain.z[..., 1])

    f, _ = jt.ModelParams.from_filter(filt, scn.noise(), steering_bias=0.02, range_bias=0.3).apply(
        filt
    )
    assert isinstance(f.motion, js.SteeringBias) and isinstance(f.sensor, js.RangeBias)
    pose, u, dt = jnp.array([1.0, 2.0, 0.3]), jnp.array([3.0, 0.1]), jnp.asarray(0.025)
    ub = u.at[1].add(0.02)
    np.testing.assert_allclose(f.motion(pose, ub, dt), filt.motion(pose, u, dt), atol=1e-14)
    for A, B in zip(f.motion.jacobians(pose, ub, dt), filt.motion.jacobians(pose, u, dt)):
        np.testing.assert_allclose(A, B, atol=1e-14)
    lm = jnp.array([10.0, 5.0])
    z = filt.sensor(pose, lm)
    zb = f.sensor(pose, lm)
    np.testing.assert_allclose(zb - z, [0.3, 0.0], atol=1e-14)
    np.testing.assert_allclose(f.sensor.inverse(pose, zb), lm, atol=1e-12)
    for A, B in zip(f.sensor.inverse_jacobians(pose, zb), filt.sensor.inverse_jacobians(pose, z)):
        np.testing.assert_allclose(A, B, atol=1e-12)
    with pytest.raises(ValueError, match="2 controls"):
        js.SteeringBias(NotBicycle())


class NotBicycle(js.AbstractMotionModel):
    control_dim: ClassVar[int] = 3

    def __call__(self, pose, control, dt):
        return pose


@pytest.mark.slow
def test_least_squares_finds_the_same_optimum(problem, fitted):
    """Levenberg-Marquardt on whitened innovations reaches the BFGS maximum-likelihood point."""
    _, data, filt, _, init = problem
    res = jt.fit(
        filt,
        init,
        data,
        tune=where_tuned,
        solver=optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6),
        max_steps=200,
    )
    assert res.success, res.message
    a, b = (
        jax.tree.leaves(eqx.filter(res.params, eqx.is_array)),
        jax.tree.leaves(eqx.filter(fitted.params, eqx.is_array)),
    )
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_tune_job_writes_outputs(tmp_path):
    wp, lm = js.scenarios.loop_geometry()
    scn = js.Scenario.create(lm, wp[:4])  # a short course
    out = tune_job(
        scn, runs=4, seed=0, out_dir=tmp_path, fit_steering_bias=True, steering_bias_deg=1.0
    )
    d = json.loads((tmp_path / "tune.json").read_text())
    assert d == json.loads(json.dumps(jsonable(out)))
    for k in ("true", "initial", "fitted", "loss_history", "iterations", "fit_seconds"):
        assert k in d
    assert d["initial"]["sigma_v"] == pytest.approx(3 * d["true"]["sigma_v"])
    assert d["loss_final"] < d["loss_initial"]
    assert (tmp_path / "tune.png").stat().st_size > 10_000
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave no temporaries


@pytest.mark.slow
def test_tune_job_on_a_log(tmp_path):
    """A log (measurements only): fit on it, report NIS instead of NEES, no truth."""
    wp, lm = js.scenarios.loop_geometry()
    scn = js.Scenario.create(lm, wp[:4])
    log = jt.simulate_runs(jr.key(5), scn, 2).measurements
    out = tune_job(scn, runs=0, seed=0, out_dir=tmp_path, data=log, max_steps=60)
    assert out["data"] == "given" and out["true"] is None and out["runs"] == 2
    assert out["success"], out["result"]
    # The fitted filter's innovations are consistent (NIS per dof near 1); the x3 start's not.
    assert 0.8 < out["after"]["nis_per_dof"] < 1.25
    assert out["before"]["nis_per_dof"] < 0.3
    assert (tmp_path / "tune.png").exists() and (tmp_path / "tune.json").exists()
