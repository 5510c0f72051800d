"""dynamax's generic EKF and jaxslam's `EKFSLAM` on the same problem (`KnownMapEKF`), timed side
by side (`dynamax_rates`). dynamax is a benchmark-only extra, imported on first use."""

from __future__ import annotations

import functools
import time
import warnings
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, Float, PRNGKeyArray

from .._misc import wrap_angle
from .._xla import filter_compiler_options
from ..filters import EKFSLAM, AbstractFilter, EKFState, SaveAt, run_filter
from ..models import AbstractMotionModel, NoiseParams, RangeBearing
from ..sim import Measurements, Scenario, simulate_epoch
from ._timing import _best_of

_DYNAMAX_HINT = (
    "the dynamax comparison needs dynamax, a benchmark-only extra: pip install 'jaxslam[bench]'"
)


def _import_dynamax():
    """``(ParamsNLGSSM, extended_kalman_filter)`` from dynamax, imported on first use."""
    try:
        with warnings.catch_warnings():
            # tfp-nightly (a dynamax dependency) reads a deprecated jax.core attribute on import.
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter
    except ImportError as e:
        raise ImportError(f"{_DYNAMAX_HINT} ({e})") from e
    return ParamsNLGSSM, extended_kalman_filter


def _epoch_noise(motion: AbstractMotionModel, Q, pose, controls, dt):
    """The pose after one epoch's steps and the control noise they add to it,
    ``sum_s Phi_(s+1..S) F_u,s Q F_u,s^T Phi_(s+1..S)^T`` (the recursion
    ``P <- F_x P F_x^T + F_u Q F_u^T`` of `EKFSLAM.predict` started from zero)."""

    def step(carry, inp):
        x, sig = carry
        u, h = inp
        Fx, Fu = motion.jacobians(x, u, h)
        return (motion(x, u, h), Fx @ sig @ Fx.T + Fu @ Q @ Fu.T), None

    (x, sig), _ = jax.lax.scan(step, (pose, jnp.zeros((3, 3), pose.dtype)), (controls, dt))
    return x, sig


def _psd_sqrt(A):
    """A ``G`` with ``G G^T = A`` for a symmetric PSD ``A`` (symmetric eigen-decomposition:
    unlike Cholesky it is exact for the near-singular noise of a vehicle driving straight)."""
    lam, V = jnp.linalg.eigh(A)
    return V * jnp.sqrt(jnp.clip(lam, 0.0))


class _KnownMapStart(AbstractFilter):
    """An `EKFSLAM` whose initial state already holds the whole map (every slot active,
    landmark ``j`` at its true position with covariance ``landmark_std**2 I``): the known-map
    problem of `KnownMapEKF` for `run_filter`. Everything but `init` is the EKF's."""

    ekf: EKFSLAM
    landmarks: Float[Array, "N 2"]
    landmark_std: float = eqx.field(static=True)
    motion: AbstractMotionModel  # the EKF's (the filter contract's fields)
    sensor: RangeBearing
    capacity: int = eqx.field(static=True)

    def __init__(self, ekf: EKFSLAM, landmarks: Float[Array, "N 2"], landmark_std: float):
        self.ekf, self.landmarks, self.landmark_std = ekf, landmarks, float(landmark_std)
        self.motion, self.sensor, self.capacity = ekf.motion, ekf.sensor, ekf.capacity

    def init(self, params, pose, pose_cov, *, key=None):
        state = self.ekf.init(params, pose, pose_cov)
        N = self.ekf.capacity
        var = jnp.asarray(self.landmark_std**2, state.cov.dtype)
        mean = state.mean.at[3:].set(self.landmarks.reshape(-1))
        cov = state.cov.at[3:, 3:].set(var * jnp.eye(2 * N, dtype=state.cov.dtype))
        return eqx.tree_at(
            lambda s: (s.mean, s.cov, s.active, s.slot_id),
            state,
            (mean, cov, jnp.ones(N, bool), jnp.arange(N, dtype=jnp.int32)),
        )

    def check_data(self, data):
        self.ekf.check_data(data)

    def predict(self, state, params, controls, dt, *, key=None):
        return self.ekf.predict(state, params, controls, dt, key=key)

    def update(self, state, params, meas, *, key=None):
        return self.ekf.update(state, params, meas, key=key)

    def pose_estimate(self, state):
        return self.ekf.pose_estimate(state)

    def pose_readout(self, state):
        return self.ekf.pose_readout(state)

    def map_estimate(self, state):
        return self.ekf.map_estimate(state)

    def result(self, state):
        return self.ekf.result(state)

    def exposed(self, state):
        return self.ekf.exposed(state)


