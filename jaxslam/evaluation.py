"""Evaluation of a filter's estimates against ground truth, with the field's definitions.

One module for `jaxslam replay`, `jaxslam evaluate`, `jaxslam montecarlo` and library use.
Every number it reports carries its definition: the alignment, the pairs used and the gate.

- **Estimates at full rate** (`Estimates`): the filter's pose and pose covariance at the
  start, after every control step and after every scan's update. At a ground-truth time between
  two of them the estimate is the filter's own at that time: the last estimate propagated with
  the control held since (`Estimates.at`), never an interpolation across a gap. Fixes outside the
  replayed span are excluded and counted.
- **Alignment** (`align`): the estimate's frame onto the ground truth's. ``"se2"``: the
  least-squares rotation and translation (Umeyama 1991 without scale, as ``evo_ape --align``);
  ``"first"``: the first estimated pose onto the first fix (rotation only where the ground
  truth has a heading); ``"none"``: the identity.
- **ATE** (`ate`): the position error ``|q_i - A(p_i)|`` at every fix, after the alignment ``A``
  (evo's APE of the translation part; Sturm et al. 2012's ATE is its RMSE).
- **RPE** (`rpe`): over consecutive pairs ``(i, j)`` of fixes chosen along the ground truth,
  ``j`` the first fix whose path length (``unit="m"``) or time (``unit="s"``) from ``i`` is at
  least ``delta`` (evo's consecutive pairs, ``evo_rpe --delta D --delta_unit m
  --pairs_from_reference``): with a ground-truth heading the translation part
  ``|t((Q_i^-1 Q_j)^-1 (P_i^-1 P_j))|`` and the rotation angle of that error (degrees); without
  one the point distance ``| |q_j - q_i| - |p_j - p_i| |`` (evo's ``point_distance``).
- **Map error** (`map_error`): estimated landmarks in the ground-truth frame, matched one to one
  with the true ones: by id where both carry ids, else by an optimal assignment within a gate
  (the largest number of pairs closer than the gate, and among those the least total
  distance; `scipy.optimize.linear_sum_assignment`). The RMSE over matched landmarks, and the
  counts matched, missed (true, unmatched) and spurious (estimated, unmatched).
- **Consistency** (`nees`): the NEES of the aligned estimate against each fix, 3 dof with a
  ground-truth heading, else position only (2 dof), with the two-sided 95 % chi-square band of a
  single fix and the fraction of fixes inside it.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from ._io import atomic_path, jsonable, write_json, write_npz

ALIGNMENTS = ("se2", "first", "none")


# -- TUM trajectories -----------------------------------------------------------------------------


def write_tum(path: str | os.PathLike, t: np.ndarray, pose: np.ndarray) -> None:
    """Write a planar trajectory in the TUM format (``t x y z qx qy qz qw`` per line, as the
    evo tool reads it; z = 0, the heading as a rotation about z), atomically. Times and
    positions with 9 decimals, the quaternion with 12."""
    t, pose = np.asarray(t, float), np.asarray(pose, float)
    if pose.ndim != 2 or pose.shape[1] != 3 or t.shape != pose.shape[:1]:
        raise ValueError(f"write_tum: want t (N,) and pose (N, 3), got {t.shape}, {pose.shape}")
    half = pose[:, 2] / 2
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            for ti, (x, y, _), qz, qw in zip(t, pose, np.sin(half), np.cos(half)):
                fh.write(f"{ti:.9f} {x:.9f} {y:.9f} 0 0 0 {qz:.12f} {qw:.12f}\n")


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a planar TUM trajectory: ``(t (N,), pose (N, 3))``, the heading from the rotation
    about z. Lines starting with ``#`` are comments. A malformed line, a pose that is not
    planar, or times that do not increase raise `ValueError` naming the file and line."""
    path = os.fspath(path)
    rows, lines = [], []
    with open(path, encoding="utf-8") as fh:
        for n, text in enumerate(fh, 1):
            text = text.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise ValueError(f"{path}:{n}: not a number in {text!r}") from None
            if len(vals) != 8 or not all(map(math.isfinite, vals)):
                raise ValueError(f"{path}:{n}: want 8 finite numbers (t x y z qx qy qz qw)")
            rows.append(vals)
            lines.append(n)
    if not rows:
        raise ValueError(f"{path}: no trajectory rows")
    a = np.asarray(rows)
    q = a[:, 4:8]
    norm = np.linalg.norm(q, axis=1)
    tilted = (np.abs(q[:, 0]) > 1e-6 * norm) | (np.abs(q[:, 1]) > 1e-6 * norm) | (norm == 0)
    if np.any(tilted):
        i = int(np.argmax(tilted))
        raise ValueError(f"{path}:{lines[i]}: not a planar pose (rotation about z only)")
    bad = np.diff(a[:, 0]) <= 0
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        raise ValueError(f"{path}:{lines[i]}: times must be strictly increasing")
    heading = 2 * np.arctan2(q[:, 2], q[:, 3])
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    return a[:, 0], np.stack([a[:, 1], a[:, 2], heading], axis=1)


# -- estimates at full rate -----------------------------------------------------------------------

START, PREDICTION, UPDATE = 0, 1, 2
"""`Estimates.kind`: the initial pose, after a control step, after a scan's update."""


