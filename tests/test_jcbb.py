"""JCBB: exact against brute-force enumeration, bounded search, codes, compilation, and better
than individual nearest neighbour with clutter and close landmarks."""

import itertools
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.filters import (
    DISCARDED,
    INVALID,
    NEW,
    individual_compatibility,
    nearest_neighbour,
)
from jaxslam.filters._jcbb import jcbb, jcbb_search, joint_innovation_blocks
from jaxslam.metrics import chi2_ppf

SENSOR = js.RangeBearing(100.0, math.pi)


def random_problem(rng, N, M, clutter):
    """An EKF state with correlated pose and map, and one scan: M - clutter true observations
    (of the first landmarks of a random order) and `clutter` spurious ones near landmarks."""
    lm = rng.uniform([3, -4], [10, 4], size=(N, 2))
    n = 3 + 2 * N
    A = rng.normal(size=(n, n)) * 0.05
    cov = A @ A.T + np.diag(np.r_[[0.05, 0.05, 0.002], np.full(2 * N, 0.01)])
    mean = np.r_[0, 0, 0, lm.ravel()]
    true_state = rng.multivariate_normal(mean, cov)
    R = np.diag([0.05**2, math.radians(1.0) ** 2])
    xv, tl = jnp.asarray(true_state[:3]), true_state[3:].reshape(N, 2)
    seen = rng.permutation(N)[: M - clutter]
    obs = [
        np.asarray(SENSOR(xv, jnp.asarray(tl[j]))) + rng.multivariate_normal([0, 0], R)
        for j in seen
    ]
    for _ in range(clutter):
        obs.append(
            np.asarray(SENSOR(xv, jnp.asarray(tl[rng.integers(N)] + rng.normal(size=2) * 0.5)))
        )
    zhat = jax.vmap(SENSOR, (None, 0))(jnp.asarray(mean[:3]), jnp.asarray(lm))
    Hv, Hf = jax.vmap(SENSOR.jacobians, (None, 0))(jnp.asarray(mean[:3]), jnp.asarray(lm))
    return dict(
        z=jnp.asarray(np.array(obs)),
        valid=jnp.ones(M, bool),
        zhat=zhat,
        Hv=Hv,
        Hf=Hf,
        cov=jnp.asarray(cov),
        R=jnp.asarray(R),
        active=jnp.ones(N, bool),
    )


def brute_force(p, gate=4.0):
    """Enumerate every hypothesis in the search order of JCBB: each prefix jointly compatible,
    landmarks unique; the most pairings, then the smallest joint NIS."""
    z, zhat = p["z"], p["zhat"]
    M, N = z.shape[0], zhat.shape[0]
    conf = 1 - math.exp(-gate / 2)
    nu = np.asarray(jax.vmap(lambda zi: SENSOR.residual(zi, zhat))(z))
    C = np.asarray(joint_innovation_blocks(p["Hv"], p["Hf"], jnp.arange(N), p["cov"]))
    R = np.asarray(p["R"])

    def d2(pairs):
        k = len(pairs)
        S = np.zeros((2 * k, 2 * k))
        for a, (i, j) in enumerate(pairs):
            for b, (i2, j2) in enumerate(pairs):
                S[2 * a : 2 * a + 2, 2 * b : 2 * b + 2] = C[j, j2] + (R if i == i2 else 0)
        v = np.concatenate([nu[i, j] for i, j in pairs])
        return float(v @ np.linalg.solve(S, v))

    opts = [[None] + [j for j in range(N) if d2([(i, j)]) < gate] for i in range(M)]
    levels = [i for i in range(M) if len(opts[i]) > 1]
    best = (0, math.inf, {})
    for combo in itertools.product(*[opts[i] for i in levels]):
        chosen = [j for j in combo if j is not None]
        if len(set(chosen)) != len(chosen):
            continue
        pairs, ok = [], True
        for i, j in zip(levels, combo):
            if j is not None:
                pairs.append((i, j))
                if d2(pairs) >= chi2_ppf(conf, 2 * len(pairs)):
                    ok = False
                    break
        if not ok:
            continue
        k, dd = len(pairs), (d2(pairs) if pairs else 0.0)
        if k > best[0] or (k == best[0] and dd < best[1]):
            best = (k, dd, dict(pairs))
    return best, d2


_search = jax.jit(
    jcbb_search,
    static_argnums=0,
    static_argnames=("max_candidates", "exhaustive_ties", "gate_accept", "gate_new"),
)


