"""The generic log format: a folder of ``log.json`` plus CSV streams, and `Log`, a log in memory
(read, checked and written here; ``log.json`` is `LogConfig`, in ``_log_config.py``; the merge
of the streams into filter epochs is `log_epochs`, in ``_epochs.py``).

A log folder holds

- ``log.json``: the motion model and its parameters, the sensor, the noise sigmas, optionally
  the initial pose and recommended filter settings (see `LogConfig`);
- ``controls.csv``: ``t`` and the model's control columns (``v,steer`` for ``bicycle`` and
  ``acfr_ute``, ``v,omega`` for ``unicycle``). Each control holds from its time until the next
  control's (zero-order hold); times strictly increasing, irregular spacing allowed;
- ``observations.csv``: ``t,range,bearing`` and optionally ``id`` (known association, an integer
  ``>= 0``; empty or ``-1``: unknown). All rows with the same ``t`` form one scan; times
  non-decreasing. A row with empty ``range`` and ``bearing`` marks a scan without detections;
- optionally ``groundtruth.csv`` (``t,x,y[,heading]``, e.g. GPS fixes) and ``landmarks.csv``
  (``[id,]x,y``).

Units are SI and radians. Columns are found by header name; other columns are ignored (the
Victoria Park converter keeps the trunk ``diameter``). Lines starting with ``#`` and blank lines
are skipped. Every problem is reported with the file and the line.
"""

from __future__ import annotations

import dataclasses
import os
from typing import TYPE_CHECKING, Any

import numpy as np

from .._io import write_json
from ._csv import _read_table, _write_csv
from ._log_config import LogConfig, read_log_config

if TYPE_CHECKING:
    from ._epochs import LogEpochs


def _check_times(path: str, t: np.ndarray, lines: np.ndarray, strict: bool) -> None:
    """Refuse a time column that is not increasing (`strict`) or sorted, naming the two lines."""
    d = np.diff(t)
    bad = (d <= 0) if strict else (d < 0)
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        what = "strictly increasing" if strict else "non-decreasing (sorted)"
        raise ValueError(
            f"{path}:{lines[i]}: times must be {what}: t={float(t[i])!r} after "
            f"t={float(t[i - 1])!r} (line {lines[i - 1]})"
        )


@dataclasses.dataclass(frozen=True)
class Log:
    """A log in memory (numpy arrays, file conventions).

    - `control_t` ``(T,)``, `controls` ``(T, c)``: the control stream;
    - `obs_t` ``(R,)``, `obs` ``(R, 2)`` range and bearing (the file's convention: the
      bearing still includes `LogConfig.bearing_offset`), `obs_ids` ``(R,)`` (``-1``: unknown).
      A row with NaN range and bearing is a scan without detections;
    - `groundtruth_t` ``(G,)``, `groundtruth` ``(G, 2)`` or ``(G, 3)`` (x, y[, heading]);
    - `landmarks` ``(L, 2)`` with `landmark_ids` ``(L,)``;
    - `obs_extra`: further observation columns to write (e.g. ``diameter``), not used;
    - `folder`: where it was read from (for messages).
    """

    config: LogConfig
    control_t: np.ndarray
    controls: np.ndarray
    obs_t: np.ndarray
    obs: np.ndarray
    obs_ids: np.ndarray | None = None
    groundtruth_t: np.ndarray | None = None
    groundtruth: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    landmark_ids: np.ndarray | None = None
    obs_extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    folder: str | None = None

    @property
    def has_ids(self) -> bool:
        return self.obs_ids is not None and bool(np.any(self.obs_ids >= 0))

    @property
    def scan_times(self) -> np.ndarray:
        return np.unique(self.obs_t)

    @property
    def duration(self) -> float:
        """Seconds from the start (initial pose time, first control or first scan) to the last
        scan."""
        return float(self.scan_times[-1] - _start_time(self))

    def epochs(self, **kwargs) -> LogEpochs:
        """`log_epochs` of this log."""
        from ._epochs import log_epochs  # which imports this module

        return log_epochs(self, **kwargs)

    def head(self, seconds: float) -> Log:
        """The first `seconds` of the log (from its start, see `duration`): controls, scans
        and ground truth up to that time; the map (`landmarks`) is kept."""
        if not seconds > 0:
            raise ValueError(f"Log.head: seconds must be > 0, got {seconds}")
        end = _start_time(self) + float(seconds)
        if not np.any(self.obs_t <= end):
            raise ValueError(f"Log.head: no scan in the first {seconds} s of the log")
        c, o = self.control_t <= end, self.obs_t <= end
        g = None if self.groundtruth_t is None else self.groundtruth_t <= end
        return dataclasses.replace(
            self,
            control_t=self.control_t[c],
            controls=self.controls[c],
            obs_t=self.obs_t[o],
            obs=self.obs[o],
            obs_ids=None if self.obs_ids is None else self.obs_ids[o],
            groundtruth_t=None if g is None else self.groundtruth_t[g],
            groundtruth=None if g is None else self.groundtruth[g],
            obs_extra={k: np.asarray(v)[o] for k, v in self.obs_extra.items()},
        )


