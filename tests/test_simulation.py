"""The simulator and the embedded scenario, the scenario and reference-map loaders, and the
driver's contract on simulated data (determinism, no recompilation, errors that name the
problem, float32)."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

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
