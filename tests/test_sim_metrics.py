"""Simulator, metrics, loaders and the driver's contract (determinism, recompilation, errors)."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.stats

import jaxslam as js


@pytest.fixture(scope="module")
def loop():
    return js.scenarios.loop()


def test_embedded_scenario_is_like_the_reference_map(loop):
    length = np.sum(np.linalg.norm(np.diff(np.asarray(loop.course_poses)[:, :2], axis=0), axis=1))
    assert 550 < length < 700
    assert loop.num_landmarks == 35
    assert loop.num_epochs == (len(loop.course_controls)) // 8
    # the course closes: the vehicle ends near where it started
    assert np.linalg.norm(np.asarray(loop.course_poses)[-1, :2]) < 5.0
    # steering respects the limits
    G = np.asarray(loop.course_controls)[:, 1]
    assert np.abs(G).max() <= np.deg2rad(30) + 1e-12
    assert np.abs(np.diff(G)).max() <= np.deg2rad(20) * 0.025 + 1e-12


def test_simulated_noise_has_the_configured_statistics(loop):
    d = js.simulate(jr.key(0), loop)
    m = d.measurements
    du = np.asarray(m.controls).reshape(-1, 2) - np.asarray(loop.course_controls)
    np.testing.assert_allclose(du.std(0), [0.3, np.deg2rad(3)], rtol=0.03)
    # observations: residual against the truth, in valid slots only
    pose = np.asarray(d.truth.pose)
    valid = np.asarray(m.valid)
    ids = np.asarray(m.ids)
    lm = np.asarray(loop.landmarks)
    dxy = lm[np.maximum(ids, 0)] - pose[:, None, :2]
    r = np.hypot(dxy[..., 0], dxy[..., 1])
    b = np.arctan2(dxy[..., 1], dxy[..., 0]) - pose[:, None, 2]
    er = (np.asarray(m.z)[..., 0] - r)[valid]
    eb = js.wrap_angle(np.asarray(m.z)[..., 1] - b)[valid]
    assert er.size > 500
    np.testing.assert_allclose([er.std(), np.asarray(eb).std()], [0.1, np.deg2rad(1)], rtol=0.1)
    assert np.all(r[valid] < 30) and np.all(np.abs(js.wrap_angle(b[valid])) < np.pi / 2)
    assert np.all(ids[~valid] == -1)


def test_simulation_is_deterministic_and_vmappable(loop):
    a = js.simulate(jr.key(3), loop)
    b = js.simulate(jr.key(3), loop)
    c = jax.vmap(js.simulate, (0, None))(jnp.stack([jr.key(3), jr.key(4)]), loop)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    # vmapped: the same runs to rounding (one call is one compiled program, fused; a vmap
    # traced op by op need not round the same way)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(c)):
        np.testing.assert_allclose(x, y[0], rtol=1e-12, atol=1e-12)
    assert not np.array_equal(c.measurements.z[0], c.measurements.z[1])


def test_filter_is_deterministic_and_does_not_recompile(loop):
    ekf = js.EKFSLAM.from_scenario(loop)
    d1 = jax.tree.map(lambda a: a[:50], js.simulate(jr.key(1), loop).measurements)
    d2 = jax.tree.map(lambda a: a[:50], js.simulate(jr.key(2), loop).measurements)
    t1 = js.run_filter(ekf, loop.noise(), d1)
    size = js.run_filter._cached._cache_size()
    t1b = js.run_filter(ekf, loop.noise(), d1)
    t2 = js.run_filter(ekf, loop.noise().scale(2.0, 8.0), d2)  # new data and new noise values
    assert js.run_filter._cached._cache_size() == size
    np.testing.assert_array_equal(t1.pose, t1b.pose)
    assert not np.array_equal(t1.pose, t2.pose)


def test_chi2_band_matches_scipy_and_the_reference_table():
    for runs, dof in [(1, 3), (50, 3), (100, 3), (1000, 3), (50, 2), (7, 1)]:
        lo, hi = js.metrics.nees_band(runs, dof)
        np.testing.assert_allclose(lo, scipy.stats.chi2.ppf(0.025, runs * dof) / runs, rtol=1e-10)
        np.testing.assert_allclose(hi, scipy.stats.chi2.ppf(0.975, runs * dof) / runs, rtol=1e-10)
    np.testing.assert_allclose(js.metrics.nees_band(50, 3), [2.360, 3.716], atol=5e-4)
    np.testing.assert_allclose(js.metrics.nees_band(1000, 3), [2.850, 3.154], atol=5e-4)


@pytest.mark.parametrize(
    "m, dof, gate", [(1, 2, 4.0), (3, 2, 4.0), (8, 2, 4.0), (17, 2, 9.0), (4, 3, 5.0)]
)
def test_gated_chi2_sum_band_covers_95_percent_of_gated_sums(m, dof, gate):
    """The band of a sum of m chi2_dof values each below the gate, against 200 000 sampled
    sums (rejection sampling): its quantiles and its coverage; a gate that never binds gives
    the plain chi2 band."""
    rng = np.random.default_rng(m * 10 + dof)
    x = rng.chisquare(dof, size=(4_000_000, 1))
    x = x[x[:, 0] < gate][: 200_000 * m].reshape(200_000, m)
    s = x.sum(axis=1)
    lo, hi = js.metrics.gated_chi2_sum_band(m, dof, gate)
    np.testing.assert_allclose([lo, hi], np.quantile(s, [0.025, 0.975]), rtol=0.02)
    assert abs(np.mean((s >= lo) & (s <= hi)) - 0.95) < 0.003
    plain = scipy.stats.chi2.ppf([0.025, 0.975], m * dof)
    assert not np.allclose([lo, hi], plain, rtol=0.02)  # the gate matters here
    np.testing.assert_allclose(js.metrics.gated_chi2_sum_band(m, dof, 1e3), plain, rtol=1e-10)
    np.testing.assert_allclose(js.metrics.gated_chi2_sum_band(m, dof, np.inf), plain, rtol=1e-10)


def test_ate_is_invariant_to_a_rigid_motion():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(50, 2)) * 10
    est = ref + rng.normal(size=(50, 2)) * 0.1
    th, t = 0.7, np.array([3.0, -2.0])
    Rm = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = est @ Rm.T + t
    a0 = js.metrics.ate(jnp.asarray(ref), jnp.asarray(est))
    a1 = js.metrics.ate(reference=jnp.asarray(ref), estimate=jnp.asarray(moved))
    np.testing.assert_allclose(a0, a1, rtol=1e-10)
    # poses (K, 3) give the positions' ATE: the heading is not used
    pose = lambda xy, h: jnp.asarray(np.column_stack([xy, np.full(len(xy), h)]))  # noqa: E731
    np.testing.assert_allclose(js.metrics.ate(pose(ref, 0.3), pose(moved, -2.0)), a0, rtol=1e-10)
    with pytest.raises(ValueError, match=r"ate: reference and estimate differ in shape"):
        js.metrics.ate(jnp.asarray(ref), jnp.asarray(est[:-1]))
    with pytest.raises(ValueError, match=r"ate: want \(K, 2\) or \(K, 3\)"):
        js.metrics.ate(jnp.zeros((5, 4)), jnp.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"pose_error: want \(\.\.\., 3\)"):
        js.metrics.pose_error(jnp.zeros((5, 2)), jnp.zeros((5, 2)))
    assert float(a0) < np.sqrt(np.mean(np.sum((est - ref) ** 2, 1))) + 1e-12


def test_nees_of_a_known_gaussian_is_chi2():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3))
    P = A @ A.T + np.eye(3)
    e = rng.multivariate_normal(np.zeros(3), P, size=20000)
    v = np.asarray(js.metrics.nees(jnp.asarray(e), jnp.broadcast_to(jnp.asarray(P), (20000, 3, 3))))
    assert abs(v.mean() - 3) < 6 * np.sqrt(6 / 20000)


# -- bad input -------------------------------------------------------------------------------


def test_measurement_shape_errors_name_the_problem(loop):
    ekf = js.EKFSLAM.from_scenario(loop)
    m = jax.tree.map(lambda a: a[:10], js.simulate(jr.key(0), loop).measurements)
    with pytest.raises(ValueError, match="valid"):
        js.run_filter(
            ekf,
            loop.noise(),
            js.Measurements(m.controls, m.dt, m.z, m.valid[:, :1], m.ids, m.heading),
        )
    with pytest.raises(ValueError, match="controls have 3 components"):
        js.run_filter(
            ekf,
            loop.noise(),
            js.Measurements(jnp.zeros((10, 8, 3)), m.dt, m.z, m.valid, m.ids, m.heading),
        )
    with pytest.raises(ValueError, match="`z`"):
        js.run_filter(
            ekf, loop.noise(), js.Measurements(m.controls, m.dt, m.z[:5], m.valid, m.ids, m.heading)
        )


@pytest.mark.parametrize("what", ["nan_control", "inf_obs", "negative_range"])
def test_nonfinite_or_invalid_data_flags_the_run(loop, what):
    ekf = js.EKFSLAM.from_scenario(loop)
    m = jax.tree.map(lambda a: a[:30], js.simulate(jr.key(0), loop).measurements)
    if what == "nan_control":
        m = js.Measurements(
            m.controls.at[5, 2, 0].set(jnp.nan), m.dt, m.z, m.valid, m.ids, m.heading
        )
    else:
        k, j = map(int, np.argwhere(np.asarray(m.valid))[3])
        val = jnp.inf if what == "inf_obs" else -1.0
        m = js.Measurements(m.controls, m.dt, m.z.at[k, j, 0].set(val), m.valid, m.ids, m.heading)
    tr = js.run_filter(ekf, loop.noise(), m, throw=False)
    assert tr.result == js.RESULTS.invalid_data
    with pytest.raises(Exception, match="NaN/inf controls or observations, a negative range"):
        js.run_filter(ekf, loop.noise(), m).pose.block_until_ready()


def test_scenario_parameter_errors():
    wp, lm = js.scenarios.loop_geometry()
    with pytest.raises(ValueError, match="unknown parameter"):
        js.Scenario.create(lm, wp, sped=3.0)
    with pytest.raises(ValueError, match="`dt` must be > 0"):
        js.Scenario.create(lm, wp, dt=-0.1)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        js.Scenario.create(lm[:, :1], wp)
    with pytest.raises(ValueError, match="NaN"):
        js.Scenario.create(np.where(lm > 50, np.nan, lm), wp)
    with pytest.raises(ValueError, match="capacity"):
        js.EKFSLAM(js.Bicycle(), js.RangeBearing(), 0)


def test_csv_and_json_errors_report_file_and_line(tmp_path):
    p = tmp_path / "lm.csv"
    p.write_text("x,y\n1.0,2.0\n3.0,abc\n")
    with pytest.raises(ValueError, match=r"lm.csv:3: column `y` is not a number"):
        js.data.read_xy_csv(p)
    p.write_text("x,y\n1.0,2.0\n\n4.0\n")
    with pytest.raises(ValueError, match=r"lm.csv:4: expected 2 fields"):
        js.data.read_xy_csv(p)
    p.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"lm.csv:1: header"):
        js.data.read_xy_csv(p)
    p.write_text("x,y\n1,nan\n")
    with pytest.raises(ValueError, match=r"lm.csv:2: column `y` is not finite"):
        js.data.read_xy_csv(p)
    j = tmp_path / "c.json"
    j.write_text('{\n  "loops": 2,\n  "speed" 3\n}\n')
    with pytest.raises(ValueError, match=r"c.json:3:"):
        js.scenarios.loop().with_json(j)
    j.write_text(json.dumps({"speed": 2.5, "loops": 1}))
    assert js.scenarios.loop().with_json(j).params["speed"] == 2.5


def test_webmap_loader_reads_the_reference_map(webmap_dir):
    s = js.data.load_webmap(webmap_dir, loops=2)
    assert s.num_landmarks == 35 and s.waypoints.shape == (17, 2)
    # ~635 m per loop at 3 m/s: about 212 s per loop
    assert 2 * 200 < s.num_epochs * 0.2 < 2 * 225


def test_float32_stays_float32_without_x64():
    code = """