@dataclasses.dataclass(frozen=True)
class Estimates:
    """A filter's pose estimates at full rate (numpy arrays).

    Rows (``T``, strictly increasing times): `t`, `pose` ``(T, 3)``, `pose_cov` ``(T, 3, 3)``;
    `kind` (`START`, `PREDICTION` or `UPDATE`: the estimate after a scan's update, also of a
    scan without detections); `detections` (valid observations of that scan, else 0);
    `next_start` and `next_control` ``(T, c)``: the start time and control of the step after the
    row (NaN after the last), with which `at` propagates the row to a later time.

    Per epoch (``K`` epochs of ``M`` observation slots): `epoch_t`, `is_scan`, `nis`, `assoc`
    (`jaxslam.filters.NEW`, ...), `valid`.
    """

    t: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    kind: np.ndarray
    detections: np.ndarray
    next_start: np.ndarray
    next_control: np.ndarray
    epoch_t: np.ndarray
    is_scan: np.ndarray
    nis: np.ndarray
    assoc: np.ndarray
    valid: np.ndarray

    @classmethod
    def from_run(
        cls,
        epochs,
        trace,
        step_pose: np.ndarray,
        step_cov: np.ndarray,
        init_pose: np.ndarray,
        init_cov: np.ndarray,
    ) -> Estimates:
        """Assemble the rows of a replayed log.

        **Arguments:**

        - `epochs`: the `jaxslam.data.LogEpochs` the filter ran on.
        - `trace`: its `jaxslam.Trace` (pose after each epoch, info).
        - `step_pose`, `step_cov`: `jaxslam.filters.step_estimates` of the run.
        - `init_pose`, `init_cov`: the estimate before the first epoch.
        """
        meas = epochs.measurements
        valid = np.asarray(meas.valid)
        end = np.asarray(epochs.step_end, float)
        real = np.isfinite(end)
        n_det = valid.sum(axis=1)
        K = len(epochs.t)
        times = np.concatenate([[epochs.t0], end[real], epochs.t])
        poses = np.concatenate(
            [np.asarray(init_pose)[None], np.asarray(step_pose)[real], np.asarray(trace.pose)]
        )
        covs = np.concatenate(
            [np.asarray(init_cov)[None], np.asarray(step_cov)[real], np.asarray(trace.pose_cov)]
        )
        kind = np.concatenate(
            [
                [START],
                np.full(int(real.sum()), PREDICTION),
                np.where(epochs.is_scan, UPDATE, PREDICTION),
            ]
        )
        dets = np.concatenate(
            [[0], np.zeros(int(real.sum()), int), np.where(epochs.is_scan, n_det, 0)]
        )
        # one row per time: at a scan the update's estimate, at the start the initial one unless
        # an update happens then
        order = np.lexsort((kind, times))
        times, poses, covs, kind, dets = (a[order] for a in (times, poses, covs, kind, dets))
        last = np.append(times[1:] != times[:-1], True)
        times, poses, covs, kind, dets = (a[last] for a in (times, poses, covs, kind, dets))
        # a step that starts where no step ended (after a stretch without controls, where
        # the vehicle holds still) gets a row too: the estimate held since the row before
        starts = np.asarray(epochs.step_start, float)[real]
        extra = np.setdiff1d(starts, times)
        if len(extra):
            r = np.clip(np.searchsorted(times, extra, side="right") - 1, 0, len(times) - 1)
            times = np.concatenate([times, extra])
            poses, covs = np.concatenate([poses, poses[r]]), np.concatenate([covs, covs[r]])
            kind = np.concatenate([kind, np.full(len(extra), PREDICTION)])
            dets = np.concatenate([dets, np.zeros(len(extra), dets.dtype)])
            o = np.argsort(times, kind="stable")
            times, poses, covs, kind, dets = (a[o] for a in (times, poses, covs, kind, dets))
        # the step that follows each row
        controls = np.asarray(meas.controls, float)[real]
        srt = np.argsort(starts, kind="stable")
        starts, controls = starts[srt], controls[srt]
        j = np.searchsorted(starts, times, side="left")
        has = j < len(starts)
        jj = np.minimum(j, max(len(starts) - 1, 0))
        next_start = np.where(has, starts[jj] if len(starts) else np.nan, np.nan)
        next_control = np.where(has[:, None], controls[jj] if len(starts) else np.nan, np.nan)
        return cls(
            t=times,
            pose=poses,
            pose_cov=covs,
            kind=kind.astype(np.int8),
            detections=dets.astype(np.int32),
            next_start=next_start,
            next_control=next_control,
            epoch_t=np.asarray(epochs.t, float),
            is_scan=np.asarray(epochs.is_scan, bool),
            nis=np.asarray(trace.info.nis, float).reshape(K, -1),
            assoc=np.asarray(trace.info.assoc).reshape(K, -1),
            valid=valid,
        )

    def save(self, path: str | os.PathLike, **extra) -> None:
        """Write as ``.npz`` (atomically), with `extra` arrays beside the fields."""
        write_npz(
            path, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, **extra
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> Estimates:
        """Read what `save` wrote, checking that every field is there with consistent shapes."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: no such file (`jaxslam replay` writes it)")
        try:
            with open(path, "rb") as fh, np.load(fh) as z:
                d = {f.name: z[f.name] for f in dataclasses.fields(cls) if f.name in z}
        except Exception as e:  # noqa: BLE001 - a zero-length, truncated or foreign file
            raise ValueError(f"{path}: not a readable .npz ({e})") from None
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in d]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (written by `jaxslam replay`?)")
        T = d["t"].shape[0]
        for name, shape in (("pose", (T, 3)), ("pose_cov", (T, 3, 3)), ("kind", (T,))):
            if d[name].shape != shape:
                raise ValueError(f"{path}: `{name}` must have shape {shape}, got {d[name].shape}")
        if not np.all(np.diff(d["t"]) > 0):
            raise ValueError(f"{path}: `t` must be strictly increasing")
        return cls(**d)

    def at(self, times: np.ndarray, motion, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The filter's estimate at `times`: the row at that time, or the last row before it
        propagated over the control step that follows it (`jaxslam.filters.propagate_pose`
        with the filter's `motion` model and noise `params`).

        **Returns:** ``(pose (G, 3), cov (G, 3, 3), inside (G,))``; `inside` is False (and the
        estimate NaN) for times before the first row or after the last.
        """
        from .filters import propagate_poses

        times = np.asarray(times, float)
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        r = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        exact = self.t[r] == times
        start = np.where(np.isfinite(self.next_start[r]), self.next_start[r], np.inf)
        # over the step after row r, from its start on (before it the vehicle holds still)
        h = np.where(inside & ~exact, np.maximum(times - start, 0.0), 0.0)
        u = np.where((h > 0)[:, None], np.nan_to_num(self.next_control[r]), 0.0)
        pose, cov = propagate_poses(motion, params, self.pose[r], self.pose_cov[r], u, h)
        pose, cov = np.array(pose), np.array(cov)
        pose[~inside] = np.nan
        cov[~inside] = np.nan
        return pose, cov, inside


# -- alignment ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Alignment:
    """A rigid motion of the plane ``x -> R(theta) x + t`` taking estimates into the ground
    truth's frame, and how it was found (`method`, `pairs`)."""

    theta: float
    t: tuple[float, float]
    method: str = "none"
    pairs: int = 0

    @property
    def R(self) -> np.ndarray:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s], [s, c]])

    def apply_xy(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, float) @ self.R.T + np.asarray(self.t)

    def apply_pose(self, pose: np.ndarray) -> np.ndarray:
        pose = np.asarray(pose, float)
        h = _wrap(pose[..., 2] + self.theta)
        return np.concatenate([self.apply_xy(pose[..., :2]), h[..., None]], axis=-1)

    def apply_cov(self, cov: np.ndarray) -> np.ndarray:
        """Pose covariances ``(..., 3, 3)`` or position ones ``(..., 2, 2)`` in the new frame."""
        cov = np.asarray(cov, float)
        A = np.eye(cov.shape[-1])
        A[:2, :2] = self.R
        return A @ cov @ A.T

    def to_dict(self) -> dict[str, Any]:
        desc = {
            "se2": "least-squares rotation and translation of the estimated positions onto the "
            "ground truth (Umeyama 1991, no scale; evo --align)",
            "first": "the first estimated pose onto the first ground-truth fix",
            "none": "identity: the estimate taken in the ground truth's frame",
            "map": "least-squares rotation and translation of the matched landmarks",
        }
        return {
            "method": self.method,
            "definition": desc.get(self.method, self.method),
            "theta": self.theta,
            "tx": self.t[0],
            "ty": self.t[1],
            "pairs": self.pairs,
        }


