"""Statistics that judge a filter (NEES and NIS with their chi-square bands: Bar-Shalom, Li & Kirubarajan 2001, ch. 5)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._misc import cholesky, solve_lower, wrap_angle

# -- chi-square quantiles, computed (no tables, no scipy) ----------------------------------------


def _gammainc_lower_regularized(a: float, x: float) -> float:
    """P(a, x) by its series (x < a + 1) or continued fraction (Numerical Recipes 6.2)."""
    if x <= 0:
        return 0.0
    lg = math.lgamma(a)
    if x < a + 1:
        term = total = 1.0 / a
        ap = a
        for _ in range(100000):
            ap += 1
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * math.exp(-x + a * math.log(x) - lg)
    tiny = 1e-300
    b = x + 1 - a
    c = 1 / tiny
    d = 1 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-16:
            break
    return 1.0 - math.exp(-x + a * math.log(x) - lg) * h


def chi2_cdf(x: float, dof: float) -> float:
    """The chi-square CDF."""
    return _gammainc_lower_regularized(dof / 2.0, x / 2.0)


def chi2_ppf(p: float, dof: float) -> float:
    """The chi-square quantile function (bisection on the CDF to machine precision)."""
    if not 0 < p < 1:
        raise ValueError(f"chi2_ppf: p must be in (0, 1), got {p}")
    if not dof > 0:
        raise ValueError(f"chi2_ppf: dof must be > 0, got {dof}")
    lo, hi = 0.0, max(1.0, dof)
    while chi2_cdf(hi, dof) < p:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-14 * hi:
            break
    return 0.5 * (lo + hi)


def nees_band(runs: int, dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the average NEES over ``runs`` runs of a ``dof``-dimensional state:
    ``[chi2_{runs*dof}((1-c)/2) / runs, chi2_{runs*dof}((1+c)/2) / runs]``."""
    if runs < 1:
        raise ValueError(f"nees_band: runs must be >= 1, got {runs}")
    a = (1 - confidence) / 2
    n = runs * dof
    return chi2_ppf(a, n) / runs, chi2_ppf(1 - a, n) / runs


