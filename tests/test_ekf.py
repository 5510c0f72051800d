"""EKF-SLAM against an independent numpy implementation, a closed-form linear-Gaussian
solution, and the tutorial's convergence properties."""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import linear_models
import numpy as np
import numpy_reference as ref
import pytest
from linear_models import Relative, Translate

import jaxslam as js

WB, DT = 4.0, 0.025
Q = np.diag([0.3**2, np.deg2rad(3.0) ** 2])
R = np.diag([0.1**2, np.deg2rad(1.0) ** 2])
NOISE = js.NoiseParams.from_std(control=np.sqrt(np.diag(Q)), obs=np.sqrt(np.diag(R)))


def random_state(rng, n_active, capacity):
    """A random EKF state with `n_active` landmarks ahead of the vehicle and a random SPD cov."""
    n = 3 + 2 * n_active
    xv = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
    lms = []
    for _ in range(n_active):
        r, b = rng.uniform(5, 25), rng.uniform(-1.2, 1.2)
        lms.append(xv[:2] + r * np.array([np.cos(xv[2] + b), np.sin(xv[2] + b)]))
    x = np.concatenate([xv, np.ravel(lms)])
    A = rng.normal(size=(n, n)) * 0.3
    P = A @ A.T + 0.05 * np.eye(n)
    N = capacity
    mean = np.zeros(3 + 2 * N)
    mean[:n] = x
    cov = np.zeros((3 + 2 * N, 3 + 2 * N))
    cov[:n, :n] = P
    state = js.EKFState(
        mean=jnp.asarray(mean),
        cov=jnp.asarray(cov),
        active=jnp.arange(N) < n_active,
        slot_id=jnp.where(jnp.arange(N) < n_active, jnp.arange(N), -1).astype(jnp.int32),
        dropped=jnp.int32(0),
        bad_data=jnp.bool_(False),
    )
    return x, P, state


def epoch(z, valid, ids):
    M = len(valid)
    return js.Measurements(
        controls=jnp.zeros((8, 2)),
        dt=jnp.full(8, DT),
        z=jnp.asarray(z, float).reshape(M, 2),
        valid=jnp.asarray(valid),
        ids=jnp.asarray(ids, jnp.int32),
        heading=jnp.zeros(()),
    )


# The filter's steps compiled whole (one program per filter configuration, shared by the cases
# below), rather than run eagerly one operation at a time.
@eqx.filter_jit
def _update(ekf, state, meas):
    return ekf.update(state, NOISE, meas)


@eqx.filter_jit
def _predict(ekf, state, controls, dt):
    return ekf.predict(state, NOISE, controls, dt)


@pytest.mark.parametrize("seed", range(4))
def test_predict_equals_naive_dense_formula(seed):
    rng = np.random.default_rng(seed)
    x, P, state = random_state(rng, 4, 6)
    ekf = js.EKFSLAM(js.Bicycle(WB), js.RangeBearing(), 6)
    controls = np.stack([rng.uniform(2, 4, 8), rng.uniform(-0.5, 0.5, 8)], axis=1)
    out = _predict(ekf, state, jnp.asarray(controls), jnp.full(8, DT))
    for u in controls:
        x, P = ref.ekf_predict(x, P, u, Q, DT, WB)
    n = len(x)
    np.testing.assert_allclose(out.mean[:n], x, atol=1e-10)
    np.testing.assert_allclose(out.cov[:n, :n], P, atol=1e-10)
    assert np.all(np.asarray(out.cov)[n:, :] == 0)  # unused slots untouched


