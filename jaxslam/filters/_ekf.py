"""EKF-SLAM (the tutorial's EKF-SLAM section; Bailey & Nieto's simulator) with a fixed
landmark capacity and static shapes."""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Bool, Float, Int

from .. import _names
from .._misc import cholesky, inverse_lower, solve_lower, symmetrize, wrap_angle
from .._solution import RESULTS
from ..models import AbstractMotionModel, RangeBearing
from ..models._base import rigid_jacobian
from ..sim import Scenario
from ._association import (
    DROPPED,
    NEW,
    AbstractAssociation,
    expected_association,
    individual_compatibility,
    make_association,
    scenario_defaults,
)
from ._base import AbstractFilter, batch_max
from ._linearization import (
    LINEARIZATIONS,
    AbstractLinearization,
    Ideal,
    IdealTruth,
    Linearization,
)
from ._symcov import PLAIN, REVERSE

_LOG_2PI = math.log(2 * math.pi)
# The covariance downdate P - W W^T goes in blocks of this many observations (2x as many
# columns of W), each a sum of outer products that XLA fuses into one elementwise pass over P.
_DOWNDATE_BLOCK = 4
# Above this many observation slots it is one matrix product and one pass (`outer_products`):
# a scan of many observations (50 a step: 5 % more steps/s, experiments/bench_dense.py),
# where skipping the blocks of padding matters less than the passes saved.
_GEMM_DOWNDATE = 32


def _recomputed(f):
    """`f` under `jax.checkpoint`: in reverse mode its intermediates are recomputed from its
    inputs instead of stored. For the epoch's small elementwise pieces (the models and their
    Jacobians, the ``2k x 2k`` Cholesky factor, the triangular solves) storing means one
    scan output, i.e. one more kernel, per scalar intermediate per epoch: with them
    recomputed a differentiated epoch stores about a third of the residuals, and the gradient
    runs faster, in less memory and compiles faster (docs/PERFORMANCE_HISTORY.md). Forward
    runs are unchanged. (The solve of the gain, `_solve_leading`, is a linear solve whose reverse mode
    keeps only ``L`` and its solution: not recomputed.)"""
    return jax.checkpoint(lambda *a: f(*a), prevent_cse=False)


def _matmul3(a, b):
    """``a @ b`` for small trailing matrices, written as a sum of broadcast products (XLA
    fuses it with its neighbours, where a ``dot`` would be a library call of its own)."""
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j, None] * b[..., None, j, :]
    return out


def _downdate(P, Wt, upd, kernel):
    """``P - Wt^T Wt`` (`kernel`, a `CovarianceOps.downdate`) for the whitened gain
    ``Wt = L^-1 H P`` ``(2k, n)`` of ``k`` observation slots, updated slots first (``upd``
    sorted, the others' rows zero). Up to `_DOWNDATE_BLOCK` slots it is one pass, above
    `_GEMM_DOWNDATE` one matrix product and one pass; in between, each
    block of slots is applied only if it holds an updated one (``lax.cond``, decided for the
    whole batch when the runs axis is named `RUN_AXIS`: a long log whose scans hold a few
    observations in many padded slots pays for the observations it has, not for the
    padding). A pass of more rows is not cheaper than two: XLA's fused pass of 16 outer
    products per entry costs several times one of 8 at large ``n``.

    ``Wt`` is materialised first (an optimisation barrier): XLA would otherwise fuse the
    elementwise (unrolled) triangular solve that makes it into the pass over ``P`` and
    recompute it for every entry (markedly slower under ``vmap``)."""
    Wt = jax.lax.optimization_barrier(Wt)
    k = upd.shape[0]
    if k <= _DOWNDATE_BLOCK or k > _GEMM_DOWNDATE:  # one pass (above: a matrix product)
        return kernel(P, Wt)
    B = _DOWNDATE_BLOCK
    for start in range(0, k, B):
        Wb = Wt[2 * start : 2 * min(start + B, k)]
        # One decision for a named batch (a block without updates is an exact no-op, its rows
        # of Wt are zero): a per-run one is a select of P under vmap, whose reverse mode
        # stores a P-sized mask per block per epoch.
        needed = batch_max(upd[start].astype(jnp.int32)) > 0
        P = jax.lax.cond(needed, kernel, lambda P, W: P, P, Wb)
    return P


def _solve_leading(L, B, upd):
    """``L^-1 B`` for the Cholesky factor ``L`` ``(2k, 2k)`` of ``S`` and ``B = H P`` ``(2k, n)``
    with the updated slots first (``upd`` sorted): a masked slot's block of ``S`` is the
    identity, uncoupled, and its rows of ``B`` are zero, so only the leading rows of the
    updated slots need the solve. Above `_DOWNDATE_BLOCK` slots it runs on the fewest leading
    blocks of `_DOWNDATE_BLOCK` slots that hold them (``lax.switch``; under ``vmap`` the
    batch's largest when the runs axis is named `RUN_AXIS`, otherwise every branch is
    evaluated).

    `solve_lower` with this substitution (``L`` is ``blockdiag(L_u, I)``, so the same switch
    solves the transposed system): reverse mode keeps ``L`` and the solution, which the
    downdate keeps anyway, where a switch of differentiated solves kept each branch's
    residuals (a larger gradient peak)."""
    k = upd.shape[0]
    if k <= _DOWNDATE_BLOCK:
        return solve_lower(L, B)
    sizes = tuple(range(_DOWNDATE_BLOCK, k, _DOWNDATE_BLOCK)) + (k,)
    need = jnp.sum(upd)
    branch = batch_max(jnp.searchsorted(jnp.asarray(sizes), need))  # one for a named batch

    def substitute(L, B, transpose):
        # One inverse for every branch (the leading block of L^-1 is L_u^-1), formed outside
        # the switch: each branch is a product.
        L_inv = inverse_lower(L)
        L_inv = L_inv.T if transpose else L_inv

        def leading(b):
            def solve(B):  # L = blockdiag(L_u, I): the rows past the updated ones are B's
                X = L_inv[: 2 * b, : 2 * b] @ B[: 2 * b]
                return jnp.concatenate([X, B[2 * b :]])

            return solve

        return jax.lax.switch(branch, [leading(b) for b in sizes], B)

    return solve_lower(L, B, substitute=substitute)


