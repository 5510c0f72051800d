"""Self-tests of the plain-numpy EKF-SLAM / FastSLAM reference (tests/numpy_reference.py).

These check mathematical properties of the reference itself (finite-difference Jacobians,
agreement of update forms, information-form identities, Monte Carlo covariances, unbiased
resampling, ...) so that it can be trusted as an independent oracle for the JAX kernels.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import numpy_reference as ref
except ImportError:  # e.g. --import-mode=importlib: the tests folder is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import numpy_reference as ref

DT = 0.025
WB = 4.0
Q = np.diag([0.3**2, np.deg2rad(3.0) ** 2])
R = np.diag([0.1**2, np.deg2rad(1.0) ** 2])


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def fd_jacobian(f, x, angle_rows=(), h=1e-6):
    """Central finite-difference Jacobian of f at x; rows in angle_rows are wrapped."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        d = np.asarray(f(x + e)) - np.asarray(f(x - e))
        for r in angle_rows:
            d[r] = ref.wrap(d[r])
        cols.append(d / (2 * h))
    return np.stack(cols, axis=-1)


def random_spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def random_slam_state(rng, n_lm, pose_scale=0.05, lm_scale=0.2):
    """A pose near the origin, landmarks 5-20 m away and a random correlated SPD covariance."""
    xv = np.array([rng.normal(0, 1), rng.normal(0, 1), rng.uniform(-np.pi, np.pi)])
    rngs = rng.uniform(5, 20, n_lm)
    bears = rng.uniform(-np.pi, np.pi, n_lm)
    lm = xv[:2] + np.stack([rngs * np.cos(bears), rngs * np.sin(bears)], axis=1)
    x = np.concatenate([xv, lm.reshape(-1)])
    n = x.size
    P = random_spd(rng, n, lm_scale**2)
    P[:3, :3] += pose_scale**2 * np.eye(3)
    return x, P


def dense_H(x, idx):
    """Dense stacked Jacobian built from the per-landmark Jacobians (test-side)."""
    n = x.size
    H = np.zeros((2 * len(idx), n))
    for k, i in enumerate(idx):
        Hv, Hf = ref.range_bearing_jacobians(x[:3], x[3 + 2 * i : 5 + 2 * i])
        H[2 * k : 2 * k + 2, :3] = Hv
        H[2 * k : 2 * k + 2, 3 + 2 * i : 5 + 2 * i] = Hf
    return H


def innovations(x, z, idx):
    nu = []
    for zk, i in zip(z, idx):
        d = zk - ref.range_bearing(x[:3], x[3 + 2 * i : 5 + 2 * i])
        d[1] = ref.wrap(d[1])
        nu.append(d)
    return np.concatenate(nu)


def noisy_obs(rng, x, idx, sigma_scale=1.0):
    z = []
    for i in idx:
        zk = ref.range_bearing(x[:3], x[3 + 2 * i : 5 + 2 * i])
        zk = zk + sigma_scale * rng.multivariate_normal(np.zeros(2), R)
        zk[1] = ref.wrap(zk[1])
        z.append(zk)
    return np.array(z)


def simulate(rng, K=40, S=8, V=3.0, G=0.05):
    """Tiny version of the reference simulator: constant steer, landmarks on a grid, sensor of
    30 m range and forward half-plane; returns noisy controls, padded observations, ids, truth."""
    gx, gy = np.meshgrid(np.arange(-10.0, 45.0, 9.0), np.arange(-20.0, 30.0, 9.0))
    lms = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-1, 1, (gx.size, 2))
    M = len(lms)
    Lq = np.linalg.cholesky(Q)
    truth = np.zeros(3)
    controls = np.zeros((K, S, 2))
    z = np.zeros((K, M, 2))
    valid = np.zeros((K, M), dtype=bool)
    poses = np.zeros((K, 3))
    for k in range(K):
        for s in range(S):
            truth = ref.bicycle(truth, [V, G], DT, WB)
            controls[k, s] = np.array([V, G]) + Lq @ rng.standard_normal(2)
        poses[k] = truth
        zt = ref.range_bearing(truth, lms)
        vis = (zt[:, 0] < 30.0) & (np.abs(zt[:, 1]) < np.pi / 2)
        zn = zt + rng.standard_normal((M, 2)) @ np.linalg.cholesky(R).T
        zn[:, 1] = ref.wrap(zn[:, 1])
        z[k] = zn
        valid[k] = vis
    ids = np.tile(np.arange(M), (K, 1))
    return controls, z, valid, ids, poses, lms


# ---------------------------------------------------------------------------------------------
# models and Jacobians
# ---------------------------------------------------------------------------------------------