@pytest.mark.parametrize("form", ["cholesky", "joseph"])
@pytest.mark.parametrize("mode", ["batch", "sequential"])
@pytest.mark.parametrize("seed", range(3))
def test_update_and_augment_equal_numpy_reference(seed, mode, form):
    """Known association: two re-observed landmarks (slots 0, 2), one new, one empty slot."""
    rng = np.random.default_rng(10 + seed)
    x, P, state = random_state(rng, 3, 6)
    ekf = js.EKFSLAM(
        js.Bicycle(WB), js.RangeBearing(), 6, association="known", update_mode=mode, form=form
    )
    z_old = [
        ref.range_bearing(x[:3], x[3 + 2 * i : 5 + 2 * i]) + rng.normal(size=2) * [0.1, 0.02]
        for i in (0, 2)
    ]
    z_new = np.array([12.0, 0.4])
    z = np.stack(z_old + [z_new, np.zeros(2)])
    st, info = _update(ekf, state, epoch(z, [True, True, True, False], [0, 2, 3, -1]))
    xr, Pr = ref.ekf_update(
        x, P, np.stack(z_old), np.array([0, 2]), R, batch=(mode == "batch"), form=form
    )
    xr, Pr = ref.ekf_augment(xr, Pr, z_new, R)
    n = len(xr)
    np.testing.assert_allclose(st.mean[:n], xr, atol=1e-10)
    np.testing.assert_allclose(st.cov[:n, :n], Pr, atol=1e-10)
    np.testing.assert_array_equal(info.assoc, [0, 2, js.filters.NEW, js.filters.INVALID])
    assert bool(st.active[3]) and int(st.slot_id[3]) == 3
    # P stays symmetric positive definite on the active block.
    C = np.asarray(st.cov)[:n, :n]
    np.testing.assert_array_equal(C, C.T)
    assert np.linalg.eigvalsh(C).min() > 0


