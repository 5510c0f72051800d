"""The hand-written kernels against the plain formulas they replace: unrolled small Cholesky
factors and triangular solves against LAPACK, and the EKF's covariance downdate (custom JVP)
and augmentation scatters (unique indices) against JAX's autodiff of the plain code."""

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest

from jaxslam._misc import SMALL_MATRIX, cholesky, solve_lower
from jaxslam.filters._ekf import _outer_downdate, _set_rows_and_columns


def _spd(rng, m, batch=()):
    A = rng.normal(size=batch + (m, m))
    return A @ np.swapaxes(A, -1, -2) + m * np.eye(m)


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6, SMALL_MATRIX, SMALL_MATRIX + 2])
def test_cholesky_and_solve_match_lapack(m):
    rng = np.random.default_rng(m)
    A = jnp.asarray(_spd(rng, m, (3,)))
    L = cholesky(A)
    np.testing.assert_allclose(L, np.linalg.cholesky(np.asarray(A)), rtol=1e-12, atol=1e-12)
    B = jnp.asarray(rng.normal(size=(m, 5)))
    b = jnp.asarray(rng.normal(size=m))
    for rhs in (B, b):
        got = solve_lower(L[0], rhs)
        ref = jsl.solve_triangular(L[0], rhs, lower=True)
        np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)


def test_cholesky_gradient_matches_lapack():
    rng = np.random.default_rng(0)
    A = jnp.asarray(_spd(rng, 4))
    B = jnp.asarray(rng.normal(size=(4, 3)))

    def loss(chol, solve, A, B):
        L = chol(A)
        return jnp.sum(jnp.sin(solve(L, B))) + jnp.sum(jnp.log(jnp.diagonal(L)))

    ref = jax.grad(
        lambda A, B: loss(
            jnp.linalg.cholesky, lambda L, B: jsl.solve_triangular(L, B, lower=True), A, B
        ),
        argnums=(0, 1),
    )(A, B)
    got = jax.grad(lambda A, B: loss(cholesky, solve_lower, A, B), argnums=(0, 1))(A, B)
    # jnp.linalg.cholesky's gradient is symmetrised: compare the symmetric parts for A.
    sym = lambda G: (G + G.T) / 2  # noqa: E731
    np.testing.assert_allclose(sym(got[0]), sym(ref[0]), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-10, atol=1e-12)


def test_not_positive_definite_is_nan_like_lapack():
    A = jnp.asarray([[1.0, 2.0], [2.0, 1.0]])
    assert bool(jnp.any(jnp.isnan(cholesky(A))))
    assert bool(jnp.any(jnp.isnan(jnp.linalg.cholesky(A))))


def test_downdate_vjp_matches_autodiff():
    rng = np.random.default_rng(1)
    P = jnp.asarray(_spd(rng, 9))
    W = jnp.asarray(rng.normal(size=(4, 9)))  # the gain's rows
    G = jnp.asarray(rng.normal(size=(9, 9)))  # a non-symmetric cotangent

    def plain(P, W):
        return P - W.T @ W

    out, vjp = jax.vjp(_outer_downdate, P, W)
    ref_out, ref_vjp = jax.vjp(plain, P, W)
    np.testing.assert_allclose(out, ref_out, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(out, out.T)  # exactly symmetric
    for a, b in zip(vjp(G), ref_vjp(G)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    dP, dW = jnp.asarray(_spd(rng, 9)), jnp.asarray(rng.normal(size=(4, 9)))  # forward mode too
    _, t = jax.jvp(_outer_downdate, (P, W), (dP, dW))
    _, t_ref = jax.jvp(plain, (P, W), (dP, dW))
    np.testing.assert_allclose(t, t_ref, rtol=1e-12, atol=1e-12)


def test_set_rows_and_columns_vjp_matches_autodiff():
    rng = np.random.default_rng(2)
    n = 9
    P = jnp.asarray(_spd(rng, n))
    idx = jnp.asarray([5, 6, n, n + 1, 1, 2])  # two indices beyond the matrix: dropped
    rows = jnp.asarray(rng.normal(size=(6, n)))
    G = jnp.asarray(rng.normal(size=(n, n)))

    def plain(P, rows):
        return P.at[idx, :].set(rows, mode="drop").at[:, idx].set(rows.T, mode="drop")

    out, vjp = jax.vjp(lambda P, r: _set_rows_and_columns(P, idx, r), P, rows)
    ref_out, ref_vjp = jax.vjp(plain, P, rows)
    np.testing.assert_array_equal(out, ref_out)
    for a, b in zip(vjp(G), ref_vjp(G)):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
