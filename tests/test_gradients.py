"""Gradients of the filter losses: reverse mode against central finite differences in float64,
finiteness at degenerate (masked, unused) landmark slots, and rematerialisation."""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import tuning as jt

K = 40  # epochs: checkpoint_every="auto" gives 8 checkpointed segments of 5
RUNS = 3
CAPACITY = 40  # > 35 landmarks: unused slots stay at the origin throughout
# Nonzero, so that the stationary first epoch of run 0 leaves a PD pose covariance (NEES).
INIT_COV = 1e-4 * jnp.eye(3)


@pytest.fixture(scope="module")
def scenario():
    return js.scenarios.loop()


@pytest.fixture(scope="module")
def data(scenario):
    d = jt.simulate_runs(jr.key(7), scenario, RUNS, steering_bias=np.deg2rad(0.5), range_bias=0.05)
    d = jax.tree.map(lambda a: a[:, :K], d)
    # Run 0 stands still during its first epoch: at the first update the vehicle is exactly at
    # the origin, where every unused landmark slot sits (the degenerate range-bearing point).
    c = d.measurements.controls
    d = eqx.tree_at(lambda s: s.measurements.controls, d, c.at[0, 0, :, 0].set(0.0))
    return d


def params0(filt, scenario):
    """Away from the truth, so that no gradient is zero by optimality."""
    n = scenario.noise()
    return jt.ModelParams(
        js.NoiseParams(n.log_control_std + 0.3, n.log_obs_std - 0.2),
        wheelbase=4.2,
        steering_bias=np.deg2rad(0.2),
        range_bias=0.01,
        speed_scale=1.02,
        speed_bias=0.05,
    )


def central_differences(f, x, h):
    """Central differences of a vector function (columns: parameters)."""
    cols = []
    for i in range(x.shape[0]):
        e = jnp.zeros_like(x).at[i].set(h[i])
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * float(h[i])))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("association", ["known", pytest.param("nn", marks=pytest.mark.slow)])
def test_gradients_match_finite_differences(scenario, data, association):
    """d(nll, pose, nees)/d(log-sigmas, wheelbase, steering and range bias, speed scale and
    offset), reverse mode
    through the checkpointed scan, against central differences (1e-6 relative, float64)."""
    filt = js.EKFSLAM.from_scenario(scenario, capacity=CAPACITY, association=association)
    x0, unravel = jax.flatten_util.ravel_pytree(params0(filt, scenario))
    assert x0.shape == (9,)

    def losses(x):
        p = unravel(x)
        t = jt.loss_terms(filt, p, data, init_cov=INIT_COV)
        v = jnp.stack([t["nll"], t["pose"], t["nees"]])
        f, noise = p.apply(filt)
        assoc = jax.vmap(lambda m: js.run_filter(f, noise, m, init_cov=INIT_COV, throw=False))(
            data.measurements
        ).info.assoc  # (dead code for the gradient; compiled with it)
        return v, (v, assoc)

    jac_and_val = jax.jit(jax.jacrev(losses, has_aux=True))
    J, (val, assoc0) = jac_and_val(x0)
    assert np.all(np.isfinite(val)) and np.all(np.isfinite(J))
    h = 1e-5 * jnp.maximum(1.0, jnp.abs(x0))
    assocs = []

    def value(x):
        _, (v, a) = jac_and_val(x)
        assocs.append(a)
        return v

    Jfd = central_differences(value, x0, h)
    # The association is discrete and held fixed: no perturbation flipped a decision, so the
    # finite differences see the same (differentiable) branch as the gradient.
    for a in assocs:
        np.testing.assert_array_equal(a, assoc0)
    assert int(jnp.sum(assoc0 >= 0)) > 100  # plenty of associated updates
    J, Jfd = np.asarray(J), np.asarray(Jfd)
    scale = np.abs(Jfd).max(axis=1, keepdims=True)
    assert np.all(np.abs(J - Jfd) <= 1e-6 * np.abs(Jfd) + 1e-7 * scale), (J, Jfd)
    # Every parameter matters for every loss (the checks above are not vacuous).
    assert np.all(np.abs(J) > 1e-6 * scale)