def _where(log: Log, name: str) -> str:
    """The path of the log's file `name`, for messages (just `name` for a log built in code)."""
    return os.path.join(log.folder, name) if log.folder else name


def validate_arrays(log: Log) -> None:
    """Check an in-memory `Log` (shapes, finiteness, time order) before writing or replaying."""
    c = len(log.config.control_columns)
    checks = [
        ("control_t", log.control_t, (None,)),
        ("controls", log.controls, (len(log.control_t), c)),
        ("obs_t", log.obs_t, (None,)),
        ("obs", log.obs, (len(log.obs_t), 2)),
    ]
    for name, a, shape in checks:
        a = np.asarray(a)
        if a.ndim != len(shape) or any(s is not None and s != g for s, g in zip(shape, a.shape)):
            raise ValueError(f"Log: `{name}` must have shape {shape}, got {a.shape}")
    if len(log.control_t) and not np.all(np.isfinite(log.control_t)):
        raise ValueError("Log: `control_t` contains NaN/inf")
    if not np.all(np.isfinite(log.controls)):
        raise ValueError("Log: `controls` contains NaN/inf")
    if not np.all(np.isfinite(log.obs_t)):
        raise ValueError("Log: `obs_t` contains NaN/inf")
    if len(log.obs_t) == 0:
        raise ValueError("Log: no observations (at least one scan is needed)")
    nan = np.isnan(log.obs)
    if np.any(nan[:, 0] != nan[:, 1]) or np.any(np.isinf(log.obs)):
        raise ValueError("Log: `obs` rows must be finite, or NaN in both columns (empty scan)")
    if np.any(log.obs[~nan[:, 0], 0] < 0):
        raise ValueError("Log: negative range in `obs`")
    if np.any(np.diff(log.control_t) <= 0):
        raise ValueError("Log: `control_t` must be strictly increasing")
    if np.any(np.diff(log.obs_t) < 0):
        raise ValueError("Log: `obs_t` must be sorted")
    if log.obs_ids is not None and (
        np.shape(log.obs_ids) != np.shape(log.obs_t) or np.any(np.asarray(log.obs_ids) < -1)
    ):
        raise ValueError("Log: `obs_ids` must be (R,) integers >= -1")
    if (log.groundtruth_t is None) != (log.groundtruth is None):
        raise ValueError("Log: `groundtruth_t` and `groundtruth` go together")
    if log.groundtruth is not None:
        g = np.asarray(log.groundtruth)
        if g.ndim != 2 or g.shape[0] != len(log.groundtruth_t) or g.shape[1] not in (2, 3):
            raise ValueError(f"Log: `groundtruth` must be (G, 2) or (G, 3), got {g.shape}")
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(log.groundtruth_t))):
            raise ValueError("Log: `groundtruth` contains NaN/inf")
        if np.any(np.diff(log.groundtruth_t) <= 0):
            raise ValueError("Log: `groundtruth_t` must be strictly increasing")
    if log.landmarks is not None:
        lm = np.asarray(log.landmarks)
        if lm.ndim != 2 or lm.shape[1] != 2 or not np.all(np.isfinite(lm)):
            raise ValueError(f"Log: `landmarks` must be finite (L, 2), got {lm.shape}")
        ids = log.landmark_ids
        if ids is not None and (
            np.shape(ids) != (lm.shape[0],)
            or np.any(np.asarray(ids) < 0)
            or len(np.unique(ids)) != len(ids)
        ):
            raise ValueError("Log: `landmark_ids` must be (L,) unique integers >= 0")
    for k, v in log.obs_extra.items():
        if np.shape(v) != np.shape(log.obs_t):
            raise ValueError(f"Log: obs_extra[{k!r}] must have shape {np.shape(log.obs_t)}")


