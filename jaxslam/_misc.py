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
# loop over the columns (the Cholesky factor) or go by blocks of that size in matrix products
# (the factor of a still larger matrix, a block of columns per iteration; a triangular solve,
# one product with the inverse formed by halves). None calls LAPACK: jaxlib 0.10's batched
# LAPACK kernels (potrf, trsm) split a vmapped batch over XLA's intra-op thread pool and wait
# for it from inside that pool, so two such calls that XLA runs side by side (as it does in a
# vmapped gradient) can occupy every worker of a 2-core machine and wait for ever (seen: the
# gradient of 10 runs with up to 11 observations in a scan hung with both workers in
# ``ParallelBatchMap``; `tests/test_kernels.py` and `tests/test_xla.py` check that no LAPACK
# call is left).
SMALL_MATRIX = 8
# Above this many rows the Cholesky factor goes by blocks of `SMALL_MATRIX` columns; up to it
# one column per iteration is faster (on one core: 54 against 78 us at 34 rows, 200 against
# 116 us at 64).
_BLOCKED_CHOLESKY = 5 * SMALL_MATRIX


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
    if m > _BLOCKED_CHOLESKY:
        return _cholesky_loop(A)
    if m > SMALL_MATRIX:
        return _cholesky_columns(A)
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


def _cholesky_columns(A: Array) -> Array:
    """`cholesky` one column per iteration: column ``j`` is ``A[:, j] - L L[j]^T`` (the columns
    not yet computed are zero) divided by its diagonal entry's square root. Below
    `_BLOCKED_CHOLESKY` rows it is faster than the blocked factor (fewer, smaller kernels)."""
    m = A.shape[-1]
    i = jnp.arange(m)

    def column(j, L):
        s = jnp.take(A, j, axis=-1) - jnp.einsum("...ik,...k->...i", L, jnp.take(L, j, axis=-2))
        d = jnp.sqrt(jnp.take(s, j, axis=-1))[..., None]
        col = jnp.where(i > j, s / d, jnp.where(i == j, d, 0.0))
        return jnp.where(i == j, col[..., :, None], L)

    return jax.lax.fori_loop(0, m, column, jnp.zeros_like(A))