def test_wrap():
    a = np.linspace(-20, 20, 2001)
    w = ref.wrap(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert ref.wrap(np.pi) == -np.pi
    assert ref.wrap(-np.pi) == -np.pi
    assert ref.wrap(0.3) == pytest.approx(0.3)


def test_motion_model_values():
    out = ref.bicycle([1.0, 2.0, 0.0], [3.0, 0.0], 0.5, WB)
    assert np.allclose(out, [2.5, 2.0, 0.0])
    out = ref.bicycle([0.0, 0.0, np.pi / 2], [2.0, np.pi / 6], 1.0, 4.0)
    a = np.pi / 2 + np.pi / 6
    assert np.allclose(out, [2 * np.cos(a), 2 * np.sin(a), np.pi / 2 + 2 * 0.5 / 4.0])
    out = ref.unicycle([0.0, 0.0, np.pi / 2], [2.0, 0.1], 0.5)
    assert np.allclose(out, [0.0, 1.0, np.pi / 2 + 0.05])
    # heading wrapped
    out = ref.unicycle([0.0, 0.0, np.pi - 0.01], [0.0, 1.0], 0.1)
    assert out[2] == pytest.approx(-np.pi + 0.09)
    # broadcasting over particles equals the loop
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(5, 3))
    us = rng.normal(size=(5, 2))
    batched = ref.bicycle(xs, us, DT, WB)
    assert np.allclose(batched, [ref.bicycle(a, b, DT, WB) for a, b in zip(xs, us)])


