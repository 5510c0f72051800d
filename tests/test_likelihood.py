"""The likelihood of all observations (`EKFInfo.scan_loglik`, `jaxslam.tuning.innovation_nll`):
its formula against numpy, its gradient against finite differences, and the property it exists
for: nearest-neighbour tuning on simulated runs recovers the true noise from any start."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import tuning as jt
from jaxslam.filters import mixture_loglik


def _np_mixture(nd, active, valid, log_kappa):
    """sum_m log(kappa + sum_j N_mj) in plain numpy (2-d observations)."""
    total = 0.0
    for m in range(nd.shape[0]):
        if not valid[m]:
            continue
        dens = math.exp(log_kappa) + sum(
            math.exp(-0.5 * nd[m, j]) / (2 * math.pi) for j in range(nd.shape[1]) if active[j]
        )
        total += math.log(dens)
    return total


def test_mixture_loglik_is_the_numpy_mixture():
    rng = np.random.default_rng(0)
    nd = rng.uniform(-8.0, 40.0, (5, 7))
    active = np.array([1, 0, 1, 1, 0, 1, 1], bool)
    valid = np.array([1, 1, 0, 1, 1], bool)
    for log_kappa in (-5.5, 2.0):
        got = float(mixture_loglik(jnp.asarray(nd), active, valid, log_kappa, 2))
        np.testing.assert_allclose(got, _np_mixture(nd, active, valid, log_kappa), rtol=1e-12)
    # no mapped landmark: every valid observation has the clutter density
    none = float(mixture_loglik(jnp.asarray(nd), np.zeros(7, bool), valid, -5.5, 2))
    np.testing.assert_allclose(none, -5.5 * valid.sum(), rtol=1e-12)


@pytest.fixture(scope="module")
def one_epoch():
    """The predicted state and measurements of the reference loop's epoch 60 (a few mapped
    landmarks and some observations of new ones), for the EKF's update."""
    scn = js.scenarios.loop()
    data = js.simulate(jr.key(1), scn)
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    pose0 = jnp.asarray(scn.params["start_pose"])
    k = 60
    head = jax.tree.map(lambda a: a[:k], data.measurements)
    tr = jax.jit(lambda m: js.run_filter(filt, scn.noise(), m, init_pose=pose0))(head)
    meas = jax.tree.map(lambda a: a[k], data.measurements)
    state = eqx.filter_jit(filt.predict)(tr.final_state, scn.noise(), meas.controls, meas.dt)
    return scn, filt, state, meas


def _np_scan_loglik(filt, state, meas, R, assoc, loglik, log_kappa):
    """The scan likelihood from the update's decisions and joint density, with every other
    observation's mixture computed here in numpy from the predicted map."""
    sensor = filt.sensor
    x, P = np.asarray(state.mean), np.asarray(filt.exposed(state).cov)
    active = np.asarray(state.active)
    pose = x[:3]
    total = float(loglik)
    for m in range(meas.z.shape[0]):
        if not meas.valid[m] or assoc[m] >= 0:
            continue
        dens = math.exp(log_kappa)
        for j in np.flatnonzero(active):
            lm = x[3 + 2 * j : 5 + 2 * j]
            zhat = np.asarray(sensor(jnp.asarray(pose), jnp.asarray(lm)))
            Hv, Hf = (np.asarray(a) for a in sensor.jacobians(jnp.asarray(pose), jnp.asarray(lm)))
            H = np.zeros((2, x.shape[0]))
            H[:, :3], H[:, 3 + 2 * j : 5 + 2 * j] = Hv, Hf
            S = H @ P @ H.T + R
            nu = np.asarray(meas.z[m]) - zhat
            nu[1] = (nu[1] + math.pi) % (2 * math.pi) - math.pi
            q = nu @ np.linalg.solve(S, nu)
            dens += math.exp(-0.5 * q) / (2 * math.pi * math.sqrt(np.linalg.det(S)))
        total += math.log(dens)
    return total


def test_scan_loglik_adds_every_observation_not_updated(one_epoch):
    scn, filt, state, meas = one_epoch
    noise = scn.noise()
    _, info = eqx.filter_jit(filt.update)(state, noise, meas)
    assoc = np.asarray(info.assoc)
    assert np.sum(np.asarray(meas.valid) & (assoc < 0)) >= 1  # the property needs one
    log_kappa = -math.log(filt.sensor.footprint())
    R = np.diag(np.asarray(noise.obs_std) ** 2)
    want = _np_scan_loglik(filt, state, meas, R, assoc, info.loglik, log_kappa)
    np.testing.assert_allclose(float(info.scan_loglik), want, rtol=1e-10)
    # known ids: the joint density plus the new-landmark density of each first sighting
    known = js.EKFSLAM.from_scenario(scn, association="known", capacity=filt.capacity)
    _, ki = eqx.filter_jit(known.update)(state, noise, meas)
    n_new = int(np.sum(np.asarray(meas.valid) & (np.asarray(ki.assoc) < 0)))
    np.testing.assert_allclose(
        float(ki.scan_loglik), float(ki.loglik) + n_new * log_kappa, rtol=1e-12
    )
    # a stated clutter density replaces the footprint's
    dense = js.EKFSLAM.from_scenario(
        scn, association=js.filters.NearestNeighbour(4.0, 25.0, clutter_density=0.5)
    )
    _, di = eqx.filter_jit(dense.update)(state, noise, meas)
    want = _np_scan_loglik(dense, state, meas, R, assoc, info.loglik, math.log(0.5))
    np.testing.assert_allclose(float(di.scan_loglik), want, rtol=1e-10)


