"""Plain-numpy reference implementation of EKF-SLAM and FastSLAM.

This module is an *independent* float64 re-implementation of EKF-SLAM and FastSLAM as
Durrant-Whyte & Bailey's tutorial (2006) and the Bailey & Nieto MATLAB simulators describe
them. It exists to cross-check the JAX kernels of ``jaxslam`` and as the
"plain numpy per-run loop" baseline in benchmarks. It uses numpy only, grows the state
dynamically (like the MATLAB simulator) and favours clarity over speed, while vectorising
within a step where that is natural.

Conventions
-----------
* Pose ``xv = (x, y, phi)``. EKF state ``x = [x, y, phi, m1x, m1y, m2x, m2y, ...]`` with the
  landmarks in order of creation; landmark ``i`` (0-based) lives at ``x[3+2i : 5+2i]``.
* Angles are wrapped to ``[-pi, pi)`` by ``wrap(a) = (a + pi) % (2 pi) - pi``. The heading
  state is wrapped after every prediction *and* after every EKF update.
* Bicycle (front-wheel referenced) model with control ``u = (V, G)``; unicycle model with
  control ``u = (v, omega)``.
* Range-bearing observation ``h(xv, m) = (|m - p|, wrap(atan2(dy, dx) - phi))``; innovations
  ``nu = z - h`` have their bearing component wrapped.
* ``Q = diag(sigma_V^2, sigma_G^2)`` is the per-step control noise, ``R = diag(sigma_r^2,
  sigma_b^2)`` the observation noise (any symmetric PSD / PD matrices are accepted).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wrap",
    "bicycle",
    "bicycle_jacobians",
    "unicycle",
    "unicycle_jacobians",
    "range_bearing",
    "range_bearing_jacobians",
    "inverse_range_bearing",
    "inverse_range_bearing_jacobians",
    "ekf_predict",
    "ekf_augment",
    "ekf_update",
    "nn_associate",
    "ekf_slam_step",
    "run_ekf_slam",
    "fastslam_landmark_update",
    "fastslam_new_landmark",
    "fastslam2_proposal",
    "resample_systematic",
    "resample_stratified",
    "resample_multinomial",
    "resample_residual",
    "run_fastslam1",
]

TWO_PI = 2.0 * np.pi
LOG_TWO_PI = np.log(TWO_PI)


# ---------------------------------------------------------------------------------------------
# Angles and small helpers
# ---------------------------------------------------------------------------------------------


def wrap(a):
    """Wrap angle(s) to ``[-pi, pi)`` via ``(a + pi) % (2 pi) - pi`` (float64, any shape)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % TWO_PI - np.pi


def _sym(A):
    """Symmetric part ``(A + A^T) / 2`` of a square matrix (last two axes)."""
    return 0.5 * (A + (A.T if A.ndim == 2 else np.swapaxes(A, -1, -2)))


def _psd_sqrt(A):
    """A square root ``L`` with ``L L^T = A`` for a symmetric PSD matrix (eigen-decomposition,
    so singular matrices such as ``Q = 0`` are fine)."""
    vals, vecs = np.linalg.eigh(_sym(np.asarray(A, dtype=np.float64)))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


def _inv_logdet_2x2(S):
    """Inverse and log-determinant of a 2x2 matrix in closed form (avoids LAPACK call overhead
    in the per-particle loops)."""
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    inv = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
    return inv, np.log(det)


def _logsumexp(a):
    """``log(sum(exp(a)))`` computed stably for a 1-D array."""
    amax = np.max(a)
    return amax + np.log(np.sum(np.exp(a - amax)))


def _num_landmarks(x):
    """Number of landmarks in an EKF state vector."""
    return (np.shape(x)[0] - 3) // 2


# ---------------------------------------------------------------------------------------------
# Motion models
# ---------------------------------------------------------------------------------------------