@pytest.mark.parametrize("seed", range(5))
def test_motion_jacobians_fd(seed):
    rng = np.random.default_rng(seed)
    xv = np.array([rng.normal(), rng.normal(), rng.uniform(-3, 3)])
    u = np.array([rng.uniform(0.5, 5), rng.uniform(-0.5, 0.5)])
    dt = 0.3  # large enough to make all entries significant
    Fx, Fu = ref.bicycle_jacobians(xv, u, dt, WB)
    assert np.allclose(Fx, fd_jacobian(lambda a: ref.bicycle(a, u, dt, WB), xv, (2,)), atol=1e-6)
    assert np.allclose(Fu, fd_jacobian(lambda b: ref.bicycle(xv, b, dt, WB), u, (2,)), atol=1e-6)
    Fx, Fu = ref.unicycle_jacobians(xv, u, dt)
    assert np.allclose(Fx, fd_jacobian(lambda a: ref.unicycle(a, u, dt), xv, (2,)), atol=1e-6)
    assert np.allclose(Fu, fd_jacobian(lambda b: ref.unicycle(xv, b, dt), u, (2,)), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_observation_jacobians_fd(seed):
    rng = np.random.default_rng(seed)
    xv = np.array([rng.normal(), rng.normal(), rng.uniform(-3, 3)])
    m = xv[:2] + rng.uniform(2, 10) * np.array([np.cos(t := rng.uniform(-3, 3)), np.sin(t)])
    Hv, Hf = ref.range_bearing_jacobians(xv, m)
    assert np.allclose(Hv, fd_jacobian(lambda a: ref.range_bearing(a, m), xv, (1,)), atol=1e-6)
    assert np.allclose(Hf, fd_jacobian(lambda b: ref.range_bearing(xv, b), m, (1,)), atol=1e-6)
    z = ref.range_bearing(xv, m)
    Gv, Gz = ref.inverse_range_bearing_jacobians(xv, z)
    assert np.allclose(Gv, fd_jacobian(lambda a: ref.inverse_range_bearing(a, z), xv), atol=1e-6)
    assert np.allclose(Gz, fd_jacobian(lambda b: ref.inverse_range_bearing(xv, b), z), atol=1e-6)
    # inverse observation is the inverse of the observation
    assert np.allclose(ref.inverse_range_bearing(xv, z), m, atol=1e-12)
    # Gz is the inverse of Hf at the same point
    assert np.allclose(Gz @ Hf, np.eye(2), atol=1e-12)


def test_observation_vectorised_matches_single():
    rng = np.random.default_rng(1)
    xv = np.array([0.5, -1.0, 2.8])
    lm = rng.uniform(-20, 20, (7, 2))
    z = ref.range_bearing(xv, lm)
    Hv, Hf = ref.range_bearing_jacobians(xv, lm)
    for i in range(7):
        assert np.allclose(z[i], ref.range_bearing(xv, lm[i]))
        hv, hf = ref.range_bearing_jacobians(xv, lm[i])
        assert np.allclose(Hv[i], hv) and np.allclose(Hf[i], hf)
    assert np.all(z[:, 1] >= -np.pi) and np.all(z[:, 1] < np.pi)
    # the definition: bearing = wrap(atan2(dy, dx) - phi)
    d = lm - xv[:2]
    assert np.allclose(z[:, 0], np.hypot(d[:, 0], d[:, 1]))
    assert np.allclose(ref.wrap(z[:, 1] - (np.arctan2(d[:, 1], d[:, 0]) - xv[2])), 0)


# ---------------------------------------------------------------------------------------------
# EKF predict / augment
# ---------------------------------------------------------------------------------------------


def test_predict_matches_block_form():
    rng = np.random.default_rng(2)
    x, P = random_slam_state(rng, 4)
    u = np.array([3.0, 0.2])
    x1, P1 = ref.ekf_predict(x, P, u, Q, DT, WB)
    Fx, Fu = ref.bicycle_jacobians(x[:3], u, DT, WB)
    assert np.allclose(x1[:3], ref.bicycle(x[:3], u, DT, WB))
    assert np.array_equal(x1[3:], x[3:])
    assert np.allclose(P1[:3, :3], Fx @ P[:3, :3] @ Fx.T + Fu @ Q @ Fu.T, atol=1e-14)
    assert np.allclose(P1[:3, 3:], Fx @ P[:3, 3:], atol=1e-14)
    assert np.allclose(P1[3:, :3], P1[:3, 3:].T, atol=1e-14)
    assert np.array_equal(P1[3:, 3:], P[3:, 3:]) or np.allclose(P1[3:, 3:], P[3:, 3:], atol=0)
    # zero initial covariance: P becomes Fu Q Fu^T
    _, P0 = ref.ekf_predict(np.zeros(3), np.zeros((3, 3)), u, Q, DT, WB)
    Fx, Fu = ref.bicycle_jacobians(np.zeros(3), u, DT, WB)
    assert np.allclose(P0, Fu @ Q @ Fu.T)


def test_augment_block_formula():
    rng = np.random.default_rng(3)
    x, P = random_slam_state(rng, 3)
    z = np.array([7.0, 0.4])
    x1, P1 = ref.ekf_augment(x, P, z, R)
    n = x.size
    assert x1.size == n + 2
    assert np.allclose(x1[n:], ref.inverse_range_bearing(x[:3], z))
    Gv, Gz = ref.inverse_range_bearing_jacobians(x[:3], z)
    assert np.allclose(P1[:n, :n], P, atol=1e-14)
    assert np.allclose(P1[n:, :3], Gv @ P[:3, :3], atol=1e-14)  # P_fv = Gv Pvv
    assert np.allclose(P1[n:, 3:n], Gv @ P[:3, 3:], atol=1e-14)  # P_fm = Gv Pvm
    assert np.allclose(P1[n:, n:], Gv @ P[:3, :3] @ Gv.T + Gz @ R @ Gz.T, atol=1e-14)
    assert np.allclose(P1, P1.T, atol=1e-14)
    # augmenting from the empty map with zero pose covariance
    x0, P0 = ref.ekf_augment(np.zeros(3), np.zeros((3, 3)), z, R)
    Gv, Gz = ref.inverse_range_bearing_jacobians(np.zeros(3), z)
    assert np.allclose(P0[3:, 3:], Gz @ R @ Gz.T) and np.allclose(P0[3:, :3], 0)


def test_augment_linear_case_monte_carlo():
    """With no heading and bearing uncertainty the augmentation map is linear in (x, y, r), so
    the linearised covariance must equal the true covariance of the augmented state."""
    rng = np.random.default_rng(4)
    x = np.array([1.0, -2.0, 0.7, 5.0, 5.0])
    P = np.zeros((5, 5))
    A = rng.normal(size=(4, 4)) * 0.3
    idx = [0, 1, 3, 4]  # everything but the heading
    P[np.ix_(idx, idx)] = A @ A.T + 0.01 * np.eye(4)
    Rl = np.diag([0.2**2, 0.0])
    z = np.array([8.0, -0.3])
    _, P1 = ref.ekf_augment(x, P, z, Rl)
    n_s = 200_000
    # Sample the non-singular block only (the heading and the bearing are exact): a square
    # root of the singular P would leak LAPACK's last bits (~1e-9) into the zero directions.
    xs = np.tile(x, (n_s, 1))
    xs[:, idx] += rng.standard_normal((n_s, 4)) @ np.linalg.cholesky(P[np.ix_(idx, idx)]).T
    zs = np.tile(z, (n_s, 1))
    zs[:, 0] += np.sqrt(Rl[0, 0]) * rng.standard_normal(n_s)
    ms = ref.inverse_range_bearing(xs[:, :3], zs)
    samples = np.concatenate([xs, ms], axis=1)
    emp = np.cov(samples.T)
    sd = np.sqrt(np.diag(P1))
    zero = sd == 0  # the heading: exactly zero in the linearised covariance and the samples
    assert zero.tolist() == [False, False, True, False, False, False, False]
    assert np.all(P1[zero] == 0) and np.all(P1[:, zero] == 0)
    assert np.abs(emp[zero]).max() < 1e-12 and np.abs(emp[:, zero]).max() < 1e-12  # round-off
    nz = np.outer(~zero, ~zero)
    assert np.max(np.abs(emp - P1)[nz] / np.outer(sd, sd)[nz]) < 0.02


# ---------------------------------------------------------------------------------------------
# EKF update
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [True, False])
def test_update_forms_agree(batch):
    rng = np.random.default_rng(5)
    x, P = random_slam_state(rng, 6)
    idx = np.array([4, 0, 2, 5])
    z = noisy_obs(rng, x, idx, sigma_scale=3.0)
    out = {
        f: ref.ekf_update(x, P, z, idx, R, batch=batch, form=f)
        for f in ("cholesky", "joseph", "naive")
    }
    for f in ("joseph", "naive"):
        assert np.allclose(out[f][0], out["cholesky"][0], atol=1e-10, rtol=0)
        assert np.allclose(out[f][1], out["cholesky"][1], atol=1e-10, rtol=0)
    # inputs untouched
    x2, P2 = random_slam_state(np.random.default_rng(5), 6)
    assert np.array_equal(x, x2) and np.array_equal(P, P2)