class KnownMapEKF(eqx.Module):
    """One EKF-SLAM problem posed both to jaxslam's `EKFSLAM` and to dynamax's generic
    ``extended_kalman_filter``, so that the two compute the same posterior (the
    side-by-side benchmark `dynamax_rates` times them; the test suite checks they agree).

    The state is fixed for the whole run: the pose (the scenario's known start, zero
    covariance) and every landmark of the map, initialised at its true position with covariance
    ``landmark_std**2 I``, so both filters carry ``n = 3 + 2N`` dimensions from the first epoch
    on and association is known (the measurements' ids; nothing is ever augmented). jaxslam
    runs it as any filter, through `run_filter`, from that state (`jaxslam_init`).

    dynamax filters a model ``z_t = f(z_(t-1), u_t) + N(0, Q)``, ``y_t = h(z_t, u_t) + N(0, R)``
    with a fixed ``Q``, a fixed ``R`` and a fixed emission size. The problem is posed to it as
    follows:

    - *Time*: dynamax conditions on ``y_t`` and then predicts, jaxslam predicts and then
      updates; a leading step with no observation aligns them (dynamax step ``t`` is jaxslam's
      epoch ``t - 1``).
    - *Inputs*: each step's ``u_t`` packs the epoch's ``S`` controls and step lengths, the
      observation slots' landmark ids and the observations themselves (`dynamax_data`).
    - *Dynamics*: ``f`` drives the pose through the epoch's steps with the same `Bicycle`;
      landmarks are static. jaxslam's process noise is the control noise mapped through the
      control Jacobians at the estimate (``F_u Q F_u^T`` per step), which a fixed ``Q`` cannot
      express. With ``noise_states=True`` three noise states ``w ~ N(0, I)`` are appended: ``f``
      adds ``G w`` to the pose, with ``G G^T`` the epoch's propagated control noise at the
      current estimate (`_epoch_noise`; ``G`` is held constant for the Jacobian, which is exact
      because the mean of ``w`` is zero), and resets ``w`` to 0, so the fixed
      ``Q = blockdiag(0, I_3)`` restores its covariance each step and dynamax's ``F P F^T + Q``
      is jaxslam's prediction exactly, on a state of ``n + 3``. With ``noise_states=False`` the
      state is exactly ``n`` and ``Q`` is the closest fixed covariance (`fixed_noise`: the noise
      of one epoch driving straight ahead at the nominal speed): the same work, not the same
      numbers.
    - *Observations*: ``M`` fixed slots (the scenario's ``max_obs``), each ``(range, bearing)``
      of the landmark whose id the inputs give. An empty slot's emission is the constant 0 and
      its observation is 0: its Jacobian rows and its innovation are zero, so ``S`` is
      block-diagonal between empty and observed slots and the gain has zero columns for the
      empty ones, which then change nothing (they only add constants to dynamax's
      log-likelihood).
    - *Bearing wrap*: dynamax's innovation is the plain difference ``y - h``. The emission's
      bearing is ``b_obs - wrap(b_obs - b_pred)`` (the observed bearing read from the inputs),
      whose difference from the observation is jaxslam's wrapped innovation, with the same
      Jacobian.
    - *Units*: dynamax regularises ``S`` with a fixed ``1e-9 I`` before solving for the gain;
      the emissions are expressed in ``1/scale`` units (default millimetres and milliradians),
      which shrinks that perturbation by ``scale**2`` (to ~1e-12 relative) and leaves the
      posterior unchanged.
    - *Heading*: jaxslam wraps the heading after each update, dynamax does not (the motion
      model wraps it at the next prediction): the filtered headings agree modulo ``2 pi``.
    """

    filt: EKFSLAM
    noise: NoiseParams
    start_pose: Float[Array, " 3"]
    landmarks: Float[Array, "N 2"]
    fixed_noise: Float[Array, "3 3"]
    landmark_std: float = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    slots: int = eqx.field(static=True)
    noise_states: bool = eqx.field(static=True)
    scale: float = eqx.field(static=True)

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        *,
        landmark_std: float = 1.0,
        noise: NoiseParams | None = None,
        noise_states: bool = True,
        scale: float = 1e3,
        **filter_kwargs,
    ) -> KnownMapEKF:
        """The problem on `scenario`'s map with its vehicle, sensor and (by default) its true
        noise; `filter_kwargs` go to `EKFSLAM.from_scenario` (``association="known"``, capacity
        the number of landmarks)."""
        if not landmark_std > 0:
            raise ValueError(f"KnownMapEKF: landmark_std must be > 0, got {landmark_std}")
        if not scale > 0:
            raise ValueError(f"KnownMapEKF: scale must be > 0, got {scale}")
        filt = EKFSLAM.from_scenario(scenario, association="known", **filter_kwargs)
        if filt.capacity != scenario.num_landmarks:
            raise ValueError("KnownMapEKF: the filter must hold exactly the map's landmarks")
        noise = scenario.noise() if noise is None else noise
        S = scenario.steps_per_epoch
        dtype = scenario.landmarks.dtype
        straight = jnp.tile(jnp.asarray([scenario.params["speed"], 0.0], dtype), (S, 1))
        _, fixed = _epoch_noise(
            filt.motion,
            noise.Q.astype(dtype),
            jnp.zeros(3, dtype),
            straight,
            jnp.full(S, scenario.params["dt"], dtype),
        )
        return cls(
            filt=filt,
            noise=noise,
            start_pose=jnp.asarray(scenario.params["start_pose"], dtype),
            landmarks=scenario.landmarks,
            fixed_noise=fixed,
            landmark_std=float(landmark_std),
            steps=S,
            slots=scenario.max_obs,
            noise_states=bool(noise_states),
            scale=float(scale),
        )

    @property
    def state_dim(self) -> int:
        """``n = 3 + 2N``, jaxslam's state (dynamax's is ``n + 3`` with `noise_states`)."""
        return 3 + 2 * self.filt.capacity

    @property
    def dynamax_state_dim(self) -> int:
        return self.state_dim + (3 if self.noise_states else 0)

    # -- jaxslam ------------------------------------------------------------------------------
    def _known_map_filter(self) -> _KnownMapStart:
        """`filt` started from the whole map, as `run_filter` drives it."""
        return _KnownMapStart(self.filt, self.landmarks, self.landmark_std)

    def jaxslam_init(self) -> EKFState:
        """`EKFSLAM.init` at the start pose, then every slot active: landmark ``j`` (true id
        ``j``) at its true position with covariance ``landmark_std**2 I``."""
        zero = jnp.zeros((3, 3), self.start_pose.dtype)
        return self._known_map_filter().init(self.noise, self.start_pose, zero)

    def jaxslam_filter(self, meas: Measurements, *, states: bool = False):
        """jaxslam's EKF over `meas`: `run_filter` (`EKFSLAM.predict` then `update` each
        epoch, one ``lax.scan``) from `jaxslam_init`.

        **Returns:** with `states`, the filtered means ``(K, n)`` and covariances ``(K, n, n)``;
        otherwise the summed innovation log-likelihood (a scalar, for timing).
        """
        trace = run_filter(
            self._known_map_filter(),
            self.noise,
            meas,
            init_pose=self.start_pose,
            init_cov=jnp.zeros((3, 3), self.start_pose.dtype),
            saveat=SaveAt(pose=False, info=not states, state=states),
            throw=False,
        )
        if states:
            return trace.states.mean, trace.states.cov
        return jnp.sum(trace.info.loglik)

    # -- dynamax ------------------------------------------------------------------------------
    def _unpack(self, u):
        S, M = self.steps, self.slots
        controls = u[: 2 * S].reshape(S, 2)
        dt = u[2 * S : 3 * S]
        ids = jnp.round(u[3 * S : 3 * S + M]).astype(jnp.int32)
        z = u[3 * S + M :].reshape(M, 2)
        return controls, dt, ids, z

    def dynamax_data(self, meas: Measurements) -> tuple[Array, Array]:
        """dynamax's ``(emissions (K+1, 2M), inputs (K+1, 3S + 3M))`` of one run's `meas`: a
        leading step with no observation, then one step per epoch. Inputs pack the controls,
        step lengths, slot ids (``-1``: empty slot) and observations."""
        K = meas.z.shape[0]
        dtype = meas.z.dtype
        z = jnp.where(meas.valid[..., None], meas.z, 0.0)
        ids = jnp.where(meas.valid, meas.ids, -1).astype(dtype)
        inputs = jnp.concatenate(
            [meas.controls.reshape(K, -1), meas.dt, ids, z.reshape(K, -1)], axis=1
        )
        ids_at = slice(3 * self.steps, 3 * self.steps + self.slots)
        first = jnp.zeros_like(inputs[:1]).at[0, ids_at].set(-1.0)  # no observation
        inputs = jnp.concatenate([first, inputs])
        emissions = self.scale * jnp.concatenate([jnp.zeros_like(z[:1]), z]).reshape(K + 1, -1)
        return emissions, inputs

    def dynamax_params(self):
        """dynamax's ``ParamsNLGSSM`` of the problem (see the class docstring)."""
        ParamsNLGSSM, _ = _import_dynamax()
        motion, sensor = self.filt.motion, self.filt.sensor
        N, M, n = self.filt.capacity, self.slots, self.state_dim
        dtype = self.landmarks.dtype
        Q = self.noise.Q.astype(dtype)
        R = self.noise.R.astype(dtype)

        def dynamics(x, u):
            controls, dt, _, _ = self._unpack(u)

            def drive(xv, inp):
                return motion(xv, *inp), None

            xv, _ = jax.lax.scan(drive, x[:3], (controls, dt))
            if not self.noise_states:
                return x.at[:3].set(xv)
            _, sig = _epoch_noise(motion, Q, jax.lax.stop_gradient(x[:3]), controls, dt)
            xv = xv + _psd_sqrt(sig) @ x[n:]
            return jnp.concatenate([xv, x[3:n], jnp.zeros(3, x.dtype)])

        def emission(x, u):
            _, _, ids, z = self._unpack(u)
            valid = ids >= 0
            lm = x[3:n].reshape(N, 2)[jnp.clip(ids, 0, N - 1)]
            zhat = jax.vmap(sensor, (None, 0))(x[:3], lm)
            bearing = z[:, 1] - wrap_angle(z[:, 1] - zhat[:, 1])
            h = jnp.stack([zhat[:, 0], bearing], axis=-1)
            return self.scale * jnp.where(valid[:, None], h, 0.0).reshape(-1)

        var = jnp.asarray(self.landmark_std**2, dtype)
        d = self.dynamax_state_dim
        mean0 = jnp.zeros(d, dtype).at[:3].set(self.start_pose).at[3:n].set(self.landmarks.ravel())
        cov0 = jnp.zeros((d, d), dtype).at[3:n, 3:n].set(var * jnp.eye(2 * N, dtype=dtype))
        Qd = jnp.zeros((d, d), dtype)
        if self.noise_states:
            cov0 = cov0.at[n:, n:].set(jnp.eye(3, dtype=dtype))
            Qd = Qd.at[n:, n:].set(jnp.eye(3, dtype=dtype))
        else:
            Qd = Qd.at[:3, :3].set(self.fixed_noise)
        return ParamsNLGSSM(
            initial_mean=mean0,
            initial_covariance=cov0,
            dynamics_function=dynamics,
            dynamics_covariance=Qd,
            emission_function=emission,
            emission_covariance=self.scale**2 * jnp.kron(jnp.eye(M, dtype=dtype), R),
        )

    def dynamax_filter(self, emissions: Array, inputs: Array, *, states: bool = False):
        """dynamax's ``extended_kalman_filter`` over one run's `dynamax_data`.

        **Returns:** with `states`, the filtered means ``(K, n)`` and covariances ``(K, n, n)``
        of jaxslam's epochs (the leading step and the noise states left out); otherwise
        dynamax's marginal log-likelihood (for timing; it differs from jaxslam's by the
        constants of the empty slots and the units).
        """
        _, ekf = _import_dynamax()
        fields = ["filtered_means", "filtered_covariances"] if states else []
        post = ekf(self.dynamax_params(), emissions, inputs=inputs, output_fields=fields)
        if not states:
            return post.marginal_loglik
        n = self.state_dim
        return post.filtered_means[1:, :n], post.filtered_covariances[1:, :n, :n]