def _start_time(log: Log) -> float:
    """The time of the initial pose: ``initial_pose.t``, else the first control or scan."""
    if log.config.initial_time is not None:
        return float(log.config.initial_time)
    first = float(log.obs_t[0])
    if len(log.control_t):
        first = min(first, float(log.control_t[0]))
    return first


def read_log(folder: str | os.PathLike) -> Log:
    """Read and validate a log folder (see the module docs for the format).

    Raises `FileNotFoundError` for a missing required file and `ValueError` naming the file and
    line of every malformed row, unsorted time, NaN, unknown model name or inconsistent setting.
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{folder}: no such log folder")
    cfg = read_log_config(os.path.join(folder, "log.json"))
    cols = cfg.control_columns
    p = os.path.join(folder, "controls.csv")
    tab, lines = _read_table(p, ("t",) + cols)
    _check_times(p, tab["t"], lines, strict=True)
    control_t, controls = tab["t"], np.stack([tab[c] for c in cols], axis=1)

    p = os.path.join(folder, "observations.csv")
    tab, lines = _read_table(
        p, ("t", "range", "bearing"), ("id",), integer=("id",), may_be_empty=("range", "bearing")
    )
    _check_times(p, tab["t"], lines, strict=False)
    r, b = tab["range"], tab["bearing"]
    half = np.isnan(r) != np.isnan(b)
    if np.any(half):
        i = int(np.argmax(half))
        raise ValueError(
            f"{p}:{lines[i]}: `range` and `bearing` must both be numbers, or both be empty "
            "(a scan without detections)"
        )
    if np.any(r < 0):
        i = int(np.argmax(r < 0))
        raise ValueError(f"{p}:{lines[i]}: negative range {r[i]!r}")
    ids = tab.get("id")
    if ids is not None:
        if np.any(ids < -1):
            i = int(np.argmax(ids < -1))
            raise ValueError(
                f"{p}:{lines[i]}: `id` must be >= 0 (or empty / -1: unknown), got {ids[i]}"
            )
        empty = np.isnan(r)
        if np.any(empty & (ids >= 0)):
            i = int(np.argmax(empty & (ids >= 0)))
            raise ValueError(f"{p}:{lines[i]}: an empty-scan row cannot carry an `id`")
    obs_t, obs = tab["t"], np.stack([r, b], axis=1)

    gt_t = gt = None
    p = os.path.join(folder, "groundtruth.csv")
    if os.path.lexists(p):  # a broken link or a loop is an error, not a missing file
        tab, lines = _read_table(p, ("t", "x", "y"), ("heading",))
        _check_times(p, tab["t"], lines, strict=True)
        gt_t = tab["t"]
        gt = np.stack([tab[c] for c in ("x", "y", "heading") if c in tab], axis=1)

    lm = lm_ids = None
    p = os.path.join(folder, "landmarks.csv")
    if os.path.lexists(p):
        tab, lines = _read_table(p, ("x", "y"), ("id",), integer=("id",))
        lm = np.stack([tab["x"], tab["y"]], axis=1)
        if "id" in tab:
            lm_ids = tab["id"]
            if np.any(lm_ids < 0):
                i = int(np.argmax(lm_ids < 0))
                raise ValueError(f"{p}:{lines[i]}: `id` must be an integer >= 0")
            _, first = np.unique(lm_ids, return_index=True)
            if len(first) != len(lm_ids):
                dup = np.setdiff1d(np.arange(len(lm_ids)), first)[0]
                raise ValueError(f"{p}:{lines[dup]}: duplicate landmark id {lm_ids[dup]}")
        else:
            lm_ids = np.arange(len(lm))
    log = Log(
        config=cfg,
        control_t=control_t,
        controls=controls,
        obs_t=obs_t,
        obs=obs,
        obs_ids=ids,
        groundtruth_t=gt_t,
        groundtruth=gt,
        landmarks=lm,
        landmark_ids=lm_ids,
        folder=folder,
    )
    t0 = cfg.initial_time
    if t0 is not None and obs_t[0] < t0:
        raise ValueError(
            f"{os.path.join(folder, 'observations.csv')}: the first scan (t={obs_t[0]!r}) is "
            f"before initial_pose.t={t0!r} in log.json"
        )
    if gt_t is not None:
        start, end = _start_time(log), float(obs_t[-1])
        if not np.any((gt_t >= start) & (gt_t <= end)):
            raise ValueError(
                f"{os.path.join(folder, 'groundtruth.csv')}: no fix inside the log's span "
                f"[{start!r}, {end!r}] s (the fixes span [{float(gt_t[0])!r}, "
                f"{float(gt_t[-1])!r}] s): ground truth and log do not overlap"
            )
    return log


def write_log(folder: str | os.PathLike, log: Log) -> None:
    """Write a `Log` as a log folder (each file atomically; the folder is created)."""
    validate_arrays(log)
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    write_json(os.path.join(folder, "log.json"), log.config.to_dict())
    cols = list(log.config.control_columns)
    _write_csv(
        os.path.join(folder, "controls.csv"),
        ["t", *cols],
        [log.control_t] + [log.controls[:, i] for i in range(len(cols))],
        ["float"] * (1 + len(cols)),
    )
    header = ["t", "range", "bearing"]
    columns = [log.obs_t, log.obs[:, 0], log.obs[:, 1]]
    kinds = ["float"] * 3
    if log.obs_ids is not None:
        header.append("id")
        columns.append(np.asarray(log.obs_ids))
        kinds.append("int")
    for k, v in log.obs_extra.items():
        header.append(k)
        columns.append(np.asarray(v, dtype=float))
        kinds.append("float")
    _write_csv(os.path.join(folder, "observations.csv"), header, columns, kinds)
    if log.groundtruth is not None:
        g = np.asarray(log.groundtruth)
        names = ["x", "y", "heading"][: g.shape[1]]
        _write_csv(
            os.path.join(folder, "groundtruth.csv"),
            ["t", *names],
            [log.groundtruth_t] + [g[:, i] for i in range(g.shape[1])],
            ["float"] * (1 + g.shape[1]),
        )
    if log.landmarks is not None:
        ids = log.landmark_ids if log.landmark_ids is not None else np.arange(len(log.landmarks))
        _write_csv(
            os.path.join(folder, "landmarks.csv"),
            ["id", "x", "y"],
            [np.asarray(ids), log.landmarks[:, 0], log.landmarks[:, 1]],
            ["int", "float", "float"],
        )


def validate_log(folder: str | os.PathLike) -> dict[str, Any]:
    """Read a log folder (raising on the first problem, with file and line) and summarise it:
    row counts, time span, scans, the static epoch shape replay will use."""
    from ._epochs import log_epochs  # which imports this module

    log = read_log(folder)
    ep = log_epochs(log)
    empty = np.isnan(log.obs[:, 0])
    return {
        "motion": log.config.motion,
        "controls": int(len(log.control_t)),
        "observations": int(np.sum(~empty)),
        "scans": int(len(log.scan_times)),
        "start": float(_start_time(log)),
        "end": float(log.scan_times[-1]),
        "duration": log.duration,
        "epochs": int(ep.measurements.num_epochs),
        "steps_per_epoch": int(ep.measurements.dt.shape[1]),
        "max_obs_per_scan": int(ep.measurements.z.shape[1]),
        "obs_outside_range_limits": int(ep.dropped_obs),
        "groundtruth": 0 if log.groundtruth is None else int(len(log.groundtruth_t)),
        "landmarks": 0 if log.landmarks is None else int(len(log.landmarks)),
        "known_ids": log.has_ids,
    }