class EKFState(eqx.Module):
    """EKF-SLAM state: ``mean = (x, y, phi, m_0x, m_0y, ...)`` of size ``3 + 2N`` and its
    covariance; slot ``j`` holds a landmark where ``active[j]``.

    ``slot_id[j]`` is the true id of the observation that created slot ``j`` (``-1`` when not
    known), used to score the map against the truth. ``dropped`` counts new landmarks refused for
    lack of capacity, ``bad_data`` records non-finite or invalid measurements. ``lin`` holds the
    linearisation points of the FEJ and ideal variants (`Linearization`; ``None`` for the
    standard EKF and the IEKF, which linearise at the current estimate).
    """

    mean: Float[Array, " n"]
    cov: Float[Array, "n n"]
    active: Bool[Array, " N"]
    slot_id: Int[Array, " N"]
    dropped: Int[Array, ""]
    bad_data: Bool[Array, ""]
    lin: Linearization | None = None


class EKFInfo(eqx.Module):
    """Per-epoch output of `EKFSLAM.update`.

    - `nis` ``(M,)``: ``nu^T S^-1 nu`` of each updated observation (individual ``S`` at the
      predicted state), 0 elsewhere;
    - `assoc` ``(M,)``: the landmark slot updated by each observation, or `NEW` (-1, augmented),
      `DISCARDED` (-2, ambiguous), `INVALID` (-3, empty slot), `DROPPED` (-4, no capacity);
    - `expected` ``(M,)``: the decision the true ids imply (the slot holding the observation's
      landmark, or `NEW`), for scoring data association;
    - `loglik`: ``log N(nu; 0, S)`` of the epoch's joint update (the innovation likelihood);
    - `scan_loglik`: the log-likelihood of *all* the scan's valid observations under the
      association model (`AbstractAssociation.scan_loglik`): known ids, `loglik` plus the
      new-landmark density of each first sighting; gated association, the mixture of every
      mapped landmark and the new-landmark/clutter density (what tuning maximises);
    - `whitened` ``(M, 2)``: the whitened innovations ``L^-1 nu`` (``S = L L^T``, rows in
      observation-slot order), 0 where not updated: ``sum(whitened**2)`` is the epoch's joint
      NIS and ``loglik = -sum(whitened**2)/2 - sum(log diag L) - n_updated log(2 pi)``. In batch
      mode ``L`` is the joint factor, in sequential mode each observation's own (residuals for
      least-squares tuning, see `jaxslam.tuning`).
    """

    nis: Float[Array, " M"]
    assoc: Int[Array, " M"]
    expected: Int[Array, " M"]
    loglik: Float[Array, ""]
    whitened: Float[Array, "M 2"]
    scan_loglik: Float[Array, ""]