def test_cholesky_update_vs_naive_formula():
    rng = np.random.default_rng(6)
    x, P = random_slam_state(rng, 5)
    idx = np.array([1, 3, 4])
    z = noisy_obs(rng, x, idx)
    H = dense_H(x, idx)
    nu = innovations(x, z, idx)
    RR = np.kron(np.eye(3), R)
    S = H @ P @ H.T + RR
    W = P @ H.T @ np.linalg.inv(S)
    x_exp = x + W @ nu
    x_exp[2] = ref.wrap(x_exp[2])
    P_exp = P - W @ S @ W.T
    x1, P1 = ref.ekf_update(x, P, z, idx, R, batch=True, form="cholesky")
    assert np.allclose(x1, x_exp, atol=1e-10, rtol=0)
    assert np.allclose(P1, P_exp, atol=1e-10, rtol=0)
    assert np.array_equal(P1, P1.T)


def test_batch_update_information_form():
    """P_new^-1 = P^-1 + H^T R^-1 H and x_new = x + P_new H^T R^-1 nu (H at the prior state)."""
    rng = np.random.default_rng(7)
    x, P = random_slam_state(rng, 4)
    idx = np.array([3, 1])
    z = noisy_obs(rng, x, idx, sigma_scale=2.0)
    H = dense_H(x, idx)
    nu = innovations(x, z, idx)
    RRinv = np.linalg.inv(np.kron(np.eye(2), R))
    x1, P1 = ref.ekf_update(x, P, z, idx, R)
    info = np.linalg.inv(P) + H.T @ RRinv @ H
    assert np.allclose(np.linalg.inv(P1), info, rtol=1e-7, atol=1e-6)
    x_exp = x + P1 @ H.T @ RRinv @ nu
    assert np.allclose(ref.wrap(x1 - x_exp)[2], 0, atol=1e-9)
    assert np.allclose(x1[[0, 1, *range(3, x.size)]], x_exp[[0, 1, *range(3, x.size)]], atol=1e-9)


@pytest.mark.parametrize("form", ["cholesky", "joseph", "naive"])
def test_single_observation_batch_equals_sequential(form):
    rng = np.random.default_rng(8)
    x, P = random_slam_state(rng, 3)
    z = noisy_obs(rng, x, [2])
    xb, Pb = ref.ekf_update(x, P, z, [2], R, batch=True, form=form)
    xs, Ps = ref.ekf_update(x, P, z, [2], R, batch=False, form=form)
    assert np.allclose(xb, xs, atol=1e-13) and np.allclose(Pb, Ps, atol=1e-13)


def test_batch_and_sequential_both_reduce_uncertainty():
    rng = np.random.default_rng(9)
    x, P = random_slam_state(rng, 5)
    idx = np.array([0, 1, 2, 3, 4])
    z = noisy_obs(rng, x, idx, sigma_scale=3.0)
    for batch in (True, False):
        x1, P1 = ref.ekf_update(x, P, z, idx, R, batch=batch)
        assert np.trace(P1) < np.trace(P)
        assert np.all(np.linalg.eigvalsh(P1) > 0)
        assert np.all(np.linalg.eigvalsh(P - P1) > -1e-12)  # P1 <= P
        assert -np.pi <= x1[2] < np.pi
    # and they are not identical for several nonlinear observations
    xb, _ = ref.ekf_update(x, P, z, idx, R, batch=True)
    xs, _ = ref.ekf_update(x, P, z, idx, R, batch=False)
    assert not np.allclose(xb, xs, atol=1e-12)


def test_update_heading_wraps():
    # estimate at the wrap boundary pulled across it by the observation
    x = np.array([0.0, 0.0, np.pi - 0.01, -10.0, 0.0])
    P = np.diag([1e-4, 1e-4, 0.05**2, 1e-6, 1e-6])
    z = np.array([[10.0, ref.wrap(-0.03)]])  # bearing implies heading pi + 0.03
    x1, _ = ref.ekf_update(x, P, z, [0], R)
    assert -np.pi <= x1[2] < np.pi
    assert x1[2] < 0  # crossed the boundary
    assert abs(ref.wrap(x1[2] - (np.pi + 0.02))) < 0.02


