"""One ``lax.scan`` driver for every filter."""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, PRNGKeyArray, PyTree

from .._measurements import Measurements
from .._solution import RESULTS
from ..models import NoiseParams
from ._base import AbstractFilter, batch_max


class SaveAt(eqx.Module):
    """What `run_filter` stores at every epoch (diffrax style).

    By default the pose mean and covariance and the update information (NIS, association,
    log-likelihood); the full filter state only on request, since with ``N`` landmarks it is
    ``O(N^2)`` per epoch. `fn`, if given, maps ``(filter, state, info)`` to any extra pytree to
    store (e.g. one landmark block).
    """

    pose: bool = True
    info: bool = True
    state: bool = False
    fn: Callable[[AbstractFilter, Any, Any], PyTree] | None = None


class Trace(eqx.Module):
    """The output of `run_filter`. Per-epoch fields have leading axis ``K`` and are ``None`` when
    not requested in `SaveAt`."""

    pose: Array | None  # (K, 3) pose mean after each epoch's update
    pose_cov: Array | None  # (K, 3, 3)
    info: PyTree | None  # the filter's per-epoch information (e.g. `EKFInfo`)
    states: PyTree | None  # the full state after each epoch
    extra: PyTree | None  # whatever `SaveAt.fn` returned
    final_state: PyTree
    result: RESULTS


def check_measurements(filt: AbstractFilter, data: Measurements) -> None:
    """Eager shape checks with messages that name the problem."""
    if not isinstance(data, Measurements):
        hint = " (pass its .measurements)" if hasattr(data, "measurements") else ""
        raise TypeError(
            f"run_filter: `data` must be a jaxslam.Measurements, got {type(data).__name__}{hint}"
        )
    c = data.controls.shape
    if len(c) != 3:
        raise ValueError(f"run_filter: controls must have shape (K, S, c), got {c}")
    K, S, cd = c
    motion = filt.motion
    if cd != motion.control_dim:
        raise ValueError(
            f"run_filter: controls have {cd} components but {type(motion).__name__} takes "
            f"{motion.control_dim}"
        )
    expect = {"dt": (K, S), "heading": (K,)}
    for name, shape in expect.items():
        got = getattr(data, name).shape
        if got != shape:
            raise ValueError(f"run_filter: `{name}` must have shape {shape}, got {got}")
    zs, d = data.z.shape, filt.sensor.obs_dim
    if len(zs) != 3 or zs[0] != K or zs[2] != d:
        raise ValueError(f"run_filter: `z` must have shape (K={K}, M, {d}), got {zs}")
    for name in ("valid", "ids"):
        got = getattr(data, name).shape
        if got != zs[:2]:
            raise ValueError(f"run_filter: `{name}` must have shape {zs[:2]}, got {got}")
    if data.valid.dtype != jnp.bool_:
        raise ValueError(f"run_filter: `valid` must be boolean, got {data.valid.dtype}")
    if not jnp.issubdtype(data.ids.dtype, jnp.integer):
        raise ValueError(f"run_filter: `ids` must be integer, got {data.ids.dtype}")
    filt.check_data(data)