def gated_chi2_sum_band(
    m: int, dof: int, gate: float, confidence: float = 0.95, *, cells: int = 4096
) -> tuple[float, float]:
    """Two-sided band for the sum of ``m`` independent ``chi2_dof`` values each conditioned on
    being below `gate`: what the summed NIS of ``m`` observations accepted by an NIS gate gives
    for a consistent filter (the plain ``chi2_{m dof}`` band ignores the gate: its upper end is
    then out of reach and its lower end too high).

    The conditioned density is discretised on `cells` cells of ``[0, gate]`` (midpoint rule,
    renormalised) and the ``m``-fold sum's distribution is its ``m``-th convolution power (by
    FFT); the quantiles are read off its CDF, to about ``m * gate / cells``. A gate that
    never binds (``inf``, or above all but 1e-12 of the mass) gives `chi2_ppf`'s band."""
    if int(m) != m or m < 1:
        raise ValueError(f"gated_chi2_sum_band: m must be a positive integer, got {m!r}")
    if not gate > 0:
        raise ValueError(f"gated_chi2_sum_band: gate must be > 0, got {gate!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"gated_chi2_sum_band: confidence must be in (0, 1), got {confidence}")
    a = (1 - confidence) / 2
    if not math.isfinite(gate) or 1.0 - chi2_cdf(gate, dof) < 1e-12:  # the gate never binds
        return chi2_ppf(a, m * dof), chi2_ppf(1 - a, m * dof)
    h = gate / cells
    x = (np.arange(cells) + 0.5) * h
    logpdf = (dof / 2 - 1) * np.log(x) - x / 2
    p = np.exp(logpdf - logpdf.max())
    p /= p.sum()
    L = 1 << int(math.ceil(math.log2(m * cells + 1)))
    pm = np.fft.irfft(np.fft.rfft(p, L) ** m, L)[: m * (cells - 1) + 1]
    cdf = np.cumsum(np.clip(pm, 0.0, None))
    cdf /= cdf[-1]
    centre = (np.arange(cdf.size) + 0.5 * m) * h  # the sum of m cell midpoints

    def q(prob):
        return float(np.interp(prob, cdf, centre))

    return q(a), q(1 - a)


# -- per-run statistics (pure JAX, vmappable) -----------------------------------------------------


def pose_error(reference: Float[Array, "*K 3"], estimate: Float[Array, "*K 3"]) -> Array:
    """The pose error ``reference - estimate`` (shape of the inputs, ``(*K, 3)``) with the
    heading wrapped to ``[-pi, pi)``. Reference (the truth) first, as every metric here."""
    _check_same_shape("pose_error", reference, estimate, last=(3,))
    e = reference - estimate
    return e.at[..., 2].set(wrap_angle(e[..., 2]))


def nees(error: Float[Array, "*K d"], cov: Float[Array, "*K d d"]) -> Array:
    """Normalised estimation error squared ``e^T P^-1 e`` (NaN where ``P`` is not positive
    definite). Closed form for ``d <= 3`` (no batched LAPACK calls over runs x epochs)."""
    d = error.shape[-1]
    if d == 2:
        a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
        det = a * c - b * b
        e0, e1 = error[..., 0], error[..., 1]
        q = (c * e0 * e0 - 2 * b * e0 * e1 + a * e1 * e1) / det
        return jnp.where((a > 0) & (det > 0), q, jnp.nan)
    if d == 3:
        P = cov
        # adjugate (P is symmetric), and Sylvester's criterion for positive definiteness
        c00 = P[..., 1, 1] * P[..., 2, 2] - P[..., 1, 2] ** 2
        c01 = P[..., 0, 2] * P[..., 1, 2] - P[..., 0, 1] * P[..., 2, 2]
        c02 = P[..., 0, 1] * P[..., 1, 2] - P[..., 0, 2] * P[..., 1, 1]
        c11 = P[..., 0, 0] * P[..., 2, 2] - P[..., 0, 2] ** 2
        c12 = P[..., 0, 1] * P[..., 0, 2] - P[..., 0, 0] * P[..., 1, 2]
        c22 = P[..., 0, 0] * P[..., 1, 1] - P[..., 0, 1] ** 2
        det = P[..., 0, 0] * c00 + P[..., 0, 1] * c01 + P[..., 0, 2] * c02
        e0, e1, e2 = error[..., 0], error[..., 1], error[..., 2]
        q = (
            c00 * e0 * e0
            + c11 * e1 * e1
            + c22 * e2 * e2
            + 2 * (c01 * e0 * e1 + c02 * e0 * e2 + c12 * e1 * e2)
        ) / det
        return jnp.where((P[..., 0, 0] > 0) & (c22 > 0) & (det > 0), q, jnp.nan)
    L = cholesky(cov)
    w = jnp.vectorize(solve_lower, signature="(m,m),(m)->(m)")(L, error)
    return jnp.sum(w * w, axis=-1)


def degenerate_covariance(cov: Float[Array, "*K d d"], floor: float = 1e-12) -> Array:
    """Whether each covariance ``(d <= 3)`` is numerically degenerate: not positive definite
    once ``floor * I`` is taken off, i.e. it claims a variance below `floor` (1e-12: a standard
    deviation under 1 um or 1 urad) in some direction, or is not positive definite at all. A
    particle filter whose weight sits on one particle reports such a covariance; its NEES is
    then huge and meaningless. Sylvester's criterion on ``cov - floor I``."""
    d = cov.shape[-1]
    P = cov - floor * jnp.eye(d, dtype=cov.dtype)
    if d == 1:
        return ~(P[..., 0, 0] > 0)
    m1 = P[..., 0, 0]
    m2 = P[..., 0, 0] * P[..., 1, 1] - P[..., 0, 1] * P[..., 1, 0]
    if d == 2:
        return ~((m1 > 0) & (m2 > 0))
    if d != 3:
        raise ValueError(f"degenerate_covariance: d must be 1, 2 or 3, got {d}")
    m3 = (
        P[..., 0, 0] * (P[..., 1, 1] * P[..., 2, 2] - P[..., 1, 2] * P[..., 2, 1])
        - P[..., 0, 1] * (P[..., 1, 0] * P[..., 2, 2] - P[..., 1, 2] * P[..., 2, 0])
        + P[..., 0, 2] * (P[..., 1, 0] * P[..., 2, 1] - P[..., 1, 1] * P[..., 2, 0])
    )
    return ~((m1 > 0) & (m2 > 0) & (m3 > 0))


def rpe_errors(
    ref: Float[Array, "K 3"], est: Float[Array, "K 3"], i: Array, j: Array
) -> tuple[Array, Array]:
    """Relative pose errors over the pairs ``(i, j)`` (reference first; pairs from
    `jaxslam.evaluation.rpe_pairs`): the translation part ``|t((Q_i^-1 Q_j)^-1 (P_i^-1 P_j))|``
    and the rotation angle (radians) of each pair, as `jaxslam.evaluation.rpe` (vmappable)."""

    def rel(a, b):
        c, s = jnp.cos(a[:, 2]), jnp.sin(a[:, 2])
        d = b[:, :2] - a[:, :2]
        return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], b[:, 2] - a[:, 2]

    qx, qy, qh = rel(ref[i], ref[j])
    px, py, ph = rel(est[i], est[j])
    return jnp.sqrt((px - qx) ** 2 + (py - qy) ** 2), jnp.abs(wrap_angle(ph - qh))


