"""FastSLAM 1.0 / 2.0: exactness against a numpy 2x2 EKF, agreement with EKF-SLAM, weight
variance, Monte Carlo consistency, association, capacity and argument checks.

Compilation dominates the run time, so the tests share a few filter configurations (each
distinct ``(version, num_particles, association, capacity)`` compiles once).
"""

import math

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.stats import chi2  # noqa: E402

import jaxslam as js  # noqa: E402
from jaxslam.filters._association import DISCARDED, INVALID, NEW  # noqa: E402
from jaxslam.filters._fastslam import FastSLAM, FastSLAMInfo, FastSLAMState  # noqa: E402

# A small course: a 40 m square, with a few landmarks along the first leg (3-4 in view at a
# time) and some further away. The tests use prefixes of the first leg (a gentle start).
LANDMARKS = np.array(
    [[8.0, -8.0], [16.0, 9.0], [26.0, -9.0], [36.0, 8.0], [47.0, 20.0], [33.0, 47.0],
     [20.0, 33.0], [-7.0, 20.0]]
)  # fmt: skip
WAYPOINTS = np.array([[40.0, 0.0], [40.0, 40.0], [0.0, 40.0], [0.0, 0.0]])


RUNS, HORIZON, PARTICLES = 50, 15, 300  # the Monte Carlo study


@pytest.fixture(scope="module")
def scn():
    return js.Scenario.create(LANDMARKS, WAYPOINTS, loops=1)


@pytest.fixture(scope="module")
def runs(scn):
    """`RUNS` simulated runs of the whole course (one jitted call)."""
    simulate = eqx.filter_jit(jax.vmap(js.simulate, (0, None)))
    return simulate(jr.split(jr.key(11), RUNS), scn)


def _run(runs, r, k):
    """The measurements of the first `k` epochs of run `r`."""
    return jax.tree.map(lambda a: a[r, :k], runs.measurements)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# -- an independent numpy FastSLAM particle (one particle, no noise) -------------------------
def _np_bicycle(x, u, dt, wb):
    v, g = u
    return np.array(
        [
            x[0] + v * dt * np.cos(x[2] + g),
            x[1] + v * dt * np.sin(x[2] + g),
            _wrap(x[2] + v * dt * np.sin(g) / wb),
        ]
    )


def _np_observe(x, m):
    dx, dy = m[0] - x[0], m[1] - x[1]
    q = dx * dx + dy * dy
    d = np.sqrt(q)
    zhat = np.array([d, _wrap(np.arctan2(dy, dx) - x[2])])
    H = np.array([[dx / d, dy / d], [-dy / q, dx / q]])
    return zhat, H


def _np_particle(meas, R, wb, capacity):
    """Dead reckoning with the given controls, then per observation the plain 2x2 EKF
    ``S = H P H^T + R, K = P H^T S^-1, m += K nu, P = (I - K H) P`` or a new landmark from the
    inverse observation with ``G_z R G_z^T``. Returns per-epoch poses, maps, log-likelihoods,
    NIS and associations."""
    controls, dt = np.asarray(meas.controls), np.asarray(meas.dt)
    z, valid, ids = np.asarray(meas.z), np.asarray(meas.valid), np.asarray(meas.ids)
    K, S, _ = controls.shape
    M = z.shape[1]
    x = np.zeros(3)
    means, covs = np.zeros((capacity, 2)), np.zeros((capacity, 2, 2))
    active = np.zeros(capacity, bool)
    out = {k: [] for k in ("pose", "means", "covs", "active", "loglik", "nis", "assoc")}
    for k in range(K):
        for s in range(S):
            x = _np_bicycle(x, controls[k, s], dt[k, s], wb)
        loglik, nis, assoc = 0.0, np.zeros(M), np.full(M, INVALID)
        for m in range(M):
            if not valid[k, m]:
                continue
            j = ids[k, m]
            if active[j]:
                zhat, H = _np_observe(x, means[j])
                nu = z[k, m] - zhat
                nu[1] = _wrap(nu[1])
                Sm = H @ covs[j] @ H.T + R
                Kg = covs[j] @ H.T @ np.linalg.inv(Sm)
                means[j] = means[j] + Kg @ nu
                covs[j] = (np.eye(2) - Kg @ H) @ covs[j]
                nis[m] = nu @ np.linalg.solve(Sm, nu)
                loglik += -0.5 * nis[m] - 0.5 * np.log(np.linalg.det(Sm)) - np.log(2 * np.pi)
                assoc[m] = j
            else:
                r, b = z[k, m]
                a = x[2] + b
                means[j] = [x[0] + r * np.cos(a), x[1] + r * np.sin(a)]
                Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
                covs[j] = Gz @ R @ Gz.T
                active[j] = True
                assoc[m] = NEW
        for name, val in zip(out, (x, means, covs, active, loglik, nis, assoc), strict=True):
            out[name].append(np.copy(val))
    return {name: np.stack(v) for name, v in out.items()}


