"""The hand-written kernels against the plain formulas they replace: unrolled small Cholesky
factors and triangular solves against LAPACK, and the EKF's covariance downdate (custom JVP)
and augmentation scatters (unique indices) against JAX's autodiff of the plain code."""

from functools import partial

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest

from jaxslam._misc import SMALL_MATRIX, _cholesky, cholesky, solve_lower, symmetrize
from jaxslam.filters._symcov import GEMM_ROWS, PLAIN, REVERSE, plain_downdate


def _slow(m):
    """A size whose blocked kernels take seconds to compile: the slow tier."""
    return pytest.param(m, marks=pytest.mark.slow)


def _spd(rng, m, batch=()):
    A = rng.normal(size=batch + (m, m))
    return A @ np.swapaxes(A, -1, -2) + m * np.eye(m)


@pytest.mark.parametrize(
    "m",
    [1, 2, 3, 4, 6, SMALL_MATRIX, SMALL_MATRIX + 2, 21, 3 * SMALL_MATRIX, 48, _slow(102)],
)
def test_cholesky_and_solve_match_lapack(m):
    rng = np.random.default_rng(m)
    A = jnp.asarray(_spd(rng, m, (3,)))
    L = cholesky(A)
    np.testing.assert_allclose(L, np.linalg.cholesky(np.asarray(A)), rtol=1e-12, atol=1e-12)
    B = jnp.asarray(rng.normal(size=(m, 5)))
    b = jnp.asarray(rng.normal(size=m))
    for rhs in (B, b):
        for transpose in (False, True):
            got = solve_lower(L[0], rhs, transpose=transpose)
            ref = jsl.solve_triangular(L[0], rhs, lower=True, trans="T" if transpose else 0)
            np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)
    # under vmap, as the filters use them
    rhs = jnp.stack([b, 2 * b, -b])
    got = jax.vmap(solve_lower)(L, rhs)
    ref = jax.vmap(lambda L, v: jsl.solve_triangular(L, v, lower=True))(L, rhs)
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("m", [4, SMALL_MATRIX + 3, _slow(6 * SMALL_MATRIX + 3)])
def test_cholesky_gradient_matches_lapack(m):
    rng = np.random.default_rng(0)
    A = jnp.asarray(_spd(rng, m))
    B = jnp.asarray(rng.normal(size=(m, 3)))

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


@pytest.mark.parametrize("m", [4, SMALL_MATRIX + 3])
@pytest.mark.parametrize("transpose", [False, True])
def test_solve_derivatives_match_lapack(m, transpose):
    """`solve_lower` is a `custom_linear_solve`: its derivatives in both modes are LAPACK's,
    and like the substitution it reads (and differentiates) only the lower triangle of L."""
    rng = np.random.default_rng(m)
    L = _spd(rng, m)
    L = jnp.asarray(np.linalg.cholesky(L) + np.triu(rng.normal(size=(m, m)), 1))  # junk above
    B = jnp.asarray(rng.normal(size=(m, 3)))
    trans = "T" if transpose else 0

    def loss(solve, L, B):
        return jnp.sum(jnp.sin(solve(L, B)))

    ours = lambda L, B: solve_lower(L, B, transpose=transpose)  # noqa: E731
    lapack = lambda L, B: jsl.solve_triangular(L, B, lower=True, trans=trans)  # noqa: E731
    got = jax.grad(partial(loss, ours), argnums=(0, 1))(L, B)
    ref = jax.grad(partial(loss, lapack), argnums=(0, 1))(L, B)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r, rtol=1e-10, atol=1e-12)
    assert float(jnp.max(jnp.abs(jnp.triu(got[0], 1)))) == 0.0
    dL, dB = jnp.asarray(rng.normal(size=(m, m))), jnp.asarray(rng.normal(size=(m, 3)))
    got = jax.jvp(partial(loss, ours), (L, B), (dL, dB))[1]
    ref = jax.jvp(partial(loss, lapack), (L, B), (dL, dB))[1]
    np.testing.assert_allclose(got, ref, rtol=1e-10)