import jax, jax.random as jr, jax.numpy as jnp, numpy as np, jaxslam as js
scn = js.scenarios.loop()
d = js.simulate(jr.key(0), scn)
m = jax.tree.map(lambda a: a[:200], d.measurements)
tr = js.run_filter(js.EKFSLAM.from_scenario(scn, association="known"), scn.noise(), m)
assert tr.pose.dtype == jnp.float32 and tr.final_state.cov.dtype == jnp.float32, tr.pose.dtype
e = js.metrics.pose_error(d.truth.pose[:200], tr.pose)
nees = np.asarray(js.metrics.nees(e, tr.pose_cov))
assert np.all(np.isfinite(nees)) and nees.mean() < 20, nees.mean()
print("ok", tr.pose.dtype)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ok float32" in out.stdout


@pytest.mark.parametrize("d", [2, 3, 4])
def test_nees_closed_forms_equal_a_linear_solve(d):
    rng = np.random.default_rng(d)
    A = rng.normal(size=(50, d, d))
    P = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(d)
    e = rng.normal(size=(50, d))
    expect = np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])
    np.testing.assert_allclose(js.metrics.nees(jnp.asarray(e), jnp.asarray(P)), expect, rtol=1e-10)
    bad = P.copy()
    bad[0] = -np.eye(d)  # not positive definite: NaN, never a silent number
    assert np.isnan(np.asarray(js.metrics.nees(jnp.asarray(e), jnp.asarray(bad)))[0])
