"""Particle resampling with static shapes (FastSLAM's resampling step, Montemerlo et al. 2002).

Every scheme maps ``(key, log_weights (P,))`` to ``ancestors (P,) int32``: particle ``k`` of the
new set is a copy of particle ``ancestors[k]`` of the old one. The log-weights need not be
normalised (a uniform shift changes nothing) and may contain ``-inf`` (such particles are never
chosen). All schemes are unbiased: the expected number of copies of particle ``i`` is
``P w_i``. Systematic, stratified and residual resampling have a lower offspring-count variance
than multinomial resampling.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, Int, PRNGKeyArray


def normalise_log_weights(log_weights: Float[Array, " P"]) -> Float[Array, " P"]:
    """Shift log-weights so that they sum to one in linear space (``logsumexp = 0``)."""
    return log_weights - jax.nn.logsumexp(log_weights)


def effective_sample_size(log_weights: Float[Array, " P"]) -> Float[Array, ""]:
    """``N_eff = 1 / sum w_i^2`` of the normalised weights ``w = softmax(log_weights)``, in
    ``[1, P]``; computed in log space, so it is exact for weights that underflow."""
    lw = normalise_log_weights(log_weights)
    return jnp.exp(-jax.nn.logsumexp(2 * lw))


def _scaled_cdf(log_weights: Float[Array, " P"]) -> tuple[Float[Array, " P"], Int[Array, ""]]:
    """Cumulative weights scaled to end at exactly ``P``, and the last index with a positive
    weight (positions that round onto the end of the CDF must not pick a zero-weight particle)."""
    P = log_weights.shape[0]
    w = jnp.exp(normalise_log_weights(log_weights))
    c = jnp.cumsum(w) * P
    return c.at[-1].set(P), _last_positive(w)


def _last_positive(w: Float[Array, " P"]) -> Int[Array, ""]:
    return jnp.max(jnp.where(w > 0, jnp.arange(w.shape[0], dtype=jnp.int32), 0))


def _invert(
    cdf: Float[Array, " P"], last: Int[Array, ""], positions: Float[Array, " K"]
) -> Int[Array, " K"]:
    """Ancestor ``i`` with ``cdf[i-1] <= position < cdf[i]`` (zero-weight particles have an empty
    interval and are never chosen), at most ``last``."""
    idx = jnp.searchsorted(cdf, positions, side="right")
    return jnp.minimum(idx, last).astype(jnp.int32)


def systematic(key: PRNGKeyArray, log_weights: Float[Array, " P"]) -> Int[Array, " P"]:
    """Systematic resampling: one uniform ``u``, positions ``(i + u) / P``. Each particle gets
    ``floor(P w_i)`` or ``ceil(P w_i)`` copies. Returns sorted ancestors."""
    P = log_weights.shape[0]
    u = jr.uniform(key, (), log_weights.dtype)
    return _invert(*_scaled_cdf(log_weights), jnp.arange(P, dtype=log_weights.dtype) + u)


def stratified(key: PRNGKeyArray, log_weights: Float[Array, " P"]) -> Int[Array, " P"]:
    """Stratified resampling: one uniform per stratum, positions ``(i + u_i) / P``. Returns
    sorted ancestors."""
    P = log_weights.shape[0]
    u = jr.uniform(key, (P,), log_weights.dtype)
    return _invert(*_scaled_cdf(log_weights), jnp.arange(P, dtype=log_weights.dtype) + u)


def multinomial(key: PRNGKeyArray, log_weights: Float[Array, " P"]) -> Int[Array, " P"]:
    """Multinomial resampling: ``P`` independent draws from the weights (inverse CDF)."""
    P = log_weights.shape[0]
    u = jr.uniform(key, (P,), log_weights.dtype) * P
    return _invert(*_scaled_cdf(log_weights), u)


def residual(key: PRNGKeyArray, log_weights: Float[Array, " P"]) -> Int[Array, " P"]:
    """Residual resampling: ``floor(P w_i)`` deterministic copies of each particle (in index
    order), then the remaining ``P - sum floor(P w_i)`` ancestors drawn multinomially from the
    residual weights ``P w_i - floor(P w_i)``."""
    P = log_weights.shape[0]
    dtype = log_weights.dtype
    Pw = jnp.exp(normalise_log_weights(log_weights)) * P
    counts = jnp.floor(Pw)
    ends = jnp.cumsum(counts)  # copies 0 .. ends[-1] - 1 are deterministic
    k = jnp.arange(P, dtype=dtype)
    det = _invert(ends, jnp.int32(P - 1), k)
    rest = jnp.maximum(Pw - counts, 0.0)
    rcdf = jnp.cumsum(rest)
    total = rcdf[-1]
    drawn = _invert(rcdf, _last_positive(rest), jr.uniform(key, (P,), dtype) * total)
    return jnp.where(k < ends[-1], det, drawn).astype(jnp.int32)


RESAMPLERS = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}
"""The resampling schemes by name (the `FastSLAM` ``resample`` option, the CLI's
``--resample`` choices); add one with `register_resampler`."""


def register_resampler(name: str, scheme) -> None:
    """Make `scheme` ``(key, log_weights (P,)) -> ancestors (P,) int32`` (static shapes,
    unbiased: particle ``i`` is copied ``P w_i`` times in expectation) available as
    ``FastSLAM(resample=name)`` and ``--resample name``."""
    if name in RESAMPLERS:
        raise ValueError(f"a resampler named {name!r} is already registered")
    if not callable(scheme):
        raise TypeError(f"register_resampler: {name!r} must be a callable, got {scheme!r}")
    RESAMPLERS[name] = scheme


def offspring_counts(ancestors: Int[Array, " P"], num_particles: int) -> Int[Array, " P"]:
    """Number of copies of each old particle in ``ancestors`` (a static-shape bincount)."""
    return jnp.zeros(num_particles, jnp.int32).at[ancestors].add(1)