class EKFSLAM(AbstractFilter):
    """EKF-SLAM with a fixed landmark capacity (static shapes for ``jit``/``vmap``).

    Prediction is O(n): only ``P_vv`` and ``P_vm`` change, and the steps of one epoch are folded
    into a single update of the cross-covariance. The measurement update associates (known ids or
    nearest neighbour with the reference gates), updates with all associated observations in one
    batch (default) or one at a time, then augments new landmarks with full correlations. The
    update is in Cholesky form (default; the downdate ``P - W W^T`` is written so that it is
    symmetric by construction, with no extra pass over ``P``) or Joseph form (symmetrised).

    Everything is differentiable (reverse and forward mode) w.r.t. the noise parameters, the
    models' array fields and the data; degenerate branches (an unused landmark slot at the
    vehicle's position, masked observation slots) are guarded so gradients stay finite. Data
    association is discrete: nearest neighbour is decided on the forward pass (on
    stop-gradient NIS values) and held fixed for the gradient, i.e. the gradient is that of the
    filter with the association it actually chose.

    **Variants** (the filters that study EKF-SLAM's inconsistency: Bailey et al. 2006, Huang
    et al. 2008), all the same filter with a different linearisation
    (`jaxslam.filters.Standard`, `FEJ`, `Ideal`):

    - ``iterations > 1``: the iterated EKF (Gauss-Newton on the epoch's update, re-linearised
      at each iterate; ``iterations=1`` is the EKF exactly);
    - ``linearization="fej"``: first-estimates Jacobians (Huang, Mourikis & Roumeliotis 2008):
      the vehicle transition between the pose's first estimates ``x_{k|k-1} -> x_{k+1|k}``,
      observation and initialisation Jacobians at the predicted pose and each landmark's first
      estimate; the linearised system keeps the three unobservable directions (x, y, heading);
    - ``linearization="ideal"``: every Jacobian at the true state (`IdealTruth`, simulation
      only) - the oracle the other variants are judged against.

    Predicted observations and innovations always use the current estimate; only the Jacobians
    move.

    **Leading blocks** (`blocks`): an epoch costs ``O(n^2)`` in the state size, but early in a
    run (and always, where the capacity leaves headroom) most slots are empty, and an empty
    slot's mean, covariance rows and columns are exactly zero. With ``blocks=(B_1, B_2, ...)``
    `run_filter` runs the epochs in phases: the state is held on the leading ``B_1`` slots
    while every active slot and every slot the next epoch's observations could fill lies
    among them, then grows to ``B_2``, ..., and to the full capacity (each phase a
    ``lax.while_loop`` over a smaller state; the same arithmetic on the nonzero part of the
    state, so the result is that of the full filter). Under ``vmap`` the phases are shared by
    the batch when the runs axis is named `RUN_AXIS` (``jax.vmap(..., axis_name=RUN_AXIS)``,
    as `jaxslam.montecarlo` does); an unnamed ``vmap`` is correct but slower. Each phase is
    one more copy of the epoch in the compiled program, and a ``while_loop`` has no reverse
    mode: use blocks for forward runs (replay, Monte Carlo), not for gradients.

    **Reverse mode** (`reverse_kernels`; `run_filter` turns it on for a run with
    ``checkpoint_every``): autodiff of an epoch gives each read of a few rows of the
    covariance its own cotangent the size of ``P`` and sums them, several passes over
    ``n x n`` per epoch. With `reverse_kernels` the covariance is threaded through kernels
    with hand-written reverse rules (`jaxslam.filters._symcov`): one cotangent buffer, updated
    a few rows and columns at a time in place and kept symmetric, so that the update's product
    with it is the one full pass. The values are the same, derivatives too (to rounding); there
    is no forward mode (``jax.jvp`` of such a run fails: forward mode needs no
    rematerialisation, run it with ``checkpoint_every=None``). With
    ``reverse_mode="autodiff"`` such a run keeps the plain kernels and JAX differentiates
    them: the reference the rules are checked and timed against.
    """

    motion: AbstractMotionModel
    sensor: RangeBearing
    capacity: int = eqx.field(static=True)
    association: AbstractAssociation
    update_mode: Literal["batch", "sequential"] = eqx.field(static=True)
    form: Literal["cholesky", "joseph"] = eqx.field(static=True)
    heading_sensor: bool = eqx.field(static=True)
    heading_std: float = eqx.field(static=True)
    linearization: AbstractLinearization
    iterations: int = eqx.field(static=True)
    blocks: tuple[int, ...] = eqx.field(static=True)
    reverse_kernels: bool = eqx.field(static=True)
    reverse_mode: Literal["rules", "autodiff"] = eqx.field(static=True)

    def __init__(
        self,
        motion: AbstractMotionModel,
        sensor: RangeBearing,
        capacity: int,
        *,
        association: AbstractAssociation | Literal["nn", "known", "jcbb"] = "nn",
        update_mode: Literal["batch", "sequential"] = "batch",
        form: Literal["cholesky", "joseph"] = "cholesky",
        gate_accept: float | None = None,
        gate_new: float | None = None,
        heading_sensor: bool = False,
        heading_std: float = math.radians(0.01),
        linearization: AbstractLinearization | Literal["standard", "fej", "ideal"] = "standard",
        iterations: int = 1,
        truth: IdealTruth | None = None,
        blocks: int | Sequence[int] | Literal["auto"] = (),
        reverse_kernels: bool = False,
        reverse_mode: Literal["rules", "autodiff"] = "rules",
    ):
        """**Arguments:**

        - `motion`: the vehicle model (e.g. `jaxslam.Bicycle`).
        - `sensor`: the observation model (`jaxslam.RangeBearing`).
        - `capacity`: the number of landmark slots ``N`` (static; changing it recompiles).
        - `association`: a strategy (`jaxslam.filters._association`): `Known()` (the
          measurements' true ids; slot = id, so ids must be ``< capacity``),
          `NearestNeighbour()` (individual compatibility) or `JCBB()` (joint compatibility
          branch and bound, Neira & Tardos 2001; bounded search), or their names ``"known"``,
          ``"nn"``, ``"jcbb"``. The association is discrete: it is chosen on the forward pass
          and held fixed for gradients.
        - `update_mode`: ``"batch"`` (one joint update per scan, linearised at the predicted
          state) or ``"sequential"`` (one observation at a time, re-linearised each time).
        - `form`: ``"cholesky"`` or ``"joseph"`` covariance update.
        - `gate_accept`, `gate_new`: with an association given by name, its NIS gates
          (default 4 and 25): associate if NIS < `gate_accept`; a new landmark only if the
          smallest NIS exceeds `gate_new`; discard in between.
        - `heading_sensor`: also fuse the measurements' `heading` each epoch (std `heading_std`).
        - `linearization`: where the Jacobians are evaluated (`jaxslam.filters._linearization`):
          `Standard()` (the current estimate), `FEJ()` (first estimates) or
          `Ideal(truth)` (the truth), or their names ``"standard"``, ``"fej"``, ``"ideal"``
          (with `truth`).
        - `iterations`: measurement-update iterations (``> 1``: iterated EKF; only with the
          standard linearisation, the others fix their linearisation points).
        - `truth`: an `IdealTruth` (only for ``linearization="ideal"``, given by name).
        - `blocks`: capacities of the smaller leading blocks of slots `run_filter` grows the
          state through (see above; the full capacity is always the last), or their number
          ``k`` (evenly spaced: ``ceil(capacity j / (k + 1))``, ``j = 1..k``); ``"auto"``: one
          per 64 slots, at most 7 (a small state is cheap and does not repay the compile).
          ``()`` or ``0`` (default): the whole state from the start.
        - `reverse_kernels`: read and write the covariance through kernels with hand-written
          reverse-mode rules (`jaxslam.filters._symcov`; the same values, no forward mode).
          `run_filter` turns them on for a run set up for reverse mode
          (``checkpoint_every=c``), see "Reverse mode" above.
        - `reverse_mode`: what such a run differentiates: ``"rules"`` (default: it turns
          `reverse_kernels` on) or ``"autodiff"`` (it keeps the plain kernels).
        """
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"EKFSLAM: capacity must be a positive integer, got {capacity!r}")
        association = make_association("EKFSLAM", association, gate_accept, gate_new, _ASSOCIATIONS)
        _check_choice("update_mode", update_mode, _names.UPDATES)
        _check_choice("form", form, ("cholesky", "joseph"))
        _check_choice("reverse_mode", reverse_mode, ("rules", "autodiff"))
        if not heading_std > 0:
            raise ValueError(f"EKFSLAM: heading_std must be > 0, got {heading_std}")
        if isinstance(linearization, str):
            _check_choice("linearization", linearization, tuple(LINEARIZATIONS))
            if (linearization == "ideal") != (truth is not None):
                raise ValueError(
                    "EKFSLAM: linearization='ideal' needs truth=IdealTruth(...) (and only it "
                    "takes one); EKFSLAM.from_scenario(scenario, linearization='ideal') fills it in"
                )
            if truth is not None and not isinstance(truth, IdealTruth):
                raise TypeError(f"EKFSLAM: truth must be an IdealTruth, got {type(truth).__name__}")
            cls = LINEARIZATIONS[linearization]
            linearization = cls(truth) if cls is Ideal else cls()
        elif not isinstance(linearization, AbstractLinearization):
            raise TypeError(
                "EKFSLAM: linearization must be a name or an AbstractLinearization, got "
                f"{type(linearization).__name__}"
            )
        elif truth is not None:
            raise ValueError("EKFSLAM: truth goes with linearization='ideal' (or Ideal(truth))")
        if int(iterations) != iterations or iterations < 1:
            raise ValueError(f"EKFSLAM: iterations must be a positive integer, got {iterations!r}")
        if iterations > 1 and linearization.fixed:
            raise ValueError(
                f"EKFSLAM: iterations > 1 re-linearises at each iterate, which "
                f"linearization={linearization.name!r} does not do (it fixes the Jacobians)"
            )
        self.motion = motion
        self.sensor = sensor
        self.capacity = int(capacity)
        self.association = association
        self.update_mode = update_mode
        self.form = form
        self.heading_sensor = bool(heading_sensor)
        self.heading_std = float(heading_std)
        self.linearization = linearization
        self.iterations = int(iterations)
        self.blocks = _check_blocks(blocks, self.capacity)
        self.reverse_kernels = bool(reverse_kernels)
        self.reverse_mode = reverse_mode

    @classmethod
    def from_scenario(cls, scenario: Scenario, capacity: int | None = None, **kwargs) -> EKFSLAM:
        """The filter the reference simulator runs on `scenario` (its vehicle, sensor and gates);
        capacity defaults to the number of landmarks (known association) or twice that (nearest
        neighbour, which may map spurious landmarks). ``linearization="ideal"`` takes the truth
        from the scenario (`IdealTruth.from_scenario`)."""
        p = scenario.params
        if kwargs.get("linearization") == "ideal":
            kwargs.setdefault("truth", IdealTruth.from_scenario(scenario))
        kwargs.setdefault("heading_std", math.radians(p["sigma_heading_deg"]))
        cap = scenario_defaults(scenario, capacity, kwargs)
        return cls(scenario.motion_model(), scenario.sensor(), cap, **kwargs)

    # -- the triple ---------------------------------------------------------------------------
    def init(self, params, pose, pose_cov, *, key=None):
        n = 3 + 2 * self.capacity
        pose = jnp.asarray(pose, dtype=float)
        mean = jnp.zeros(n, pose.dtype).at[:3].set(pose)
        cov = jnp.zeros((n, n), pose.dtype).at[:3, :3].set(jnp.asarray(pose_cov, pose.dtype))
        lin = self.linearization.init_points(pose, self.capacity)
        return EKFState(
            mean=mean,
            cov=cov,
            active=jnp.zeros(self.capacity, bool),
            slot_id=jnp.full(self.capacity, -1, jnp.int32),
            dropped=jnp.zeros((), jnp.int32),
            bad_data=jnp.zeros((), bool),
            lin=lin,
        )

    def check_data(self, data):
        self.linearization.check_data(data)

    @property
    def truth(self) -> IdealTruth | None:
        """The truth of the ideal linearisation (`Ideal`), else ``None``."""
        return getattr(self.linearization, "truth", None)

    def predict(self, state, params, controls, dt, *, key=None):
        Q = params.Q.astype(state.mean.dtype)
        ops = self._cov_ops
        P, top = ops.take_rows(state.cov, 3)
        (xv, Pvv, Phi), lin = self._propagate(state, top[:, :3], Q, controls, dt)
        Pvm = Phi @ top[:, 3:]  # the S steps folded into one O(n) update of the cross-covariance
        P = ops.set_rows(P, 3, jnp.concatenate([symmetrize(Pvv), Pvm], axis=1))
        bad = ~jnp.all(jnp.isfinite(controls)) | ~jnp.all(jnp.isfinite(dt)) | jnp.any(dt < 0)
        return eqx.tree_at(
            lambda s: (s.mean, s.cov, s.bad_data, s.lin),
            state,
            (state.mean.at[:3].set(xv), P, state.bad_data | bad, lin),
            is_leaf=lambda x: x is None,
        )

    def transition_jacobian(self, state, controls, dt):
        """The vehicle transition Jacobian ``Phi`` of one epoch's ``S`` steps (the product of
        the steps' ``F_x``, at this variant's linearisation points) that `predict` applies:
        the full-state transition is ``blockdiag(Phi, I)``."""
        Q = jnp.zeros((controls.shape[-1],) * 2, state.mean.dtype)
        (_, _, Phi), _ = self._propagate(state, state.cov[:3, :3], Q, controls, dt)
        return Phi

    @property
    def _cov_ops(self):
        return REVERSE if self.reverse_kernels else PLAIN

    def _propagate(self, state, Pvv, Q, controls, dt):
        """The epoch's new pose, ``P_vv`` (from `Pvv`, the current one), composed ``Phi`` and
        new linearisation points.

        For a rigid motion model (`AbstractMotionModel.rigid`) every step's transition is
        ``rigid_jacobian(a_s, a_{s+1})`` between consecutive linearisation poses ``a`` (the
        estimates, the first estimates or the truth), and a product of such matrices is
        ``rigid_jacobian`` of its end points. So the epoch is written in closed form, all
        steps at once: ``Phi = rigid_jacobian(a_0, a_S)`` and ``P_vv = Phi P_vv Phi^T +
        sum_s B_s Q B_s^T`` with ``B_s = rigid_jacobian(a_{s+1}, a_S) F_u,s``, and the poses
        by `AbstractMotionModel.trajectory` (cumulative sums, no loop either): a scan costs a
        few small kernels per step, a few dozen per step in reverse mode. Other models take
        `_propagate_steps`, the step-by-step recursion (the reference the closed form is tested
        against).
        """
        motion = self.motion
        if not motion.rigid:
            return self._propagate_steps(state, Pvv, Q, controls, dt)
        lin = state.lin
        S = dt.shape[0]
        x0 = state.mean[:3]
        after = _recomputed(motion.trajectory)(x0, controls, dt)  # x_1..x_S, in closed form
        xv = after[-1]
        # F_u at `at`; the transition from the (first) estimate or true pose `first` on
        at, first, later = self.linearization.epoch_points(lin, x0, after)
        _, Fu = _recomputed(jax.vmap(motion.jacobians))(at, controls, dt)  # (S, 3, c)
        d = later[-1, :2] - later[:, :2]  # a_S - a_{s+1}, (S, 2)
        B = jnp.stack(  # rigid_jacobian(a_{s+1}, a_S) F_u,s
            [Fu[:, 0] - d[:, 1, None] * Fu[:, 2], Fu[:, 1] + d[:, 0, None] * Fu[:, 2], Fu[:, 2]],
            axis=1,
        )
        BQ = _matmul3(B, Q)
        noise = jnp.sum(BQ[:, :, None, :] * B[:, None, :, :], axis=(0, 3))
        Phi = rigid_jacobian(first, later[-1])
        Pvv = _matmul3(_matmul3(Phi, Pvv), Phi.T) + noise
        if lin is not None:  # x_{k+1|k} is the first estimate of the new pose
            lin = Linearization(pose=xv, landmarks=lin.landmarks, step=lin.step + S)
        return (xv, Pvv, Phi), lin

    def _propagate_steps(self, state, Pvv0, Q, controls, dt):
        """`_propagate` for any motion model: a scan of the epoch's steps, composing ``P_vv``
        and ``Phi`` one step at a time."""
        motion = self.motion
        linearization = self.linearization
        lin = state.lin

        def step(carry, inp):
            xv, Pvv, Phi, anchor, k = carry
            u, h = inp
            xn = motion(xv, u, h)
            Fx, Fu = linearization.step_jacobians(motion, xv, xn, u, h, anchor, k)
            Pvv = _matmul3(_matmul3(Fx, Pvv), Fx.T) + _matmul3(_matmul3(Fu, Q), Fu.T)
            return (xn, Pvv, _matmul3(Fx, Phi), xn, k + 1), None

        eye = jnp.eye(3, dtype=Pvv0.dtype)
        anchor = state.mean[:3] if lin is None else lin.pose
        k0 = jnp.zeros((), jnp.int32) if lin is None else lin.step
        init = (state.mean[:3], Pvv0, eye, anchor, k0)
        (xv, Pvv, Phi, _, k), _ = jax.lax.scan(step, init, (controls, dt))
        if lin is not None:  # x_{k+1|k} is the first estimate of the new pose
            lin = Linearization(pose=xv, landmarks=lin.landmarks, step=k)
        return (xv, Pvv, Phi), lin

    # -- reverse mode (see the class docstring) ----------------------------------------------
    def for_reverse_mode(self):
        if self.reverse_mode == "autodiff":
            return self
        return dataclasses.replace(self, reverse_kernels=True)

    def exposed(self, state):
        return eqx.tree_at(lambda s: s.cov, state, self._cov_ops.exposed(state.cov))

    def pack_state(self, state):
        """The covariance as its upper triangle (row by row): half the memory of the states
        reverse mode stores between rematerialisation segments."""
        P = self._cov_ops.exposed(state.cov)  # the triangle's cotangent, symmetrised
        i, j = jnp.triu_indices(P.shape[-1])
        return eqx.tree_at(lambda s: s.cov, state, P[i, j])

    def unpack_state(self, packed):
        n = packed.mean.shape[-1]
        i, j = jnp.triu_indices(n)
        at = jnp.zeros((n, n), jnp.int32).at[i, j].set(jnp.arange(i.shape[0], dtype=jnp.int32))
        at = jnp.maximum(at, at.T)  # entry (i, j) of the triangle for both (i, j) and (j, i)
        return eqx.tree_at(lambda s: s.cov, packed, packed.cov[at])

    def pose_readout(self, state):
        P, top = self._cov_ops.take_rows(state.cov, 3)  # threaded: no covariance-sized cotangent
        return eqx.tree_at(lambda s: s.cov, state, P), (state.mean[:3], top[:, :3])

    # -- leading blocks (see the class docstring) ---------------------------------------------
    def leading_blocks(self):
        return self.blocks

    def restricted(self, slots):
        if slots == self.capacity:
            return self
        return dataclasses.replace(self, capacity=int(slots), blocks=())

    def resize_state(self, state, slots):
        """`state` on the leading `slots` landmark slots: cut, or padded with empty slots."""
        nb = 3 + 2 * slots

        def fit(a, m, fill):  # the leading axis cut or padded to m
            if m <= a.shape[0]:
                return a[:m]
            return jnp.concatenate([a, jnp.full((m - a.shape[0],) + a.shape[1:], fill, a.dtype)])

        n = state.mean.shape[0]
        cov = state.cov[:nb, :nb] if nb <= n else jnp.pad(state.cov, [(0, nb - n)] * 2)
        lin = state.lin
        if lin is not None:
            lin = Linearization(lin.pose, fit(lin.landmarks, slots, 0), lin.step)
        return EKFState(
            fit(state.mean, nb, 0),
            cov,
            fit(state.active, slots, False),
            fit(state.slot_id, slots, -1),
            state.dropped,
            state.bad_data,
            lin,
        )

    def slots_needed(self, state, meas):
        """The leading slots the next update must see: every active slot and every slot the
        valid observations could fill (``capacity`` when a known id is out of range)."""
        last = jnp.max(jnp.where(state.active, jnp.arange(1, state.active.shape[0] + 1), 0))
        return self.association.slots_needed(last, meas.valid, meas.ids, self.capacity)

    def update(self, state, params, meas, *, key=None):
        R = params.R.astype(state.mean.dtype)
        valid = meas.valid
        z = jnp.where(valid[:, None], meas.z, 0.0)
        bad = jnp.any(valid & ~self.sensor.is_valid(meas.z))
        state = eqx.tree_at(lambda s: s.bad_data, state, state.bad_data | bad)
        if self.heading_sensor:
            state = self._update_heading(state, meas.heading)

        # 1. Associate at the predicted state.
        points = self._jacobian_points(state)
        zhat, Hv, Hf = self._predict_observations(state.mean, points)
        P, S = self._innovation_covariances(state.cov, Hv, Hf, R)
        state = eqx.tree_at(lambda s: s.cov, state, P)
        nis_all, nd_all = individual_compatibility(self.sensor, z, zhat, S)  # also for `info`
        joint = (zhat, Hv, Hf, state.cov, R) if self.association.needs_joint else None
        assoc = self.association.associate(
            self.sensor, z, valid, meas.ids, state.active, nis_all, nd_all, joint
        )
        expected = expected_association(state.active, state.slot_id, meas.ids, valid)
        upd = assoc >= 0
        jsafe = jnp.where(upd, assoc, 0)
        nis = jnp.where(upd, jnp.take_along_axis(nis_all, jsafe[:, None], axis=1)[:, 0], 0.0)

        # 2. Update with the associated observations.
        if self.update_mode == "batch":
            mean, cov, loglik, white = self._joint_update(
                state.mean, state.cov, jsafe, z, upd, R, points
            )
        else:

            def seq(carry, inp):
                mean, cov, ll = carry
                jm, zm, um = inp
                mean, cov, l1, w1 = self._joint_update(
                    mean, cov, jm[None], zm[None], um[None], R, points
                )
                return (mean, cov, ll + l1), w1[0]

            zero = jnp.zeros((), state.mean.dtype)
            (mean, cov, loglik), white = jax.lax.scan(
                seq, (state.mean, state.cov, zero), (jsafe, z, upd)
            )
        state = eqx.tree_at(lambda s: (s.mean, s.cov), state, (mean, cov))
        scan_ll = self.association.scan_loglik(
            self.sensor, loglik, assoc, valid, state.active, nd_all
        )

        # 3. Augment the new landmarks, in slot order.
        # Known ids outside the capacity are dropped observations too: count them.
        n_out = jnp.sum(assoc == DROPPED).astype(state.dropped.dtype)
        state = eqx.tree_at(lambda s_: s_.dropped, state, state.dropped + n_out)
        state, assoc = self._augment(state, z, assoc, meas.ids, R, points)
        info = EKFInfo(
            nis=nis,
            assoc=assoc,
            expected=expected,
            loglik=loglik,
            whitened=white,
            scan_loglik=scan_ll,
        )
        return state, info

    # -- read-outs ----------------------------------------------------------------------------
    def pose_estimate(self, state):
        return state.mean[:3], self._cov_ops.read_leading(3, state.cov)

    def map_estimate(self, state):
        N = self.capacity
        means = state.mean[3:].reshape(N, 2)
        idx = 3 + 2 * jnp.arange(N)[:, None] + jnp.arange(2)
        covs = self._cov_ops.exposed(state.cov)[idx[:, :, None], idx[:, None, :]]
        return means, covs, state.active, state.slot_id

    def result(self, state):
        finite = jnp.all(jnp.isfinite(state.mean)) & jnp.all(jnp.isfinite(state.cov))
        r = RESULTS.where(state.dropped > 0, RESULTS.capacity_exceeded, RESULTS.successful)
        r = RESULTS.where(finite, r, RESULTS.nonfinite)
        return RESULTS.where(state.bad_data, RESULTS.invalid_data, r)

    # -- kernels ------------------------------------------------------------------------------
    def observation_jacobians(self, state):
        """``(H_v, H_f)`` ``(N, 2, 3)``, ``(N, 2, 2)`` of every landmark slot at this variant's
        linearisation points, as the next `update` uses them (before its heading update)."""
        _, Hv, Hf = self._predict_observations(state.mean, self._jacobian_points(state))
        return Hv, Hf

    def _jacobian_points(self, state):
        """Where the observation Jacobians are evaluated: ``None`` (the current estimate,
        standard EKF and IEKF), or ``(pose (3,), landmarks (N, 2))``: the first estimates
        (FEJ) or the truth (ideal; a slot with no true id falls back to its estimate)."""
        return self.linearization.observation_points(state, self.capacity)

    def _predict_observations(self, mean, points=None):
        """Predicted observations of every slot at `mean`, Jacobians at `points`."""
        xv = mean[:3]
        m = mean[3:].reshape(self.capacity, 2)
        sensor = self.sensor
        if points is None:

            def one(lm):
                Hv, Hf = sensor.jacobians(xv, lm)
                return sensor(xv, lm), Hv, Hf

            return jax.vmap(one)(m)
        x_lin, m_lin = points
        Hv, Hf = jax.vmap(sensor.jacobians, (None, 0))(x_lin, m_lin)
        return jax.vmap(sensor, (None, 0))(xv, m), Hv, Hf

    def _innovation_covariances(self, P, Hv, Hf, R):
        """``(P, S)``: ``S_j = H_j P H_j^T + R`` for every slot ``j`` (O(N)), and `P` to be
        used on (`CovarianceOps`)."""
        N = self.capacity
        ops = self._cov_ops
        idx = 3 + 2 * jnp.arange(N)[:, None] + jnp.arange(2)  # (N, 2)
        P, top = ops.take_rows(P, 3)
        P, Pff = ops.take_blocks(P, idx)  # (N, 2, 2)
        Pvv = top[:, :3]
        Pvf = jnp.moveaxis(top[:, idx], 1, 0)  # (N, 3, 2)
        cross = Hv @ Pvf @ jnp.swapaxes(Hf, -1, -2)
        S = Hv @ Pvv @ jnp.swapaxes(Hv, -1, -2) + cross + jnp.swapaxes(cross, -1, -2)
        return P, symmetrize(S + Hf @ Pff @ jnp.swapaxes(Hf, -1, -2) + R)

    def _joint_update(self, mean, cov, slots, z, upd, R, points=None):
        """One EKF update with ``k`` observations of the landmarks in ``slots`` where ``upd``;
        rows with ``upd == False`` are exact no-ops. Returns the new mean and covariance,
        ``log N(nu; 0, S)`` and the whitened innovations ``(k, 2)``.

        The Jacobians are taken at `points` (FEJ, ideal) or at the estimate; with
        ``iterations > 1`` the update is iterated (Gauss-Newton): at iterate ``x_i`` the
        innovation is ``z - h(x_i) - H_i (x - x_i)`` and ``x_{i+1} = x + K_i nu_i``, the
        covariance from the last linearisation. ``H`` is never formed: ``H P`` gathers the
        vehicle rows and each observed landmark's two rows of ``P`` (O(n k)); the covariance
        update is the rank-``2k`` downdate. Above `_DOWNDATE_BLOCK` slots the updated ones go
        first, so the triangular solve (`_solve_leading`) and the downdate (`_downdate`) skip
        the padding.
        """
        k = slots.shape[0]
        n = mean.shape[0]
        dtype = mean.dtype
        sensor = self.sensor
        ops = self._cov_ops
        order = None
        if k > _DOWNDATE_BLOCK:  # updated slots first (`_solve_leading`, `_downdate`)
            order = jnp.argsort(~upd, stable=True)
            slots, z, upd = slots[order], z[order], upd[order]
        mask = upd[:, None, None]
        cols = 3 + 2 * slots[:, None] + jnp.arange(2)  # (k, 2)
        cov, P_v = ops.take_rows(cov, 3)  # the vehicle's rows of P and the observed landmarks'
        cov, P_f = ops.take_rows(cov, cols.reshape(-1))
        P_f = P_f.reshape(k, 2, n)
        eye2 = jnp.eye(2, dtype=dtype)
        Rk = jnp.where(mask, R, eye2)  # unit blocks keep unused rows out of S and the likelihood
        R_blocks = jsl.block_diag(*Rk) if k > 1 else Rk[0]

        def times_Ht(A, Hv, Hf):  # A H^T for A (r, n) -> (r, k, 2)
            return jnp.einsum("ra,mba->rmb", A[:, :3], Hv) + jnp.einsum(
                "rma,mba->rmb", A[:, cols], Hf
            )

        def linearize(point):
            """Jacobians, ``P H^T``, the Cholesky factor of ``S`` and the whitened gain and
            innovation, linearised at the full state vector `point`."""
            xv = point[:3]
            lm = point[3:].reshape(self.capacity, 2)[slots]
            zhat = _recomputed(jax.vmap(sensor, (None, 0)))(xv, lm)
            if points is None:
                Hv, Hf = _recomputed(jax.vmap(sensor.jacobians, (None, 0)))(xv, lm)
            else:
                Hv, Hf = _recomputed(jax.vmap(sensor.jacobians, (None, 0)))(
                    points[0], points[1][slots]
                )
            Hv = jnp.where(mask, Hv, 0.0)
            Hf = jnp.where(mask, Hf, 0.0)
            nu = sensor.residual(z, zhat)
            if self.iterations > 1:  # z - h(x_i) - H_i (x - x_i); zero at the first iterate
                dx = (mean - point).at[2].set(wrap_angle(mean[2] - point[2]))
                nu = (
                    nu
                    - jnp.einsum("mab,b->ma", Hv, dx[:3])
                    - jnp.einsum("mab,mb->ma", Hf, dx[cols])
                )
            nu = jnp.where(upd[:, None], nu, 0.0)
            # H P = (P H^T)^T from the rows of P (P is symmetric): contiguous reads, and the
            # rows come out as the downdate wants them, with no transpose.
            HP = jnp.einsum("mab,bn->man", Hv, P_v) + jnp.einsum(
                "mab,mbn->man", Hf, P_f
            )  # (k, 2, n)
            HPHt = jnp.einsum("man,lcn->malc", HP[:, :, :3], Hv) + jnp.einsum(
                "malb,lcb->malc", HP[:, :, cols], Hf
            )
            S = symmetrize(HPHt.reshape(2 * k, 2 * k) + R_blocks)
            L = _recomputed(cholesky)(S)
            HP = HP.reshape(2 * k, n)
            Wt = _solve_leading(L, HP, upd)  # (P H^T L^-T)^T, rows contiguous for the downdate
            v = _recomputed(solve_lower)(L, nu.reshape(-1))
            return Hv, Hf, HP.T, L, Wt, v

        def corrected(Wt, v):
            new = mean + v @ Wt
            return new.at[2].set(wrap_angle(new[2]))

        point = mean
        if self.iterations > 1:

            def iterate(_, point):
                *_, Wt, v = linearize(point)
                return corrected(Wt, v)

            point = jax.lax.fori_loop(0, self.iterations - 1, iterate, point)
        Hv, Hf, PHt, L, Wt, v = linearize(point)
        new_mean = corrected(Wt, v)
        if self.form == "cholesky":
            cov = _downdate(cov, Wt, upd, ops.downdate)
        else:  # Joseph: (I - K H) P (I - K H)^T + K R K^T, without forming I - K H
            cov = ops.exposed(cov)
            K = solve_lower(L, Wt, transpose=True).T  # P H^T S^-1
            A = cov - K @ PHt.T
            AHt = times_Ht(A, Hv, Hf).reshape(n, 2 * k)
            Rblk = jsl.block_diag(*jnp.where(mask, R, 0.0)) if k > 1 else jnp.where(mask[0], R, 0.0)
            cov = symmetrize(A - AHt @ K.T + K @ Rblk @ K.T)
        num = jnp.sum(upd).astype(dtype)
        loglik = -0.5 * (v @ v + 2 * jnp.sum(jnp.log(jnp.diagonal(L))) + 2 * num * _LOG_2PI)
        white = v.reshape(k, 2)
        if order is not None:  # back in observation-slot order
            white = jnp.zeros_like(white).at[order].set(white)
        return new_mean, cov, loglik, white

    def _update_heading(self, state, heading):
        ops = self._cov_ops
        P, top = ops.take_rows(state.cov, 3)
        var = jnp.asarray(self.heading_std**2, P.dtype)
        p = top[2]
        s = p[2] + var
        nu = wrap_angle(heading - state.mean[2])
        mean = state.mean + p * (nu / s)
        mean = mean.at[2].set(wrap_angle(mean[2]))
        cov = ops.downdate(P, (p * jax.lax.rsqrt(s))[None])  # P - p p^T / s
        return eqx.tree_at(lambda s_: (s_.mean, s_.cov), state, (mean, cov))

    def _augment(self, state, z, assoc, ids, R, points=None):
        """Add the observations marked `NEW` as landmarks, all at once, with full correlations.

        All new landmarks hang off the same (updated) pose through independent observations:
        landmark ``m`` gets the rows ``G_v,m P[:3, :]`` (its cross-covariance with the old state;
        the columns of empty slots are zero), the blocks ``G_v,m P_vv G_v,l^T`` with the other
        new landmarks and ``G_v,m P_vv G_v,m^T + G_z,m R G_z,m^T`` on the diagonal: the same as
        adding them one after the other, written as three scatters of ``2M`` rows and columns
        (O(M n), no copy of ``P`` per observation). Slots are filled in observation order
        (known association: slot = id; a repeated new id in one scan is added once).
        """
        N = self.capacity
        n = state.mean.shape[0]
        M = z.shape[0]
        sensor = self.sensor
        ops = self._cov_ops
        mean = state.mean
        cov, top = ops.take_rows(state.cov, 3)
        new = assoc == NEW
        slot = self.association.new_slots(state.active, new, ids)
        # A slot named twice in one scan (known association: a repeated new id) is filled once.
        earlier = jnp.tril(jnp.ones((M, M), bool), -1)
        repeat = jnp.any(earlier & new[None, :] & (slot[:, None] == slot[None, :]), axis=1)
        fits = (slot >= 0) & (slot < N)
        do = new & fits & ~repeat
        slot = jnp.where(do, slot, N).astype(jnp.int32)  # N: out of bounds, dropped by scatters

        xv = mean[:3]
        m_new = _recomputed(jax.vmap(sensor.inverse, (None, 0)))(xv, z)  # (M, 2)
        Gv, Gz = _recomputed(jax.vmap(sensor.inverse_jacobians, (None, 0)))(xv, z)
        if points is not None:
            # The landmark is carried rigidly with the pose: G_v = [I, J (m - p)], taken between
            # the pose's and the landmark's first estimates (FEJ) or true values (ideal).
            m_lin = self.linearization.landmark_points(ids, m_new)
            Gv = jax.vmap(lambda m: rigid_jacobian(points[0], m)[:2])(m_lin)
        Gv = jnp.where(do[:, None, None], Gv, 0.0)
        Gz = jnp.where(do[:, None, None], Gz, 0.0)
        rows = jnp.einsum("mab,bn->man", Gv, top).reshape(2 * M, n)
        GvPvv = jnp.einsum("mab,bc->mac", Gv, top[:, :3])
        D = jnp.einsum("mac,ldc->mald", GvPvv, Gv)  # (M, 2, M, 2)
        GzRGz = jnp.einsum("mab,bc,mdc->mad", Gz, R, Gz)
        D = D + jnp.einsum("mad,ml->mald", GzRGz, jnp.eye(M, dtype=D.dtype))
        D = symmetrize(D.reshape(2 * M, 2 * M))
        # Distinct indices, >= n (dropped) for observations not added.
        base = jnp.where(do, 3 + 2 * slot, n + 2 * jnp.arange(M))
        idx = (base[:, None] + jnp.arange(2)).reshape(-1)
        rows = rows.at[:, idx].add(D, mode="drop")
        cov = ops.set_rows(cov, idx, rows)
        mean = mean.at[idx].set(m_new.reshape(-1), mode="drop")
        active = state.active.at[slot].set(True, mode="drop")
        slot_id = state.slot_id.at[slot].set(ids, mode="drop")
        dropped = state.dropped + jnp.sum(new & ~fits).astype(state.dropped.dtype)
        lin = state.lin
        if lin is not None:
            first = lin.landmarks.at[slot].set(m_new, mode="drop")
            lin = Linearization(pose=lin.pose, landmarks=first, step=lin.step)
        # Augmented observations stay reported as NEW; those refused for capacity as DROPPED.
        assoc = jnp.where(new & ~fits, DROPPED, assoc)
        state = EKFState(mean, cov, active, slot_id, dropped, state.bad_data, lin)
        return state, assoc