@pytest.mark.parametrize(
    "updated, form",
    [
        ((), "cholesky"),
        ((6,), "cholesky"),
        ((0, 3, 5, 9), "cholesky"),
        ((1, 2, 4, 7, 8), "cholesky"),
        (tuple(range(11)), "cholesky"),
        ((1, 2, 4, 7, 8), "joseph"),
    ],
)
def test_many_slot_update_equals_numpy_reference(updated, form):
    """Eleven observation slots, more than one bucket of `_DOWNDATE_BLOCK`: the updated slots
    are scattered among invalid ones, the update runs on the fewest leading buckets of them
    (sorted first) and must equal the dense batch update over just the updated observations,
    with the joint likelihood and the whitened innovations in observation-slot order; under
    a named vmap (one bucket for the batch) and an unnamed one each run keeps its own result
    (checked for one case)."""
    from jaxslam.filters._ekf import _DOWNDATE_BLOCK

    M, N = 11, 12
    assert M > 2 * _DOWNDATE_BLOCK
    rng = np.random.default_rng(7)
    x, P, state = random_state(rng, N, N)
    ekf = js.EKFSLAM(js.Bicycle(WB), js.RangeBearing(), N, association="known", form=form)
    lm_of = rng.permutation(N)[:M]  # slot i observes landmark lm_of[i]
    z = np.stack([ref.range_bearing(x[:3], x[3 + 2 * j : 5 + 2 * j]) for j in lm_of]) + rng.normal(
        size=(M, 2)
    ) * [0.1, 0.02]
    upd = np.isin(np.arange(M), updated)

    def meas(mask):
        return epoch(np.where(mask[:, None], z, 0.0), mask, np.where(mask, lm_of, -1))

    update = ft.partial(_update, ekf, state)
    st, info = update(meas(upd))
    idx = lm_of[upd]
    xr, Pr = ref.ekf_update(x, P, z[upd], idx, R, batch=True, form=form)
    np.testing.assert_allclose(st.mean, xr, atol=1e-10)
    np.testing.assert_allclose(st.cov, Pr, atol=1e-10)
    white = np.asarray(info.whitened)
    assert np.all(white[~upd] == 0)
    if len(idx):
        nu, H = ref._stacked_observation(x, z[upd], idx)
        S = H @ P @ H.T + np.kron(np.eye(len(idx)), R)
        Lr = np.linalg.cholesky(S)
        np.testing.assert_allclose(white[upd].reshape(-1), np.linalg.solve(Lr, nu), atol=1e-10)
        loglik = -0.5 * (nu @ np.linalg.solve(S, nu) + np.linalg.slogdet(S)[1])
        loglik -= len(idx) * np.log(2 * np.pi)
        np.testing.assert_allclose(float(info.loglik), loglik, rtol=1e-12)
    else:
        assert float(info.loglik) == 0.0
        np.testing.assert_array_equal(st.cov, state.cov)
    if form == "cholesky":
        C = np.asarray(st.cov)
        np.testing.assert_array_equal(C, C.T)

    if updated != (1, 2, 4, 7, 8) or form != "cholesky":
        return  # the batch checks below once (each vmap is a compile)
    # A batch of this epoch and one with a single updated slot.
    small = np.zeros(M, bool)
    small[updated[:1]] = True
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), meas(upd), meas(small))
    one = update(meas(small))
    for axis_name in (js.RUN_AXIS, None):
        sts, infos = eqx.filter_jit(jax.vmap(update, axis_name=axis_name))(batch)
        for r, (s_ref, i_ref) in enumerate([(st, info), one]):
            np.testing.assert_allclose(sts.cov[r], s_ref.cov, rtol=0, atol=1e-12)
            np.testing.assert_allclose(sts.mean[r], s_ref.mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(infos.whitened[r], i_ref.whitened, rtol=0, atol=1e-12)


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_many_slot_update_gradient_matches_finite_differences():
    """The many-slot update's derivatives: its leading-block solve is a linear solve whose
    reverse mode is the transposed substitution (`_solve_leading`), forward mode the plain
    one. The gradient (plain kernels and the reverse-mode ones) against central finite
    differences and forward mode, in a direction of the mean and the covariance."""
    M, N = 11, 12
    rng = np.random.default_rng(11)
    x, P, state = random_state(rng, N, N)
    ekf = js.EKFSLAM(js.Bicycle(WB), js.RangeBearing(), N, association="known")
    lm_of = rng.permutation(N)[:M]
    z = np.stack([ref.range_bearing(x[:3], x[3 + 2 * j : 5 + 2 * j]) for j in lm_of])
    z = z + rng.normal(size=(M, 2)) * [0.1, 0.02]
    upd = np.isin(np.arange(M), (1, 2, 4, 7, 8))  # two leading blocks of slots
    meas = epoch(np.where(upd[:, None], z, 0.0), upd, np.where(upd, lm_of, -1))
    W = jnp.asarray(rng.normal(size=P.shape))

    def loss(filt):
        def f(mean, cov):
            st = eqx.tree_at(lambda s: (s.mean, s.cov), state, (mean, cov))
            new, info = filt.update(st, NOISE, meas)
            new = filt.exposed(new)  # as `run_filter` hands it on (reverse kernels: symmetric)
            return info.loglik + 0.1 * jnp.sum(new.mean**2) + jnp.sum(W * new.cov)

        return f

    f = jax.jit(loss(ekf))
    m0, c0 = jnp.asarray(state.mean), jnp.asarray(state.cov)
    dm = jnp.asarray(rng.normal(size=m0.shape)) * 0.1
    dc = rng.normal(size=P.shape) * 0.01
    dc = jnp.asarray(dc + dc.T)
    h = 1e-5
    fd = (f(m0 + h * dm, c0 + h * dc) - f(m0 - h * dm, c0 - h * dc)) / (2 * h)
    forward = jax.jit(lambda m, c: jax.jvp(f, (m, c), (dm, dc))[1])(m0, c0)
    np.testing.assert_allclose(forward, fd, rtol=1e-6)
    for filt in (ekf, ekf.for_reverse_mode()):
        gm, gc = jax.jit(jax.grad(loss(filt), argnums=(0, 1)))(m0, c0)
        np.testing.assert_allclose(jnp.sum(gm * dm) + jnp.sum(gc * dc), forward, rtol=1e-9)


def test_nearest_neighbour_equals_numpy_reference():
    rng = np.random.default_rng(3)
    x, P, state = random_state(rng, 4, 8)
    P = P * 0.01
    state = eqx.tree_at(lambda s: s.cov, state, state.cov * 0.01)
    lm = x[3:].reshape(-1, 2)
    z = [ref.range_bearing(x[:3], lm[i]) + rng.normal(size=2) * [0.05, 0.005] for i in (1, 3)]
    z.append(np.array([20.0, -1.0]))  # far from any landmark: new
    z = np.stack(z)
    ekf = js.EKFSLAM(js.Bicycle(WB), js.RangeBearing(), 8, association="nn")
    _, info = _update(ekf, state, epoch(np.vstack([z, np.zeros((1, 2))]), [1, 1, 1, 0], [-1] * 4))
    *_, rinfo = ref.nn_associate(x, P, z, R)
    np.testing.assert_array_equal(np.asarray(info.assoc)[:3], [1, 3, js.filters.NEW])
    np.testing.assert_array_equal(
        np.asarray(info.assoc)[:3], np.asarray(rinfo["assoc"] if isinstance(rinfo, dict) else rinfo)
    )


@pytest.mark.parametrize("association", ["known", "nn"])
def test_full_run_equals_numpy_reference(webmap, association):
    """150 epochs of the reference simulator: every pose, covariance and the final map agree."""
    data = js.simulate(jr.key(5), webmap)
    K = 150
    m = jax.tree.map(lambda a: a[:K], data.measurements)
    ekf = js.EKFSLAM.from_scenario(webmap, association=association)
    tr = js.run_filter(ekf, NOISE, m)
    out = ref.run_ekf_slam(
        np.asarray(m.controls),
        DT,
        WB,
        Q,
        np.asarray(m.z),
        np.asarray(m.valid),
        R,
        ids=np.asarray(m.ids) if association == "known" else None,
    )
    np.testing.assert_allclose(tr.pose, out["pose"], atol=1e-9)
    np.testing.assert_allclose(tr.pose_cov, out["pose_cov"], atol=1e-10)
    n = len(out["x"])
    st = tr.final_state
    if association == "nn":
        np.testing.assert_allclose(st.mean[:n], out["x"], atol=1e-9)
        np.testing.assert_allclose(st.cov[:n, :n], out["P"], atol=1e-10)
    assert int(st.active.sum()) == (n - 3) // 2


# -- linear-Gaussian case --------------------------------------------------------------------


def linear_problem(K=40, N=3, seed=0):
    """8 steps of 0.025 s per epoch, landmark j first seen at epoch 3j."""
    q, r = np.array([0.2, 0.1]), np.array([0.3, 0.25])
    meas, u, z, valid = linear_models.linear_problem(
        K, N, seed, steps=8, dt=DT, q=q, r=r, half_width=10.0, stagger=3
    )
    return meas, u, z, valid, q, r


def batch_posterior(u, z, valid, q, r, P0):
    """Closed form: the Gaussian posterior of (p_1..p_K, m) by batch least squares, marginal of
    (p_K, m) from the information matrix. Independent of any filter recursion."""
    K, S, _ = u.shape
    N = z.shape[1]
    nv = 2 * K + 2 * N
    Lam, eta = np.zeros((nv, nv)), np.zeros(nv)
    Qk = np.diag(S * (DT * q) ** 2)  # S steps of white velocity noise, marginalised
    Rk = np.diag(r**2)

    def add(J, res, C):  # factor res = J x - y with cov C: adds J^T C^-1 J, J^T C^-1 y
        Ci = np.linalg.inv(C)
        Lam[np.ix_(J[0], J[0])] += J[1].T @ Ci @ J[1]
        eta[J[0]] += J[1].T @ Ci @ res

    I2 = np.eye(2)
    for k in range(K):
        d = DT * u[k].sum(0)
        pk = list(range(2 * k, 2 * k + 2))
        if k == 0:  # p_1 = p_0 + d + w, p_0 ~ N(0, P0)
            add((pk, I2), d, Qk + P0)
        else:
            prev = list(range(2 * k - 2, 2 * k))
            add((prev + pk, np.hstack([-I2, I2])), d, Qk)
        for j in range(N):
            if valid[k, j]:
                mj = list(range(2 * K + 2 * j, 2 * K + 2 * j + 2))
                add((pk + mj, np.hstack([-I2, I2])), z[k, j], Rk)
    cov = np.linalg.inv(Lam)
    mean = cov @ eta
    keep = list(range(2 * K - 2, 2 * K)) + list(range(2 * K, nv))
    return mean[keep], cov[np.ix_(keep, keep)]


@pytest.mark.parametrize("mode", ["batch", "sequential"])
def test_linear_gaussian_equals_closed_form(mode):
    meas, u, z, valid, q, r = linear_problem()
    P0 = np.diag([0.4, 0.3])
    ekf = js.EKFSLAM(Translate(), Relative(), 3, association="known", update_mode=mode)
    noise = js.NoiseParams.from_std(control=q, obs=r)
    tr = js.run_filter(ekf, noise, meas, init_cov=np.diag([0.4, 0.3, 0.0]))
    mean, cov = batch_posterior(u, z, valid, q, r, P0)
    st = tr.final_state
    idx = [0, 1] + list(range(3, 9))
    np.testing.assert_allclose(st.mean[jnp.asarray(idx)], mean, atol=1e-9)
    np.testing.assert_allclose(np.asarray(st.cov)[np.ix_(idx, idx)], cov, atol=1e-9)


def test_linear_gaussian_convergence_properties():
    """Dissanayake et al.: determinants of landmark and landmark-pair blocks never increase;
    correlations tend to 1; each landmark's covariance is bounded below by the initial vehicle
    covariance."""
    meas, *_ = linear_problem(K=300, N=3, seed=1)
    P0 = np.diag([0.5, 0.5, 0.0])
    ekf = js.EKFSLAM(Translate(), Relative(), 3, association="known")
    noise = js.NoiseParams.from_std(control=[0.2, 0.1], obs=[0.3, 0.25])
    tr = js.run_filter(ekf, noise, meas, init_cov=P0, saveat=js.SaveAt(state=True))
    C = np.asarray(tr.states.cov)  # (K, 9, 9)
    active = np.asarray(tr.states.active)
    blocks = {j: [3 + 2 * j, 4 + 2 * j] for j in range(3)}
    for j, b in blocks.items():
        first = int(np.argmax(active[:, j]))
        det = np.linalg.det(C[first:][:, b][:, :, b])
        assert np.all(np.diff(det) <= 1e-12 * det[:-1]), f"landmark {j} determinant increased"
        # lower bound: P_jj - P0 is PSD at every epoch, and approached at the end
        gap = np.linalg.eigvalsh(C[first:][:, b][:, :, b] - P0[:2, :2])
        assert gap.min() > -1e-9
        assert gap[-1].max() < 0.1 * P0[0, 0]
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        first = int(np.argmax(active[:, j]))
        b = blocks[i] + blocks[j]
        det = np.linalg.det(C[first:][:, b][:, :, b])
        assert np.all(np.diff(det) <= 1e-12 * det[:-1]), f"pair ({i},{j}) determinant increased"
        corr = C[-1, blocks[i][0], blocks[j][0]] / np.sqrt(
            C[-1, blocks[i][0], blocks[i][0]] * C[-1, blocks[j][0], blocks[j][0]]
        )
        assert corr > 0.9, f"correlation of landmarks {i},{j} is {corr:.3f}, not tending to 1"


# -- the reference map -----------------------------------------------------------------------


@pytest.mark.slow  # a Monte Carlo study: the slow tier (pytest -m slow)
def test_known_association_nees_inside_band_first_minute(webmap):
    runs, K = 100, 300  # 300 epochs x 0.2 s = the first minute
    keys = jr.split(jr.key(0), runs)
    data = jax.vmap(js.simulate, (0, None))(keys, webmap)
    m = jax.tree.map(lambda a: a[:, :K], data.measurements)
    ekf = js.EKFSLAM.from_scenario(webmap, association="known")
    tr = jax.vmap(lambda d: js.run_filter(ekf, webmap.noise(), d))(m)
    err = js.metrics.pose_error(data.truth.pose[:, :K], tr.pose)
    anees = np.asarray(js.metrics.nees(err, tr.pose_cov)).mean(0)
    lo, hi = js.metrics.nees_band(runs, 3)
    inside = np.mean((anees >= lo) & (anees <= hi))
    assert inside > 0.8, f"only {inside:.2f} of the first minute inside the band"
    assert 2.0 < anees.mean() < 4.0


def test_nearest_neighbour_recovers_true_association(webmap):
    ekf = js.EKFSLAM.from_scenario(webmap, association="nn")
    res = js.montecarlo(ekf, webmap.noise(), webmap, runs=8, key=jr.key(1))
    s = res.summary()
    assert s["failed_runs"] == 0
    assert s["association_correct_fraction"] > 0.995
    # Gate 4 on a 2-dof NIS rejects ~exp(-2) = 13.5 % of true matches: discarded, not wrong.
    assert 0.05 < s["association_discarded_fraction"] < 0.25
    assert abs(s["landmarks_mapped_mean"] - 30) <= 1  # 30 of the 35 landmarks are on the route


def test_capacity_overflow_is_reported(webmap):
    data = js.simulate(jr.key(0), webmap)
    ekf = js.EKFSLAM.from_scenario(webmap, capacity=5, association="nn")
    tr = js.run_filter(ekf, webmap.noise(), data.measurements, throw=False)
    assert tr.result == js.RESULTS.capacity_exceeded
    assert int(tr.final_state.dropped) > 0
    with pytest.raises(Exception, match="capacity exceeded"):
        js.run_filter(ekf, webmap.noise(), data.measurements).pose.block_until_ready()


def test_heading_sensor_reduces_heading_error(webmap):
    data = js.simulate(jr.key(2), webmap)
    m = jax.tree.map(lambda a: a[:400], data.measurements)
    plain = js.EKFSLAM.from_scenario(webmap, association="known")
    hs = js.EKFSLAM.from_scenario(webmap, association="known", heading_sensor=True)
    a = js.run_filter(plain, webmap.noise(), m)
    b = js.run_filter(hs, webmap.noise(), m)
    assert float(b.pose_cov[-1, 2, 2]) < 1e-3 * float(a.pose_cov[-1, 2, 2])
    assert float(jnp.sqrt(b.pose_cov[-1, 2, 2])) < np.deg2rad(0.02)


def test_known_ids_beyond_capacity_are_reported(webmap):
    data = js.simulate(jr.key(0), webmap)
    m = jax.tree.map(lambda a: a[:200], data.measurements)
    ekf = js.EKFSLAM.from_scenario(webmap, association="known", capacity=10)
    tr = js.run_filter(ekf, webmap.noise(), m, throw=False)
    assert int(np.sum(np.asarray(m.ids) >= 10)) > 0
    assert tr.result == js.RESULTS.capacity_exceeded


def test_jcbb_association_in_the_filter_is_correct(webmap):
    data = js.simulate(jr.key(4), webmap)
    m = jax.tree.map(lambda a: a[:300], data.measurements)
    tr = js.run_filter(js.EKFSLAM.from_scenario(webmap, association="jcbb"), webmap.noise(), m)
    assoc, expected, valid = map(np.asarray, (tr.info.assoc, tr.info.expected, m.valid))
    decided = valid & (assoc != js.filters.DISCARDED)
    assert decided.sum() > 100
    assert np.mean(assoc[decided] == expected[decided]) > 0.995


@pytest.mark.parametrize("association, form", [("nn", "cholesky"), ("known", "joseph")])
def test_covariance_stays_symmetric_without_a_symmetrising_pass(webmap, association, form):
    """The fast path never symmetrises P (one pass over P per epoch); its downdate, prediction
    and augmentation must keep P symmetric by construction over a long run."""
    ekf = js.EKFSLAM.from_scenario(webmap, association=association, form=form)
    data = js.simulate(jr.key(5), webmap)
    m = jax.tree.map(lambda a: a[:600], data.measurements)
    tr = js.run_filter(
        ekf,
        webmap.noise(),
        m,
        saveat=js.SaveAt(fn=lambda f, s, i: jnp.max(jnp.abs(s.cov - s.cov.T)) / jnp.max(s.cov)),
    )
    assert int(tr.final_state.active.sum()) > 10
    assert float(jnp.max(tr.extra)) <= 1e-15