def umeyama(ref_xy: np.ndarray, est_xy: np.ndarray) -> tuple[float, np.ndarray]:
    """The rotation angle and translation ``(theta, t)`` minimising
    ``sum_i |ref_i - (R(theta) est_i + t)|^2`` (Umeyama 1991 without scale: the SVD of the
    cross-covariance, a reflection excluded)."""
    ref, est = np.asarray(ref_xy, float), np.asarray(est_xy, float)
    if ref.shape != est.shape or ref.ndim != 2 or ref.shape[1] != 2:
        raise ValueError(f"umeyama: want two (N, 2) arrays, got {ref.shape} and {est.shape}")
    if len(ref) < 2:
        raise ValueError(f"umeyama: need at least 2 point pairs, got {len(ref)}")
    mr, me = ref.mean(axis=0), est.mean(axis=0)
    C = (ref - mr).T @ (est - me) / len(ref)
    U, _, Vt = np.linalg.svd(C)
    S = np.diag([1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    theta = math.atan2(R[1, 0], R[0, 0])
    return theta, mr - R @ me


def align(ref: np.ndarray, est: np.ndarray, method: str = "se2") -> Alignment:
    """The `Alignment` of estimated poses or positions `est` ``(N, 3|2)`` onto the ground truth
    `ref` ``(N, 3|2)`` (same rows): ``"se2"`` (Umeyama on the positions), ``"first"`` (the
    first pose onto the first fix; the rotation from the headings, so `ref` needs one) or
    ``"none"``."""
    ref, est = np.asarray(ref, float), np.asarray(est, float)
    if method not in ALIGNMENTS:
        raise ValueError(f"align: method must be one of {ALIGNMENTS}, got {method!r}")
    n = len(ref)
    if method == "none":
        return Alignment(0.0, (0.0, 0.0), "none", n)
    if method == "first":
        if ref.shape[1] < 3 or est.shape[1] < 3:
            raise ValueError("align: 'first' needs a ground-truth heading; use 'se2' or 'none'")
        theta = float(_wrap(ref[0, 2] - est[0, 2]))
        R = Alignment(theta, (0.0, 0.0)).R
        t = ref[0, :2] - R @ est[0, :2]
        return Alignment(theta, (float(t[0]), float(t[1])), "first", n)
    theta, t = umeyama(ref[:, :2], est[:, :2])
    return Alignment(float(theta), (float(t[0]), float(t[1])), "se2", n)


# -- metrics --------------------------------------------------------------------------------------


def error_stats(err: np.ndarray) -> dict[str, Any]:
    """The statistics evo reports for an error series: ``rmse``, ``mean``, ``median``,
    ``std`` (population), ``min``, ``max``, ``sse`` and the number of values ``pairs``."""
    e = np.asarray(err, float).ravel()
    if e.size == 0:
        return {"pairs": 0, **dict.fromkeys(("rmse", "mean", "median", "std", "min", "max", "sse"))}
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
        "sse": float(np.sum(e**2)),
        "pairs": int(e.size),
    }


def ate(ref: np.ndarray, est: np.ndarray, alignment: Alignment | str = "se2") -> dict[str, Any]:
    """Absolute trajectory error: `error_stats` of ``|ref_i - A(est_i)|`` over the rows of
    `ref` ``(N, 2|3)`` and `est` ``(N, 2|3)`` (reference first, as evo), after the alignment
    ``A`` (an `Alignment`, or a method for `align`). Also returns ``errors`` ``(N,)`` (not
    JSON: pop it) and the ``alignment``."""
    ref, est = _check_pair(ref, est, "ate")
    A = alignment if isinstance(alignment, Alignment) else align(ref, est, alignment)
    e = np.linalg.norm(ref[:, :2] - A.apply_xy(est[:, :2]), axis=1)
    return {**error_stats(e), "alignment": A.to_dict(), "errors": e}


def rpe_pairs(
    ref: np.ndarray, delta: float, unit: str = "m", t: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive pairs ``(i, j)`` along the reference (evo's `filter_pairs_by_path`, by time
    for ``unit="s"``): from ``i = 0``, ``j`` is the first row whose path length (``m``: summed
    distances between consecutive positions) or time (``s``) since ``i`` reaches `delta`, then
    ``i = j`` (times within a relative 1e-9 of `delta` count as reaching it: sampled times
    carry round-off)."""
    if not delta > 0:
        raise ValueError(f"rpe: delta must be > 0, got {delta!r}")
    if unit == "m":
        steps = np.linalg.norm(np.diff(np.asarray(ref, float)[:, :2], axis=0), axis=1)
    elif unit == "s":
        if t is None:
            raise ValueError("rpe: unit 's' needs the times `t`")
        steps = np.diff(np.asarray(t, float))
    else:
        raise ValueError(f"rpe: unit must be 'm' or 's', got {unit!r}")
    reach = delta if unit == "m" else delta * (1 - 1e-9)  # times: no miss by round-off
    ids = [0]
    acc = 0.0
    for k, s in enumerate(steps.tolist(), start=1):
        acc += s
        if acc >= reach:
            ids.append(k)
            acc = 0.0
    ids = np.asarray(ids)
    return ids[:-1], ids[1:]


def rpe(
    ref: np.ndarray,
    est: np.ndarray,
    *,
    delta: float,
    unit: str = "m",
    t: np.ndarray | None = None,
) -> dict[str, Any]:
    """Relative pose error over the consecutive pairs of `rpe_pairs` (reference first).

    With a heading in `ref` ``(N, 3)``: ``translation`` is `error_stats` of the translation
    part of ``E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` (metres) and ``rotation_deg`` of its
    rotation angle (degrees), as evo's ``translation_part`` and ``rotation_angle_deg``. With
    positions only, ``(N, 2)``: ``translation`` is the point distance ``| |q_j - q_i| -
    |p_j - p_i| |`` (evo's ``point_distance``), and no rotation part. Both are invariant to a
    rigid motion of either trajectory, so no alignment enters. ``span`` gives the smallest and
    largest actual path length or time of the pairs, ``pairs_over_twice_delta`` how many span
    more than ``2 delta`` (sparse ground truth, or a gap in it)."""
    ref, est = _check_pair(ref, est, "rpe")
    i, j = rpe_pairs(ref, delta, unit, t)
    out: dict[str, Any] = {"delta": float(delta), "unit": unit, "pairs": int(len(i))}
    if len(i):
        if unit == "m":
            cum = np.concatenate(
                [[0.0], np.cumsum(np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1))]
            )
        else:
            cum = np.asarray(t, float)
        span = cum[j] - cum[i]
        out["span"] = [float(span.min()), float(span.max())]
        out["pairs_over_twice_delta"] = int(np.sum(span > 2 * delta))  # e.g. across a gap
    if ref.shape[1] >= 3:
        dq = _relative(ref[i], ref[j])
        dp = _relative(est[i], est[j])
        out["relation"] = "translation_part"
        out["translation"] = error_stats(np.linalg.norm(dp[:, :2] - dq[:, :2], axis=1))
        out["rotation_deg"] = error_stats(np.degrees(np.abs(_wrap(dp[:, 2] - dq[:, 2]))))
    else:
        d_ref = np.linalg.norm(ref[j, :2] - ref[i, :2], axis=1)
        d_est = np.linalg.norm(est[j, :2] - est[i, :2], axis=1)
        out["relation"] = "point_distance"
        out["translation"] = error_stats(np.abs(d_ref - d_est))
        out["rotation_deg"] = None
    return out


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` for SE(2) poses ``(N, 3)``."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    return np.stack(
        [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], _wrap(b[:, 2] - a[:, 2])], 1
    )