@pytest.mark.parametrize("m", [4, SMALL_MATRIX + 3, _slow(6 * SMALL_MATRIX + 3)])
def test_cholesky_derivatives_read_the_lower_triangle(m):
    """`cholesky`'s closed-form derivative: forward mode equals LAPACK's in a symmetric
    direction, and what it reads is the lower triangle: a tangent above the diagonal is
    ignored, and the gradient there is zero (below, it is autodiff's of the plain loop)."""
    rng = np.random.default_rng(m + 1)
    A = jnp.asarray(_spd(rng, m))
    D = rng.normal(size=(m, m))
    D = jnp.asarray(D + D.T)
    got = jax.jvp(cholesky, (A,), (D,))[1]
    ref = jax.jvp(jnp.linalg.cholesky, (A,), (D,))[1]
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jax.jvp(cholesky, (A,), (jnp.tril(D),))[1], got, rtol=1e-12)
    loss = lambda chol: lambda A: jnp.sum(jnp.sin(chol(A)))  # noqa: E731
    g = jax.grad(loss(cholesky))(A)
    assert float(jnp.max(jnp.abs(jnp.triu(g, 1)))) == 0.0
    plain = jax.grad(loss(_cholesky))(A)  # autodiff of the plain unrolled factor or loop
    np.testing.assert_allclose(g, plain, rtol=1e-10, atol=1e-12)


def test_no_lapack_calls_in_a_vmapped_gradient():
    """jaxlib 0.10's batched LAPACK kernels can deadlock XLA's thread pool when two run side by
    side (`jaxslam._misc`): the helpers must not call them, at any size, under vmap and grad."""
    rng = np.random.default_rng(1)
    m = SMALL_MATRIX + 3
    A = jnp.asarray(_spd(rng, m, (16,)))
    B = jnp.asarray(rng.normal(size=(16, m, 4)))

    def loss(A, B):
        L = cholesky(A)
        return jnp.sum(solve_lower(L, B) ** 2) + jnp.sum(solve_lower(L, B, transpose=True))

    g = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1))))
    assert "lapack" not in g.lower(A, B).as_text()
    assert "lapack" in jax.jit(jax.vmap(jnp.linalg.cholesky)).lower(A).as_text()  # the check bites
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in g(A, B))


def test_not_positive_definite_is_nan_like_lapack():
    A = jnp.asarray([[1.0, 2.0], [2.0, 1.0]])
    assert bool(jnp.any(jnp.isnan(cholesky(A))))
    assert bool(jnp.any(jnp.isnan(jnp.linalg.cholesky(A))))


