"""FastSLAM's marginal-likelihood estimate and its gradient through resampling.

On a linear-Gaussian SLAM problem (translation motion, relative-position sensor: the EKF is the
exact Kalman filter) the exact log-likelihood and score come from EKF-SLAM by autodiff. FastSLAM
1.0 with 10 000 particles, resampling at every epoch, estimates both; with the stop-gradient
resampling estimator (Scibior & Wood 2021) the particle score matches the exact one within 20 %
(median over 10 seeds), while detaching the weights at resampling (the naive gradient) does not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from linear_models import Relative, Translate, linear_problem

import jaxslam as js

DT = 0.1


def _problem(K=15, N=3, seed=0):
    """2 steps of 0.1 s per epoch, every landmark seen from the start."""
    q, r = [0.4, 0.3], [0.3, 0.25]
    meas, *_ = linear_problem(K, N, seed, steps=2, dt=DT, q=q, r=r, half_width=5.0)
    return meas, js.NoiseParams.from_std(control=q, obs=r), N


def _exact_nll(meas, N):
    ekf = js.EKFSLAM(Translate(), Relative(), N, association="known")
    return lambda p: -jnp.sum(js.run_filter(ekf, p, meas).info.loglik)


def _particle_nll(meas, N, key, **kw):
    fs = js.FastSLAM(
        Translate(), Relative(), N, num_particles=10_000, version=1, association="known", **kw
    )
    return lambda p: js.tuning.particle_nll(fs, p, meas, key=key, checkpoint_every=None)


def test_fastslam_likelihood_estimate_is_the_kalman_likelihood():
    meas, noise, N = _problem()
    exact = float(_exact_nll(meas, N)(noise))
    est = [float(_particle_nll(meas, N, jr.key(s))(noise)) for s in range(3)]
    assert np.all(np.abs(np.array(est) - exact) < 0.05 * abs(exact) + 0.5), (est, exact)


def _rel_errors(K, seeds, **kw):
    """Relative error of the particle score against the exact one, per seed."""
    meas, noise, N = _problem(K=K)
    g_exact = jax.grad(_exact_nll(meas, N))(noise)
    g_exact = np.concatenate([g_exact.log_control_std, g_exact.log_obs_std])
    errs = []
    for s in seeds:
        g = jax.grad(_particle_nll(meas, N, jr.key(s), resample_threshold=1.0, **kw))(noise)
        g = np.concatenate([g.log_control_std, g.log_obs_std])
        errs.append(np.linalg.norm(g - g_exact) / np.linalg.norm(g_exact))
    return np.array(errs)


@pytest.mark.slow  # ~50 s: the slow tier (CI runs it) keeps the default tier under 13 min
def test_stop_gradient_score_matches_the_kalman_score_and_the_detached_one_does_not():
    """40 epochs, resampling at every one: the stop-gradient particle score is within 20 % of
    the exact score (median over 10 seeds; measured 2-5 %), while dropping the weights'
    gradient at resampling (``"none"``) is biased (measured about 40 %)."""
    good = _rel_errors(40, range(10), resample_gradient="stop_gradient")
    assert np.median(good) < 0.2, good
    bad = _rel_errors(40, range(2), resample_gradient="none")
    assert np.median(bad) > 0.25, bad


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_soft_resampling_score_is_close_on_a_short_run():
    errs = _rel_errors(15, range(5), resample_gradient="soft")
    assert np.median(errs) < 0.2, errs


def test_resample_gradient_option_is_checked():
    with pytest.raises(ValueError, match="resample_gradient"):
        js.FastSLAM(Translate(), Relative(), 3, resample_gradient="magic")
    with pytest.raises(ValueError, match="soft_alpha"):
        js.FastSLAM(Translate(), Relative(), 3, resample_gradient="soft", soft_alpha=0.0)