def _check_same_shape(who, reference, estimate, last, ndim=None):
    r, e = jnp.shape(reference), jnp.shape(estimate)
    if r != e:
        raise ValueError(f"{who}: reference and estimate differ in shape, {r} vs {e}")
    if not r or r[-1] not in last or (ndim is not None and len(r) != ndim):
        want = " or ".join(f"(K, {d})" if ndim == 2 else f"(..., {d})" for d in last)
        raise ValueError(f"{who}: want {want} arrays, got shape {r}")


def _positions(who, reference, estimate):
    _check_same_shape(who, reference, estimate, last=(2, 3), ndim=2)
    return jnp.asarray(reference)[:, :2], jnp.asarray(estimate)[:, :2]


def align_rigid(
    reference: Float[Array, "K _"], estimate: Float[Array, "K _"]
) -> tuple[Array, Array]:
    """The best rigid 2-D alignment of `estimate` onto `reference`, in the least-squares sense
    (Horn/Umeyama without scale): the rotation angle ``theta`` (scalar) and translation ``t``
    ``(2,)`` such that ``R(theta) p_est + t`` is closest to ``p_ref``. Takes positions
    ``(K, 2)`` or poses ``(K, 3)`` (the heading is not used)."""
    ref, est = _positions("align_rigid", reference, estimate)
    ce, cr = jnp.mean(est, axis=0), jnp.mean(ref, axis=0)
    a, b = est - ce, ref - cr
    theta = jnp.arctan2(jnp.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), jnp.sum(a * b))
    c, s = jnp.cos(theta), jnp.sin(theta)
    Rm = jnp.array([[c, -s], [s, c]])
    return theta, cr - Rm @ ce


def ate(reference: Float[Array, "K _"], estimate: Float[Array, "K _"]) -> Array:
    """Absolute trajectory error (scalar): the position RMSE over all ``K`` rows after the best
    rigid alignment of `estimate` onto `reference` (`align_rigid`; evo's ``--align`` without
    scale). Takes positions ``(K, 2)`` or poses ``(K, 3)``, reference first. The full report,
    with statistics and the alignment, is `jaxslam.evaluation.ate`."""
    ref, est = _positions("ate", reference, estimate)
    theta, t = align_rigid(ref, est)
    c, s = jnp.cos(theta), jnp.sin(theta)
    aligned = est @ jnp.array([[c, s], [-s, c]]) + t
    return jnp.sqrt(jnp.mean(jnp.sum((aligned - ref) ** 2, axis=-1)))


def landmark_rmse(
    means: Float[Array, "N 2"], active: Array, true_ids: Array, landmarks: Float[Array, "L 2"]
) -> Array:
    """RMSE of the mapped landmarks against the true positions via the association ``true_ids``
    (slots with ``true_ids < 0`` or inactive are ignored; NaN if none)."""
    ok = active & (true_ids >= 0)
    truth = landmarks[jnp.clip(true_ids, 0, landmarks.shape[0] - 1)]
    sq = jnp.where(ok, jnp.sum((means - truth) ** 2, axis=-1), 0.0)
    n = jnp.sum(ok)
    return jnp.where(n > 0, jnp.sqrt(jnp.sum(sq) / jnp.maximum(n, 1)), jnp.nan)


def fraction_inside(series: np.ndarray, band: tuple[float, float]) -> float:
    """Fraction of the finite entries of ``series`` inside ``band``."""
    s = np.asarray(series)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return float("nan")
    return float(np.mean((s >= band[0]) & (s <= band[1])))
