"""EKF-SLAM variants: iterated EKF, first-estimates Jacobians (FEJ) and the ideal EKF.

The properties checked (Bailey et al. 2006; Huang, Mourikis & Roumeliotis 2008): the
observability matrix of the linearised system over a window has a 3-dimensional null space
(global x, y and heading) for FEJ and ideal, 2 for the standard EKF; on a stationary vehicle
the ideal (and FEJ) EKF's heading variance never drops below its initial value while the
standard EKF's does; the IEKF with one iteration is the EKF, and with many it reaches the
stationary point of the update's MAP cost.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from linear_models import Relative, Translate, linear_problem

import jaxslam as js
from jaxslam.models import SteeringBias
from jaxslam.models._acfr import WhiteControlNoise
from jaxslam.models._base import step_trajectory

DT = 0.025
LANDMARKS = np.array([[10.0, 5.0], [15.0, -8.0], [-5.0, 12.0], [20.0, 10.0], [3.0, -14.0]])


def _problem(seed=0, K=10, S=4, control=(3.0, 0.08), stationary=False, sig_u=(0.3, 0.05)):
    """A vehicle (driving an arc, or standing still) observing every landmark at every epoch,
    with noisy controls and observations; returns the measurements and the truth."""
    rng = np.random.default_rng(seed)
    motion = js.Bicycle(4.0)
    sensor = js.RangeBearing(max_range=1000.0, half_fov=math.pi)
    u = np.zeros(2) if stationary else np.asarray(control)
    poses = [np.array([0.0, 0.0, 0.1])]
    for _ in range(K * S):
        poses.append(np.asarray(motion(jnp.asarray(poses[-1]), jnp.asarray(u), DT)))
    poses = np.stack(poses)
    su = np.zeros(2) if stationary else np.asarray(sig_u)
    controls = u + rng.normal(size=(K, S, 2)) * su
    z = np.stack(
        [
            np.stack(
                [
                    np.asarray(sensor(jnp.asarray(poses[(k + 1) * S]), jnp.asarray(m)))
                    for m in LANDMARKS
                ]
            )
            for k in range(K)
        ]
    )
    z = z + rng.normal(size=z.shape) * np.array([0.1, math.radians(1.0)])
    M = len(LANDMARKS)
    meas = js.Measurements(
        controls=jnp.asarray(controls),
        dt=jnp.full((K, S), DT),
        z=jnp.asarray(z),
        valid=jnp.ones((K, M), bool),
        ids=jnp.tile(jnp.arange(M, dtype=jnp.int32), (K, 1)),
        heading=jnp.zeros(K),
    )
    truth = js.IdealTruth(poses, LANDMARKS)
    noise = js.NoiseParams.from_std(control=np.maximum(su, 1e-9), obs=[0.1, math.radians(1.0)])
    return motion, sensor, meas, truth, noise


def _filter(motion, sensor, truth, variant, **kw):
    lin = {"standard": {}, "fej": {"linearization": "fej"}}.get(variant)
    if variant == "ideal":
        lin = {"linearization": "ideal", "truth": truth}
    return js.EKFSLAM(motion, sensor, len(LANDMARKS), association="known", **lin, **kw)


def _epoch(meas, k):
    return jax.tree.map(lambda a: a[k], meas)


def _observability_nullity(variant, seed=0):
    motion, sensor, meas, truth, noise = _problem(seed)
    filt = _filter(motion, sensor, truth, variant)
    P0 = np.diag([0.05, 0.05, math.radians(2.0)]) ** 2
    state = filt.init(noise, truth.poses[0], P0)
    jit = eqx.filter_jit
    transition, observation = jit(filt.transition_jacobian), jit(filt.observation_jacobians)
    predict, update = jit(filt.predict), jit(filt.update)
    M = len(LANDMARKS)
    n = 3 + 2 * M
    blocks, Phi_acc = [], np.eye(n)
    for k in range(meas.num_epochs):
        e = _epoch(meas, k)
        if k >= 2:  # the full-state transition blockdiag(Phi_v, I) of this epoch
            Phi = np.eye(n)
            Phi[:3, :3] = np.asarray(transition(state, e.controls, e.dt))
            Phi_acc = Phi @ Phi_acc
        state = predict(state, noise, e.controls, e.dt)
        if k >= 1:  # every landmark is in the map after the first epoch's update
            Hv, Hf = (np.asarray(a) for a in observation(state))
            H = np.zeros((2 * M, n))
            for j in range(M):
                H[2 * j : 2 * j + 2, :3] = Hv[j]
                H[2 * j : 2 * j + 2, 3 + 2 * j : 5 + 2 * j] = Hf[j]
            blocks.append(H @ Phi_acc)
        state, _ = update(state, noise, e)
    O = np.concatenate(blocks)
    sv = np.linalg.svd(O, compute_uv=False)
    return int(np.sum(sv < 1e-9 * sv[0])), sv


@pytest.mark.parametrize("variant, expect", [("standard", 2), ("fej", 3), ("ideal", 3)])
def test_observability_null_space(variant, expect):
    nullity, sv = _observability_nullity(variant)
    assert nullity == expect, (variant, sv[-4:] / sv[0])


def test_standard_ekf_gains_spurious_heading_information_fej_and_ideal_do_not():
    motion, sensor, meas, truth, noise = _problem(seed=1, K=40, stationary=True)
    P0 = np.diag([0.1, 0.1, math.radians(5.0)]) ** 2
    var = {}
    for variant in ("standard", "fej", "ideal"):
        filt = _filter(motion, sensor, truth, variant)
        tr = js.run_filter(filt, noise, meas, init_pose=truth.poses[0], init_cov=P0)
        var[variant] = np.asarray(tr.pose_cov[:, 2, 2])
    p0 = P0[2, 2]
    # The ideal EKF: heading is unobservable, its variance never drops below the initial one.
    assert var["ideal"].min() >= p0 * (1 - 1e-9)
    assert var["fej"].min() >= p0 * (1 - 1e-6)
    # The standard EKF's does: spurious information from re-linearising at changing estimates.
    assert var["standard"][-1] < 0.9 * p0


def test_iekf_one_iteration_is_the_ekf_and_more_iterations_differ():
    motion, sensor, meas, truth, noise = _problem(seed=2)
    a = js.run_filter(_filter(motion, sensor, truth, "standard"), noise, meas)
    b = js.run_filter(_filter(motion, sensor, truth, "standard", iterations=1), noise, meas)
    c = js.run_filter(_filter(motion, sensor, truth, "standard", iterations=3), noise, meas)
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.final_state.cov, b.final_state.cov)
    assert np.abs(np.asarray(a.pose) - np.asarray(c.pose)).max() > 1e-6


def test_iekf_on_a_linear_model_is_the_ekf():
    """Gauss-Newton on a linear model converges in one step, so every further IEKF iterate
    must land on the same point: this fails if the iterate's innovation ``z - h(x_i) -
    H (x - x_i)`` is wrong (with ``iterations=1`` that term is never exercised)."""
    meas, *_ = linear_problem(
        30, 3, 0, steps=4, dt=DT, q=[0.2, 0.1], r=[0.3, 0.25], half_width=10.0, stagger=2
    )
    noise = js.NoiseParams.from_std(control=[0.2, 0.1], obs=[0.3, 0.25])
    runs = {
        it: js.run_filter(
            js.EKFSLAM(Translate(), Relative(), 3, association="known", iterations=it),
            noise,
            meas,
        )
        for it in (1, 4)
    }
    np.testing.assert_allclose(runs[4].final_state.mean, runs[1].final_state.mean, atol=1e-10)
    np.testing.assert_allclose(runs[4].final_state.cov, runs[1].final_state.cov, atol=1e-12)
    np.testing.assert_allclose(runs[4].info.loglik, runs[1].info.loglik, atol=1e-9)


@pytest.mark.parametrize(
    "mode",
    [pytest.param("batch", marks=pytest.mark.slow), "sequential"],  # batch: 21 s, slow tier
)
def test_iekf_converges_to_the_map_estimate_of_one_update(mode):
    """Many IEKF iterations reach the minimiser of the update's MAP cost
    ``|x - x_pred|^2_{P^-1} + sum_j |z_j - h(x)|^2_{R^-1}`` (Gauss-Newton's fixed point), which
    is checked through the cost's gradient computed independently (dense, with inverses)."""
    rng = np.random.default_rng(3)
    sensor = js.RangeBearing(max_range=1000.0, half_fov=math.pi)
    N = 3
    x = np.concatenate([[1.0, -2.0, 0.4], LANDMARKS[:N].ravel()])
    A = rng.normal(size=(9, 9)) * 0.4
    P = A @ A.T + 0.2 * np.eye(9)  # a strongly uncertain prior: the update is nonlinear
    R = np.diag([0.1, math.radians(1.0)]) ** 2
    state = js.EKFState(
        mean=jnp.asarray(x),
        cov=jnp.asarray(P),
        active=jnp.ones(N, bool),
        slot_id=jnp.arange(N, dtype=jnp.int32),
        dropped=jnp.int32(0),
        bad_data=jnp.bool_(False),
    )
    truth = x + rng.multivariate_normal(np.zeros(9), P)
    z = np.stack(
        [
            np.asarray(sensor(jnp.asarray(truth[:3]), jnp.asarray(truth[3 + 2 * j : 5 + 2 * j])))
            for j in range(N)
        ]
    )
    meas = js.Measurements(
        controls=jnp.zeros((1, 2)),
        dt=jnp.full(1, DT),
        z=jnp.asarray(z),
        valid=jnp.ones(N, bool),
        ids=jnp.arange(N, dtype=jnp.int32),
        heading=jnp.zeros(()),
    )
    noise = js.NoiseParams.from_std(control=[0.3, 0.05], obs=[0.1, math.radians(1.0)])
    Pinv, Rinv = np.linalg.inv(P), np.linalg.inv(R)

    def cost(s):
        d = s - x
        c = d @ Pinv @ d
        for j in range(N):
            nu = sensor.residual(jnp.asarray(z[j]), sensor(s[:3], s[3 + 2 * j : 5 + 2 * j]))
            c = c + nu @ Rinv @ nu
        return 0.5 * c

    grads = {}
    for it in (1, 50):
        f = js.EKFSLAM(
            js.Bicycle(), sensor, N, association="known", iterations=it, update_mode=mode
        )
        out, _ = eqx.filter_jit(f.update)(state, noise, meas)
        grads[it] = np.linalg.norm(jax.jit(jax.grad(cost))(out.mean))
    if mode == "batch":
        assert grads[50] < 1e-8 * max(grads[1], 1.0), grads
    else:  # each observation's own update converges; the scan as a whole is not one MAP step
        assert grads[50] < grads[1], grads
    assert grads[1] > 1e-3  # the single EKF step is not at the MAP point: the check can fail


def test_two_point_transition_jacobian_is_F_x_for_every_model():
    pose = jnp.array([1.0, -2.0, 0.7])
    models = [
        (js.Bicycle(2.5), jnp.array([3.0, 0.2])),
        (js.Unicycle(), jnp.array([2.0, 0.3])),
        (js.AcfrUte(), jnp.array([3.0, 0.15])),
        (SteeringBias(js.Bicycle(2.5), 0.03), jnp.array([3.0, 0.2])),
        (WhiteControlNoise(js.AcfrUte(), 0.025), jnp.array([3.0, 0.15])),
    ]
    for m, u in models:  # what `rigid = True` promises (the EKF's closed-form prediction)
        assert m.rigid, type(m).__name__
        Fx, _ = m.jacobians(pose, u, 0.1)
        two = m.transition_jacobian(pose, m(pose, u, 0.1))
        np.testing.assert_allclose(two, Fx, atol=1e-12, err_msg=type(m).__name__)
        np.testing.assert_allclose(two, jax.jacfwd(m.__call__)(pose, u, 0.1), atol=1e-12)


def test_rigid_trajectory_is_the_chain_of_steps():
    """`AbstractMotionModel.trajectory` of a rigid model (increments composed in closed form)
    against `step_trajectory` (the model applied one step after the other), for every
    shipped model, over a chain that turns through +-pi, with zero-length steps; values and
    the gradient w.r.t. the start pose, the controls and a model parameter."""
    rng = np.random.default_rng(7)
    S = 24
    dt = jnp.asarray(rng.uniform(0.0, 0.3, S)).at[5].set(0.0).at[17].set(0.0)
    pose = jnp.array([3.0, -1.0, 2.9])  # turning left: the heading wraps past pi
    models = [
        (js.Bicycle(2.5), [3.0, 0.4]),
        (js.Unicycle(), [2.0, 0.8]),
        (js.AcfrUte(), [3.0, 0.3]),
        (SteeringBias(js.Bicycle(2.5), 0.03), [3.0, 0.4]),
        (WhiteControlNoise(js.AcfrUte(), 0.025), [3.0, 0.3]),
    ]

    def loss(pose, u, m, traj):
        x = traj(m, pose, u, dt)
        return jnp.sum(jnp.sin(x[:, 2]) + x[:, 0] * x[:, 1] / 10)

    @eqx.filter_jit
    def both(m, u):  # poses and gradients (start pose, controls, model) of both
        grad = jax.grad(loss, (0, 1, 2))
        traj = type(m).trajectory
        return (traj(m, pose, u, dt), grad(pose, u, m, traj)), (
            step_trajectory(m, pose, u, dt),
            grad(pose, u, m, step_trajectory),
        )

    for m, u in models:
        u = jnp.asarray(u) * (1.0 + 0.2 * jnp.asarray(rng.standard_normal((S, 2))))
        (a, ga), (b, gb) = both(m, u)
        name = type(m).__name__
        assert np.any(np.diff(b[:, 2]) < -6), name  # the chain wraps past pi
        np.testing.assert_allclose(a[:, :2], b[:, :2], rtol=1e-13, atol=1e-13, err_msg=name)
        np.testing.assert_allclose(a[:, 2], b[:, 2], rtol=0, atol=1e-13, err_msg=name)
        assert np.all((a[:, 2] >= -np.pi) & (a[:, 2] < np.pi))
        np.testing.assert_array_equal(a[5], a[4])  # a zero-length step, bit for bit
        np.testing.assert_array_equal(a[17], a[16])
        for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-11, atol=1e-12, err_msg=name)
    x = jnp.array([0.0, 0.0, 0.1])  # a model that does not say it is rigid keeps the scan
    np.testing.assert_array_equal(
        Translate().trajectory(x, u, dt), step_trajectory(Translate(), x, u, dt)
    )
    for m in [js.Bicycle(2.5), Translate()]:  # float64 parameters, a float32 pose
        assert m.trajectory(x.astype(jnp.float32), u, dt).dtype == jnp.float32