def test_clutter_density_must_be_positive():
    with pytest.raises(ValueError, match="clutter_density must be finite and > 0"):
        js.filters.NearestNeighbour(clutter_density=0.0)
    with pytest.raises(ValueError, match="clutter_density must be finite and > 0"):
        js.filters.Known(clutter_density=float("nan"))


def test_the_nn_likelihood_gradient_matches_finite_differences():
    """The gradient of the nearest-neighbour likelihood (the joint density of the updates and
    the mixture of the others) against central differences, at a point where no decision
    flips within the step."""
    scn = js.scenarios.loop()
    data = jax.tree.map(lambda a: a[:, :120], jt.simulate_runs(jr.key(2), scn, 2))
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    pose0 = jnp.asarray(scn.params["start_pose"])
    p0 = scn.noise()

    def f(x):
        p = js.NoiseParams(x[:2], x[2:])
        return jt.innovation_nll(filt, p, data, init_pose=pose0, checkpoint_every=None)

    x0 = jnp.concatenate([p0.log_control_std, p0.log_obs_std]) + jnp.array([0.1, -0.2, 0.2, 0.1])
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    fj = jax.jit(f)
    h = 1e-5
    fd = np.array(
        [(float(fj(x0.at[i].add(h))) - float(fj(x0.at[i].add(-h)))) / (2 * h) for i in range(4)]
    )
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-4)


# -- recovery under nearest neighbour ------------------------------------------------------------

RUNS, EPOCHS = 4, 500
TRUE_FACTORS = np.array([1.6, 0.6, 0.6, 1.6])  # the truth: the reference sigmas x these


@pytest.fixture(scope="module")
def nn_problem():
    scn = js.scenarios.loop()
    d = scn.noise()
    ref = np.r_[np.asarray(d.control_std), np.asarray(d.obs_std)]
    truth = ref * TRUE_FACTORS
    true = js.NoiseParams.from_std(truth[:2], truth[2:])
    data = jt.simulate_runs(jr.key(0), scn, RUNS, noise=true)
    data = jax.tree.map(lambda a: a[:, :EPOCHS], data)
    filt = js.EKFSLAM.from_scenario(scn, association="nn")  # the reference gates 4 / 25
    return scn, data, filt, ref, truth


STARTS = {
    "reference": None,  # the reference simulator's sigmas
    "x1/3": np.full(4, 1 / 3),
    "x3": np.full(4, 3.0),
    "mixed": np.array([3.0, 1 / 3, 1 / 3, 3.0]),
}


def _recover(nn_problem, start):
    scn, data, filt, ref, truth = nn_problem
    s = ref if STARTS[start] is None else truth * STARTS[start]
    res = jt.fit(
        filt,
        js.NoiseParams.from_std(s[:2], s[2:]),
        data,
        init_pose=jnp.asarray(scn.params["start_pose"]),
        max_steps=60,
    )
    p = res.params.noise
    got = np.r_[np.asarray(p.control_std), np.asarray(p.obs_std)]
    return res, got / truth


@pytest.mark.slow
@pytest.mark.parametrize("start", STARTS)
def test_nn_tuning_recovers_the_truth_from_any_start(nn_problem, start):
    """Nearest neighbour at the reference gates, 4 runs of 500 epochs whose true sigmas are
    the reference's x (1.6, 0.6, 0.6, 1.6): from the reference sigmas and from x1/3, x3 and
    a mixed x3 / x1/3 start, BFGS on the likelihood of all observations converges to within
    10 % of the truth in every sigma (the likelihood with the filter's own gate 4 ends
    between 0.36x and 2.3x the true steering sigma from these starts; the likelihood of the
    accepted observations alone, between 0.19x and 7x; `experiments/likelihood_forms.py`)."""
    res, ratio = _recover(nn_problem, start)
    assert res.success, res.message
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


class _NoFootprint(js.RangeBearing):
    """A user's sensor that defines no footprint."""

    def footprint(self):
        return None


def test_a_sensor_without_footprint_filters_and_tuning_says_what_it_needs(one_epoch):
    scn, filt, state, meas = one_epoch
    sensor = _NoFootprint(filt.sensor.max_range, filt.sensor.half_fov)
    nn = eqx.tree_at(lambda f: f.sensor, filt, sensor)
    _, info = eqx.filter_jit(nn.update)(state, scn.noise(), meas)
    _, ref = eqx.filter_jit(filt.update)(state, scn.noise(), meas)
    np.testing.assert_array_equal(info.assoc, ref.assoc)  # filtering is unchanged
    assert np.isnan(float(info.scan_loglik))
    known = eqx.tree_at(
        lambda f: f.sensor, js.EKFSLAM.from_scenario(scn, association="known"), sensor
    )
    data = jax.tree.map(lambda a: a[:, :20], jt.simulate_runs(jr.key(0), scn, 1))
    assert np.isfinite(float(jt.innovation_nll(known, scn.noise(), data, checkpoint_every=None)))
    with pytest.raises(ValueError, match="_NoFootprint defines no footprint"):
        jt.innovation_nll(nn, scn.noise(), data)
    dense = js.filters.NearestNeighbour(4.0, 25.0, clutter_density=1e-3)
    nn2 = eqx.tree_at(lambda f: f.sensor, js.EKFSLAM.from_scenario(scn, association=dense), sensor)
    assert np.isfinite(float(jt.innovation_nll(nn2, scn.noise(), data, checkpoint_every=None)))