def map_error(
    true_xy: np.ndarray,
    est_xy: np.ndarray,
    *,
    alignment: Alignment,
    true_ids: np.ndarray | None = None,
    est_ids: np.ndarray | None = None,
    gate: float = 2.0,
    realign: bool = False,
    max_iterations: int = 20,
) -> dict[str, Any]:
    """Error of an estimated map `est_xy` ``(N, 2)`` against the true landmarks `true_xy`
    ``(L, 2)``, the estimate taken into the truth's frame by `alignment`.

    Matching, one to one: where `est_ids` has ids (``>= 0``) and `true_ids` is given, an
    estimated landmark is matched to the true one of its id (of several with the same id, the
    nearest; those without an id or with an unknown one are spurious); else by an optimal
    assignment within `gate` metres (the most pairs closer than the gate, of least total
    distance). `realign`: align the map by itself instead, the least-squares rotation and
    translation of the matched pairs, re-matching until the matches no longer change (at most
    `max_iterations` times), starting from `alignment`.

    **Returns:** ``rmse``, ``mean``, ``max`` (over matched landmarks, metres), ``matched``,
    ``missed``, ``spurious``, ``method`` (``"ids"`` or ``"assignment"``), ``gate`` and the
    ``alignment`` used.
    """
    if not (isinstance(gate, int | float) and math.isfinite(gate) and gate > 0):
        raise ValueError(f"map_error: gate must be a finite number > 0 (metres), got {gate!r}")
    true_xy = np.asarray(true_xy, float).reshape(-1, 2)
    est_xy = np.asarray(est_xy, float).reshape(-1, 2)
    by_id = (
        true_ids is not None
        and est_ids is not None
        and len(est_ids)
        and bool(np.any(np.asarray(est_ids) >= 0))
    )
    A = alignment
    pairs = _match(true_xy, A.apply_xy(est_xy), true_ids, est_ids, gate, by_id)
    if realign:
        for _ in range(max_iterations):
            if len(pairs[0]) < 2:
                break
            theta, t = umeyama(true_xy[pairs[0]], est_xy[pairs[1]])
            A = Alignment(float(theta), (float(t[0]), float(t[1])), "map", len(pairs[0]))
            new = _match(true_xy, A.apply_xy(est_xy), true_ids, est_ids, gate, by_id)
            same = np.array_equal(new[0], pairs[0]) and np.array_equal(new[1], pairs[1])
            pairs = new
            if same:
                break
    ti, ei = pairs
    err = np.linalg.norm(true_xy[ti] - A.apply_xy(est_xy[ei]), axis=1) if len(ti) else np.zeros(0)
    st = error_stats(err)
    return {
        "rmse": st["rmse"],
        "mean": st["mean"],
        "max": st["max"],
        "matched": int(len(ti)),
        "missed": int(len(true_xy) - len(ti)),
        "spurious": int(len(est_xy) - len(ei)),
        "true_landmarks": int(len(true_xy)),
        "estimated_landmarks": int(len(est_xy)),
        "method": "ids" if by_id else "assignment",
        "gate": None if by_id else float(gate),
        "alignment": A.to_dict(),
    }


