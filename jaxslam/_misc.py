"""Small numerical helpers shared by every module."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike


def wrap_angle(a: ArrayLike) -> Array:
    """Wrap an angle to [-pi, pi)."""
    a = jnp.asarray(a)
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def wrap_if_needed(a: Array) -> Array:
    """`wrap_angle`, but the identity (bit for bit) on angles already in [-pi, pi), so a
    zero-length step leaves a heading exactly unchanged."""
    inside = (a >= -jnp.pi) & (a < jnp.pi)
    return jnp.where(inside, a, wrap_angle(a))


def symmetrize(P: Array) -> Array:
    """Return (P + P^T) / 2 over the last two axes."""
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def safe_norm(v: Array, axis: int = -1) -> tuple[Array, Array]:
    """Euclidean norm with a finite gradient at zero ("double where").

    Returns ``(norm, is_zero)``. Where ``v`` is zero the norm is 0 and its gradient is 0,
    rather than NaN, so that masked-out branches evaluated at degenerate points (for example
    an unused landmark slot at the vehicle's position) cannot poison reverse-mode gradients.
    """
    sq = jnp.sum(v * v, axis=axis)
    tiny = jnp.finfo(sq.dtype).tiny
    is_zero = sq <= tiny
    safe_sq = jnp.where(is_zero, 1.0, sq)
    return jnp.where(is_zero, 0.0, jnp.sqrt(safe_sq)), is_zero


def safe_atan2(y: Array, x: Array) -> Array:
    """atan2 with a finite (zero) gradient at the origin."""
    is_zero = (x == 0) & (y == 0)
    xs = jnp.where(is_zero, 1.0, x)
    return jnp.where(is_zero, 0.0, jnp.arctan2(y, xs))


def default_float():
    """The floating dtype JAX uses by default (float64 when x64 is enabled)."""
    return jnp.zeros(()).dtype


# Cholesky factors and triangular solves of the small matrices filters meet every epoch (the
# 2k x 2k innovation covariance of k observations). Up to `SMALL_MATRIX` rows they are
# unrolled into elementwise arithmetic, which XLA fuses with its neighbours; larger ones are a
# loop over the columns (rows) in plain jnp. Neither calls LAPACK: jaxlib 0.10's batched
# LAPACK kernels (potrf, trsm) split a vmapped batch over XLA's intra-op thread pool and wait
# for it from inside that pool, so two such calls that XLA runs side by side (as it does in a
# vmapped gradient) can occupy every worker of a 2-core machine and wait for ever (seen: the
# gradient of 10 runs with up to 11 observations in a scan hung with both workers in
# ``ParallelBatchMap``; `tests/test_kernels.py` and `tests/test_xla.py` check that no LAPACK
# call is left).
SMALL_MATRIX = 8


def cholesky(A: Array) -> Array:
    """Lower Cholesky factor of the symmetric positive-definite ``A`` ``(..., m, m)`` (NaN
    where it is not positive definite, as `jnp.linalg.cholesky`); only the lower triangle of
    ``A`` is read.

    Its derivative is given in closed form, ``dL = L Phi(L^-1 dA L^-T)`` (``Phi``: the lower
    triangle, half the diagonal), with `solve_lower`'s solves, which transpose into solves:
    autodiff of the unrolled factor transposes it operation by operation, and reverse mode
    of the loop stores every iteration's ``L``."""
    return _cholesky_jvp(A)


@jax.custom_jvp
def _cholesky_jvp(A):
    return _cholesky(A)


@_cholesky_jvp.defjvp
def _cholesky_tangent(primals, tangents):
    (A,), (dA,) = primals, tangents
    L = _cholesky(A)
    dA = jnp.tril(dA) + jnp.swapaxes(jnp.tril(dA, -1), -1, -2)  # as read: the lower triangle
    solve = jnp.vectorize(solve_lower, signature="(m,m),(m,r)->(m,r)")
    X = solve(L, jnp.swapaxes(solve(L, dA), -1, -2))  # L^-1 dA L^-T
    phi = jnp.tril(X, -1) + 0.5 * jnp.tril(jnp.triu(X))
    return L, L @ phi


def _cholesky(A: Array) -> Array:
    m = A.shape[-1]
    if m > SMALL_MATRIX:
        return _cholesky_loop(A)
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        s = A[..., j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(s)
        for i in range(j + 1, m):
            t = A[..., i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t / L[j][j]
    zero = jnp.zeros_like(A[..., 0, 0])
    return jnp.stack(
        [jnp.stack([L[i][j] if j <= i else zero for j in range(m)], axis=-1) for i in range(m)],
        axis=-2,
    )


def _cholesky_loop(A: Array) -> Array:
    """`cholesky` one column per iteration: column ``j`` is ``A[:, j] - L L[j]^T`` (the columns
    not yet computed are zero) divided by its diagonal entry's square root."""
    m = A.shape[-1]
    i = jnp.arange(m)

    def column(j, L):
        s = jnp.take(A, j, axis=-1) - jnp.einsum("...ik,...k->...i", L, jnp.take(L, j, axis=-2))
        d = jnp.sqrt(jnp.take(s, j, axis=-1))[..., None]
        col = jnp.where(i > j, s / d, jnp.where(i == j, d, 0.0))
        return jnp.where(i == j, col[..., :, None], L)

    return jax.lax.fori_loop(0, m, column, jnp.zeros_like(A))


def solve_lower(L: Array, B: Array, *, transpose: bool = False, substitute=None) -> Array:
    """``L^-1 B`` (``L^-T B`` with `transpose`) for a lower-triangular ``L`` ``(m, m)`` and
    ``B`` ``(m,)`` or ``(m, r)``: forward (back) substitution, unrolled up to `SMALL_MATRIX`
    rows, a loop over the rows for larger ``m`` (`substitute_lower`; `substitute`, a function
    ``(L, B, transpose)`` of the same values, replaces it where ``L`` has structure to use).

    A `jax.lax.custom_linear_solve`, so that derivatives are solves too: the tangent is
    ``L^-1 (dB - dL X)``, and in reverse mode the cotangent of ``B`` is one substitution the
    other way, ``L^-T X_bar``, and that of ``L`` a product, ``-B_bar X^T``, where autodiff of
    the unrolled substitution would transpose it operation by operation (under `vmap`, a few
    kernels per row of ``B``)."""
    substitute = substitute_lower if substitute is None else substitute
    system = jnp.tril(L)  # only the lower triangle is read, and differentiated
    system = system.T if transpose else system
    return jax.lax.custom_linear_solve(
        lambda X: system @ X,
        B,
        lambda _, b: substitute(L, b, transpose),
        lambda _, b: substitute(L, b, not transpose),
    )


def substitute_lower(L: Array, B: Array, transpose: bool = False) -> Array:
    """`solve_lower`'s substitution itself (its derivatives by plain autodiff)."""
    m = L.shape[-1]
    Lt = L.T if transpose else L  # the system's matrix, upper triangular if transposed
    order = range(m - 1, -1, -1) if transpose else range(m)
    if m > SMALL_MATRIX:

        def row(step, X):
            i = m - 1 - step if transpose else step
            t = B[i] - jnp.tensordot(Lt[i], X, axes=1)  # the rows not yet solved are zero
            return X.at[i].set(t / Lt[i, i])

        return jax.lax.fori_loop(0, m, row, jnp.zeros_like(B))
    rows = [None] * m
    for i in order:
        t = B[i]
        for k in range(i + 1, m) if transpose else range(i):
            t = t - Lt[i, k] * rows[k]
        rows[i] = t / Lt[i, i]
    return jnp.stack(rows)