def _args(p):
    return (SENSOR, p["z"], p["valid"], p["zhat"], p["Hv"], p["Hf"], p["cov"], p["R"], p["active"])


def test_exhaustive_search_equals_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(12):
        p = random_problem(rng, N=6, M=5, clutter=2)
        r = _search(*_args(p), max_candidates=6, max_iters=5000, exhaustive_ties=True)
        (k, dd, pairs), _ = brute_force(p)
        assert bool(r.complete)
        got = {i: int(a) for i, a in enumerate(np.asarray(r.assoc)) if a >= 0}
        assert got == pairs
        assert int(r.pairings) == k
        if k:
            np.testing.assert_allclose(float(r.joint_nis), dd, rtol=1e-9)


def test_published_search_finds_the_most_jointly_compatible_pairings():
    rng = np.random.default_rng(1)
    for _ in range(12):
        p = random_problem(rng, N=6, M=5, clutter=2)
        r = _search(*_args(p), max_candidates=6, max_iters=5000, exhaustive_ties=False)
        (k, _, _), d2 = brute_force(p)
        a = np.asarray(r.assoc)
        pairs = [(i, int(j)) for i, j in enumerate(a) if j >= 0]
        assert len(pairs) == k == int(r.pairings)
        assert len({j for _, j in pairs}) == len(pairs)  # each landmark at most once
        if k:
            np.testing.assert_allclose(float(r.joint_nis), d2(pairs), rtol=1e-9)
            assert d2(pairs) < chi2_ppf(1 - math.exp(-2.0), 2 * k)


def test_codes_invalid_new_and_discarded():
    rng = np.random.default_rng(2)
    p = random_problem(rng, N=6, M=5, clutter=0)
    valid = jnp.array([True, True, False, True, True])
    kw = dict(max_candidates=6, max_iters=5000, exhaustive_ties=True)

    def assoc(q, **more):
        return np.asarray(_search(*_args(q), **kw, **more).assoc)

    # empty map: every valid observation starts a landmark
    a = assoc({**p, "valid": valid, "active": jnp.zeros(6, bool)})
    np.testing.assert_array_equal(a, [NEW, NEW, INVALID, NEW, NEW])
    # an observation far from every landmark is new, or discarded if it is not beyond gate_new
    z = p["z"].at[0].set(jnp.array([60.0, 1.0]))
    a = assoc({**p, "z": z, "valid": valid})
    assert a[0] == NEW and a[2] == INVALID and (a[[1, 3, 4]] >= 0).all()
    a = assoc({**p, "z": z, "valid": valid}, gate_new=1e9)
    assert a[0] == DISCARDED and (NEW, DISCARDED, INVALID) == (-1, -2, -3)


def test_bounded_search_returns_a_compatible_hypothesis():
    rng = np.random.default_rng(3)
    p = random_problem(rng, N=6, M=5, clutter=2)
    kw = dict(max_candidates=6, exhaustive_ties=True)
    full = _search(*_args(p), max_iters=100000, **kw)
    assert bool(full.complete) and int(full.iterations) > 10
    # stopped early: the best hypothesis found so far (the first leaf comes after <= M (K + 1))
    short = _search(*_args(p), max_iters=5 * 7, **kw)
    assert not bool(short.complete) and int(short.iterations) == 35
    assert 0 < int(short.pairings) <= int(full.pairings)
    _, d2 = brute_force(p)
    pairs = [(i, int(j)) for i, j in enumerate(np.asarray(short.assoc)) if j >= 0]
    np.testing.assert_allclose(float(short.joint_nis), d2(pairs), rtol=1e-9)


def test_compiles_once_for_new_data_and_active_sets():
    rng = np.random.default_rng(4)
    kw = dict(max_candidates=6, exhaustive_ties=True)
    p = random_problem(rng, N=6, M=5, clutter=1)
    _search(*_args(p), max_iters=50, **kw)
    n = _search._cache_size()
    _search(
        *_args({**p, "active": jnp.array([True, False, True, True, False, True])}),
        max_iters=70,
        **kw,
    )
    _search(*_args(random_problem(rng, N=6, M=5, clutter=1)), max_iters=50, **kw)
    assert _search._cache_size() == n


# -- the difference: clutter and close landmarks ---------------------------------------------