def test_update_bearing_innovation_wraps():
    """Landmark right behind the vehicle: predicted bearing just below pi, measured bearing just
    above -pi. The innovation must be the small wrapped difference, not ~2 pi."""
    x = np.array([0.0, 0.0, 0.0, -10.0, 0.01])
    P = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    zhat = ref.range_bearing(x[:3], x[3:])
    assert zhat[1] > np.pi - 0.01
    z = np.array([[10.0, ref.wrap(zhat[1] + 0.004)]])
    assert z[0, 1] < -np.pi + 0.01
    for batch in (True, False):
        x1, _ = ref.ekf_update(x, P, z, [0], R, batch=batch)
        assert np.max(np.abs(ref.wrap(x1 - x))) < 0.01
    _, _, ll = ref.fastslam_landmark_update(x[:3], x[3:], P[3:, 3:], z[0], R)
    assert ll > -5.0
    _, _, _, info = ref.nn_associate(x, P, z, R)
    assert info.tolist() == [0]


# ---------------------------------------------------------------------------------------------
# data association
# ---------------------------------------------------------------------------------------------


def test_nn_associate_toy_map():
    lm = np.array([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -10.0]])
    x = np.concatenate([np.zeros(3), lm.ravel()])
    P = np.eye(x.size) * 1e-6
    zt = ref.range_bearing(x[:3], lm)
    z = np.array(
        [
            zt[2],  # landmark 2
            ref.range_bearing(x[:3], [10.0, 5.0]),  # far from everything: new
            zt[0] + [0.3, 0.0],  # NIS ~ 9 against landmark 0: discard
            zt[1] + [0.05, 0.005],  # landmark 1 (NIS ~ 0.33)
        ]
    )
    az, aidx, nz, info = ref.nn_associate(x, P, z, R)
    assert info.tolist() == [2, -1, -2, 1]
    assert aidx.tolist() == [2, 1] and np.allclose(az, z[[0, 3]])
    assert np.allclose(nz, z[[1]])
    # a wider reject gate accepts the discarded one
    _, _, _, info = ref.nn_associate(x, P, z, R, gate_reject=16.0)
    assert info.tolist() == [2, -1, 0, 1]
    # empty map: everything is new
    az, aidx, nz, info = ref.nn_associate(np.zeros(3), np.zeros((3, 3)), z, R)
    assert info.tolist() == [-1] * 4 and len(az) == 0 and len(aidx) == 0 and len(nz) == 4


def test_nn_prefers_normalised_distance_over_nis():
    """Landmark 0 is vague (small NIS, large det S); landmark 1 is sharp (larger NIS, tiny det S).
    The normalised distance NIS + ln det S must pick landmark 1."""
    x = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 10.0, 0.3])
    P = np.zeros((7, 7))
    P[3:5, 3:5] = 4.0 * np.eye(2)
    P[5:7, 5:7] = 1e-6 * np.eye(2)
    z = ref.range_bearing(x[:3], [10.15, 0.3])[None]
    nis, nd = ref._association_scores(x, P, z, R)
    assert nis[0, 0] < nis[0, 1] < 4.0 and nd[0, 1] < nd[0, 0]
    _, aidx, _, info = ref.nn_associate(x, P, z, R)
    assert info.tolist() == [1] and aidx.tolist() == [1]


@pytest.mark.parametrize("seed", range(4))
def test_nn_associate_matches_brute_force(seed):
    rng = np.random.default_rng(seed + 20)
    x, P = random_slam_state(rng, 8, pose_scale=0.1, lm_scale=0.3)
    N = 8
    z = np.concatenate([noisy_obs(rng, x, rng.choice(N, 5), 2.0), rng.uniform(-1, 1, (3, 2))])
    z[:, 0] = np.abs(z[:, 0]) + 1
    gr, ga = 4.0 + rng.uniform(0, 5), 25.0
    _, _, _, info = ref.nn_associate(x, P, z, R, gr, ga)
    nis_all, nd_all = ref._association_scores(x, P, z, R)
    for k in range(len(z)):
        best, best_nd, min_nis = -1, np.inf, np.inf
        for i in range(N):
            H = dense_H(x, [i])
            S = H @ P @ H.T + R
            nu = innovations(x, z[k : k + 1], [i])
            nis = nu @ np.linalg.inv(S) @ nu
            nd = nis + np.log(np.linalg.det(S))
            assert nis_all[k, i] == pytest.approx(nis, rel=1e-9)
            assert nd_all[k, i] == pytest.approx(nd, rel=1e-9, abs=1e-9)
            min_nis = min(min_nis, nis)
            if nis < gr and nd < best_nd:
                best, best_nd = i, nd
        expected = best if best >= 0 else (-1 if min_nis > ga else -2)
        assert info[k] == expected


# ---------------------------------------------------------------------------------------------
# EKF-SLAM step / run
# ---------------------------------------------------------------------------------------------