def _check_blocks(blocks, capacity):
    """`blocks` as ascending leading-block capacities below `capacity` (an int ``k``: ``k``
    evenly spaced, ``ceil(capacity j / (k + 1))`` for ``j = 1..k``)."""
    msg = f"EKFSLAM: blocks must be an int, a sequence of ints or 'auto', got {blocks!r}"
    if isinstance(blocks, str) and blocks == "auto":
        blocks = min(7, capacity // 64)
    if isinstance(blocks, bool):
        raise TypeError(msg)
    if hasattr(blocks, "__index__"):  # a number of blocks (int, numpy integer)
        blocks = operator.index(blocks)
        if blocks < 0:
            raise ValueError(f"EKFSLAM: the number of blocks must be >= 0, got {blocks}")
        blocks = [-(-capacity * j // (blocks + 1)) for j in range(1, blocks + 1)]
    try:
        sizes = [operator.index(b) for b in blocks]
    except TypeError:
        raise TypeError(msg) from None
    if any(b < 1 or b > capacity for b in sizes):
        raise ValueError(f"EKFSLAM: blocks must lie in [1, capacity={capacity}], got {sizes}")
    return tuple(sorted(set(sizes) - {capacity}))


_ASSOCIATIONS = ("nn", "known", "jcbb")


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"EKFSLAM: {name} must be one of {choices}, got {value!r}")