@functools.partial(jax.jit, static_argnums=2)
def _simulate_head(key: PRNGKeyArray, scenario: Scenario, epochs: int) -> Measurements:
    """The first `epochs` epochs of ``simulate(key, scenario).measurements`` (the same numbers:
    epoch ``k`` uses ``fold_in(key, k)``), without simulating the rest."""
    ks = jnp.arange(epochs)
    keys = jax.vmap(jr.fold_in, (None, 0))(key, ks)
    data = jax.vmap(simulate_epoch, (0, 0, None, None))(keys, ks, scenario, scenario.noise())
    return data.measurements


def _compiled_rate(fn, problem, data, repeat: int) -> tuple[float, float]:
    """``(compile seconds, best-of-`repeat` seconds)`` of ``jit(vmap(fn))(problem, *data)``
    (the problem shared, the data batched over runs)."""
    f = jax.jit(jax.vmap(fn, in_axes=(None,) + (0,) * len(data)))
    t0 = time.perf_counter()
    compiled = f.lower(problem, *data).compile(compiler_options=filter_compiler_options())
    compile_s = time.perf_counter() - t0
    return compile_s, _best_of(compiled, problem, *data, repeat=repeat)


def _default_epochs(scenario: Scenario, runs: int, budget: int = 2_000) -> int:
    """Epochs timed at `runs` runs: about `budget` run-epochs (a short row for dynamax, the
    slower of the two), at least 10, at most the scenario's. The state's size is fixed, so an
    epoch costs the same throughout a run and a few epochs measure the rate."""
    return min(scenario.num_epochs, max(10, budget // runs))


def dynamax_rates(
    scenario: Scenario,
    runs: Sequence[int],
    *,
    epochs: int | Sequence[int] | None = None,
    landmark_std: float = 1.0,
    same_size: bool = True,
    seed: int = 0,
    repeat: int = 3,
) -> list[dict[str, Any]]:
    """Run-epochs per second of jaxslam's `EKFSLAM` and of dynamax's generic
    ``extended_kalman_filter``, side by side in this process, on the same simulated runs of
    `scenario` posed as `KnownMapEKF` (every landmark in the state from the start at its true
    position, std `landmark_std`; known association).

    Each filter is ``jax.jit(jax.vmap(...))`` over the runs, compiled first and timed best of
    `repeat` (``block_until_ready``); the simulation and dynamax's input packing are outside
    the timing. Three filters per row:

    - ``jaxslam``: `EKFSLAM` (batch Cholesky update) on ``n = 3 + 2N``;
    - ``dynamax``: dynamax computing the same posterior (the test suite checks it to 1e-8) on
      ``n + 3`` (the control-noise states, see `KnownMapEKF`);
    - ``dynamax_same_size`` (if `same_size`): dynamax on exactly ``n`` with a fixed process
      noise: the same work, not the same numbers.

    dynamax's rates count its ``K + 1`` steps (its leading no-observation step included), which
    favours it by ``1/K``. Ratios are jaxslam's rate over dynamax's.

    **Arguments:**

    - `scenario`: the `Scenario` (e.g. ``jaxslam.data.load_webmap(...)``).
    - `runs`: the numbers of runs, one row each.
    - `epochs`: epochs timed (the first ones of each run): one number for every row, one per
      row, or ``None`` (about 2,000 run-epochs a row, at least 10, at most the scenario's).
    - `landmark_std`, `seed`, `repeat`: see above.

    **Returns:** one dict per row (rates, compile and run seconds, ratios).

    **Raises:** `ImportError` naming ``pip install 'jaxslam[bench]'`` without dynamax.
    """
    _import_dynamax()
    runs = [int(r) for r in runs]
    if epochs is None:
        per_row = [_default_epochs(scenario, r) for r in runs]
    elif isinstance(epochs, int):
        per_row = [min(epochs, scenario.num_epochs)] * len(runs)
    else:
        per_row = [min(int(e), scenario.num_epochs) for e in epochs]
        if len(per_row) != len(runs):
            raise ValueError(f"dynamax_rates: {len(per_row)} epoch counts for {len(runs)} rows")
    if any(r < 1 for r in runs) or any(e < 1 for e in per_row):
        raise ValueError("dynamax_rates: runs and epochs must be positive")
    exact = KnownMapEKF.from_scenario(scenario, landmark_std=landmark_std)
    variants = {"dynamax": exact}
    if same_size:
        variants["dynamax_same_size"] = KnownMapEKF.from_scenario(
            scenario, landmark_std=landmark_std, noise_states=False
        )
    to_dynamax = jax.jit(jax.vmap(KnownMapEKF.dynamax_data, in_axes=(None, 0)))
    out = []
    for r, K in zip(runs, per_row):
        keys = jr.split(jr.key(seed), r)
        meas = jax.block_until_ready(jax.vmap(_simulate_head, (0, None, None))(keys, scenario, K))
        c, t = _compiled_rate(KnownMapEKF.jaxslam_filter, exact, (meas,), repeat)
        rate = r * K / t
        row: dict[str, Any] = {
            "runs": r,
            "epochs": K,
            "state_dim": exact.state_dim,
            "slots": exact.slots,
            "jaxslam_compile_seconds": c,
            "jaxslam_seconds": t,
            "jaxslam_run_epochs_per_second": rate,
        }
        data = jax.block_until_ready(to_dynamax(exact, meas))
        for name, problem in variants.items():
            c, t = _compiled_rate(KnownMapEKF.dynamax_filter, problem, data, repeat)
            row[f"{name}_state_dim"] = problem.dynamax_state_dim
            row[f"{name}_compile_seconds"] = c
            row[f"{name}_seconds"] = t
            row[f"{name}_run_epochs_per_second"] = r * (K + 1) / t
            row[f"ratio_{name}"] = rate / row[f"{name}_run_epochs_per_second"]
        out.append(row)
    return out
