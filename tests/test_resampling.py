"""Resampling schemes: unbiasedness, variance ordering, shift invariance, N_eff."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxslam.filters import _resampling as rs  # noqa: E402

SCHEMES = ("systematic", "stratified", "multinomial", "residual")
# Uneven weights with a zero (never chosen), one large weight (several copies) and
# fractional P * w everywhere.
W = np.array([0.31, 0.0, 0.05, 0.17, 0.02, 0.11, 0.23, 0.11])
P = W.size
DRAWS = 4000


_KEYS = jr.split(jr.key(0), DRAWS)
_DRAW = {name: jax.jit(jax.vmap(rs.RESAMPLERS[name], in_axes=(0, None))) for name in SCHEMES}


def _draws(name, lw):
    """``DRAWS`` independent resamplings of the log-weights `lw` (fixed keys)."""
    anc = _DRAW[name](_KEYS, lw)
    assert anc.shape == (DRAWS, lw.shape[0]) and anc.dtype == jnp.int32
    return np.asarray(anc)


@pytest.fixture(scope="module")
def counts():
    """Offspring counts ``(DRAWS, P)`` of every scheme for the weights `W`."""
    lw = jnp.log(jnp.asarray(W))  # log(0) = -inf: a zero weight
    count = jax.jit(jax.vmap(lambda a: rs.offspring_counts(a, P)))
    return {name: np.asarray(count(_draws(name, lw))) for name in SCHEMES}


@pytest.mark.parametrize("name", SCHEMES)
def test_unbiased_offspring_counts(counts, name):
    c = counts[name]
    assert np.all(c.sum(axis=1) == P)
    assert np.all(c[:, 1] == 0), "a zero-weight particle was resampled"
    # Mean count = P w within 6 sigma; the multinomial variance P w (1 - w) bounds the others.
    sigma = np.sqrt(P * W * (1 - W) / DRAWS)
    np.testing.assert_array_less(np.abs(c.mean(axis=0) - P * W), 6 * sigma + 1e-12)


def test_low_variance_schemes(counts):
    var = {name: counts[name].var(axis=0).sum() for name in SCHEMES}
    for name in ("systematic", "stratified", "residual"):
        assert var[name] < 0.8 * var["multinomial"], var
    # Systematic and residual resampling give each particle floor(P w) copies at least, and
    # systematic at most ceil(P w).
    for name in ("systematic", "residual"):
        assert np.all(counts[name] >= np.floor(P * W))
    assert np.all(counts["systematic"] <= np.ceil(P * W))


@pytest.mark.parametrize("name", SCHEMES)
def test_shift_invariance_and_degenerate_weights(name):
    lw = 2.0 * np.random.default_rng(1).standard_normal(P)
    a = _draws(name, lw)
    np.testing.assert_array_equal(a, _draws(name, lw + 37.5))
    np.testing.assert_array_equal(a, _draws(name, lw - 1000.0))
    one = np.full(P, -np.inf)
    one[5] = -3.0
    np.testing.assert_array_equal(_draws(name, one), 5)


def test_float32():
    @jax.jit
    def all_schemes(key, lw):
        return [rs.RESAMPLERS[name](key, lw) for name in SCHEMES]

    lw = jnp.log(jnp.asarray(W, jnp.float32))
    for anc in all_schemes(jr.key(2), lw):
        assert anc.dtype == jnp.int32 and anc.shape == (P,)
        assert 1 not in np.asarray(anc)


def test_systematic_uniform_weights_keep_every_particle():
    anc = _draws("systematic", np.zeros(P))
    np.testing.assert_array_equal(anc, np.broadcast_to(np.arange(P), anc.shape))


def test_effective_sample_size():
    ess = jax.jit(rs.effective_sample_size)
    assert float(ess(np.zeros(P))) == pytest.approx(P)
    one = np.full(P, -np.inf)
    one[3] = -5.0
    assert float(ess(one)) == pytest.approx(1.0)
    lw = np.random.default_rng(4).standard_normal(P)
    w = np.exp(lw)
    w /= w.sum()
    expect = 1.0 / np.sum(w**2)
    assert float(ess(lw)) == pytest.approx(expect, rel=1e-12)
    assert float(ess(lw + 800.0)) == pytest.approx(expect, rel=1e-12)
    # Weights that underflow in linear space are handled in log space.
    assert float(ess(lw - 2000.0)) == pytest.approx(expect, rel=1e-12)