def _zero_control_noise(noise):
    return js.NoiseParams(jnp.full_like(noise.log_control_std, -jnp.inf), noise.log_obs_std)


_SAVE_STATE = js.SaveAt(state=True)


def _run_one_particle(scn, meas):
    """FastSLAM 1.0 with one particle and zero control noise: a deterministic particle."""
    params = _zero_control_noise(scn.noise())
    f = FastSLAM.from_scenario(scn, num_particles=1, version=1, association="known")
    tr = js.run_filter(f, params, meas, key=jr.key(1), saveat=_SAVE_STATE, throw=False)
    return f, params, tr


def test_one_particle_matches_numpy_ekf(scn, runs):
    K = 15
    meas = _run(runs, 0, K)
    f, params, tr = _run_one_particle(scn, meas)
    assert tr.result == js.RESULTS.successful
    ref = _np_particle(meas, np.asarray(params.R), scn.params["wheelbase"], f.capacity)
    st = tr.states
    assert isinstance(st, FastSLAMState) and isinstance(tr.info, FastSLAMInfo)
    assert st.poses.shape == (K, 1, 3) and st.covs.shape == (K, 1, f.capacity, 2, 2)
    np.testing.assert_allclose(st.poses[:, 0], ref["pose"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(st.active[:, 0], ref["active"])
    act = ref["active"]
    np.testing.assert_allclose(st.means[:, 0][act], ref["means"][act], rtol=0, atol=1e-9)
    np.testing.assert_allclose(st.covs[:, 0][act], ref["covs"][act], rtol=1e-8, atol=1e-14)
    np.testing.assert_array_equal(st.slot_id[:, 0][act], np.nonzero(act)[1])
    np.testing.assert_allclose(tr.info.loglik, ref["loglik"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tr.info.nis, ref["nis"], rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(tr.info.assoc, ref["assoc"])
    assert np.any(tr.info.assoc >= 0) and np.any(tr.info.assoc == NEW)  # both paths exercised
    # One particle: weight 1, never degenerate.
    np.testing.assert_allclose(st.log_weights, 0.0, atol=1e-12)
    np.testing.assert_allclose(tr.info.neff, 1.0)
    assert np.all(np.asarray(tr.info.distinct_ancestors) == 1)
    # The read-outs of one particle: its pose with zero covariance, its map.
    np.testing.assert_allclose(tr.pose, ref["pose"], atol=1e-9)
    np.testing.assert_allclose(tr.pose_cov, 0.0, atol=1e-20)
    (means, covs, active, _), mix = eqx.filter_jit(
        lambda st: (f.map_estimate(st), f.map_mixture(st))
    )(tr.final_state)
    np.testing.assert_allclose(means[act[-1]], ref["means"][-1][act[-1]], atol=1e-9)
    np.testing.assert_allclose(mix[0], means, atol=1e-12)
    np.testing.assert_allclose(mix[1], covs, atol=1e-14)
    np.testing.assert_array_equal(mix[2], active)


def test_known_ids_beyond_capacity_are_dropped(scn, runs):
    """Known association, slot = id: an id >= capacity cannot be stored and is reported."""
    K = 15
    meas = _run(runs, 0, K)
    k, m = 6, int(np.argmax(np.asarray(meas.valid[6])))
    ids = meas.ids.at[k, m].set(len(LANDMARKS) + 2)
    bad = js.Measurements(meas.controls, meas.dt, meas.z, meas.valid, ids, meas.heading)
    _, _, tr = _run_one_particle(scn, bad)
    assert tr.result == js.RESULTS.capacity_exceeded
    assert int(tr.final_state.dropped) == 1
    assert int(tr.info.assoc[k, m]) == js.filters.DROPPED


def _np_information_proposal(x, Pv, means, covs, z, R):
    """The FastSLAM 2.0 proposal of Montemerlo et al. 2003 verbatim (information form), re-linearised after each landmark."""
    x, Pv = np.array(x), np.array(Pv)
    for m, C, zm in zip(means, covs, z, strict=True):
        dx, dy = m[0] - x[0], m[1] - x[1]
        q = dx * dx + dy * dy
        Hf = np.array([[dx, dy], [-dy / np.sqrt(q), dx / np.sqrt(q)]]) / np.sqrt(q)
        Hv = np.concatenate([-Hf, [[0.0], [-1.0]]], axis=1)
        nu = zm - np.array([np.sqrt(q), _wrap(np.arctan2(dy, dx) - x[2])])
        nu[1] = _wrap(nu[1])
        Sinv = np.linalg.inv(Hf @ C @ Hf.T + R)
        Pv = np.linalg.inv(Hv.T @ Sinv @ Hv + np.linalg.inv(Pv))
        x = x + Pv @ Hv.T @ Sinv @ nu
        x[2] = _wrap(x[2])
    return x, Pv


def test_fastslam2_proposal_matches_information_form():
    from scipy.stats import multivariate_normal

    f = FastSLAM(js.Bicycle(4.0), js.RangeBearing(), 3, num_particles=1, version=2)
    x_pred = np.array([2.0, 1.0, 3.1])  # near the heading wrap
    A = np.array([[0.2, 0.03, 0.01], [0.0, 0.15, -0.02], [0.0, 0.0, 0.04]])
    P_pred = A @ A.T
    lm = np.array([[-8.0, 3.0], [-6.0, -4.0], [-15.0, 2.0]])
    covs = np.array(
        [[[0.3, 0.1], [0.1, 0.2]], [[0.05, 0.0], [0.0, 0.08]], [[1.0, -0.2], [-0.2, 0.5]]]
    )
    R = np.diag([0.1, np.deg2rad(1.0)]) ** 2
    true = np.array([2.3, 0.8, -3.12])
    rng = np.random.default_rng(0)
    slots = np.array([0, 2, 1, 1])
    upd = np.array([True, True, False, True])
    z = np.stack([_np_observe(true, lm[j])[0] for j in slots]) + rng.normal(0, 0.05, (4, 2))
    eps = np.concatenate([np.zeros((1, 3)), np.eye(3), rng.standard_normal((2, 3))])

    def sample(e, upd):
        args = (x_pred, P_pred, lm, covs, z, slots, upd, R)
        return f.proposal.sample(f.sensor, e, *map(jnp.asarray, args))

    x_s, log_ratio = jax.jit(jax.vmap(sample, (0, None)))(eps, upd)
    x_s, log_ratio = np.asarray(x_s), np.asarray(log_ratio)
    mean, Pv = _np_information_proposal(x_pred, P_pred, lm[slots[upd]], covs[slots[upd]], z[upd], R)
    np.testing.assert_allclose(x_s[0], mean, atol=1e-10)
    L = x_s[1:4] - x_s[0]
    L[:, 2] = _wrap(L[:, 2])
    np.testing.assert_allclose(L.T @ L, Pv, rtol=1e-8, atol=1e-14)  # x_s = mean + chol(Pv) eps
    for xs, lr in zip(x_s, log_ratio, strict=True):
        d_prior, d_prop = xs - x_pred, xs - mean
        d_prior[2], d_prop[2] = _wrap(d_prior[2]), _wrap(d_prop[2])
        expect = multivariate_normal(np.zeros(3), P_pred).logpdf(d_prior) - multivariate_normal(
            np.zeros(3), Pv
        ).logpdf(d_prop)
        np.testing.assert_allclose(lr, expect, rtol=1e-9, atol=1e-9)
    # No re-observed landmark: the proposal is the prior and the weight factor is 1.
    x_s, log_ratio = jax.jit(jax.vmap(sample, (0, None)))(eps, np.zeros(4, bool))
    np.testing.assert_allclose(x_s[0], x_pred, atol=1e-12)
    np.testing.assert_allclose(log_ratio, 0.0, atol=1e-12)


# -- Monte Carlo: consistency, agreement with EKF-SLAM, FastSLAM 2.0 against 1.0 ----------------
COMPARE = 10  # runs on which FastSLAM 2.0 is compared with EKF-SLAM and FastSLAM 1.0


@eqx.filter_jit
def _run_batch(filt, noise, meas, keys):
    """`run_filter` vmapped over runs (``keys=None``: a filter that does not sample). One
    compilation per filter configuration and data shape, shared by the fixtures below."""
    if keys is None:
        return jax.vmap(lambda m: js.run_filter(filt, noise, m, throw=False))(meas)
    return jax.vmap(lambda m, k: js.run_filter(filt, noise, m, key=k, throw=False))(meas, keys)


def _study_filters(scn):
    fs = {
        v: FastSLAM.from_scenario(scn, num_particles=PARTICLES, version=v, association="known")
        for v in (1, 2)
    }
    return fs, js.EKFSLAM.from_scenario(scn, association="known")


@pytest.fixture(scope="module")
def monte_carlo(scn, runs):
    """FastSLAM 2.0 over `RUNS` runs; EKF-SLAM and FastSLAM 1.0 on the first `COMPARE` of them,
    all with known association."""
    meas = jax.tree.map(lambda a: a[:, :HORIZON], runs.measurements)
    truth = jax.tree.map(lambda a: a[:, :HORIZON], runs.truth)
    noise = scn.noise()
    keys = jr.split(jr.key(12), RUNS)
    fs, ekf = _study_filters(scn)
    first = lambda tr: jax.tree.map(lambda a: a[:COMPARE], tr)
    out = {"truth": truth}
    out[2] = _run_batch(fs[2], noise, meas, keys)
    out[1] = first(_run_batch(fs[1], noise, meas, keys))
    out["ekf"] = first(_run_batch(ekf, noise, meas, None))
    for tr in out.values():
        if isinstance(tr, js.Trace):
            assert np.all(np.asarray(tr.result._value) == js.RESULTS.successful._value)
    return out


def _pose_nees(truth, tr):
    e = np.array(truth.pose - tr.pose)
    e[..., 2] = _wrap(e[..., 2])
    return np.einsum("...i,...ij,...j->...", e, np.linalg.inv(np.asarray(tr.pose_cov)), e)


@pytest.mark.slow  # a Monte Carlo study: the slow tier (pytest -m slow)
def test_fastslam2_pose_nees_consistent(monte_carlo):
    anees = _pose_nees(monte_carlo["truth"], monte_carlo[2]).mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * RUNS) / RUNS
    assert lo < anees.mean() < hi, (anees, lo, hi)
    assert np.mean((anees > lo) & (anees < hi)) >= 0.8, (anees, lo, hi)


@pytest.mark.slow  # a Monte Carlo study: the slow tier (pytest -m slow)
def test_fastslam2_approaches_ekf(monte_carlo):
    ekf = monte_carlo["ekf"]
    fs = jax.tree.map(lambda a: a[:COMPARE], monte_carlo[2])
    d = np.array(fs.pose - ekf.pose)
    d[..., 2] = _wrap(d[..., 2])
    P = np.asarray(ekf.pose_cov)
    maha = np.einsum("...i,...ij,...j->...", d, np.linalg.inv(P), d)
    assert maha.mean() < 0.05, maha.mean()
    # Covariances agree: generalised eigenvalues of (P_fastslam, P_ekf) near 1.
    Li = np.linalg.inv(np.linalg.cholesky(P))
    ev = np.linalg.eigvalsh(Li @ np.asarray(fs.pose_cov) @ np.swapaxes(Li, -1, -2))
    assert abs(np.log(ev).mean()) < 0.15, np.log(ev).mean()
    assert np.mean((ev > 0.5) & (ev < 2.0)) > 0.95


@pytest.mark.slow  # a Monte Carlo study: the slow tier (pytest -m slow)
def test_fastslam2_has_lower_weight_variance(monte_carlo):
    infos = {1: monte_carlo[1].info, 2: jax.tree.map(lambda a: a[:COMPARE], monte_carlo[2].info)}
    neff = {v: np.asarray(info.neff) for v, info in infos.items()}
    resampled = {v: np.asarray(info.resampled) for v, info in infos.items()}
    # Higher N_eff (lower weight variance) on every run, and fewer resamplings.
    assert np.all(neff[2].mean(axis=1) > neff[1].mean(axis=1)), (neff[1], neff[2])
    assert neff[2].mean() > 1.05 * neff[1].mean(), (neff[1].mean(), neff[2].mean())
    assert resampled[2].mean() < 0.8 * resampled[1].mean()
    for v, info in infos.items():
        assert np.all((neff[v] >= 1 - 1e-9) & (neff[v] <= PARTICLES + 1e-6))
        np.testing.assert_array_equal(resampled[v], neff[v] < 0.75 * PARTICLES)
        d = np.asarray(info.distinct_ancestors)
        assert np.all(np.diff(d, axis=-1) <= 0) and np.all(d >= 1)
        assert np.all(np.isfinite(np.asarray(info.loglik)))


# -- dead reckoning: nothing observed ----------------------------------------------------------
@pytest.fixture(scope="module")
def dead_reckoning(scn, runs):
    """The study's runs with every observation marked invalid: nothing is ever observed, the
    weights stay uniform, FastSLAM 1.0's particles are a sample of the motion model (each
    particle draws its own control noise at every control step) and 2.0's a sample of the
    linearised prediction. FastSLAM 1.0 and 2.0 with `PARTICLES` particles and EKF-SLAM (then
    prediction only) on the same data; the shapes and filters of `monte_carlo`, so nothing is
    compiled again."""
    meas = jax.tree.map(lambda a: a[:, :HORIZON], runs.measurements)
    meas = eqx.tree_at(lambda m: m.valid, meas, jnp.zeros_like(meas.valid))
    noise = scn.noise()
    keys = jr.split(jr.key(13), RUNS)
    fs, ekf = _study_filters(scn)
    out = {"truth": jax.tree.map(lambda a: a[:, :HORIZON], runs.truth)}
    out["ekf"] = _run_batch(ekf, noise, meas, None)
    for v in (1, 2):
        out[v] = _run_batch(fs[v], noise, meas, keys)
    return out


@pytest.mark.slow  # a Monte Carlo study: the slow tier (pytest -m slow)
@pytest.mark.parametrize("version", [1, 2])
def test_dead_reckoning_is_the_motion_model(dead_reckoning, version):
    """The particle cloud's weighted mean and covariance are the EKF prediction's up to the
    sampling error of `PARTICLES` particles, and the average pose NEES is inside the 95 % band.
    Control noise drawn once per epoch instead of once per control step (8 times the variance),
    shared between particles or mis-scaled, or weights that move without observations, fail
    here."""
    tr, ekf = dead_reckoning[version], dead_reckoning["ekf"]
    assert np.all(np.asarray(tr.result._value) == js.RESULTS.successful._value)
    info = tr.info
    np.testing.assert_allclose(info.neff, PARTICLES, rtol=1e-9)
    assert not np.any(np.asarray(info.resampled))
    np.testing.assert_array_equal(info.distinct_ancestors, PARTICLES)
    # Mean against the EKF prediction: chi2_3 / PARTICLES sampling error (mean 0.01). FastSLAM
    # 1.0 also has the motion model's true nonlinear mean (E cos(G + e) = cos(G) exp(-s^2 / 2):
    # 1.2 cm behind the EKF's after the 9 m here, about 0.1 sd along the track).
    P = np.asarray(ekf.pose_cov)
    d = np.array(tr.pose - ekf.pose)
    d[..., 2] = _wrap(d[..., 2])
    maha = np.einsum("...i,...ij,...j->...", d, np.linalg.inv(P), d)
    assert maha.mean() < 0.05, maha.mean()
    assert np.all(maha < 0.5), maha.max()
    # Covariance: generalised eigenvalues of (P_particles, P_ekf) near 1 (sample-covariance
    # eigenvalues of P particles spread by about 2 sqrt(3 / P) = 0.2 either way).
    Li = np.linalg.inv(np.linalg.cholesky(P))
    ev = np.linalg.eigvalsh(Li @ np.asarray(tr.pose_cov) @ np.swapaxes(Li, -1, -2))
    assert abs(np.log(ev).mean()) < 0.03, np.log(ev).mean()
    assert np.all(np.abs(np.log(ev)) < 0.4), np.abs(np.log(ev)).max()
    # Consistency against the truth.
    anees = _pose_nees(dead_reckoning["truth"], tr).mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * RUNS) / RUNS
    assert lo < anees.mean() < hi, (anees, lo, hi)
    assert np.mean((anees > lo) & (anees < hi)) >= 0.8, (anees, lo, hi)


# -- nearest-neighbour association, per particle; capacity overflow ----------------------------
def test_nearest_neighbour_association_and_overflow(scn, runs):
    K = 40
    meas = _run(runs, 1, K)
    cap = 3  # fewer slots than landmarks: the fourth landmark overflows
    f = FastSLAM.from_scenario(scn, capacity=cap, num_particles=20, version=1, association="nn")
    tr = js.run_filter(f, scn.noise(), meas, key=jr.key(4), throw=False)
    assert tr.result == js.RESULTS.capacity_exceeded
    st = tr.final_state
    assert int(st.dropped) > 0 and np.all(np.asarray(st.active))
    assoc, expected, valid = map(np.asarray, (tr.info.assoc, tr.info.expected, meas.valid))
    ids = np.asarray(meas.ids)
    # Every observation of a mapped landmark is associated with its slot; new ones are NEW or
    # DROPPED; invalid slots are INVALID.
    mapped = valid & (expected >= 0)
    assert mapped.sum() > 50
    # The reference gate (NIS < 4) rejects ~13.5% of the true pairings as ambiguous
    # (DISCARDED); no observation is ever paired with the wrong landmark.
    got = assoc[mapped]
    ok = got == expected[mapped]
    assert np.all(ok | (got == DISCARDED)), (got, expected[mapped])
    assert ok.mean() > 0.7, ok.mean()
    np.testing.assert_array_equal(assoc[~valid], INVALID)
    first = valid & (expected == NEW)
    assert set(np.unique(assoc[first])) <= {NEW, js.filters.DROPPED}
    assert np.any(assoc[first] == js.filters.DROPPED)
    # Each particle's slots hold distinct landmarks, created in order of first sighting.
    sid = np.asarray(st.slot_id)
    order = [i for i in dict.fromkeys(ids[valid].tolist())][:cap]
    np.testing.assert_array_equal(sid, np.broadcast_to(order, sid.shape))
    np.testing.assert_allclose(f.map_estimate(st)[0], LANDMARKS[order], atol=1.0)


# -- spatial gating (candidates) -----------------------------------------------------------------
def _np_nis(pose, P, m, C, z, R):
    """NIS of observation `z` against landmark `m` (covariance `C`) from `pose` with pose
    covariance `P`, in plain numpy: ``S = H_f C H_f^T + R + H_v P H_v^T``."""
    d = m - pose[:2]
    q = d @ d
    r = np.sqrt(q)
    Hf = np.array([[d[0] / r, d[1] / r], [-d[1] / q, d[0] / q]])
    Hv = np.hstack([-Hf, [[0.0], [-1.0]]])
    S = Hf @ C @ Hf.T + R + Hv @ P @ Hv.T
    nu = z - np.array([r, np.arctan2(d[1], d[0]) - pose[2]])
    nu[1] = _wrap(nu[1])
    return nu @ np.linalg.solve(S, nu), S, nu


def test_could_match_never_rules_out_a_pair_inside_the_gate():
    """`RangeBearing.could_match` may only rule out pairs whose NIS is above the gate: checked
    against the numpy NIS on random maps and on pairs placed just inside the gate (NIS = 0.999
    gate, in every direction), with wide and narrow landmark and pose covariances; and it does
    rule out most of a spread-out map."""
    rng = np.random.default_rng(3)
    sensor, gate = js.RangeBearing(max_range=80.0), 25.0
    R = np.diag([0.5**2, np.deg2rad(1.5) ** 2])
    match = jax.jit(sensor.could_match, static_argnums=6)
    kept = total = boundary = 0
    for trial in range(60):
        pose = np.array([*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi)])
        scale = rng.choice([1e-3, 0.1, 1.0])
        A = rng.normal(size=(3, 3)) * scale
        P = A @ A.T * (trial % 3 > 0)  # FastSLAM 1.0's zero pose covariance too
        N, M = 40, 12
        means = pose[:2] + rng.uniform(-70, 70, (N, 2))
        means[0] = pose[:2] + rng.normal(size=2) * 0.5  # near the sensor
        B = rng.normal(size=(N, 2, 2)) * rng.choice([0.01, 0.3, 3.0], (N, 1, 1))
        covs = B @ np.swapaxes(B, 1, 2) + 1e-6 * np.eye(2)
        # Observations: some just inside the gate of a landmark, the rest anywhere in range.
        z = np.column_stack([rng.uniform(0.5, 80, M), rng.uniform(-np.pi, np.pi, M)])
        targets = rng.choice(N, M // 2, replace=False)
        for i, n in enumerate(targets):
            _, S, _ = _np_nis(pose, P, means[n], covs[n], np.zeros(2), R)
            u = rng.normal(size=2)
            u *= np.sqrt(0.999 * gate) / np.sqrt(u @ np.linalg.solve(S, u))
            d = means[n] - pose[:2]
            zhat = np.array([np.hypot(*d), np.arctan2(d[1], d[0]) - pose[2]])
            z[i] = zhat + u
            z[i, 1] = _wrap(z[i, 1])
            z[i, 0] = abs(z[i, 0])
        near = np.asarray(match(pose, P, means, covs, z, R, gate))
        for mi in range(M):
            for n in range(N):
                nis = _np_nis(pose, P, means[n], covs[n], z[mi], R)[0]
                if nis < gate:
                    assert near[mi, n], (trial, mi, n, nis)
                    boundary += nis > 0.99 * gate
        if scale < 0.01:  # a pose known to within centimetres and a few degrees
            kept += near.sum()
            total += near.size
    assert boundary > 100  # the pairs at the gate's edge were reached
    assert kept / total < 0.2, kept / total  # and most of the map is ruled out


@pytest.mark.slow  # three compiles; the named-batch test below covers both paths by default
@pytest.mark.parametrize("version", [1, 2])
def test_candidate_gating_changes_nothing(scn, runs, version):
    """With nearest neighbour, examining only the candidate slots (`candidates=K`) gives the
    same run as examining every slot: K = 32 keeps the gated path in every
    epoch (at most 8 landmarks), K = 1 falls back to every slot in most of them."""
    meas = _run(runs, 2, 45)
    noise = scn.noise()

    def run(K):
        f = FastSLAM.from_scenario(
            scn, capacity=160, num_particles=16, version=version, candidates=K
        )
        assert f.candidates == K
        return js.run_filter(f, noise, meas, key=jr.key(9), throw=False)

    ref = run(None)
    assert ref.result == js.RESULTS.successful
    assert int(np.sum(np.asarray(ref.info.assoc) >= 0)) > 40  # re-observations happened
    for K in (32, 1):
        tr = run(K)
        _assert_same_run(ref, tr)


def test_candidate_gating_under_a_named_batch(scn, runs):
    """Under ``vmap`` with the runs axis named `RUN_AXIS` (as `js.montecarlo`'s), the
    fallback to every slot is one decision for the batch: runs that would not need it in an
    epoch get it anyway, and the results are those of each run alone. With 2 candidates both
    paths run: 5 of the 30 epochs are gated, the others fall back."""
    meas = jax.tree.map(lambda a: a[:3, :30], runs.measurements)
    noise = scn.noise()

    def batch(K):
        f = FastSLAM.from_scenario(scn, capacity=160, num_particles=8, candidates=K)
        one = lambda m, k: js.run_filter(f, noise, m, key=k, throw=False)  # noqa: E731
        return eqx.filter_jit(jax.vmap(one, axis_name=js.RUN_AXIS))(meas, jr.split(jr.key(2), 3))

    _assert_same_run(batch(None), batch(2))


def _assert_same_run(ref, got):
    """Two traces of one run from different programs: XLA may fuse and vectorise the same
    arithmetic differently, so the floats agree to rounding; the decisions (associations,
    resampling, lineages, the map's slots) bit for bit."""
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10)
        else:
            np.testing.assert_array_equal(b, a)


def test_candidates_default_and_scope(scn):
    args = (js.Bicycle(), js.RangeBearing())
    assert FastSLAM(*args, 256).candidates == 64  # "auto": 64 from 256 slots
    assert FastSLAM(*args, 255).candidates is None  # a small map: every slot
    assert FastSLAM(*args, 256, candidates=None).candidates is None
    assert FastSLAM(*args, 10, candidates=10).candidates is None  # K >= N: nothing to skip
    assert FastSLAM(*args, 500, association="known").candidates is None  # slot = id


# -- argument checks -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_particles": 0}, "num_particles"),
        ({"num_particles": -5}, "num_particles"),
        ({"num_particles": 2.5}, "num_particles"),
        ({"num_particles": True}, "num_particles"),
        ({"resample_threshold": 0.0}, "resample_threshold"),
        ({"resample_threshold": 1.5}, "resample_threshold"),
        ({"resample_threshold": -0.2}, "resample_threshold"),
        ({"resample_threshold": math.nan}, "resample_threshold"),
        ({"version": 3}, "version"),
        ({"association": "jcbb"}, "association"),
        ({"resample": "optimal"}, "resample"),
        ({"capacity": 0}, "capacity"),
        ({"gate_accept": 30.0, "gate_new": 25.0}, "gate"),
        ({"candidates": 0}, "candidates"),
        ({"candidates": -3}, "candidates"),
        ({"candidates": 2.5}, "candidates"),
        ({"candidates": True}, "candidates"),
        ({"candidates": "many"}, "candidates"),
    ],
)
def test_bad_arguments(scn, kwargs, match):
    with pytest.raises(ValueError, match=match):
        FastSLAM.from_scenario(scn, **kwargs)