def test_ekf_slam_step_known_ids():
    controls = np.tile([3.0, 0.0], (8, 1))
    xv_true = np.zeros(3)
    for u in controls:
        xv_true = ref.bicycle(xv_true, u, DT, WB)
    lm = np.array([[10.0, 2.0], [12.0, -3.0]])
    z = ref.range_bearing(xv_true, lm)
    x, P, info = ref.ekf_slam_step(
        np.zeros(3), np.zeros((3, 3)), controls, DT, WB, Q, z, R, ids=[7, 3], id_table={}
    )
    assert info["id_table"] == {7: 0, 3: 1}
    assert info["assoc"].tolist() == [-1, -1] and info["landmark"].tolist() == [0, 1]
    assert np.all(np.isnan(info["nis"])) and info["n_landmarks"] == 2
    assert np.allclose(x[3:].reshape(2, 2), lm, atol=1e-9)
    # next epoch: id 3 re-observed (update), id 5 new (augment), id 5 repeated (discarded)
    xv_true2 = xv_true
    for u in controls:
        xv_true2 = ref.bicycle(xv_true2, u, DT, WB)
    z2 = ref.range_bearing(xv_true2, np.array([lm[1], [15.0, 0.0], [15.0, 0.0]]))
    x2, P2, info2 = ref.ekf_slam_step(
        x, P, controls, DT, WB, Q, z2, R, ids=[3, 5, 5], id_table=info["id_table"]
    )
    assert info2["id_table"] == {7: 0, 3: 1, 5: 2}
    assert info2["assoc"].tolist() == [1, -1, -2] and info2["landmark"].tolist() == [1, 2, -2]
    assert np.isfinite(info2["nis"][0]) and np.all(np.isnan(info2["nis"][1:]))
    assert x2.size == 3 + 6
    # the update reduced the pose uncertainty relative to the pure prediction
    xp, Pp = x, P
    for u in controls:
        xp, Pp = ref.ekf_predict(xp, Pp, u, Q, DT, WB)
    assert np.trace(P2[:3, :3]) < np.trace(Pp[:3, :3])
    # the step is exactly predict x S, update, augment
    xe, Pe = ref.ekf_update(xp, Pp, z2[:1], [1], R)
    xe, Pe = ref.ekf_augment(xe, Pe, z2[1], R)
    assert np.allclose(x2, xe, atol=1e-12) and np.allclose(P2, Pe, atol=1e-12)
    # its NIS uses the individual S at the predicted state
    H = dense_H(xp, [1])
    nu = innovations(xp, z2[:1], [1])
    assert info2["nis"][0] == pytest.approx(nu @ np.linalg.solve(H @ Pp @ H.T + R, nu))


def test_run_ekf_slam_nn_equals_known_and_is_consistent():
    rng = np.random.default_rng(11)
    controls, z, valid, ids, poses, lms = simulate(rng, K=40)
    known = ref.run_ekf_slam(controls, DT, WB, Q, z, valid, R, ids=ids)
    nn = ref.run_ekf_slam(controls, DT, WB, Q, z, valid, R)
    # well-separated landmarks: NN creates the same landmarks in the same order, every
    # association it accepts is the true one, and it discards about P(chi2_2 > 4) = 13.5%
    assert np.array_equal(known["n_landmarks"], nn["n_landmarks"])
    ka, na = known["assoc"], nn["assoc"]
    assert np.array_equal(ka == -1, na == -1) and np.array_equal(ka == -3, na == -3)
    assert np.array_equal(na[na >= 0], ka[na >= 0])
    frac_discarded = np.mean(na[ka >= 0] == -2)
    assert 0.05 < frac_discarded < 0.25
    assert np.max(np.abs(known["pose"][:, :2] - nn["pose"][:, :2])) < 0.1
    assert known["n_landmarks"][-1] == len(np.unique(np.flatnonzero(valid.any(axis=0))))
    assert known["pose"].shape == (40, 3) and known["pose_cov"].shape == (40, 3, 3)
    # filter statistics are sane on this short run
    nis = known["nis"][np.isfinite(known["nis"])]
    assert nis.size > 300 and 1.5 < nis.mean() < 2.6
    err = poses - known["pose"]
    err[:, 2] = ref.wrap(err[:, 2])
    nees = np.einsum("ki,kij,kj->k", err[1:], np.linalg.inv(known["pose_cov"][1:]), err[1:])
    assert nees.mean() < 10.0
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 1.0
    # sequential update gives a similar (not identical) answer
    seq = ref.run_ekf_slam(controls, DT, WB, Q, z, valid, R, ids=ids, batch=False)
    assert np.max(np.abs(seq["pose"][:, :2] - known["pose"][:, :2])) < 0.05


# ---------------------------------------------------------------------------------------------
# FastSLAM pieces
# ---------------------------------------------------------------------------------------------


