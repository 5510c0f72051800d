"""Reverse-mode kernels for a symmetric covariance that is read and written a few rows at a time.

An EKF epoch touches its ``n x n`` covariance ``P`` in a handful of ways: it reads a few rows
(the vehicle's, the observed landmarks'), writes a few rows and the matching columns (the
prediction, the new landmarks) and subtracts a low-rank product (the update). Autodiff gives
each read a cotangent of its own, the size of ``P`` (a slice transposes into a pad), and adds
them up: several full passes over ``n x n`` per epoch in reverse mode where the forward makes
one. The kernels here thread ``P`` through every access instead, so that ``P`` is used once
and its cotangent ``P_bar`` is a single buffer that each kernel's reverse rule updates a few
rows and columns at a time, in place; the only full pass left is the update's product
``W P_bar``. (Where XLA cannot order a read before an in-place write it still copies ``P``:
per epoch of `experiments/bench_gradient.py`'s reverse loop 2 copies, against 8 full passes
of autodiff's.)

They keep ``P_bar`` **symmetric**: ``P`` is symmetric and so is every tangent of it, so only
the symmetric part of a cotangent matters, and these rules produce symmetric cotangents from
symmetric ones (a read of rows ``r`` adds half its cotangent to the rows and half to the
columns). That is an invariant of the code that uses them: every other use of ``P`` must go
through `sym_cotangent` (or `read_leading`), whose reverse rule symmetrises what comes back.
With it, the product's cotangent ``-W (P_bar + P_bar^T)`` is ``-2 W P_bar``, one product
contracting the rows of ``P_bar``, with no transposed read.

They have no forward mode (``jax.custom_vjp``): `EKFSLAM` uses them only for runs set up for
reverse mode (``run_filter(..., checkpoint_every=c)``); elsewhere it uses plain ``jnp`` code
with the same values. Each rule is checked against autodiff of the plain code in
``tests/test_kernels.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._misc import symmetrize


def _add_rows_and_columns(Pbar, r, G):
    """``Pbar`` plus ``G / 2`` on rows `r` and ``G^T / 2`` on columns `r` (an int: the leading
    rows; an index array, repeats allowed: those rows)."""
    half = 0.5 * G
    if isinstance(r, int):
        return Pbar.at[:r].add(half).at[:, :r].add(half.T)
    return Pbar.at[r].add(half).at[:, r].add(half.T)


# -- reads ------------------------------------------------------------------------------------
@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _take_leading(m: int, P):
    return P, P[:m]


def _take_leading_fwd(m, P):
    return _take_leading(m, P), None


def _take_leading_bwd(m, _, ct):
    Pbar, G = ct
    return (_add_rows_and_columns(Pbar, m, G),)


_take_leading.defvjp(_take_leading_fwd, _take_leading_bwd)


@jax.custom_vjp
def _take_indexed(P, r):
    return P, P[r]


def _take_indexed_fwd(P, r):
    return _take_indexed(P, r), r


def _take_indexed_bwd(r, ct):
    Pbar, G = ct
    return _add_rows_and_columns(Pbar, r, G), None


_take_indexed.defvjp(_take_indexed_fwd, _take_indexed_bwd)


def take_rows(P, r):
    """``(P, P[r])``: rows `r` of the symmetric `P` (an int ``m``: the leading ``m`` rows; an
    integer array: those rows, repeats allowed), and `P` itself to be used from here on."""
    if isinstance(r, int):
        return _take_leading(r, P)
    return _take_indexed(P, r)


def _block_index(idx):
    return idx[:, :, None], idx[:, None, :]


@jax.custom_vjp
def take_blocks(P, idx):
    """``(P, P[idx_j, idx_j])``: the diagonal blocks of `P` on the rows of ``idx`` ``(N, b)``
    (``(N, b, b)``, e.g. every landmark's ``2 x 2`` covariance), and `P` to be used on."""
    return P, P[_block_index(idx)]


def _take_blocks_fwd(P, idx):
    return take_blocks(P, idx), idx


def _take_blocks_bwd(idx, ct):
    Pbar, G = ct
    return Pbar.at[_block_index(idx)].add(symmetrize(G)), None


take_blocks.defvjp(_take_blocks_fwd, _take_blocks_bwd)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def read_leading(m: int, P):
    """``P[:m, :m]`` for a read that does not thread `P` on (e.g. the pose covariance of a
    read-out): its cotangent is a full-size (symmetric) array, added to the others."""
    return P[:m, :m]


def _read_leading_fwd(m, P):
    return P[:m, :m], P.shape


def _read_leading_bwd(m, shape, G):
    return (jnp.zeros(shape, G.dtype).at[:m, :m].set(symmetrize(G)),)


read_leading.defvjp(_read_leading_fwd, _read_leading_bwd)


@jax.custom_vjp
def sym_cotangent(P):
    """`P` itself; in reverse mode its cotangent is symmetrised. Anything that reads ``P``
    other than through these kernels reads `sym_cotangent(P)`."""
    return P


sym_cotangent.defvjp(lambda P: (P, None), lambda _, Pbar: (symmetrize(Pbar),))


# -- writes -----------------------------------------------------------------------------------
def _set(P, r, rows):
    """`set_rows` in ``jnp``. The indices are declared unique, which gives the scatters the
    plain linear derivative, whose reverse mode keeps only `r`: JAX's rule for possibly
    repeated indices stores a mask the size of ``P`` per call, i.e. ``O(n^2)`` per epoch of a
    differentiated run. The leading rows' columns are copied from the updated rows, not from
    `rows`: XLA fuses `rows`' computation into its consumers, and a second one would read the
    old ``P`` after the first write had updated it in place, i.e. copy ``P``."""
    if isinstance(r, int):
        P = P.at[:r].set(rows)
        return P.at[:, :r].set(P[:r].T)
    P = P.at[r, :].set(rows, mode="drop", unique_indices=True)
    return P.at[:, r].set(rows.T, mode="drop", unique_indices=True)


def _rows_cotangent(Pbar, r):
    """The cotangent of `rows` in `set_rows` (see there) and ``Pbar`` without rows and
    columns `r`."""
    if isinstance(r, int):
        G = Pbar[:r]
        Pbar = Pbar.at[:r].set(0.0).at[:, :r].set(0.0)
        return (2.0 * G).at[:, :r].set(G[:, :r]), Pbar
    G = Pbar.at[r].get(mode="fill", fill_value=0.0)
    block = G.at[:, r].get(mode="fill", fill_value=0.0)
    Pbar = Pbar.at[r].set(0.0, mode="drop", unique_indices=True)
    G = (2.0 * G).at[:, r].set(block, mode="drop", unique_indices=True)
    return G, Pbar.at[:, r].set(0.0, mode="drop", unique_indices=True)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _set_leading(m: int, P, rows):
    return _set(P, m, rows)


def _set_leading_fwd(m, P, rows):
    return _set(P, m, rows), None


def _set_leading_bwd(m, _, Pbar):
    G, Pbar = _rows_cotangent(Pbar, m)
    return Pbar, G


_set_leading.defvjp(_set_leading_fwd, _set_leading_bwd)


@jax.custom_vjp
def _set_indexed(P, r, rows):
    return _set(P, r, rows)


def _set_indexed_fwd(P, r, rows):
    return _set(P, r, rows), r


def _set_indexed_bwd(r, Pbar):
    G, Pbar = _rows_cotangent(Pbar, r)
    return Pbar, None, G


_set_indexed.defvjp(_set_indexed_fwd, _set_indexed_bwd)


def set_rows(P, r, rows):
    """`P` with rows `r` set to `rows` ``(m, n)`` and columns `r` to ``rows^T``; `r` an int
    (the leading rows) or distinct indices (those ``>= n`` dropped). ``rows[:, r]`` must be
    symmetric (it is the block ``P[r, r]``, written twice)."""
    if isinstance(r, int):
        return _set_leading(r, P, rows)
    return _set_indexed(P, r, rows)


# -- the low-rank update ----------------------------------------------------------------------
GEMM_ROWS = 8
"""Above this many rows of ``Wt``, `outer_products` is a matrix product."""


def outer_products(P, Wt):
    """``P - Wt^T Wt`` for ``Wt`` ``(r, n)`` as a sum of outer products of its rows: one fused
    pass, exactly symmetric (the products ``w_i w_j`` and ``w_j w_i`` are the same number).
    The rows are contiguous, so the pass vectorises along them (with the gain as columns
    ``(n, r)`` it is slower on one CPU core). Above `GEMM_ROWS` rows it is one matrix product
    ``G = Wt^T Wt`` and one pass ``P - (G + G^T) / 2`` (exactly symmetric too): a fused pass
    of that many products per entry is slower than the product."""
    if Wt.shape[0] > GEMM_ROWS:
        G = Wt.T @ Wt
        return P - 0.5 * (G + G.T)
    for c in range(Wt.shape[0]):
        P = P - Wt[c][:, None] * Wt[c][None, :]
    return P


@jax.custom_jvp
def plain_downdate(P, Wt):
    """`outer_products` with its derivative given as ``dP - (X + X^T)``, ``X = Wt^T dWt``, a
    matrix product, forward and (transposed by JAX) in reverse mode: autodiff of the sum
    would read the cotangent twice per row of ``Wt``. The product is written so that its
    transpose, ``Wt (P_bar + P_bar^T)``, contracts the rows of the symmetrised cotangent: with
    ``X = dWt^T Wt`` (the same value) it contracts its columns, which XLA:CPU's batched dot
    runs several times slower (docs/PERFORMANCE_HISTORY.md)."""
    return outer_products(P, Wt)


@plain_downdate.defjvp
def _plain_downdate_jvp(primals, tangents):
    (P, Wt), (dP, dWt) = primals, tangents
    X = Wt.T @ dWt  # not dWt.T @ Wt: see the docstring
    return outer_products(P, Wt), dP - (X + X.T)


@jax.custom_vjp
def downdate(P, Wt):
    """`outer_products` whose reverse rule passes the symmetric ``P_bar`` through and gives
    ``Wt_bar = -2 Wt P_bar``."""
    return outer_products(P, Wt)


def _downdate_fwd(P, Wt):
    return outer_products(P, Wt), Wt


def _downdate_bwd(Wt, Pbar):
    return Pbar, -2.0 * (Wt @ Pbar)


downdate.defvjp(_downdate_fwd, _downdate_bwd)


# -- the two implementations --------------------------------------------------------------------
class CovarianceOps(NamedTuple):
    """How a filter reads and writes its covariance: `PLAIN` (``jnp`` code, any autodiff) or
    `REVERSE` (the same values; the reverse-mode rules of this module, no forward mode)."""

    take_rows: Callable  # (P, r) -> (P, P[r])
    take_blocks: Callable  # (P, idx (N, b)) -> (P, (N, b, b) diagonal blocks)
    read_leading: Callable  # (m, P) -> P[:m, :m], P not threaded on
    set_rows: Callable  # (P, r, rows) -> P with rows and columns r set
    downdate: Callable  # (P, Wt) -> P - Wt^T Wt
    exposed: Callable  # P as handed to any other code


def _plain_take_rows(P, r):
    return P, (P[:r] if isinstance(r, int) else P[r])


PLAIN = CovarianceOps(
    take_rows=_plain_take_rows,
    take_blocks=lambda P, idx: (P, P[_block_index(idx)]),
    read_leading=lambda m, P: P[:m, :m],
    set_rows=_set,
    downdate=plain_downdate,
    exposed=lambda P: P,
)
REVERSE = CovarianceOps(
    take_rows=take_rows,
    take_blocks=take_blocks,
    read_leading=read_leading,
    set_rows=set_rows,
    downdate=downdate,
    exposed=sym_cotangent,
)
