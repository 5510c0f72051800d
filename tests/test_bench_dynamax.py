"""The dynamax comparison of `jaxslam.bench` computes what it claims: posed as
`bench.KnownMapEKF`, dynamax's generic ``extended_kalman_filter`` and jaxslam's `EKFSLAM`
give the same filtered means and covariances (so `bench.dynamax_rates` times the same
computation twice)."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import bench

with warnings.catch_warnings():  # tfp-nightly, which dynamax imports, warns on import
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    pytest.importorskip(
        "dynamax.nonlinear_gaussian_ssm",
        reason="the dynamax cross-check needs the benchmark extra: pip install 'jaxslam[bench]'",
    )

EPOCHS = 40
TOL = 1e-8

jaxslam_states = jax.jit(lambda p, m: p.jaxslam_filter(m, states=True))
dynamax_states = jax.jit(lambda p, m: p.dynamax_filter(*p.dynamax_data(m), states=True))


@jax.jit
def dynamax_innovation(problem, meas, x):
    """dynamax's innovation ``y - h(x, u)`` of `meas`'s first epoch at state `x`, in the
    measurements' units."""
    y, u = problem.dynamax_data(meas)
    return (y[1] - problem.dynamax_params().emission_function(x, u[1])) / problem.scale


def differences(a, b):
    """Largest absolute differences of two ``(means, covs)``, headings compared mod 2 pi."""
    dm = np.array(a[0] - b[0])
    dm[:, 2] = np.asarray(js.wrap_angle(dm[:, 2]))
    return np.abs(dm).max(), np.abs(np.asarray(a[1] - b[1])).max()


@pytest.fixture(scope="module")
def run():
    """The first epochs of one run of the loop, with an all-round sensor (up to 4 slots, some
    empty, landmarks seen behind the vehicle), and jaxslam's filtered states."""
    scn = js.scenarios.loop(half_fov_deg=180.0)
    meas = jax.tree.map(lambda a: a[:EPOCHS], jax.jit(js.simulate)(jr.key(7), scn).measurements)
    problem = bench.KnownMapEKF.from_scenario(scn, landmark_std=0.5)
    return scn, meas, problem, jaxslam_states(problem, meas)


def test_same_posterior(run):
    scn, meas, problem, ref = run
    valid = np.asarray(meas.valid)
    assert valid.all(axis=1).any() and (~valid).any()  # full scans and empty slots both occur
    assert problem.dynamax_state_dim == problem.state_dim + 3 == 3 + 2 * scn.num_landmarks + 3
    means, covs = dynamax_states(problem, meas)
    assert means.shape == (EPOCHS, problem.state_dim) and covs.shape[0] == EPOCHS
    dm, dP = differences((means, covs), ref)
    assert dm < TOL and dP < TOL, (dm, dP)
    # The filters did learn: the first landmark's variance fell well below its prior.
    assert float(ref[1][-1, 3, 3]) < 0.5 * problem.landmark_std**2


@pytest.mark.parametrize("control, obs", [(1.01, 1.0), (1.0, 1.01)])
def test_power(run, control, obs):
    """The check can fail: dynamax with control or observation noise 1% off (in std) is far
    outside the tolerance (the same compiled filter, only the noise differs)."""
    _, meas, problem, ref = run
    noise = problem.noise.scale(control=control**2, obs=obs**2)
    off = eqx.tree_at(lambda p: p.noise, problem, noise)
    dm, dP = differences(dynamax_states(off, meas), ref)
    assert max(dm, dP) > 1e3 * TOL, (dm, dP)


def test_empty_slots_change_nothing(run):
    """With every slot emptied, dynamax only predicts: the landmarks keep their prior exactly,
    uncorrelated with the pose, and the pose follows the controls."""
    scn, meas, problem, _ = run
    K, M = meas.valid.shape
    empty = js.Measurements(
        meas.controls, meas.dt, np.zeros((K, M, 2)), np.zeros((K, M), bool),
        np.full((K, M), -1, np.int32), meas.heading,
    )  # fmt: skip
    means, covs = dynamax_states(problem, empty)
    n, var = problem.state_dim, problem.landmark_std**2
    for k in range(EPOCHS):
        np.testing.assert_array_equal(means[k, 3:], np.ravel(scn.landmarks))
        np.testing.assert_array_equal(covs[k, 3:, 3:], var * np.eye(n - 3))
    np.testing.assert_array_equal(covs[:, :3, 3:], 0.0)
    dm, dP = differences((means, covs), jaxslam_states(problem, empty))
    assert dm < TOL and dP < TOL, (dm, dP)


def test_bearing_innovation_is_wrapped(run):
    """A landmark straight behind: predicted bearing just below pi, observed just above -pi.
    dynamax's innovation ``y - h`` is jaxslam's wrapped residual (0.01 rad, not -2 pi)."""
    scn, meas, problem, _ = run
    lm, z = np.array([-10.0, 0.05]), np.array([10.1, -np.pi + 0.005])
    x = np.zeros(problem.dynamax_state_dim)  # the pose at the origin, heading 0
    x[3 : problem.state_dim] = np.ravel(scn.landmarks)
    x[3:5] = lm  # landmark 0 behind the vehicle
    M = meas.z.shape[1]
    zs, valid, ids = np.zeros((1, M, 2)), np.zeros((1, M), bool), np.full((1, M), -1, np.int32)
    zs[0, 0], valid[0, 0], ids[0, 0] = z, True, 0
    m = js.Measurements(meas.controls[:1], meas.dt[:1], zs, valid, ids, meas.heading[:1])
    innovation = np.asarray(dynamax_innovation(problem, m, x))
    sensor = problem.filt.sensor
    expected = np.asarray(sensor.residual(z, sensor(jnp.zeros(3), jnp.asarray(lm))))
    assert abs(expected[1] - 0.01) < 1e-3
    np.testing.assert_allclose(innovation[:2], expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(innovation[2:], 0.0)  # the empty slots