def _match(true_xy, est_w, true_ids, est_ids, gate, by_id):
    """Index arrays ``(true, est)`` of the matched pairs (see `map_error`), sorted by `true`."""
    if len(true_xy) == 0 or len(est_w) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.linalg.norm(true_xy[:, None, :] - est_w[None, :, :], axis=-1)
    if by_id:
        pos = {int(v): k for k, v in enumerate(np.asarray(true_ids))}
        best: dict[int, int] = {}
        for e, i in enumerate(np.asarray(est_ids).tolist()):
            k = pos.get(int(i))
            if k is not None and (k not in best or d[k, e] < d[k, best[k]]):
                best[k] = e
        ti = np.array(sorted(best), dtype=int)
        return ti, np.array([best[k] for k in ti], dtype=int)
    from scipy.optimize import linear_sum_assignment

    big = gate * (1 + min(d.shape))  # any pair beyond the gate costs more than all within it
    ti, ei = linear_sum_assignment(np.where(d <= gate, d, big))
    keep = d[ti, ei] <= gate
    return ti[keep], ei[keep]


def nees(
    ref: np.ndarray, est: np.ndarray, cov: np.ndarray, confidence: float = 0.95
) -> dict[str, Any]:
    """NEES of estimates `est` ``(N, 3)`` with covariances `cov` ``(N, 3, 3)`` (already in the
    ground truth's frame) against `ref`: ``e^T P^-1 e`` with ``e = ref - est`` (heading wrapped),
    3 dof where `ref` has a heading, else the position block (2 dof). Reports its ``mean``,
    ``median``, the two-sided `confidence` chi-square ``band`` of one fix, the
    ``fraction_inside`` it, and ``degenerate`` (fixes whose covariance is not positive definite:
    no NEES) next to ``pairs``. Also ``values`` ``(N,)`` (not JSON: pop it)."""
    from .metrics import chi2_ppf

    ref, est = _check_pair(ref, est, "nees")
    dof = 3 if ref.shape[1] >= 3 else 2
    e = ref[:, :dof] - est[:, :dof]
    if dof == 3:
        e[:, 2] = _wrap(e[:, 2])
    P = np.asarray(cov, float)[:, :dof, :dof]
    values = np.full(len(e), np.nan)
    ok = np.zeros(len(e), bool)
    try:  # all positive definite: one batched factorisation
        L = np.linalg.cholesky(P)
        w = np.linalg.solve(L, e[..., None])[..., 0]
        values, ok = np.sum(w * w, axis=-1), np.ones(len(e), bool)
    except np.linalg.LinAlgError:  # some are not: one at a time
        for k in range(len(e)):
            try:
                Lk = np.linalg.cholesky(P[k])
            except np.linalg.LinAlgError:
                continue
            wk = np.linalg.solve(Lk, e[k])
            values[k] = float(wk @ wk)
            ok[k] = True
    ok &= np.isfinite(values)
    a = (1 - confidence) / 2
    band = (chi2_ppf(a, dof), chi2_ppf(1 - a, dof))
    v = values[ok]
    return {
        "dof": dof,
        "mean": float(v.mean()) if v.size else None,
        "median": float(np.median(v)) if v.size else None,
        "band": [band[0], band[1]],
        "confidence": confidence,
        "fraction_inside": float(np.mean((v >= band[0]) & (v <= band[1]))) if v.size else None,
        "pairs": int(v.size),
        "degenerate": int((~ok).sum()),
        "values": values,
    }


