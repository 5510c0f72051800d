"""The measurements ``.npz`` that `jaxslam simulate` writes and `jaxslam filter` reads."""

from __future__ import annotations

import os

import numpy as np

from .._io import write_npz
from .._text import INT_ID_MAX


def write_simulation_npz(path: str | os.PathLike, scenario, data) -> None:
    """Write a simulated run (`jaxslam.SimData` of `scenario`) as one ``.npz``: the
    measurements (``controls`` (K, S, 2), ``dt`` (K, S), ``z`` (K, M, 2), ``valid``, ``ids``
    (K, M), ``heading`` (K,)), the truth (``t`` (K,), ``truth_pose`` (K, 3)), ``landmarks``
    (L, 2) and ``start_pose`` (3,)."""
    m, t = data.measurements, data.truth
    write_npz(
        path,
        controls=np.asarray(m.controls),
        dt=np.asarray(m.dt),
        z=np.asarray(m.z),
        valid=np.asarray(m.valid),
        ids=np.asarray(m.ids),
        heading=np.asarray(m.heading),
        t=np.asarray(t.t),
        truth_pose=np.asarray(t.pose),
        landmarks=np.asarray(scenario.landmarks),
        start_pose=np.asarray(scenario.params["start_pose"]),
    )


def load_measurements_npz(path: str):
    """Read a measurements ``.npz`` (the keys `write_simulation_npz` writes), checking every
    array's shape, dtype and values; an error names the file, the array and the epoch.

    **Returns:** ``(measurements, arrays)``: a `jaxslam.Measurements` and the dict of every
    array in the file (``t``, ``start_pose``, ... where present)."""
    import jax.numpy as jnp

    from .._measurements import Measurements

    if not os.path.lexists(path):
        raise FileNotFoundError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, not an .npz file")
    f = {}
    try:
        with open(path, "rb") as fh:  # closed even if np.load fails
            z = np.load(fh)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single array (.npy), not an .npz archive of named arrays")
            with z:
                for k in z.files:
                    try:
                        f[k] = z[k]
                    except Exception as e:  # noqa: BLE001 - e.g. an object array
                        raise ValueError(f"array `{k}` cannot be read: {e}") from None
    except Exception as e:  # noqa: BLE001 - a zero-length, truncated or foreign file
        raise ValueError(f"{path}: not a readable .npz file ({e})") from None
    for k in ("controls", "z", "valid", "dt"):
        if k not in f:
            raise ValueError(f"{path}: missing array `{k}`")

    def floats(k):
        a = f[k]
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{path}: `{k}` must be numbers, got dtype {a.dtype}")
        return np.asarray(a, dtype=float)

    controls, z, dt = floats("controls"), floats("z"), floats("dt")
    valid = f["valid"]
    if controls.ndim != 3 or controls.shape[2] != 2:
        raise ValueError(f"{path}: `controls` must be (K, S, 2), got {controls.shape}")
    K, S = controls.shape[:2]
    if z.ndim != 3 or z.shape[2] != 2 or z.shape[0] != K:
        raise ValueError(f"{path}: `z` must be (K={K}, M, 2), got {z.shape}")
    if valid.shape != z.shape[:2]:
        raise ValueError(f"{path}: `valid` must be {z.shape[:2]}, got {valid.shape}")
    if valid.dtype != np.bool_ and not (
        np.issubdtype(valid.dtype, np.integer) and np.isin(valid, (0, 1)).all()
    ):
        raise ValueError(f"{path}: `valid` must be boolean (or 0/1), got dtype {valid.dtype}")
    if dt.shape != (K, S):
        raise ValueError(f"{path}: `dt` must be ({K}, {S}) (step lengths), got {dt.shape}")
    ids = f["ids"] if "ids" in f else np.full(z.shape[:2], -1)
    if ids.shape != z.shape[:2] or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(
            f"{path}: `ids` must be integers of shape {z.shape[:2]}, got {ids.dtype} {ids.shape}"
        )
    if ids.size and (ids.min() < -1 or ids.max() > INT_ID_MAX):
        k = int(np.argmax(((ids < -1) | (ids > INT_ID_MAX)).any(axis=-1)))
        raise ValueError(
            f"{path}: `ids` at epoch {k}: an id must be -1 (unknown) or in [0, {INT_ID_MAX}]"
        )
    heading = floats("heading") if "heading" in f else np.zeros(K)
    if heading.shape != (K,):
        raise ValueError(f"{path}: `heading` must be ({K},), got {heading.shape}")
    for k, shape in (("start_pose", (3,)), ("t", (K,))):
        if k in f and (floats(k).shape != shape or not np.isfinite(floats(k)).all()):
            raise ValueError(f"{path}: `{k}` must be {shape} finite numbers, got {f[k].shape}")
    valid = valid.astype(bool)
    bad = [
        ("controls", ~np.isfinite(controls).all(axis=(1, 2)), "NaN/inf"),
        ("dt", ~np.isfinite(dt).all(axis=-1), "NaN/inf"),
        ("dt", (dt < 0).any(axis=-1), "a negative step length"),
        ("z", (valid & ~np.isfinite(z).all(axis=-1)).any(axis=-1), "NaN/inf"),
        ("z", (valid & (z[..., 0] < 0)).any(axis=-1), "a negative range"),
        ("heading", ~np.isfinite(heading), "NaN/inf"),
    ]
    for name, rows, what in bad:
        if rows.any():
            k = int(np.argmax(rows))
            raise ValueError(f"{path}: `{name}` has {what} at epoch {k}")
    meas = Measurements(
        jnp.asarray(controls),
        jnp.asarray(dt),
        jnp.asarray(z),
        jnp.asarray(valid),
        jnp.asarray(ids.astype(np.int32)),
        jnp.asarray(heading),
    )
    return meas, f