def test_the_proposal_is_a_class_that_version_names(scn):
    from jaxslam.filters._proposal import MotionProposal, OptimalProposal

    args = (js.Bicycle(), js.RangeBearing(), 4)
    assert FastSLAM(*args).proposal == OptimalProposal() and FastSLAM(*args).version == 2
    one = FastSLAM(*args, version=1)
    assert one.proposal == MotionProposal() and one == FastSLAM(*args, proposal=MotionProposal())
    assert FastSLAM(*args, version=1, proposal=MotionProposal()).version == 1
    with pytest.raises(ValueError, match="disagree"):
        FastSLAM(*args, version=2, proposal=MotionProposal())
    with pytest.raises(TypeError, match="AbstractProposal"):
        FastSLAM(*args, proposal="optimal")
    # The motion model's proposal leaves the predicted pose as it is, with weight factor 1.
    pose = jnp.array([1.0, 2.0, 0.3])
    x, lr = MotionProposal().sample(js.RangeBearing(), jnp.ones(3), pose, *[None] * 7)
    np.testing.assert_array_equal(x, pose)
    assert float(lr) == 0.0
    # Only the optimal proposal adds the pose's uncertainty to an innovation covariance.
    S, Hv, Pv = jnp.eye(2), jnp.ones((2, 3)), jnp.eye(3)
    np.testing.assert_array_equal(MotionProposal().innovation_covariance(S, Hv, Pv), S)
    np.testing.assert_allclose(OptimalProposal().innovation_covariance(S, Hv, Pv), S + 3.0)


def test_needs_key(scn, runs):
    f = FastSLAM.from_scenario(scn, num_particles=4)
    assert f.needs_key
    meas = _run(runs, 0, 2)
    with pytest.raises(ValueError, match="key"):
        js.run_filter(f, scn.noise(), meas)