def blind_stretches(est: Estimates, factor: float = 2.0) -> np.ndarray:
    """The stretches ``(B, 2)`` (start, end times) between consecutive scans with at least one
    detection that are longer than `factor` times the median interval between scans (the scans
    between them, if any, detected nothing)."""
    scans = est.epoch_t[est.is_scan]
    seen = est.epoch_t[est.is_scan & est.valid.any(axis=1)]
    if len(scans) < 2 or len(seen) < 2:
        return np.zeros((0, 2))
    period = float(np.median(np.diff(scans)))
    gap = np.diff(seen)
    long = gap > factor * period
    return np.stack([seen[:-1][long], seen[1:][long]], axis=1)


def _check_pair(ref, est, who):
    ref, est = np.asarray(ref, float), np.asarray(est, float)
    if ref.ndim != 2 or est.ndim != 2 or ref.shape[1] not in (2, 3) or est.shape[1] not in (2, 3):
        raise ValueError(f"{who}: want (N, 2) or (N, 3) arrays, got {ref.shape} and {est.shape}")
    if len(ref) != len(est):
        raise ValueError(f"{who}: ref has {len(ref)} rows but est {len(est)}")
    return ref, est


def _wrap(a):
    return (np.asarray(a, float) + np.pi) % (2 * np.pi) - np.pi


# -- the evaluation of a run ----------------------------------------------------------------------

RPE_DISTANCES = (1.0, 5.0, 10.0)
RPE_SECONDS = (1.0, 10.0)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """The outcome of `evaluate`: `report` (JSON-ready, every number with its definition)
    and the arrays behind it for plots: at each ground-truth fix used, its time `t`, the fix
    `groundtruth` ``(G, 2|3)``, the estimate `pose` ``(G, 3)`` and `pose_cov` ``(G, 3, 3)`` in
    the ground truth's frame through the NEES's alignment, and the `blind` stretches
    ``(B, 2)``."""

    report: dict[str, Any]
    t: np.ndarray
    groundtruth: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    blind: np.ndarray