def test_jcbb_beats_nearest_neighbour_with_clutter_and_close_landmarks():
    """Six pairs of landmarks 0.8 m apart, 6-14 m away, a well-known map and an uncertain pose
    (0.3 m, 2 deg), 80 % detection and three spurious detections near landmarks per scan.
    Individually, an observation is compatible with both landmarks of its pair (and clutter
    with whatever is near); jointly, only the hypothesis that explains the common pose error
    is. NN takes the nearest in Mahalanobis distance, may use a landmark twice, and pairs
    clutter."""
    R = jnp.diag(jnp.array([0.05, math.radians(0.5)]) ** 2)
    centres = np.array([[8, -5], [10, 0], [7, 4], [13, 3], [12, -3], [6, 0.5]], float)
    lm = jnp.asarray(np.concatenate([centres + [0.4, 0], centres - [0.4, 0]]))
    N, n_clutter = lm.shape[0], 3
    Pvv = jnp.diag(jnp.array([0.3, 0.3, math.radians(2.0)]) ** 2)
    cov = jnp.zeros((3 + 2 * N, 3 + 2 * N)).at[:3, :3].set(Pvv)
    cov = cov.at[3:, 3:].set(jnp.eye(2 * N) * 0.02**2)
    gate = float(chi2_ppf(0.99, 2))
    truth = jnp.concatenate([jnp.arange(N), jnp.full(n_clutter, -1)])

    def trial(key):
        k1, k2, k3, k4, k5 = jr.split(key, 5)
        est = jnp.zeros(3)
        true = est + jr.multivariate_normal(k1, jnp.zeros(3), Pvv)
        seen = jr.uniform(k2, (N,)) < 0.8
        zt = jax.vmap(SENSOR, (None, 0))(true, lm) + jr.normal(k3, (N, 2)) * jnp.sqrt(jnp.diag(R))
        near = lm[jr.randint(k4, (n_clutter,), 0, N)]
        near = near + jr.uniform(k5, (n_clutter, 2), minval=-0.6, maxval=0.6)
        z = jnp.concatenate([zt, jax.vmap(SENSOR, (None, 0))(true, near)])
        valid = jnp.concatenate([seen, jnp.ones(n_clutter, bool)])
        zhat = jax.vmap(SENSOR, (None, 0))(est, lm)
        Hv, Hf = jax.vmap(SENSOR.jacobians, (None, 0))(est, lm)
        active = jnp.ones(N, bool)
        S = jnp.einsum("nab,bc,ndc->nad", Hv, Pvv, Hv)
        S = S + jnp.einsum("nab,bc,ndc->nad", Hf, cov[3:5, 3:5], Hf) + R
        nis, nd = individual_compatibility(SENSOR, z, zhat, S)
        a_nn = nearest_neighbour(nis, nd, active, valid, gate, 25.0)
        a_jc = jcbb(
            SENSOR,
            z,
            valid,
            zhat,
            Hv,
            Hf,
            cov,
            R,
            active,
            gate_accept=gate,
            gate_new=25.0,
            max_candidates=3,
            max_iters=600,
        )

        def score(a):
            ok = jnp.where(truth >= 0, a == truth, a < 0)  # clutter must not be paired
            return jnp.sum(ok & valid), jnp.all(ok | ~valid)

        return score(a_nn), score(a_jc), jnp.sum(valid)

    (nn_ok, nn_all), (jc_ok, jc_all), n = jax.jit(jax.vmap(trial))(jr.split(jr.key(0), 64))
    nn_rate = float(nn_ok.sum() / n.sum())
    jc_rate = float(jc_ok.sum() / n.sum())
    assert jc_rate > 0.95, jc_rate
    assert nn_rate < 0.8, nn_rate
    assert float(jc_all.mean()) > 0.6 > float(nn_all.mean())


def test_joint_blocks_diagonal_is_the_individual_innovation_covariance():
    rng = np.random.default_rng(5)
    p = random_problem(rng, N=4, M=3, clutter=0)
    C = joint_innovation_blocks(p["Hv"], p["Hf"], jnp.arange(4), p["cov"])
    ekf = js.EKFSLAM(js.Bicycle(), SENSOR, 4)
    _, S = ekf._innovation_covariances(p["cov"], p["Hv"], p["Hf"], p["R"])
    np.testing.assert_allclose(C[jnp.arange(4), jnp.arange(4)] + p["R"], S, rtol=1e-12)
    np.testing.assert_allclose(C, jnp.transpose(C, (1, 0, 3, 2)), rtol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [dict(max_candidates=0), dict(max_iters=0), dict(gate_accept=30.0), dict(joint_confidence=1.5)],
)
def test_rejects_bad_settings(bad):
    p = random_problem(np.random.default_rng(6), N=3, M=2, clutter=0)
    with pytest.raises(ValueError, match="jcbb"):
        jcbb(*_args(p), **bad)