def _cholesky_loop(A: Array) -> Array:
    """`cholesky` of a larger matrix, `SMALL_MATRIX` columns per iteration (a blocked
    left-looking factor): the block's columns are ``A[:, J] - L L[J]^T`` (one matrix product;
    the columns not yet computed are zero), its diagonal block is factored unrolled and the
    rows below times that factor's inverse transposed (unrolled, `_inverse_small`) give the
    rest of the block's columns. Only the lower triangle of ``A``
    is read. A size that is not a multiple of the block is padded with the identity (which
    factors to itself)."""
    m, b = A.shape[-1], SMALL_MATRIX
    mp = -(-m // b) * b
    if mp > m:
        A = _pad_identity(A, mp)
    i = jnp.arange(mp)[:, None]

    def block(j, L):
        c = j * b
        Lj = jax.lax.dynamic_slice_in_dim(L, c, b, axis=-2)  # (..., b, mp): rows J of L
        S = jax.lax.dynamic_slice_in_dim(A, c, b, axis=-1) - L @ jnp.swapaxes(Lj, -1, -2)
        D = _cholesky(jax.lax.dynamic_slice_in_dim(S, c, b, axis=-2))  # (..., b, b), unrolled
        below = S @ jnp.swapaxes(_inverse_small(D), -1, -2)  # S D^-T, kept for the rows below J
        diag = jax.lax.dynamic_update_slice_in_dim(jnp.zeros_like(S), D, c, axis=-2)
        cols = jnp.where(i >= c + b, below, diag)  # (only the lower triangle of A is read)
        return jax.lax.dynamic_update_slice_in_dim(L, cols, c, axis=-1)

    L = jax.lax.fori_loop(0, mp // b, block, jnp.zeros_like(A))
    return L[..., :m, :m]


def _pad_identity(A: Array, mp: int) -> Array:
    """``blockdiag(A, I)`` of size ``mp`` (batch dimensions kept)."""
    m = A.shape[-1]
    out = jnp.zeros(A.shape[:-2] + (mp, mp), A.dtype).at[..., :m, :m].set(A)
    k = jnp.arange(m, mp)
    return out.at[..., k, k].set(1.0)


def _inverse_small(D: Array) -> Array:
    """The inverse of small lower-triangular matrices ``D`` ``(..., b, b)``, row by row,
    unrolled (elementwise over the batch)."""
    b = D.shape[-1]
    eye = jnp.eye(b, dtype=D.dtype)
    rows = []
    for i in range(b):
        t = jnp.broadcast_to(eye[i], D.shape[:-1])
        for k in range(i):
            t = t - D[..., i, k, None] * rows[k]
        rows.append(t / D[..., i, i, None])
    return jnp.stack(rows, axis=-2)


def solve_lower(L: Array, B: Array, *, transpose: bool = False, substitute=None) -> Array:
    """``L^-1 B`` (``L^-T B`` with `transpose`) for a lower-triangular ``L`` ``(m, m)`` and
    ``B`` ``(m,)`` or ``(m, r)``: forward (back) substitution, unrolled up to `SMALL_MATRIX`
    rows, by blocks for larger ``m`` (`substitute_lower`; `substitute`, a function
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


def _substitute_blocked(L: Array, B: Array, transpose: bool) -> Array:
    """`substitute_lower` for a larger ``L``: ``L^-1 B`` (``L^-T B`` with
    `transpose`) as one matrix product with the inverse, formed by blocks (`_inverse_blocked`),
    so the whole solve is a few matrix products and no loop: a substitution a row (or a
    block) at a time is a chain of small kernels, slower on a CPU at the sizes of a scan's
    joint update (docs/PERFORMANCE_HISTORY.md). Its derivatives are those of `solve_lower`
    (solves)."""
    L_inv = inverse_lower(L)
    return (L_inv.T if transpose else L_inv) @ B


def inverse_lower(L: Array) -> Array:
    """The inverse of a lower-triangular ``L`` ``(m, m)`` (unrolled up to `SMALL_MATRIX`, by
    blocks above: `_inverse_blocked`). Its leading ``(r, r)`` block is the inverse of ``L``'s
    leading block."""
    m, b = L.shape[-1], SMALL_MATRIX
    if m <= b:
        return _inverse_small(L)
    mp = -(-m // b) * b
    return _inverse_blocked(_pad_identity(L, mp) if mp > m else L)[:m, :m]


def _inverse_blocked(L: Array) -> Array:
    """The inverse of a lower-triangular ``L`` ``(m, m)``, ``m`` a multiple of `SMALL_MATRIX`:
    every diagonal block inverted at once (`_inverse_small`, elementwise), then by halves,
    ``[[A, 0], [C, D]]^-1 = [[A^-1, 0], [-D^-1 C A^-1, D^-1]]`` (a static recursion of
    matrix products)."""
    b = SMALL_MATRIX
    nb = L.shape[-1] // b
    k = jnp.arange(nb)[:, None, None] * b + jnp.arange(b)
    leaves = _inverse_small(L[jnp.swapaxes(k, -1, -2), k])  # (nb, b, b), at once

    def inverse(lo, hi):  # of the diagonal block of blocks lo .. hi - 1
        if hi - lo == 1:
            return leaves[lo]
        mid = (lo + hi) // 2
        A_inv, D_inv = inverse(lo, mid), inverse(mid, hi)
        C = L[..., mid * b : hi * b, lo * b : mid * b]
        lower = -(D_inv @ (C @ A_inv))
        zero = jnp.zeros(A_inv.shape[:-1] + (D_inv.shape[-1],), L.dtype)
        top = jnp.concatenate([A_inv, zero], -1)
        return jnp.concatenate([top, jnp.concatenate([lower, D_inv], -1)], -2)

    return inverse(0, nb)


def substitute_lower(L: Array, B: Array, transpose: bool = False) -> Array:
    """`solve_lower`'s substitution itself (its derivatives by plain autodiff)."""
    m = L.shape[-1]
    if m > SMALL_MATRIX:
        return _substitute_blocked(L, B, transpose)
    Lt = L.T if transpose else L  # the system's matrix, upper triangular if transposed
    order = range(m - 1, -1, -1) if transpose else range(m)
    rows = [None] * m
    for i in order:
        t = B[i]
        for k in range(i + 1, m) if transpose else range(i):
            t = t - Lt[i, k] * rows[k]
        rows[i] = t / Lt[i, i]
    return jnp.stack(rows)