def evaluate(
    est: Estimates,
    *,
    motion,
    params,
    groundtruth_t: np.ndarray | None = None,
    groundtruth: np.ndarray | None = None,
    landmarks: np.ndarray | None = None,
    landmark_ids: np.ndarray | None = None,
    map_xy: np.ndarray | None = None,
    map_ids: np.ndarray | None = None,
    alignment: str = "se2",
    nees_alignment: str = "none",
    gate: float = 2.0,
    rpe_distances: Sequence[float] = RPE_DISTANCES,
    rpe_seconds: Sequence[float] = RPE_SECONDS,
    source: str = "groundtruth",
) -> Evaluation:
    """Evaluate a run's full-rate estimates against ground truth and a true map.

    **Arguments:**

    - `est`: the run's `Estimates`.
    - `motion`, `params`: the filter's motion model and noise (to propagate the estimate to
      fixes between its rows, `Estimates.at`).
    - `groundtruth_t` ``(G,)``, `groundtruth` ``(G, 2|3)``: fixes ``x, y[, heading]``.
    - `landmarks` ``(L, 2)``, `landmark_ids` ``(L,)``: the true map; `map_xy` ``(N, 2)``,
      `map_ids` ``(N,)`` the estimated one (``-1``: no id).
    - `alignment`: ``"se2"``, ``"first"`` or ``"none"`` (`align`), used for the ATE and the
      map's first score.
    - `nees_alignment`: the same for the NEES and the errors against time. A consistency
      check needs the estimate in the ground truth's own frame, not fitted onto it: the
      default ``"none"`` takes the log's frame to be the ground truth's (a log gives its
      initial pose in it: the simulator's logs and the Victoria Park converter do).
    - `gate`: the map assignment's gate (metres).
    - `rpe_distances`, `rpe_seconds`: the RPE's deltas.
    - `source`: the ground truth's name in messages (e.g. its file).

    **Returns:** an `Evaluation`.
    """
    report: dict[str, Any] = {
        "estimates": {
            "rows": int(len(est.t)),
            "span": [float(est.t[0]), float(est.t[-1])],
            "definition": "the filter's pose after the start, every control step and every "
            "scan's update; at a fix between rows the last row propagated with the control "
            "held since (never interpolated)",
        }
    }
    blind = blind_stretches(est)
    report["blind_stretches"] = {
        "count": int(len(blind)),
        "seconds": float(np.sum(blind[:, 1] - blind[:, 0])) if len(blind) else 0.0,
        "definition": "intervals between consecutive scans with detections longer than twice "
        "the median scan interval",
    }
    G = np.zeros((0, 3))
    gt_t = np.zeros(0)
    pose = np.zeros((0, 3))
    cov = np.zeros((0, 3, 3))
    A = Alignment(0.0, (0.0, 0.0), "none", 0)
    if groundtruth is not None:
        gt_t_all = np.asarray(groundtruth_t, float)
        G_all = np.asarray(groundtruth, float)
        if G_all.ndim != 2 or G_all.shape[1] not in (2, 3) or len(G_all) != len(gt_t_all):
            raise ValueError(f"{source}: ground truth must be (G, 2) or (G, 3), got {G_all.shape}")
        if not (np.all(np.isfinite(G_all)) and np.all(np.isfinite(gt_t_all))):
            raise ValueError(f"{source}: ground truth contains NaN/inf")
        if np.any(np.diff(gt_t_all) <= 0):
            raise ValueError(f"{source}: ground-truth times must be strictly increasing")
        p_all, c_all, inside = est.at(gt_t_all, motion, params)
        before = int(np.sum(gt_t_all < est.t[0]))
        after = int(np.sum(gt_t_all > est.t[-1]))
        if inside.sum() < 2:
            raise ValueError(
                f"{source}: {int(inside.sum())} ground-truth fixes inside the estimated span "
                f"[{est.t[0]:.3f}, {est.t[-1]:.3f}] s (the fixes span "
                f"[{gt_t_all[0]:.3f}, {gt_t_all[-1]:.3f}] s): ground truth and log do not overlap"
            )
        gt_t, G, pose, cov = gt_t_all[inside], G_all[inside], p_all[inside], c_all[inside]
        report["groundtruth"] = {
            "rows": int(len(gt_t_all)),
            "used": int(len(gt_t)),
            "excluded": {"before_start": before, "after_end": after},
            "heading": bool(G.shape[1] == 3),
        }
        A = align(G, pose, alignment)
        report["alignment"] = A.to_dict()
        a = ate(G, pose, A)
        errors = a.pop("errors")
        a["definition"] = (
            "position error |q_i - A(p_i)| at every ground-truth fix inside the estimated "
            "span, after the alignment A (evo_ape, translation part)"
        )
        in_blind = np.zeros(len(gt_t), bool)
        for b0, b1 in blind:
            in_blind |= (gt_t > b0) & (gt_t < b1)
        a["blind"] = error_stats(errors[in_blind])
        report["ate"] = a
        report["rpe"] = [rpe(G, pose, delta=d, unit="m", t=gt_t) for d in rpe_distances] + [
            rpe(G, pose, delta=d, unit="s", t=gt_t) for d in rpe_seconds
        ]
        An = A if nees_alignment == alignment else align(G, pose, nees_alignment)
        pose = An.apply_pose(pose)
        cov = An.apply_cov(cov)
        n = nees(G, pose, cov)
        n.pop("values")
        n["alignment"] = An.to_dict()
        n["definition"] = (
            f"e^T P^-1 e of the estimate at each fix, in the ground truth's frame through the "
            f"alignment ({n['dof']} dof"
            + ("" if n["dof"] == 3 else ", position only: the ground truth has no heading")
            + "); band: two-sided 95 % chi-square of one fix"
        )
        report["nees"] = n
    if landmarks is not None and map_xy is not None:  # without ground truth A is the identity
        m_traj = map_error(
            landmarks, map_xy, alignment=A, true_ids=landmark_ids, est_ids=map_ids, gate=gate
        )
        m_map = map_error(
            landmarks,
            map_xy,
            alignment=A,
            true_ids=landmark_ids,
            est_ids=map_ids,
            gate=gate,
            realign=True,
        )
        report["map"] = {
            "trajectory_alignment": m_traj,
            "map_alignment": m_map,
            "definition": "estimated landmarks matched one to one with the true ones (by id "
            "where both have ids, else an optimal assignment within the gate); RMSE over "
            "matched landmarks; missed: true landmarks unmatched; spurious: estimated "
            "landmarks unmatched. trajectory_alignment: in the frame of the trajectory's "
            "alignment; map_alignment: aligned by the matched landmarks themselves",
        }
    return Evaluation(
        report=jsonable(report), t=gt_t, groundtruth=G, pose=pose, pose_cov=cov, blind=blind
    )