@pytest.mark.parametrize(
    "association, mode, reverse",
    [
        pytest.param("nn", "batch", False, marks=pytest.mark.slow),
        ("nn", "batch", True),
        pytest.param("known", "sequential", False, marks=pytest.mark.slow),
        pytest.param("known", "sequential", True, marks=pytest.mark.slow),
    ],
)
def test_update_gradients_finite_at_degenerate_slots(association, mode, reverse):
    """Vehicle exactly at the origin, every landmark slot unused and at the origin too, one
    empty measurement slot: the update's gradient w.r.t. state, noise, models and data is
    finite (the unused slots are evaluated and masked; the guards keep masked NaNs out)."""
    N = 4
    filt = js.EKFSLAM(
        js.Bicycle(4.0), js.RangeBearing(), N, association=association, update_mode=mode
    )
    if reverse:  # the covariance kernels' hand-written reverse rules
        filt = filt.for_reverse_mode()
    noise = js.NoiseParams.from_std(control=[0.3, 0.05], obs=[0.1, 0.02])
    state = filt.init(noise, jnp.zeros(3), 0.01 * jnp.eye(3))
    meas = js.Measurements(
        controls=jnp.zeros((8, 2)),
        dt=jnp.full(8, 0.025),
        z=jnp.array([[10.0, 0.3], [15.0, -0.4], [0.0, 0.0]]),
        valid=jnp.array([True, True, False]),
        ids=jnp.array([0, 1, -1], jnp.int32),
        heading=jnp.zeros(()),
    )
    p = jt.ModelParams.from_filter(filt, noise, steering_bias=0.01, range_bias=0.02)

    def loss(p, mean, cov, z):
        f, n = p.apply(filt)
        st = eqx.tree_at(lambda s: (s.mean, s.cov), state, (mean, cov))
        st = f.predict(st, n, meas.controls, meas.dt)
        st, info = f.update(st, n, eqx.tree_at(lambda m: m.z, meas, z))
        st2, info2 = f.update(st, n, eqx.tree_at(lambda m: m.z, meas, z))  # re-observe
        st2 = f.exposed(st2)
        return (
            info.loglik
            + info2.loglik
            + jnp.sum(info2.nis)
            + jnp.sum(st2.mean)
            + jnp.sum(st2.cov)
            + jnp.sum(info2.whitened)
        )

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(p, state.mean, state.cov, meas.z)
    for g in jax.tree.leaves(grads):
        assert np.all(np.isfinite(g))
    # the unused slots are exactly where the vehicle is
    assert np.all(np.asarray(state.mean) == 0.0)


@pytest.mark.parametrize(
    "kwargs, ce",
    [
        # nested segments: 40 = 3 * 12 + 4, 12 = 2 * 5 + 2, and the tail 4 < 5 unsegmented.
        # Slow tier (45 s): the default tier checks the reverse rules kernel by kernel
        # (tests/test_kernels.py), the whole gradient against finite differences (above) and
        # nested segments' values (test_whitened_residuals_are_the_nll...).
        pytest.param(
            dict(association="nn", update_mode="sequential", heading_sensor=True),
            (12, 5),
            marks=pytest.mark.slow,
        ),
        pytest.param(dict(association="known", form="joseph"), "auto", marks=pytest.mark.slow),
        pytest.param(dict(association="nn", linearization="fej"), "auto", marks=pytest.mark.slow),
        pytest.param(
            dict(association="known", linearization="ideal"), "auto", marks=pytest.mark.slow
        ),
        pytest.param(dict(association="nn", iterations=2), "auto", marks=pytest.mark.slow),
        pytest.param(dict(association="jcbb"), "auto", marks=pytest.mark.slow),
    ],
    ids=lambda v: ",".join(f"{k}={x}" for k, x in v.items()) if isinstance(v, dict) else str(v),
)
def test_reverse_kernels_give_the_autodiff_gradient(scenario, data, kwargs, ce):
    """A run set up for reverse mode (checkpoint_every: `EKFSLAM.reverse_kernels`, the
    covariance's hand-written reverse rules; one level of segments or nested ones) against
    plain autodiff of the same losses (checkpoint_every=None), for the filter's variants: the
    same values and Jacobians. (The batch Cholesky update is covered by
    `test_gradients_match_finite_differences`.)"""
    filt = js.EKFSLAM.from_scenario(scenario, capacity=CAPACITY, **kwargs)
    x0, unravel = jax.flatten_util.ravel_pytree(params0(filt, scenario))

    def losses(x, ce):
        t = jt.loss_terms(filt, unravel(x), data, init_cov=INIT_COV, checkpoint_every=ce)
        v = jnp.stack([t["nll"], t["pose"], t["nees"]])
        return v, v

    plain, v_plain = jax.jit(jax.jacrev(lambda x: losses(x, None), has_aux=True))(x0)
    reverse, v_rev = jax.jit(jax.jacrev(lambda x: losses(x, ce), has_aux=True))(x0)
    np.testing.assert_allclose(v_rev, v_plain, rtol=1e-12)
    assert np.all(np.isfinite(plain)) and np.all(np.abs(plain) > 0)
    np.testing.assert_allclose(reverse, plain, rtol=1e-9, atol=1e-12)