def memory_limit() -> int | None:
    """The bytes a filter's state may take on the default device: the memory a GPU reports
    (``bytes_limit``), on a CPU the machine's physical memory; None where unknown."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # a backend without memory statistics
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not a POSIX system
        return None


def check_memory(filt: AbstractFilter, state_shape: PyTree) -> None:
    """Refuse a filter whose state alone (`state_shape`, from ``jax.eval_shape`` of its
    ``init``) would not fit in memory, before XLA tries to allocate it (e.g. a landmark capacity
    of 10**9 makes an EKF covariance of 3.2e19 bytes)."""
    need = sum(
        math.prod(int(d) for d in leaf.shape) * np.dtype(leaf.dtype).itemsize
        for leaf in jax.tree.leaves(state_shape)
    )
    limit = memory_limit()
    if limit is not None and need > limit:
        raise ValueError(
            f"run_filter: {type(filt).__name__} with capacity {filt.capacity}"
            f" needs {need / 2**30:.3g} GiB for its state alone, more than the "
            f"{limit / 2**30:.3g} GiB of memory here: lower the landmark capacity"
        )


def run_filter(
    filt: AbstractFilter,
    params: NoiseParams,
    data: Measurements,
    *,
    init_pose: Array | None = None,
    init_cov: Array | None = None,
    key: PRNGKeyArray | None = None,
    saveat: SaveAt = SaveAt(),
    throw: bool = True,
    checkpoint_every: int | tuple[int, ...] | None = None,
) -> Trace:
    """Run a filter over a sequence of measurement epochs with one ``lax.scan``.

    **Arguments:**

    - `filt`: any `AbstractFilter` (`EKFSLAM`, ...).
    - `params`: the filter's `NoiseParams`.
    - `data`: `Measurements` with leading axis ``K`` (e.g. ``simulate(...).measurements``).
    - `init_pose`, `init_cov`: the initial pose estimate (default: zeros, the reference's known
      start) and covariance (default: zero).
    - `key`: PRNG key for filters that sample (required by them, ignored by the EKF).
    - `saveat`: what to store per epoch (`SaveAt`).
    - `throw`: raise on failure (non-finite values, invalid data, capacity exceeded). Under
      ``vmap`` one failed run would raise for all, so Monte Carlo studies pass ``throw=False``
      and read `Trace.result` per run.
    - `checkpoint_every`: rematerialisation for reverse-mode differentiation. ``None`` (default):
      one scan, and reverse mode stores every epoch's residuals (``O(K n^2)`` for ``n``-dim
      states). An integer ``c``: the epochs are scanned in segments of ``c``, each under
      `jax.checkpoint`, so the reverse pass stores only the state at segment boundaries (as
      `AbstractFilter.pack_state` holds it: the EKF's covariance as its upper triangle) plus one
      segment's residuals (``O((K / c + c) n^2)``, least at ``c ~ sqrt(K)``) at the price of one
      more forward pass. A remainder ``K mod c`` is a shorter last segment (static, no padding;
      it is a second copy of the scan body, so a ``c`` that divides ``K`` compiles faster, see
      `default_checkpoint`). A tuple ``(c1, c2, ...)`` nests the segments:
      each segment of ``c1`` epochs is scanned in checkpointed segments of ``c2``, and so on,
      so reverse mode stores ``K / c1 + c1 / c2 + ...`` boundaries plus ``c_last`` epochs of
      residuals (less memory, e.g. ``O(K^(1/3))`` states for two levels) at the price of one
      more forward pass per level. The forward result is identical. Such a run is set up for
      reverse mode: it runs `AbstractFilter.for_reverse_mode` (`EKFSLAM`: kernels
      with hand-written reverse rules), which need not support forward mode (``jax.jvp``
      then fails; forward mode needs no rematerialisation: use ``None``).

    **Returns:** a `Trace`.
    """
    check_measurements(filt, data)
    levels = _levels(checkpoint_every)
    if levels:
        filt = filt.for_reverse_mode()
    dtype = data.controls.dtype
    pose0 = jnp.zeros(3, dtype) if init_pose is None else jnp.asarray(init_pose, dtype)
    cov0 = jnp.zeros((3, 3), dtype) if init_cov is None else jnp.asarray(init_cov, dtype)
    if filt.needs_key and key is None:
        raise ValueError(f"run_filter: {type(filt).__name__} samples and needs `key=`")
    K = data.controls.shape[0]
    if key is None:
        k0, keys = None, None
    else:
        k0, kr = jr.split(key)
        keys = jr.split(kr, (K, 2))
    check_memory(filt, jax.eval_shape(lambda: filt.init(params, pose0, cov0, key=k0)))
    state0 = filt.init(params, pose0, cov0, key=k0)

    blocks = filt.leading_blocks()
    if blocks and checkpoint_every is not None:
        raise ValueError(
            f"run_filter: {type(filt).__name__}(blocks={blocks}) runs its phases in "
            "lax.while_loop, which has no reverse mode; rematerialisation (checkpoint_every) is "
            "for reverse mode: use blocks=() to differentiate"
        )

    def body(f, state, xs):
        """One epoch of the filter `f` (`filt`, or `filt` on a leading block of slots)."""
        meas, ks = xs
        kp, ku = (None, None) if ks is None else (ks[0], ks[1])
        state = f.predict(state, params, meas.controls, meas.dt, key=kp)
        state, info = f.update(state, params, meas, key=ku)
        out = {}
        if saveat.pose:
            state, out["pose"] = f.pose_readout(state)
        if saveat.info:
            out["info"] = info
        if saveat.state or saveat.fn is not None:  # always at the full capacity
            full = filt.exposed(state if f is filt else filt.resize_state(state, filt.capacity))
            if saveat.state:
                out["state"] = full
            if saveat.fn is not None:
                out["extra"] = saveat.fn(filt, full, info)
        return state, out

    if blocks:
        final, out = _grow(filt, body, state0, (data, keys), K, blocks)
    else:
        final, out = _scan(
            lambda state, xs: body(filt, state, xs),
            state0,
            (data, keys),
            K,
            levels,
            (filt.pack_state, filt.unpack_state),
        )
    final = filt.exposed(final)
    result = filt.result(final)
    if throw:
        final = result.error_if(final, result != RESULTS.successful)
    pose, pose_cov = out["pose"] if "pose" in out else (None, None)
    return Trace(
        pose=pose,
        pose_cov=pose_cov,
        info=out.get("info"),
        states=out.get("state"),
        extra=out.get("extra"),
        final_state=final,
        result=result,
    )


# The function itself, for callers that trace it inside their own jit under vmap
# (`jaxslam.montecarlo`'s chunk program), where the nested jit would only be traced once more
# by vmap's batching rule (0.1 s of the main job's lowering).
run_filter_unjitted = run_filter
run_filter = eqx.filter_jit(run_filter)


def _scan(body, init, xs, length: int, levels: tuple[int, ...], packing=None):
    """``lax.scan(body, init, xs)``, optionally in rematerialised segments of ``levels[0]``
    epochs (a scan over segments whose body is a `jax.checkpoint`-ed inner scan; a remainder is
    one more, shorter, checkpointed segment), each of them in turn scanned in segments of
    ``levels[1]``, and so on (`run_filter`'s `checkpoint_every`). The state between segments,
    which reverse mode stores, is held as ``pack(state)`` (`packing` = ``(pack, unpack)``,
    `AbstractFilter.pack_state`). Each epoch's inputs are indexed in `xs` in place: scanning
    over `xs` would, under vmap, first move the runs axis of all the data behind the epochs
    axis (a copy of the data), and a segment's slice of them would be stored for reverse mode.
    """
    if levels and levels[0] >= length:
        return _scan(body, init, xs, length, levels[1:], packing)
    if not levels:
        return jax.lax.scan(lambda s, k: body(s, _epoch(xs, k)), init, jnp.arange(length))
    pack, unpack = packing or (lambda s: s, lambda s: s)
    c, inner = levels[0], levels[1:]
    nseg, rem = divmod(length, c)

    def segment(packed, start, n):
        """Epochs ``start, ..., start + n - 1``, their inputs sliced from `xs` (loop-invariant)
        inside the checkpoint."""
        seg = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, n), xs)
        carry, out = _scan(body, unpack(packed), seg, n, inner, packing)
        return pack(carry), out

    segment = jax.checkpoint(segment, prevent_cse=False, static_argnums=(2,))
    carry, out = jax.lax.scan(lambda p, i: segment(p, i * c, c), pack(init), jnp.arange(nseg))
    out = jax.tree.map(lambda a: a.reshape((nseg * c,) + a.shape[2:]), out)
    if rem:
        carry, out_tail = segment(carry, nseg * c, rem)
        out = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), out, out_tail)
    return unpack(carry), out


def _epoch(xs, k):
    """The inputs of epoch `k`."""
    return jax.tree.map(lambda a: a[k], xs)


def _levels(checkpoint_every) -> tuple[int, ...]:
    """`run_filter`'s `checkpoint_every` as a tuple of segment lengths, outermost first."""
    if checkpoint_every is None:
        return ()
    many = isinstance(checkpoint_every, (tuple, list))
    levels = tuple(checkpoint_every) if many else (checkpoint_every,)
    if not levels or any(
        isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 1 for c in levels
    ):
        raise ValueError(
            "run_filter: checkpoint_every must be None, a positive integer or a non-empty "
            f"tuple of them, got {checkpoint_every!r}"
        )
    return tuple(int(c) for c in levels)


def _grow(filt, body, state0, xs, length: int, blocks: tuple[int, ...]):
    """The epochs in phases on growing leading blocks of slots (`AbstractFilter.leading_blocks`):
    a ``lax.while_loop`` per block, which runs while the next epoch fits the block
    (`AbstractFilter.slots_needed`; the largest over the batch when the runs axis is named
    `RUN_AXIS`), then hands the state on, padded, to the next; the last is the full capacity.
    Per-epoch outputs are written into arrays of length `length`."""
    at = functools.partial(_epoch, xs)
    out_shape = jax.eval_shape(lambda s, x: body(filt, s, x)[1], state0, at(0))
    out = jax.tree.map(lambda sd: jnp.zeros((length,) + sd.shape, sd.dtype), out_shape)
    k = jnp.zeros((), jnp.int32)
    sizes = tuple(blocks) + (filt.capacity,)
    state = filt.resize_state(state0, sizes[0])
    for i, B in enumerate(sizes):
        f = filt.restricted(B)
        last = i == len(sizes) - 1

        def fits(carry, B=B, last=last):
            k, state, _ = carry
            more = k < length
            if last:
                return more
            # one phase for the whole batch when the runs axis is named
            need = batch_max(filt.slots_needed(state, at(jnp.minimum(k, length - 1))[0]))
            return more & (need <= B)

        def epoch(carry, f=f):
            k, state, out = carry
            state, o = body(f, state, at(k))
            out = jax.tree.map(lambda a, v: a.at[k].set(v), out, o)
            return k + 1, state, out

        k, state, out = jax.lax.while_loop(fits, epoch, (k, state, out))
        if not last:  # pad on to the next block
            state = filt.resize_state(state, sizes[i + 1])
    return state, out


def default_checkpoint(num_epochs: int, levels: int = 1) -> int | tuple[int, ...]:
    """The rematerialisation segment for ``K`` epochs (`run_filter`'s `checkpoint_every`).

    ``levels=1``: about ``sqrt(K)``, which minimises the reverse pass's memory for one level
    (``K/c`` boundary states plus ``c`` epochs of residuals) at the price of one more forward
    pass. A divisor of ``K`` within a factor 2 of ``sqrt(K)`` is preferred (the one with the
    least ``K/c + c``): a remainder segment is a second copy of the scan body and roughly
    doubles the compile time. Otherwise ``ceil(sqrt(K))`` with a remainder.

    ``levels=L > 1``: nested segments ``(c_1, ..., c_L)``, ``c_i = s^(L + 1 - i)`` with
    ``s ~ K^(1/(L+1))`` (each a multiple of the next, so only the outermost level has a
    remainder), so that reverse mode stores ``~ L K^(1/(L+1))`` boundary states plus
    ``c_L ~ K^(1/(L+1))`` epochs of residuals, at the price of ``L`` forward passes more than
    none (each segment of a level is rerun to rebuild the boundaries of the next).
    """
    K = int(num_epochs)
    if int(levels) != levels or levels < 1:
        raise ValueError(f"default_checkpoint: levels must be a positive integer, got {levels!r}")
    levels = int(levels)
    if levels > 1:
        step = max(2, round(K ** (1 / (levels + 1))))
        return tuple(step ** (levels + 1 - i) for i in range(1, levels + 1))
    if K < 4:
        return max(K, 1)
    r = math.sqrt(K)
    divisors = [c for c in range(max(1, math.ceil(r / 2)), int(2 * r) + 1) if K % c == 0]
    if divisors:
        return min(divisors, key=lambda c: (K // c + c, c))
    return math.ceil(r)