def test_fastslam_landmark_update_is_kalman_update():
    rng = np.random.default_rng(12)
    xv = np.array([1.0, 2.0, 0.4])
    mean = np.array([8.0, 5.0])
    cov = random_spd(rng, 2, 0.3)
    z = ref.range_bearing(xv, mean + [0.2, -0.1]) + [0.05, 0.01]
    m1, c1, ll = ref.fastslam_landmark_update(xv, mean, cov, z, R)
    # generic 2-state Kalman update with the linearised observation
    _, Hf = ref.range_bearing_jacobians(xv, mean)
    nu = z - ref.range_bearing(xv, mean)
    nu[1] = ref.wrap(nu[1])
    S = Hf @ cov @ Hf.T + R
    K = cov @ Hf.T @ np.linalg.inv(S)
    assert np.allclose(m1, mean + K @ nu, atol=1e-12)
    assert np.allclose(c1, (np.eye(2) - K @ Hf) @ cov, atol=1e-12)
    expected_ll = np.log(
        np.exp(-0.5 * nu @ np.linalg.inv(S) @ nu) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
    )
    assert ll == pytest.approx(expected_ll, abs=1e-10)
    # equals the EKF-SLAM update of the landmark block with a perfectly known pose
    x = np.concatenate([xv, mean])
    P = np.zeros((5, 5))
    P[3:, 3:] = cov
    x2, P2 = ref.ekf_update(x, P, z[None], [0], R)
    assert np.allclose(x2[3:], m1, atol=1e-12) and np.allclose(P2[3:, 3:], c1, atol=1e-12)
    assert np.allclose(x2[:3], xv) and np.allclose(P2[:3], 0)


def test_fastslam_new_landmark_matches_augment():
    xv = np.array([-1.0, 0.5, 2.0])
    z = np.array([12.0, -0.7])
    m, c = ref.fastslam_new_landmark(xv, z, R)
    x1, P1 = ref.ekf_augment(xv, np.zeros((3, 3)), z, R)
    assert np.allclose(m, x1[3:]) and np.allclose(c, P1[3:, 3:])
    assert np.allclose(ref.range_bearing(xv, m), z)


def test_fastslam2_proposal():
    rng = np.random.default_rng(13)
    xv = np.array([0.5, -0.2, 0.3])
    Pv = random_spd(rng, 3, 0.05)
    means = np.array([[10.0, 3.0], [-4.0, 9.0]])
    covs = np.stack([random_spd(rng, 2, 0.1), random_spd(rng, 2, 0.1)])
    z = np.array([ref.range_bearing(xv + [0.1, 0.05, -0.02], mm) for mm in means])
    # no observation: proposal = prediction
    m0, P0 = ref.fastslam2_proposal(xv, Pv, means[:0], covs[:0], z[:0], R)
    assert np.array_equal(m0, xv) and np.array_equal(P0, Pv)
    # one landmark: information form == Kalman form with observation noise S = Hf Pf Hf^T + R
    m1, P1 = ref.fastslam2_proposal(xv, Pv, means[:1], covs[:1], z[:1], R)
    Hv, Hf = ref.range_bearing_jacobians(xv, means[0])
    Sj = Hf @ covs[0] @ Hf.T + R
    K = Pv @ Hv.T @ np.linalg.inv(Hv @ Pv @ Hv.T + Sj)
    nu = z[0] - ref.range_bearing(xv, means[0])
    nu[1] = ref.wrap(nu[1])
    assert np.allclose(P1, Pv - K @ Hv @ Pv, atol=1e-12)
    assert np.allclose(m1, xv + K @ nu, atol=1e-12)
    # two landmarks: second step re-linearised at the first step's mean
    m2, P2 = ref.fastslam2_proposal(xv, Pv, means, covs, z, R)
    mb, Pb = ref.fastslam2_proposal(m1, P1, means[1:], covs[1:], z[1:], R)
    assert np.allclose(m2, mb, atol=1e-12) and np.allclose(P2, Pb, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(np.linalg.inv(P2) - np.linalg.inv(Pv)) > 0)
    # heading wrapped when the refinement pulls it across pi
    xw = np.array([0.0, 0.0, np.pi - 0.002])
    zw = ref.range_bearing(np.array([0.0, 0.0, -np.pi + 0.003]), means[:1])
    mw, _ = ref.fastslam2_proposal(
        xw, np.diag([1e-6, 1e-6, 0.1**2]), means[:1], covs[:1] * 1e-6, zw, R
    )
    assert -np.pi <= mw[2] < 0
    # the proposal moved towards the pose that generated the observations
    assert np.linalg.norm(m2 - (xv + [0.1, 0.05, -0.02])) < np.linalg.norm([0.1, 0.05, 0.02])


# ---------------------------------------------------------------------------------------------
# resampling
# ---------------------------------------------------------------------------------------------

W_TEST = np.array([0.31, 0.0, 0.05, 0.22, 0.137, 0.003, 0.08, 0.2])


def _draw(name, w, rng):
    P = len(w)
    if name == "systematic":
        return ref.resample_systematic(w, rng.random())
    return getattr(ref, f"resample_{name}")(w, rng.random(P))


