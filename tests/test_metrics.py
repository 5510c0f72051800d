"""The metrics (`jaxslam.metrics`): the NEES chi2 bands against scipy and the reference table,
the gated band against sampled gated sums, ATE's invariance to a rigid motion and its shape
checks, NEES of a known Gaussian and its closed forms against a linear solve."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import jaxslam as js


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