def short_summary(report: dict[str, Any]) -> dict[str, Any]:
    """The few figures of an evaluation report that ``summary.json`` keeps."""
    out: dict[str, Any] = {}
    a = report.get("ate")
    out["ate_vs_groundtruth"] = a["rmse"] if a else None
    if a:
        out["ate_pairs"] = a["pairs"]
        out["ate_max"] = a["max"]
        out["ate_alignment"] = report["alignment"]["method"]
        out["groundtruth_excluded"] = report["groundtruth"]["excluded"]
        n = report["nees"]
        out["nees_vs_groundtruth_mean"] = n["mean"]
        out["nees_vs_groundtruth_dof"] = n["dof"]
        out["nees_vs_groundtruth_fraction_inside"] = n["fraction_inside"]
    m = report.get("map")
    out["landmark_rmse"] = m["trajectory_alignment"]["rmse"] if m else None
    if m:
        mt = m["trajectory_alignment"]
        out["landmark_rmse_map_aligned"] = m["map_alignment"]["rmse"]
        out.update(
            landmarks_matched=mt["matched"],
            landmarks_missed=mt["missed"],
            landmarks_spurious=mt["spurious"],
            landmark_match=mt["method"],
        )
    return out


def evaluate_log(
    est: Estimates, log, *, map_xy=None, map_ids=None, config=None, **kwargs
) -> Evaluation:
    """`evaluate` against a `jaxslam.data.Log`'s ground truth and landmarks, with its motion
    model and control noise (`config`: a `LogConfig` to use instead, e.g. the one replayed)."""
    cfg = log.config if config is None else config
    folder = log.folder or "the log"
    return evaluate(
        est,
        motion=cfg.motion_model(),
        params=cfg.noise(),
        groundtruth_t=log.groundtruth_t,
        groundtruth=log.groundtruth,
        landmarks=log.landmarks,
        landmark_ids=log.landmark_ids,
        map_xy=map_xy,
        map_ids=map_ids,
        source=os.path.join(folder, "groundtruth.csv"),
        **kwargs,
    )


def write_evaluation(
    out_dir: str | os.PathLike, ev: Evaluation, *, plots: bool = True, title: str = ""
) -> None:
    """Write ``evaluation.json``, the fixes used and the estimate at them as TUM files
    (``groundtruth.tum``, ``trajectory_at_groundtruth.tum``: ``evo_ape tum groundtruth.tum
    trajectory_at_groundtruth.tum --align`` gives the ATE; the estimate in its own frame) and,
    with `plots`, ``errors.png``."""
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, "evaluation.json"), ev.report)
    if len(ev.t):
        G = ev.groundtruth
        gpose = G if G.shape[1] == 3 else np.concatenate([G, np.zeros((len(G), 1))], axis=1)
        write_tum(os.path.join(out_dir, "groundtruth.tum"), ev.t, gpose)
        a = ev.report["nees"]["alignment"]
        inv = _inverse(Alignment(a["theta"], (a["tx"], a["ty"])))
        write_tum(
            os.path.join(out_dir, "trajectory_at_groundtruth.tum"), ev.t, inv.apply_pose(ev.pose)
        )
        if plots:
            from . import plot

            plot.errors(os.path.join(out_dir, "errors.png"), ev, title=title)


def _inverse(A: Alignment) -> Alignment:
    R = A.R.T
    t = -R @ np.asarray(A.t)
    return Alignment(-A.theta, (float(t[0]), float(t[1])), A.method, A.pairs)


def read_map_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The estimated map of a run folder's ``map.csv``: ``(xy (N, 2), true_id (N,))``
    (``-1`` where the id is unknown)."""
    path = os.fspath(path)
    from ._text import read_text
    from .data._csv import _read_table

    rows = [ln for ln in read_text(path).splitlines() if ln.strip() and not ln.startswith("#")]
    if len(rows) <= 1:  # the header alone: a run that mapped no landmark
        return np.zeros((0, 2)), np.zeros(0, int)
    tab, _ = _read_table(
        path, ("id", "x", "y"), ("true_id", "var_x", "cov_xy", "var_y"), integer=("id", "true_id")
    )
    ids = tab.get("true_id")
    ids = np.full(len(tab["x"]), -1) if ids is None else np.where(ids >= 0, ids, -1)
    return np.stack([tab["x"], tab["y"]], axis=1), ids.astype(int)


def evaluate_run(
    run_dir: str | os.PathLike,
    log_dir: str | os.PathLike,
    *,
    out_dir: str | os.PathLike | None = None,
    config: str | os.PathLike | None = None,
    plots: bool = True,
    **kwargs,
) -> dict[str, Any]:
    """The ``jaxslam evaluate`` job: evaluate a replay's folder (``estimates.npz``,
    ``map.csv``) against a log folder's ground truth and landmarks, and write the results
    (`write_evaluation`) to `out_dir` (default `run_dir`). `config`: the ``log.json`` the
    replay used, if not the log's own (for the motion model and noise that propagate the
    estimate). Returns the report."""
    from .data import read_log, read_log_config

    run_dir = os.fspath(run_dir)
    est = Estimates.load(os.path.join(run_dir, "estimates.npz"))
    log = read_log(log_dir)
    if config is not None:
        log = dataclasses.replace(log, config=read_log_config(config))
    map_path = os.path.join(run_dir, "map.csv")
    map_xy = map_ids = None
    if os.path.exists(map_path):
        map_xy, map_ids = read_map_csv(map_path)
    if log.groundtruth is None and log.landmarks is None:
        raise ValueError(f"{log_dir}: the log has neither groundtruth.csv nor landmarks.csv")
    ev = evaluate_log(est, log, map_xy=map_xy, map_ids=map_ids, **kwargs)
    write_evaluation(
        out_dir or run_dir, ev, plots=plots, title=os.path.basename(os.path.abspath(run_dir))
    )
    return ev.report