def bicycle(xv, u, dt, wb):
    """Front-wheel-referenced bicycle model (Bailey & Nieto), noise free.

    ``x += V dt cos(phi + G)``, ``y += V dt sin(phi + G)``, ``phi = wrap(phi + V dt sin(G) / WB)``.

    Broadcasts over leading axes: ``xv`` is ``(..., 3)`` and ``u = (V, G)`` is ``(..., 2)``.
    """
    xv = np.asarray(xv, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    x, y, phi = xv[..., 0], xv[..., 1], xv[..., 2]
    V, G = u[..., 0], u[..., 1]
    a = phi + G
    return np.stack(
        [x + V * dt * np.cos(a), y + V * dt * np.sin(a), wrap(phi + V * dt * np.sin(G) / wb)],
        axis=-1,
    )


def bicycle_jacobians(xv, u, dt, wb):
    """Analytic Jacobians of :func:`bicycle` at ``(xv, u)`` (single pose, spec §4).

    With ``s = sin(phi+G)``, ``c = cos(phi+G)``::

        Fx = [[1, 0, -V dt s], [0, 1, V dt c], [0, 0, 1]]                       (3x3)
        Fu = [[dt c, -V dt s], [dt s, V dt c], [dt sin G / WB, V dt cos G / WB]]  (3x2)
    """
    phi = float(xv[2])
    V, G = float(u[0]), float(u[1])
    s, c = np.sin(phi + G), np.cos(phi + G)
    Fx = np.array([[1.0, 0.0, -V * dt * s], [0.0, 1.0, V * dt * c], [0.0, 0.0, 1.0]])
    Fu = np.array(
        [
            [dt * c, -V * dt * s],
            [dt * s, V * dt * c],
            [dt * np.sin(G) / wb, V * dt * np.cos(G) / wb],
        ]
    )
    return Fx, Fu


def unicycle(xv, u, dt):
    """Unicycle model with control ``u = (v, omega)``, noise free.

    ``x += v dt cos(phi)``, ``y += v dt sin(phi)``, ``phi = wrap(phi + omega dt)``.
    Broadcasts over leading axes like :func:`bicycle`.
    """
    xv = np.asarray(xv, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    x, y, phi = xv[..., 0], xv[..., 1], xv[..., 2]
    v, w = u[..., 0], u[..., 1]
    return np.stack(
        [x + v * dt * np.cos(phi), y + v * dt * np.sin(phi), wrap(phi + w * dt)], axis=-1
    )


def unicycle_jacobians(xv, u, dt):
    """Analytic Jacobians of :func:`unicycle` at ``(xv, u)`` (single pose)::

    Fx = [[1, 0, -v dt sin phi], [0, 1, v dt cos phi], [0, 0, 1]]
    Fu = [[dt cos phi, 0], [dt sin phi, 0], [0, dt]]
    """
    phi = float(xv[2])
    v = float(u[0])
    s, c = np.sin(phi), np.cos(phi)
    Fx = np.array([[1.0, 0.0, -v * dt * s], [0.0, 1.0, v * dt * c], [0.0, 0.0, 1.0]])
    Fu = np.array([[dt * c, 0.0], [dt * s, 0.0], [0.0, dt]])
    return Fx, Fu


# ---------------------------------------------------------------------------------------------
# Observation model
# ---------------------------------------------------------------------------------------------


def range_bearing(xv, m):
    """Range-bearing observation ``h(xv, m) = (d, wrap(atan2(dy, dx) - phi))``.

    ``dx = mx - x``, ``dy = my - y``, ``d = sqrt(dx^2 + dy^2)``. Broadcasts: ``xv`` ``(..., 3)``,
    ``m`` ``(..., 2)`` (e.g. one pose against ``(N, 2)`` landmarks gives ``(N, 2)``).
    """
    xv = np.asarray(xv, dtype=np.float64)
    m = np.asarray(m, dtype=np.float64)
    dx = m[..., 0] - xv[..., 0]
    dy = m[..., 1] - xv[..., 1]
    z = np.empty(np.shape(dx) + (2,))
    z[..., 0] = np.sqrt(dx * dx + dy * dy)
    z[..., 1] = wrap(np.arctan2(dy, dx) - xv[..., 2])
    return z


def range_bearing_jacobians(xv, m):
    """Jacobians of :func:`range_bearing` w.r.t. the pose and the landmark (spec §4)::

        Hv = [[-dx/d, -dy/d, 0], [dy/d^2, -dx/d^2, -1]]    (..., 2, 3)
        Hf = [[ dx/d,  dy/d],    [-dy/d^2, dx/d^2]]        (..., 2, 2)

    Broadcasts like :func:`range_bearing`.
    """
    xv = np.asarray(xv, dtype=np.float64)
    m = np.asarray(m, dtype=np.float64)
    dx = m[..., 0] - xv[..., 0]
    dy = m[..., 1] - xv[..., 1]
    d2 = dx * dx + dy * dy
    d = np.sqrt(d2)
    Hf = np.empty(np.shape(d) + (2, 2))
    Hf[..., 0, 0] = dx / d
    Hf[..., 0, 1] = dy / d
    Hf[..., 1, 0] = -dy / d2
    Hf[..., 1, 1] = dx / d2
    Hv = np.zeros(np.shape(d) + (2, 3))
    Hv[..., :, :2] = -Hf
    Hv[..., 1, 2] = -1.0
    return Hv, Hf


def inverse_range_bearing(xv, z):
    """Landmark position from an observation ``z = (r, b)`` taken at pose ``xv``:
    ``m = (x + r cos(phi + b), y + r sin(phi + b))``. Broadcasts over leading axes."""
    xv = np.asarray(xv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    r = z[..., 0]
    a = xv[..., 2] + z[..., 1]
    return np.stack([xv[..., 0] + r * np.cos(a), xv[..., 1] + r * np.sin(a)], axis=-1)


def inverse_range_bearing_jacobians(xv, z):
    """Jacobians of :func:`inverse_range_bearing` w.r.t. the pose and the observation (§2)::

    Gv = [[1, 0, -r sin(phi+b)], [0, 1, r cos(phi+b)]]              (..., 2, 3)
    Gz = [[cos(phi+b), -r sin(phi+b)], [sin(phi+b), r cos(phi+b)]]   (..., 2, 2)
    """
    xv = np.asarray(xv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    r = z[..., 0]
    a = xv[..., 2] + z[..., 1]
    s, c = np.sin(a), np.cos(a)
    Gz = np.empty(np.shape(a) + (2, 2))
    Gz[..., 0, 0] = c
    Gz[..., 0, 1] = -r * s
    Gz[..., 1, 0] = s
    Gz[..., 1, 1] = r * c
    Gv = np.zeros(np.shape(a) + (2, 3))
    Gv[..., 0, 0] = 1.0
    Gv[..., 1, 1] = 1.0
    Gv[..., :, 2] = Gz[..., :, 1]
    return Gv, Gz


# ---------------------------------------------------------------------------------------------
# EKF-SLAM
# ---------------------------------------------------------------------------------------------


def ekf_predict(x, P, u, Q, dt, wb):
    """EKF-SLAM time update with the bicycle model, in the NAIVE dense form.

    Builds the full ``n x n`` transition Jacobian ``F = blkdiag(Fx, I)`` and the full ``n x 2``
    control Jacobian ``G = [Fu; 0]`` (both evaluated at the prior pose and the given control) and
    computes ``P = F P F^T + G Q G^T``. Landmarks are static. This is deliberately the O(n^3)
    textbook formula, not the O(n) block form of spec §2.

    Returns the new ``(x, P)`` (copies; inputs are not modified).
    """
    x = np.array(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    n = x.shape[0]
    Fx, Fu = bicycle_jacobians(x[:3], u, dt, wb)
    F = np.eye(n)
    F[:3, :3] = Fx
    G = np.zeros((n, 2))
    G[:3, :] = Fu
    x[:3] = bicycle(x[:3], u, dt, wb)
    P_new = F @ P @ F.T + G @ Q @ G.T
    return x, P_new


def ekf_augment(x, P, z, R):
    """Append one landmark initialised from observation ``z = (r, b)`` at the current pose.

    NAIVE dense form: with ``g(xv, z)`` the inverse observation (:func:`inverse_range_bearing`)
    and ``Y`` the ``(n+2) x (n+2)`` Jacobian of the augmentation map ``(x, z) -> (x, g(xv, z))``::

        Y = [[I_n, 0], [Gv 0 ... 0, Gz]],     P_new = Y blkdiag(P, R) Y^T.

    This reproduces ``P_ff = Gv Pvv Gv^T + Gz R Gz^T``, ``P_fv = Gv Pvv``, ``P_fm = Gv Pvm``.
    """
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    n = x.shape[0]
    xv = x[:3]
    Gv, Gz = inverse_range_bearing_jacobians(xv, z)
    Y = np.zeros((n + 2, n + 2))
    Y[:n, :n] = np.eye(n)
    Y[n:, :3] = Gv
    Y[n:, n:] = Gz
    B = np.zeros((n + 2, n + 2))
    B[:n, :n] = P
    B[n:, n:] = R
    x_new = np.concatenate([x, inverse_range_bearing(xv, z)])
    return x_new, Y @ B @ Y.T


def _stacked_observation(x, z, idx):
    """Stacked innovation ``nu`` (2m,) and dense Jacobian ``H`` (2m, n) for observations ``z``
    (m, 2) of landmarks ``idx`` (m,), linearised at state ``x``; bearings of ``nu`` wrapped."""
    n = x.shape[0]
    m = len(idx)
    lm = x[3:].reshape(-1, 2)[idx]  # (m, 2)
    nu = z - range_bearing(x[:3], lm)
    nu[:, 1] = wrap(nu[:, 1])
    Hv, Hf = range_bearing_jacobians(x[:3], lm)  # (m, 2, 3), (m, 2, 2)
    H = np.zeros((m, 2, n))
    H[:, :, :3] = Hv
    for k, i in enumerate(idx):  # one 2x2 block per observation
        H[k, :, 3 + 2 * i : 5 + 2 * i] = Hf[k]
    return nu.reshape(-1), H.reshape(2 * m, n)


def _kalman_update(x, P, nu, H, RR, form):
    """Generic linearised Kalman update ``x += W nu`` with ``W = P H^T S^-1``.

    ``form`` selects the covariance update:

    * ``"cholesky"`` (Bailey's ``KF_cholesky_update``): ``S = U^T U`` (``U = L^T`` with numpy's
      lower Cholesky factor ``L``), ``W1 = P H^T U^-1``, ``W = W1 U^-T``, ``P -= W1 W1^T``, then
      symmetrise;
    * ``"joseph"``: ``P = (I - W H) P (I - W H)^T + W R W^T``;
    * ``"naive"``: ``P = P - W S W^T``.
    """
    PHt = P @ H.T
    S = H @ PHt + RR
    if form == "cholesky":
        S = _sym(S)
        L = np.linalg.cholesky(S)  # S = L L^T = U^T U with U = L^T
        W1 = np.linalg.solve(L, PHt.T).T  # P H^T U^-1 = P H^T L^-T
        x_new = x + W1 @ np.linalg.solve(L, nu)  # W nu = W1 L^-1 nu
        P_new = _sym(P - W1 @ W1.T)
    elif form == "joseph":
        W = np.linalg.solve(S, PHt.T).T  # P H^T S^-1 (S symmetric)
        x_new = x + W @ nu
        A = np.eye(P.shape[0]) - W @ H
        P_new = A @ P @ A.T + W @ RR @ W.T
    elif form == "naive":
        W = np.linalg.solve(S, PHt.T).T
        x_new = x + W @ nu
        P_new = P - W @ S @ W.T
    else:
        raise ValueError(f"unknown update form {form!r}; use 'cholesky', 'joseph' or 'naive'")
    return x_new, P_new


def ekf_update(x, P, z, idx, R, *, batch=True, form="cholesky"):
    """EKF-SLAM measurement update with observations of already-mapped landmarks.

    Parameters
    ----------
    x, P : state (n,) and covariance (n, n).
    z : (m, 2) range-bearing observations (a single (2,) observation is accepted).
    idx : (m,) 0-based landmark indices (landmark ``i`` is ``x[3+2i : 5+2i]``).
    R : (2, 2) observation noise of one observation.
    batch : if True, all observations are stacked into one update linearised at the current
        state with block-diagonal ``R``; if False they are applied one at a time in the given
        order, each re-linearised at the current (already partly updated) estimate.
    form : ``"cholesky"`` (default), ``"joseph"`` or ``"naive"``; see :func:`_kalman_update`.

    The heading of the returned state is wrapped to ``[-pi, pi)``.
    """
    x = np.array(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    R = np.asarray(R, dtype=np.float64)
    if len(idx) != len(z):
        raise ValueError("z and idx must have the same length")
    if len(idx) == 0:
        return x, P.copy()
    if batch:
        nu, H = _stacked_observation(x, z, idx)
        RR = np.kron(np.eye(len(idx)), R)
        x, P = _kalman_update(x, P, nu, H, RR, form)
        x[2] = wrap(x[2])
    else:
        for k in range(len(idx)):
            nu, H = _stacked_observation(x, z[k : k + 1], idx[k : k + 1])
            x, P = _kalman_update(x, P, nu, H, R, form)
            x[2] = wrap(x[2])
    return x, P


def _predicted_observations(x, P, idx, R):
    """Predicted observation ``zhat`` (k, 2) and individual innovation covariances ``S`` (k, 2, 2)
    of landmarks ``idx`` (k,), with ``S = H P H^T + R`` and ``H = [Hv, Hf]`` the Jacobian w.r.t.
    the vehicle and that landmark only (vectorised over landmarks)."""
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    xv = x[:3]
    lm = x[3:].reshape(-1, 2)[idx]
    zhat = range_bearing(xv, lm)
    Hv, Hf = range_bearing_jacobians(xv, lm)
    N = _num_landmarks(x)
    Pvv = P[:3, :3]
    Pvf = P[:3, 3:].reshape(3, N, 2).transpose(1, 0, 2)[idx]  # (k, 3, 2)
    Pff = np.einsum("iaib->iab", P[3:, 3:].reshape(N, 2, N, 2))[idx]  # (k, 2, 2)
    HfT = np.swapaxes(Hf, -1, -2)
    cross = Hv @ Pvf @ HfT
    S = Hv @ Pvv @ np.swapaxes(Hv, -1, -2) + cross + np.swapaxes(cross, -1, -2) + Hf @ Pff @ HfT
    return zhat, S + R


def _association_scores(x, P, z, R):
    """NIS and normalised distance (NIS + ln det S) of every measurement (M) against every mapped
    landmark (N): two (M, N) arrays."""
    N = _num_landmarks(x)
    zhat, S = _predicted_observations(x, P, np.arange(N), R)
    nu = z[:, None, :] - zhat[None, :, :]  # (M, N, 2)
    nu[..., 1] = wrap(nu[..., 1])
    Sinv = np.linalg.inv(S)
    nis = np.einsum("mni,nij,mnj->mn", nu, Sinv, nu)
    logdet = np.linalg.slogdet(S)[1]
    return nis, nis + logdet[None, :]


def nn_associate(x, P, z, R, gate_reject=4.0, gate_augment=25.0):
    """Nearest-neighbour data association with individual compatibility (spec §4).

    For each measurement and each mapped landmark, NIS = nu^T S^-1 nu and the normalised distance
    ND = NIS + ln det S are computed with ``S = H P H^T + R`` (``H`` w.r.t. the vehicle and that
    landmark). Among the landmarks with ``NIS < gate_reject`` the one with the smallest ND is
    chosen (first one on ties); if there is none, the measurement is a new landmark when the
    smallest NIS exceeds ``gate_augment`` (strictly) or the map is empty, and is discarded
    otherwise. All decisions are made at the given (predicted) state, before any update; new
    landmarks of the same scan are not associated with one another.

    Returns
    -------
    assoc_z : (a, 2) associated measurements, in measurement order.
    assoc_idx : (a,) their landmark indices.
    new_z : (b, 2) measurements to augment, in measurement order.
    info : (M,) int, per measurement: chosen landmark index, -1 for new, -2 for discarded.
    """
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    M = z.shape[0]
    if _num_landmarks(x) == 0 or M == 0:
        info = np.full(M, -1, dtype=np.int64)
    else:
        nis, nd = _association_scores(x, P, z, R)
        inside = nis < gate_reject
        best = np.argmin(np.where(inside, nd, np.inf), axis=1)
        new = nis.min(axis=1) > gate_augment
        info = np.where(inside.any(axis=1), best, np.where(new, -1, -2)).astype(np.int64)
    sel = info >= 0
    return z[sel], info[sel], z[info == -1], info


def ekf_slam_step(
    x,
    P,
    controls,
    dt,
    wb,
    Q,
    z,
    R,
    *,
    ids=None,
    gates=(4.0, 25.0),
    batch=True,
    id_table=None,
):
    """One observation epoch of the reference simulator: predict, associate, update, augment.

    1. ``S`` prediction steps (:func:`ekf_predict`) with the given (already noisy) controls
       ``controls`` (S, 2).
    2. Association at the predicted state: nearest neighbour (:func:`nn_associate`, gates
       ``gates = (gate_reject, gate_augment)``) when ``ids`` is None; otherwise known association:
       ``ids`` (m,) are landmark identities, an id already in ``id_table`` (dict id -> 0-based
       landmark index, in order of first sight) is updated and an unseen id is augmented. If an
       unseen id occurs more than once in one scan, only its first occurrence is used (it
       initialises the landmark) and the others are discarded.
    3. :func:`ekf_update` with the associated observations (``batch`` as there).
    4. :func:`ekf_augment` with the new observations, in measurement order.

    Returns ``(x, P, info)`` with ``info`` a dict:

    * ``"nis"`` (m,): NIS of each associated measurement with its individual ``S`` at the
      predicted state (nan for new / discarded measurements);
    * ``"assoc"`` (m,) int: landmark index updated, -1 new, -2 discarded;
    * ``"landmark"`` (m,) int: landmark index each measurement refers to after the step
      (the index created for new ones), -2 for discarded;
    * ``"id_table"``: the updated id -> landmark-index dict (known association) or None;
    * ``"n_landmarks"``: number of landmarks after the step.
    """
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    for u in np.asarray(controls, dtype=np.float64).reshape(-1, 2):
        x, P = ekf_predict(x, P, u, Q, dt, wb)
    x = np.array(x)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    M = z.shape[0]
    N = _num_landmarks(x)

    table = None
    if ids is None:
        _, _, _, assoc = nn_associate(x, P, z, R, gate_reject=gates[0], gate_augment=gates[1])
    else:
        table = dict(id_table) if id_table is not None else {}
        ids = np.asarray(ids).reshape(-1)
        if len(ids) != M:
            raise ValueError("ids and z must have the same length")
        assoc = np.empty(M, dtype=np.int64)
        seen_new = set()
        for k, ident in enumerate(ids.tolist()):
            if ident in table:
                assoc[k] = table[ident]
            elif ident in seen_new:
                assoc[k] = -2
            else:
                seen_new.add(ident)
                assoc[k] = -1

    old = np.flatnonzero(assoc >= 0)
    new = np.flatnonzero(assoc == -1)
    nis = np.full(M, np.nan)
    if len(old):
        zhat, S = _predicted_observations(x, P, assoc[old], R)
        nu = z[old] - zhat
        nu[:, 1] = wrap(nu[:, 1])
        nis[old] = np.einsum("ki,ki->k", nu, np.linalg.solve(S, nu[..., None])[..., 0])
        x, P = ekf_update(x, P, z[old], assoc[old], R, batch=batch)

    landmark = assoc.copy()
    for j, k in enumerate(new):
        x, P = ekf_augment(x, P, z[k], R)
        landmark[k] = N + j
        if table is not None:
            table[ids[k].item()] = N + j

    info = {
        "nis": nis,
        "assoc": assoc,
        "landmark": landmark,
        "id_table": table,
        "n_landmarks": _num_landmarks(x),
    }
    return x, P, info


def run_ekf_slam(
    controls,
    dt,
    wb,
    Q,
    z,
    valid,
    R,
    *,
    ids=None,
    gates=(4.0, 25.0),
    batch=True,
    x0=None,
    P0=None,
):
    """Run EKF-SLAM over ``K`` observation epochs (the plain numpy per-run loop baseline).

    Parameters
    ----------
    controls : (K, S, 2) noisy controls, ``S`` prediction steps per epoch.
    z : (K, M, 2) padded observations; ``valid`` (K, M) bool marks the real ones.
    ids : optional (K, M) int landmark identities (known association); NN association if None.
    x0, P0 : initial pose (3,) and covariance (3, 3); default zeros (spec §4).

    Returns a dict with ``"pose"`` (K, 3) and ``"pose_cov"`` (K, 3, 3) after each epoch's update
    and augmentation, ``"x"`` / ``"P"`` the final state and covariance, ``"nis"`` (K, M) (nan
    where no association), ``"assoc"`` (K, M) int (as :func:`ekf_slam_step`, -3 for invalid
    entries) and ``"n_landmarks"`` (K,).
    """
    controls = np.asarray(controls, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    K, M = valid.shape
    x = np.zeros(3) if x0 is None else np.array(x0, dtype=np.float64)
    P = np.zeros((3, 3)) if P0 is None else np.array(P0, dtype=np.float64)
    pose = np.zeros((K, 3))
    pose_cov = np.zeros((K, 3, 3))
    nis = np.full((K, M), np.nan)
    assoc = np.full((K, M), -3, dtype=np.int64)
    n_landmarks = np.zeros(K, dtype=np.int64)
    table = {} if ids is not None else None
    for k in range(K):
        sel = np.flatnonzero(valid[k])
        x, P, info = ekf_slam_step(
            x,
            P,
            controls[k],
            dt,
            wb,
            Q,
            z[k, sel],
            R,
            ids=None if ids is None else np.asarray(ids)[k, sel],
            gates=gates,
            batch=batch,
            id_table=table,
        )
        table = info["id_table"]
        pose[k] = x[:3]
        pose_cov[k] = P[:3, :3]
        nis[k, sel] = info["nis"]
        assoc[k, sel] = info["assoc"]
        n_landmarks[k] = info["n_landmarks"]
    return {
        "pose": pose,
        "pose_cov": pose_cov,
        "x": x,
        "P": P,
        "nis": nis,
        "assoc": assoc,
        "n_landmarks": n_landmarks,
    }


# ---------------------------------------------------------------------------------------------
# FastSLAM pieces
# ---------------------------------------------------------------------------------------------


def fastslam_landmark_update(xv, mean, cov, z, R):
    """2x2 EKF update of one landmark of one particle, the pose ``xv`` being given.

    ``S = Hf P Hf^T + R``, ``K = P Hf^T S^-1``, ``mean += K nu``, ``cov -= K S K^T``
    (symmetrised). The log-likelihood is ``log N(nu; 0, S)`` (natural log, normalising constant
    included: ``-nu^T S^-1 nu / 2 - ln det S / 2 - ln(2 pi)``), evaluated with the prior landmark.

    Returns ``(mean, cov, log_likelihood)``.
    """
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    nu = np.asarray(z, dtype=np.float64) - range_bearing(xv, mean)
    nu[1] = wrap(nu[1])
    _, Hf = range_bearing_jacobians(xv, mean)
    PHt = cov @ Hf.T
    S = _sym(Hf @ PHt + R)
    Sinv, logdet = _inv_logdet_2x2(S)
    K = PHt @ Sinv
    mean_new = mean + K @ nu
    cov_new = _sym(cov - K @ S @ K.T)
    loglik = -0.5 * (nu @ Sinv @ nu) - 0.5 * logdet - LOG_TWO_PI
    return mean_new, cov_new, float(loglik)


def fastslam_new_landmark(xv, z, R):
    """New landmark of one particle from observation ``z``: mean = inverse observation,
    ``cov = Gz R Gz^T``. Returns ``(mean (2,), cov (2, 2))``."""
    _, Gz = inverse_range_bearing_jacobians(xv, z)
    return inverse_range_bearing(xv, z), Gz @ np.asarray(R, dtype=np.float64) @ Gz.T


def fastslam2_proposal(xv_pred, Pv_pred, means, covs, z, R):
    """FastSLAM 2.0 proposal distribution of one particle (spec §3, Bailey's sample_proposal).

    Starting from the predicted pose mean ``xv_pred`` and covariance ``Pv_pred`` (which must be
    invertible), for each re-observed landmark ``j`` in the given order, re-linearised at the
    current proposal mean::

        Sj = Hf Pf Hf^T + R
        Pv <- (Hv^T Sj^-1 Hv + Pv^-1)^-1
        mean <- mean + Pv Hv^T Sj^-1 nu_j,   heading wrapped.

    ``means`` (k, 2), ``covs`` (k, 2, 2), ``z`` (k, 2). Returns ``(mean (3,), cov (3, 3))``;
    with ``k = 0`` the prediction is returned unchanged.
    """
    mean = np.array(xv_pred, dtype=np.float64)
    Pv = np.array(Pv_pred, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    covs = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    for j in range(len(z)):
        nu = z[j] - range_bearing(mean, means[j])
        nu[1] = wrap(nu[1])
        Hv, Hf = range_bearing_jacobians(mean, means[j])
        Sinv = np.linalg.inv(Hf @ covs[j] @ Hf.T + R)
        Pv = _sym(np.linalg.inv(Hv.T @ Sinv @ Hv + np.linalg.inv(Pv)))
        mean = mean + Pv @ Hv.T @ Sinv @ nu
        mean[2] = wrap(mean[2])
    return mean, Pv


# ---------------------------------------------------------------------------------------------
# Resampling: all take normalised weights w (P,) and explicit uniforms; return ancestors (P,)
# ---------------------------------------------------------------------------------------------


def _inverse_cdf(w, positions, scale=1.0):
    """Ancestor indices ``i`` with ``C[i-1] <= position < C[i]``, ``C`` the cumulative weights
    scaled so that ``C[-1] = scale`` exactly (``scale = P`` with positions ``i + u`` keeps the
    uniform-weight case free of rounding); zero-weight particles are never chosen."""
    w = np.asarray(w, dtype=np.float64)
    c = np.cumsum(w * (scale / np.sum(w)))
    c[-1] = scale
    idx = np.searchsorted(c, positions, side="right")
    return np.minimum(idx, len(c) - 1).astype(np.int64)


def resample_systematic(w, u0):
    """Systematic resampling. Uniforms: ONE scalar ``u0 ~ U[0, 1)``; positions
    ``(i + u0) / P`` for ``i = 0..P-1``. Each offspring count is ``floor(P w_i)`` or
    ``ceil(P w_i)``. Returns sorted ancestors (P,)."""
    P = len(w)
    return _inverse_cdf(w, np.arange(P) + float(u0), scale=P)


def resample_stratified(w, u):
    """Stratified resampling. Uniforms: ``u`` (P,) iid ``U[0, 1)``, one per stratum; positions
    ``(i + u_i) / P``. Returns sorted ancestors (P,)."""
    P = len(w)
    u = np.asarray(u, dtype=np.float64).reshape(P)
    return _inverse_cdf(w, np.arange(P) + u, scale=P)


def resample_multinomial(w, u):
    """Multinomial resampling (P iid draws by inverting the CDF). Uniforms: ``u`` (P,) iid
    ``U[0, 1)``; ancestor ``k`` is ``F^-1(u_k)``, i.e. the result is in the order of ``u``
    (not sorted)."""
    P = len(w)
    u = np.asarray(u, dtype=np.float64).reshape(P)
    return _inverse_cdf(w, u)


def resample_residual(w, u):
    """Residual resampling with a multinomial residual step.

    Particle ``i`` first gets ``floor(P w_i)`` deterministic copies; the remaining
    ``Rn = P - sum floor(P w_i)`` ancestors are drawn multinomially from the residual weights
    ``(P w_i - floor(P w_i)) / Rn``. Uniforms: ``u`` (P,) iid ``U[0, 1)``, of which only the first
    ``Rn`` are used (``u[:Rn]``, in that order). Returns the deterministic copies in index order
    followed by the ``Rn`` residual draws.
    """
    w = np.asarray(w, dtype=np.float64)
    P = len(w)
    u = np.asarray(u, dtype=np.float64).reshape(P)
    Pw = P * w / np.sum(w)
    counts = np.floor(Pw).astype(np.int64)
    n_rest = P - int(counts.sum())
    det = np.repeat(np.arange(P), counts)
    if n_rest <= 0:
        return det[:P]
    rest = _inverse_cdf(Pw - counts, u[:n_rest])
    return np.concatenate([det, rest])


# ---------------------------------------------------------------------------------------------
# FastSLAM 1.0 run (benchmark baseline)
# ---------------------------------------------------------------------------------------------


def _weighted_pose_stats(poses, w):
    """Weighted mean pose (circular mean heading) and covariance (heading differences wrapped)."""
    mean = np.empty(3)
    mean[:2] = w @ poses[:, :2]
    mean[2] = np.arctan2(w @ np.sin(poses[:, 2]), w @ np.cos(poses[:, 2]))
    d = poses - mean
    d[:, 2] = wrap(d[:, 2])
    return mean, (d * w[:, None]).T @ d


def run_fastslam1(
    controls,
    dt,
    wb,
    Q,
    z,
    valid,
    ids,
    R,
    num_particles,
    rng,
    resample_threshold=0.75,
    *,
    x0=None,
):
    """Plain FastSLAM 1.0 with known data association (benchmark baseline).

    Per epoch ``k``:

    1. for each of the ``S`` control steps every particle moves with the bicycle model using the
       given control plus its own noise ``N(0, Q)`` (drawn as ``rng.standard_normal((P, 2))``
       per step; the motion itself is vectorised over particles);
    2. per particle (Python loop), each re-observed landmark (id already known at the start of
       the epoch) gets its 2x2 EKF update (:func:`fastslam_landmark_update`) and the particle's
       log-weight accumulates the marginal log-likelihoods;
    3. log-weights are normalised, ``N_eff = 1 / sum w^2`` is recorded and the weighted mean
       pose / covariance are computed (before resampling);
    4. if ``N_eff < resample_threshold * P``: systematic resampling with ``u0 = rng.random()``,
       weights reset to uniform;
    5. per particle, new landmark ids are initialised (:func:`fastslam_new_landmark`); a new id
       occurring twice in one scan is initialised from its first occurrence only.

    Landmark storage: since association is known, all particles hold the same landmark set, kept
    as arrays ``means`` (P, n, 2) and ``covs`` (P, n, 2, 2) grown as ids are first seen.

    Returns a dict with ``"pose"`` (K, 3) weighted-mean pose (circular-mean heading),
    ``"pose_cov"`` (K, 3, 3), ``"neff"`` (K,), and the final ``"particles"`` (P, 3),
    ``"weights"`` (P,), ``"landmark_means"`` (P, n, 2), ``"landmark_covs"`` (P, n, 2, 2) and
    ``"id_table"`` (id -> landmark slot).
    """
    controls = np.asarray(controls, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    ids = np.asarray(ids)
    R = np.asarray(R, dtype=np.float64)
    K = controls.shape[0]
    Np = int(num_particles)
    Lq = _psd_sqrt(Q)

    start = np.zeros(3) if x0 is None else np.asarray(x0, dtype=np.float64)
    poses = np.tile(start, (Np, 1))
    logw = np.full(Np, -np.log(Np))
    means = np.zeros((Np, 0, 2))
    covs = np.zeros((Np, 0, 2, 2))
    table: dict = {}

    pose_out = np.zeros((K, 3))
    cov_out = np.zeros((K, 3, 3))
    neff_out = np.zeros(K)
    for k in range(K):
        for u in controls[k]:
            noisy = u + rng.standard_normal((Np, 2)) @ Lq.T
            poses = bicycle(poses, noisy, dt, wb)

        sel = np.flatnonzero(valid[k])
        old = [(z[k, j], table[ids[k, j].item()]) for j in sel if ids[k, j].item() in table]
        new = {}
        for j in sel:
            ident = ids[k, j].item()
            if ident not in table and ident not in new:
                new[ident] = z[k, j]

        for i in range(Np):
            for zj, slot in old:
                m, c, ll = fastslam_landmark_update(poses[i], means[i, slot], covs[i, slot], zj, R)
                means[i, slot] = m
                covs[i, slot] = c
                logw[i] += ll

        logw -= _logsumexp(logw)
        w = np.exp(logw)
        neff_out[k] = 1.0 / np.sum(w * w)
        pose_out[k], cov_out[k] = _weighted_pose_stats(poses, w)

        if neff_out[k] < resample_threshold * Np:
            anc = resample_systematic(w, rng.random())
            poses, means, covs = poses[anc], means[anc], covs[anc]
            logw = np.full(Np, -np.log(Np))

        if new:
            n_old = means.shape[1]
            means = np.concatenate([means, np.zeros((Np, len(new), 2))], axis=1)
            covs = np.concatenate([covs, np.zeros((Np, len(new), 2, 2))], axis=1)
            for j, (ident, zj) in enumerate(new.items()):
                table[ident] = n_old + j
                for i in range(Np):
                    means[i, n_old + j], covs[i, n_old + j] = fastslam_new_landmark(poses[i], zj, R)

    return {
        "pose": pose_out,
        "pose_cov": cov_out,
        "neff": neff_out,
        "particles": poses,
        "weights": np.exp(logw),
        "landmark_means": means,
        "landmark_covs": covs,
        "id_table": table,
    }