@pytest.mark.parametrize("rows", [4, GEMM_ROWS + 12])  # fused passes; a matrix product
def test_downdate_vjp_matches_autodiff(rows):
    rng = np.random.default_rng(1)
    P = jnp.asarray(_spd(rng, 9))
    W = jnp.asarray(rng.normal(size=(rows, 9)))  # the gain's rows
    G = jnp.asarray(rng.normal(size=(9, 9)))  # a non-symmetric cotangent

    def plain(P, W):
        return P - W.T @ W

    out, vjp = jax.vjp(plain_downdate, P, W)
    ref_out, ref_vjp = jax.vjp(plain, P, W)
    np.testing.assert_allclose(out, ref_out, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(out, out.T)  # exactly symmetric
    for a, b in zip(vjp(G), ref_vjp(G)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    dP, dW = jnp.asarray(_spd(rng, 9)), jnp.asarray(rng.normal(size=(rows, 9)))  # forward too
    _, t = jax.jvp(plain_downdate, (P, W), (dP, dW))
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

    out, vjp = jax.vjp(lambda P, r: PLAIN.set_rows(P, idx, r), P, rows)
    ref_out, ref_vjp = jax.vjp(plain, P, rows)
    np.testing.assert_array_equal(out, ref_out)
    for a, b in zip(vjp(G), ref_vjp(G)):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)


def _epoch_like(ops, P, x):
    """A composite of every `CovarianceOps` kernel, as an EKF epoch uses them (reads, a
    prediction-like and an augmentation-like write, a low-rank downdate, block reads, a
    read-out and an outside use), to a scalar: P symmetric (n = 9), x a parameter vector."""
    n = P.shape[0]
    P, top = ops.take_rows(P, 3)
    A = jnp.eye(3) + 0.1 * x[:9].reshape(3, 3)
    Pvv = A @ top[:, :3] @ A.T + jnp.diag(x[9:12] ** 2)
    P = ops.set_rows(P, 3, jnp.concatenate([symmetrize(Pvv), A @ top[:, 3:]], axis=1))
    r = jnp.asarray([5, 6, 5, 3])  # a repeat, as masked observation slots do
    P, rows = ops.take_rows(P, r)
    P, top = ops.take_rows(P, 3)
    Wt = (x[12:16, None] * rows + x[16:20, None] * top[jnp.asarray([0, 1, 2, 0])]) / 10
    P = ops.downdate(P, Wt)
    P, blocks = ops.take_blocks(P, 3 + 2 * jnp.arange(3)[:, None] + jnp.arange(2))
    P, top = ops.take_rows(P, 3)
    idx = jnp.asarray([7, 8, n, n + 1])  # two dropped
    new = jnp.einsum("ab,bn->an", x[20:28].reshape(4, 2)[:, :1] * jnp.ones((4, 3)), top) / 5
    D = jnp.outer(x[28:32], x[28:32]) + jnp.eye(4)
    new = new.at[:, idx].set(D, mode="drop")  # the block P[idx, idx]: symmetric
    P = ops.set_rows(P, idx, new)
    pose = ops.read_leading(3, P)
    out = ops.exposed(P)
    return (
        jnp.sum(jnp.sin(out) * jnp.arange(n * n).reshape(n, n))  # a non-symmetric use
        + jnp.sum(jnp.cos(blocks) * jnp.arange(12).reshape(3, 2, 2))
        + jnp.sum(pose * jnp.arange(9).reshape(3, 3))
        + jnp.sum(Wt**2)
    )


def test_reverse_covariance_kernels_match_autodiff_of_the_plain_ones():
    """`_symcov.REVERSE` (hand-written reverse rules, symmetric cotangents) against JAX's
    autodiff of `_symcov.PLAIN` through every kernel: the same value, the same gradient w.r.t.
    the parameters, and for P the same symmetric part (all that matters for a symmetric P)."""
    rng = np.random.default_rng(3)
    P = jnp.asarray(_spd(rng, 9))
    x = jnp.asarray(rng.normal(size=32))

    def grad(ops):
        return jax.jit(jax.value_and_grad(lambda P, x: _epoch_like(ops, P, x), (0, 1)))

    v0, (gP0, gx0) = grad(PLAIN)(P, x)
    v1, (gP1, gx1) = grad(REVERSE)(P, x)
    assert np.isfinite(float(v0))
    np.testing.assert_allclose(v1, v0, rtol=1e-13)
    np.testing.assert_allclose(gx1, gx0, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(symmetrize(gP1), symmetrize(gP0), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(gP1, gP1.T, rtol=0, atol=1e-12)  # kept symmetric
    assert float(jnp.max(jnp.abs(gP0 - gP0.T))) > 1e-3  # autodiff's is not: the check bites
    # Under vmap too (the batched scatters and products).
    Pb, xb = jnp.stack([P, 2 * P]), jnp.stack([x, -x])
    gb = jax.jit(jax.vmap(jax.grad(lambda P, x: _epoch_like(REVERSE, P, x), 1)))(Pb, xb)
    gb0 = jax.jit(jax.vmap(jax.grad(lambda P, x: _epoch_like(PLAIN, P, x), 1)))(Pb, xb)
    np.testing.assert_allclose(gb, gb0, rtol=1e-11, atol=1e-11)