@pytest.mark.parametrize("variant", ["standard", "fej", "ideal"])
def test_closed_form_prediction_is_the_step_recursion(variant):
    """`EKFSLAM._propagate` (rigid models: the epoch's steps composed in closed form) against
    `_propagate_steps` (one step at a time, any model), along a run of uneven steps and for
    the wrapped models tuning and the Victoria Park replay use; the epoch's covariance and its
    gradient w.r.t. the control noise and a model parameter."""
    motion, sensor, meas, truth, noise = _problem(seed=3, K=6, S=5)
    dts = jnp.asarray(np.random.default_rng(0).uniform(0.0, 2 * DT, meas.dt.shape))
    meas = eqx.tree_at(lambda m: m.dt, meas, dts.at[2, 1].set(0.0))
    truth = js.IdealTruth(  # the true poses the uneven steps connect (ideal's Jacobians)
        np.concatenate([truth.poses[:1], truth.poses[1:] + 0.01]), truth.landmarks
    )
    P0 = np.diag([0.05, 0.05, math.radians(2.0)]) ** 2

    @eqx.filter_jit
    def both(filt, state, e):
        Pvv = state.cov[:3, :3]
        a = filt._propagate(state, Pvv, noise.Q, e.controls, e.dt)
        b = filt._propagate_steps(state, Pvv, noise.Q, e.controls, e.dt)
        state = filt.predict(state, noise, e.controls, e.dt)
        # as an update would: the estimate moves off the pose's first estimate (FEJ's point)
        return a, b, eqx.tree_at(lambda s: s.mean, state, state.mean.at[:3].add(0.02))

    for model in [motion, SteeringBias(motion, 0.02), WhiteControlNoise(js.AcfrUte(), DT)]:
        filt = _filter(model, sensor, truth, variant)
        state = filt.init(noise, truth.poses[0], P0)
        for k in range(4):
            e = _epoch(meas, k)
            ((x1, P1, F1), l1), ((x2, P2, F2), l2), state = both(filt, state, e)
            np.testing.assert_allclose(x1, x2, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(P1, P2, rtol=1e-11, atol=1e-16)
            np.testing.assert_allclose(F1, F2, rtol=1e-12, atol=1e-14)
            if l1 is not None:
                np.testing.assert_allclose(l1.pose, l2.pose, rtol=1e-13)
                assert int(l1.step) == int(l2.step) == (k + 1) * 5

    def pvv(q, wheelbase, propagate):  # the last state, through the bicycle's parameter
        m = eqx.tree_at(lambda m: m.wheelbase, motion, wheelbase)
        f = _filter(SteeringBias(m, 0.02), sensor, truth, variant)
        (_, P, _), _ = getattr(f, propagate)(state, state.cov[:3, :3], q, e.controls, e.dt)
        return jnp.sum(P * jnp.arange(1.0, 10.0).reshape(3, 3))

    grad = jax.jit(jax.grad(pvv, argnums=(0, 1)), static_argnums=2)
    g1 = grad(noise.Q, jnp.asarray(4.0), "_propagate")
    g2 = grad(noise.Q, jnp.asarray(4.0), "_propagate_steps")
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
    assert not Translate().rigid  # a model that does not say so keeps the step recursion


@pytest.mark.slow
def test_ideal_and_fej_stay_consistent_where_the_standard_ekf_does_not(webmap):
    """One loop of the reference map, known association, 30 runs through `montecarlo`: the
    standard EKF turns over-confident as the loop goes on (Bailey et al. 2006) and its average
    pose NEES keeps growing; with Jacobians at the truth (ideal) or at the first estimates (FEJ)
    it stays bounded and the last third of the loop is back inside the 95 % band."""
    noise = webmap.noise()
    late = {}
    for name, kw in {
        "standard": {},
        "ideal": {"linearization": "ideal"},
        "fej": {"linearization": "fej"},
    }.items():
        f = js.EKFSLAM.from_scenario(webmap, association="known", **kw)
        r = js.montecarlo(f, noise, webmap, runs=30, key=jax.random.key(0))
        assert r.good_runs == 30
        a = np.asarray(r.anees_pose)
        late[name] = a[2 * len(a) // 3 :].mean()
    lo, hi = r.band(3)
    assert late["standard"] > hi, late  # measured 5.9 (band [2.19, 3.94])
    assert lo < late["ideal"] < hi, late  # measured 3.3
    assert lo < late["fej"] < hi, late  # measured 3.4


def test_variant_bad_input():
    motion, sensor = js.Bicycle(), js.RangeBearing()
    with pytest.raises(ValueError, match="iterations"):
        js.EKFSLAM(motion, sensor, 5, iterations=0)
    with pytest.raises(ValueError, match="re-linearises"):
        js.EKFSLAM(motion, sensor, 5, iterations=2, linearization="fej")
    with pytest.raises(ValueError, match="linearization"):
        js.EKFSLAM(motion, sensor, 5, linearization="oracle")
    with pytest.raises(ValueError, match="needs truth"):
        js.EKFSLAM(motion, sensor, 5, linearization="ideal")
    with pytest.raises(ValueError, match="shape"):
        js.IdealTruth(np.zeros((4, 2)), LANDMARKS)
    motion, sensor, meas, truth, noise = _problem(K=3)
    short = js.IdealTruth(truth.poses[:5], LANDMARKS)
    f = js.EKFSLAM(motion, sensor, 5, association="known", linearization="ideal", truth=short)
    with pytest.raises(ValueError, match="truth holds 5 poses"):
        js.run_filter(f, noise, meas)