def residual_bytes(f, x, inputs=()):
    """Bytes of the residuals reverse mode stores (from the traced VJP; nothing is run), less
    those that are `inputs` themselves (the data, which the VJP holds but XLA does not copy;
    told apart by shape and dtype)."""
    res = jax.eval_shape(lambda x: jax.tree.leaves(jax.vjp(f, x)[1]), x)
    held = {(a.shape, a.dtype) for a in jax.tree.leaves(inputs)}
    res = [r for r in res if (r.shape, r.dtype) not in held]
    return sum(int(np.prod(r.shape)) * r.dtype.itemsize for r in res), res


def test_rematerialisation_two_loops_does_not_store_every_epoch():
    """On a two-loop run the checkpointed reverse pass stores the state only at segment
    boundaries, the covariance as its upper triangle: no residual has one row per epoch, no
    copy of the data is stored, and the total is > 10x smaller; nested segments store only the
    outer boundaries."""
    scn = js.scenarios.loop(loops=2)
    Kfull = scn.num_epochs
    assert Kfull > 2000
    d = jt.simulate_runs(jr.key(0), scn, 1)
    filt = js.EKFSLAM.from_scenario(scn, association="known")
    noise = scn.noise()
    n = 3 + 2 * filt.capacity

    def stored(ce):
        f = lambda p: jt.innovation_nll(filt, p, d, checkpoint_every=ce)  # noqa: E731
        return residual_bytes(f, noise, inputs=d.measurements)

    plain, res_plain = stored(None)
    remat, res_remat = stored("auto")
    assert any(Kfull in r.shape for r in res_plain)  # without: per-epoch residuals
    assert not any(Kfull in r.shape for r in res_remat)
    c = js.filters.default_checkpoint(Kfull)
    n_boundaries = -(-Kfull // c)
    assert remat < plain / 10
    # what is left is essentially the boundary covariances, O(K/c n^2), held packed: their
    # upper triangles (`EKFSLAM.pack_state`), no full covariance
    assert not any(r.shape[-2:] == (n, n) for r in res_remat if r.ndim >= 2)
    assert any(r.shape[-1:] == (n * (n + 1) // 2,) for r in res_remat)
    assert remat < 1.1 * n_boundaries * n * (n + 1) // 2 * 8 + 8 * Kfull * 64
    # the segments read their epochs' data in place: no copy of it, (K/c, c, ...), is stored
    assert not any(r.shape[:1] == (Kfull // c,) and c in r.shape[1:] for r in res_remat)
    # nested segments store only the outer boundaries (the inner ones are rebuilt)
    c1, c2 = js.filters.default_checkpoint(Kfull, levels=2)
    assert c1 == c2 * c2 and c2 == round(Kfull ** (1 / 3))
    nested, _ = stored((c1, c2))
    assert nested < 1.1 * -(-Kfull // c1) * (n * (n + 1) // 2 + n) * 8 < remat / 3


def test_whitened_residuals_are_the_nll_and_segments_change_nothing(scenario, data):
    """0.5 |r|^2 - nll is a constant (the least-squares and likelihood problems coincide), and
    a segmented scan with a remainder (40 = 6 * 6 + 4), or nested segments, computes the same
    as one scan; malformed segments are refused."""
    filt = js.EKFSLAM.from_scenario(scenario, capacity=CAPACITY, association="known")
    p = params0(filt, scenario)
    f = jax.jit(lambda p: jt.innovation_residuals(filt, p, data, checkpoint_every=None))
    g = jax.jit(lambda p: jt.innovation_residuals(filt, p, data, checkpoint_every=6))
    r1, nll1 = f(p)
    r1b, nll1b = g(p)
    np.testing.assert_allclose(r1b, r1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(nll1b, nll1, rtol=1e-12)
    q = eqx.tree_at(lambda p: p.noise.log_obs_std, p, p.noise.log_obs_std + 0.7)
    q = eqx.tree_at(lambda p: p.range_bias, q, 0.2)
    r2, nll2 = f(q)
    c1, c2 = 0.5 * jnp.sum(r1**2) - nll1, 0.5 * jnp.sum(r2**2) - nll2
    assert abs(float(nll1 - nll2)) > 1.0
    np.testing.assert_allclose(c1, c2, rtol=0, atol=1e-8 * abs(float(nll1)))
    # nested segments, with remainders at both levels
    h = jax.jit(lambda p: jt.innovation_residuals(filt, p, data, checkpoint_every=(12, 5)))
    r1c, nll1c = h(p)
    np.testing.assert_allclose(r1c, r1, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(nll1c, nll1, rtol=1e-12)
    one = jax.tree.map(lambda a: a[0], data.measurements)
    for bad in (0, (), (6, 0), 2.5, True, "6"):
        with pytest.raises(ValueError, match="checkpoint_every"):
            js.run_filter(filt, p.noise, one, checkpoint_every=bad)