@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial", "residual"])
def test_resampling_unbiased(name):
    rng = np.random.default_rng(14)
    w = W_TEST / W_TEST.sum()
    P = len(w)
    n_draws = 4000
    counts = np.zeros((n_draws, P))
    for t in range(n_draws):
        a = _draw(name, w, rng)
        assert a.shape == (P,) and a.dtype.kind == "i"
        assert a.min() >= 0 and a.max() < P
        counts[t] = np.bincount(a, minlength=P)
    assert np.all(counts[:, 1] == 0)  # zero weight never drawn
    mean = counts.mean(axis=0)
    se = counts.std(axis=0) / np.sqrt(n_draws) + 1e-3
    assert np.all(np.abs(mean - P * w) < 5 * se)
    if name in ("systematic", "residual"):
        assert np.all(counts >= np.floor(P * w))
    if name == "systematic":
        assert np.all(counts <= np.ceil(P * w))
    if name == "multinomial":  # multinomial variance P w (1 - w)
        assert np.allclose(counts.var(axis=0), P * w * (1 - w), rtol=0.15, atol=0.01)


def test_resampling_deterministic_cases():
    P = 6
    w = np.full(P, 1 / P)
    assert ref.resample_systematic(w, 0.0).tolist() == list(range(P))  # boundaries exact
    assert ref.resample_systematic(w, 0.999).tolist() == list(range(P))
    assert ref.resample_stratified(w, np.full(P, 0.5)).tolist() == list(range(P))
    assert ref.resample_residual(w, np.zeros(P)).tolist() == list(range(P))
    one = np.zeros(P)
    one[3] = 1.0
    for name in ("systematic", "stratified", "multinomial", "residual"):
        assert _draw(name, one, np.random.default_rng(0)).tolist() == [3] * P
    # multinomial keeps the order of the uniforms
    w2 = np.array([0.5, 0.25, 0.25])
    assert ref.resample_multinomial(w2, np.array([0.9, 0.1, 0.6])).tolist() == [2, 0, 1]


def test_residual_resampling_explicit():
    w = np.array([0.5, 0.25, 0.25])
    # floor(3 w) = (1, 0, 0): one deterministic copy of 0, two draws from residuals
    # (0.5, 0.75, 0.75) / 2 = (0.25, 0.375, 0.375) with u[:2]
    a = ref.resample_residual(w, np.array([0.1, 0.9, 0.0]))
    assert a.tolist() == [0, 0, 2]
    a = ref.resample_residual(w, np.array([0.3, 0.5, 0.99]))
    assert a.tolist() == [0, 1, 1]


# ---------------------------------------------------------------------------------------------
# FastSLAM 1.0 run
# ---------------------------------------------------------------------------------------------


def test_run_fastslam1_tracks_truth():
    rng = np.random.default_rng(15)
    controls, z, valid, ids, poses, lms = simulate(rng, K=15)
    out = ref.run_fastslam1(controls, DT, WB, Q, z, valid, ids, R, 30, np.random.default_rng(1))
    assert out["pose"].shape == (15, 3) and out["neff"].shape == (15,)
    assert np.all(out["neff"] > 0) and np.all(out["neff"] <= 30 + 1e-9)
    assert np.any(out["neff"] < 30 * 0.75)  # observations do discriminate between particles
    err = poses - out["pose"]
    err[:, 2] = ref.wrap(err[:, 2])
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 1.0
    assert np.max(np.abs(err[:, 2])) < 0.1
    assert np.isclose(out["weights"].sum(), 1.0)
    # each particle's map is close to the truth for the landmarks it has seen
    seen = sorted(out["id_table"].items(), key=lambda kv: kv[1])
    lm_est = np.einsum("p,pni->ni", out["weights"], out["landmark_means"])
    lm_true = lms[[ident for ident, _ in seen]]
    assert np.max(np.linalg.norm(lm_est - lm_true, axis=1)) < 1.5
    # resampling resets the weights: always vs never
    kw = dict(num_particles=20, rng=np.random.default_rng(2))
    always = ref.run_fastslam1(
        controls[:6], DT, WB, Q, z[:6], valid[:6], ids[:6], R, resample_threshold=1.01, **kw
    )
    assert np.allclose(always["weights"], 1 / 20)
    kw = dict(num_particles=20, rng=np.random.default_rng(2))
    never = ref.run_fastslam1(
        controls[:6], DT, WB, Q, z[:6], valid[:6], ids[:6], R, resample_threshold=0.0, **kw
    )
    assert never["neff"].min() < 0.75 * 20 and np.std(never["weights"]) > 0
    assert never["neff"][-1] == pytest.approx(1 / np.sum(never["weights"] ** 2))
    # same generator seed -> same result (all randomness comes from rng)
    out2 = ref.run_fastslam1(controls, DT, WB, Q, z, valid, ids, R, 30, np.random.default_rng(1))
    assert np.array_equal(out["pose"], out2["pose"])
