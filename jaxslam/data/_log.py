"""The generic log format: a folder of ``log.json`` plus CSV streams, and its replay as padded
`Measurements` with the actual length of every step.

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
import math
import os
import sys
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._io import atomic_path, write_json
from .._text import read_json
from ..models import (
    AbstractMotionModel,
    AcfrUte,
    Bicycle,
    NoiseParams,
    RangeBearing,
    Unicycle,
    WhiteControlNoise,
)
from ..sim import Measurements
from ._csv import _read_table

LOG_FORMAT = "jaxslam-log"
LOG_VERSION = 1

# name -> (control columns, {parameter: default (None: required)})
MOTION_MODELS: dict[str, tuple[tuple[str, ...], dict[str, float | None]]] = {
    "bicycle": (("v", "steer"), {"wheelbase": None}),
    "unicycle": (("v", "omega"), {}),
    "acfr_ute": (("v", "steer"), {"L": 2.83, "H": 0.76, "a": 0.95, "b": 0.5}),
}
_POSITIVE_PARAMS = {"wheelbase", "L"}
_TOP_KEYS = {"format", "version", "motion", "sensor", "noise", "initial_pose", "filter", "meta"}
_SENSOR_KEYS = {"model", "max_range", "min_range", "half_fov", "field_of_view", "bearing_offset"}
_FILTER_KEYS = {
    "capacity",
    "gate_accept",
    "gate_new",
    "max_steps",
    "min_range",
    "max_range",
    "max_dt",
}


# -- configuration ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogConfig:
    """The content of ``log.json``.

    ```json
    {
      "format": "jaxslam-log", "version": 1,
      "motion": {"model": "acfr_ute", "L": 2.83, "H": 0.76, "a": 0.95, "b": 0.5},
      "sensor": {"max_range": 75.0, "min_range": 0.0, "field_of_view": 3.14159,
                 "bearing_offset": 0.0},
      "noise": {"nominal_dt": 0.025, "control": {"v": 0.5, "steer": 0.05},
                "observation": {"range": 0.5, "bearing": 0.02}},
      "initial_pose": {"t": 0.0, "pose": [0, 0, 0], "std": [0, 0, 0]},
      "filter": {"capacity": 400, "gate_accept": 4.0, "gate_new": 25.0, "max_range": 40.0},
      "meta": {"anything": "free-form"}
    }
    ```

    - `motion`: ``bicycle`` {``wheelbase``}, ``unicycle`` {} or ``acfr_ute`` {``L``, ``H``,
      ``a``, ``b``} (`jaxslam.models.AcfrUte`; defaults: the Victoria Park ute).
    - `sensor` (range-bearing): ``max_range`` (default inf), ``min_range`` (default 0),
      ``half_fov`` or the full ``field_of_view`` (rad; default: all around) describe the sensor
      (`RangeBearing`; the filters do not gate on them); ``bearing_offset`` (rad, default 0) is
      the value of the file's ``bearing`` that points straight ahead: the reader subtracts it,
      so the filter sees conventional bearings (0 ahead, positive to the left).
    - `noise`: control sigmas (one per control column) for a control held ``nominal_dt``
      seconds, scaled to each step's actual length as white noise (`WhiteControlNoise`);
      observation sigmas of range (m) and bearing (rad).
    - `initial_pose` (optional): the pose at time ``t`` (default: the first control or scan
      time) with its standard deviations (default 0: the map frame is the start pose).
    - `filter` (optional): replay defaults recommended for this log: ``capacity``,
      ``gate_accept``, ``gate_new``, ``max_steps`` and ``max_dt`` (`log_epochs`) and
      ``min_range`` / ``max_range``: use only the observations in that range (e.g. to leave
      out far, noisy detections).
    """

    motion: str
    motion_params: dict[str, float]
    nominal_dt: float
    control_std: tuple[float, ...]
    obs_std: tuple[float, float]
    max_range: float = math.inf
    min_range: float = 0.0
    half_fov: float = math.pi
    bearing_offset: float = 0.0
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_time: float | None = None
    filter: dict[str, Any] = dataclasses.field(default_factory=dict)
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.motion not in MOTION_MODELS:
            raise ValueError(
                f"LogConfig: motion: unknown motion model {self.motion!r}; known: "
                f"{', '.join(MOTION_MODELS)}"
            )
        if len(self.control_std) != len(self.control_columns) or len(self.obs_std) != 2:
            raise ValueError(
                f"LogConfig: need {len(self.control_columns)} control sigmas "
                f"{self.control_columns} and 2 observation sigmas, got {self.control_std}, "
                f"{self.obs_std}"
            )
        _config_from_dict(self.to_dict(), "LogConfig")  # the same checks as for log.json

    @property
    def control_columns(self) -> tuple[str, ...]:
        return MOTION_MODELS[self.motion][0]

    def base_motion_model(self) -> AbstractMotionModel:
        """The motion model itself (control noise per step, as in the simulator)."""
        p = self.motion_params
        if self.motion == "bicycle":
            return Bicycle(p["wheelbase"])
        if self.motion == "unicycle":
            return Unicycle()
        return AcfrUte(p["L"], p["H"], p["a"], p["b"])

    def motion_model(self) -> WhiteControlNoise:
        """The motion model with its control noise scaled to each step's length."""
        return WhiteControlNoise(self.base_motion_model(), self.nominal_dt)

    def sensor(self) -> RangeBearing:
        return RangeBearing(self.max_range, self.half_fov)

    def noise(self) -> NoiseParams:
        return NoiseParams.from_std(control=list(self.control_std), obs=list(self.obs_std))

    @property
    def initial_cov(self) -> np.ndarray:
        return np.diag(np.square(self.initial_std))

    def to_dict(self) -> dict[str, Any]:
        """The ``log.json`` object."""
        d: dict[str, Any] = {
            "format": LOG_FORMAT,
            "version": LOG_VERSION,
            "motion": {
                "model": self.motion,
                **{k: float(v) for k, v in self.motion_params.items()},
            },
            "sensor": {
                "max_range": _json_float(self.max_range),
                "min_range": float(self.min_range),
                "half_fov": float(self.half_fov),
                "bearing_offset": float(self.bearing_offset),
            },
            "noise": {
                "nominal_dt": float(self.nominal_dt),
                "control": {c: float(s) for c, s in zip(self.control_columns, self.control_std)},
                "observation": {"range": float(self.obs_std[0]), "bearing": float(self.obs_std[1])},
            },
            "initial_pose": {
                "pose": [float(v) for v in self.initial_pose],
                "std": [float(v) for v in self.initial_std],
            },
        }
        if self.initial_time is not None:
            d["initial_pose"]["t"] = float(self.initial_time)
        if self.filter:
            d["filter"] = dict(self.filter)
        if self.meta:
            d["meta"] = self.meta
        return d

    def replace(self, **changes) -> LogConfig:
        return dataclasses.replace(self, **changes)


def _json_float(v: float):
    return None if math.isinf(v) else float(v)


MAX_CAPACITY = 100_000
"""The most landmark slots a ``log.json`` may ask for (an EKF covariance of 80 GB)."""
MAX_STEPS = 100_000
"""The most control steps per epoch a ``log.json`` may ask for."""


def _config_from_dict(d: Any, where: str) -> LogConfig | None:
    """Validate a ``log.json`` object (every error names `where` and the key path)."""

    def err(key, msg):
        raise ValueError(f"{where}: {key}: {msg}")

    def num(sec, key, value, *, positive=False, nonneg=False, allow_inf=False, sigma=False):
        if isinstance(value, bool) or not isinstance(value, int | float):
            err(f"{sec}.{key}", f"must be a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond float's range
            err(f"{sec}.{key}", f"must be finite, got {value!r}")
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            err(f"{sec}.{key}", f"must be finite, got {value!r}")
        if positive and not v > 0:
            err(f"{sec}.{key}", f"must be > 0, got {value!r}")
        if nonneg and not v >= 0:
            err(f"{sec}.{key}", f"must be >= 0, got {value!r}")
        if sigma and not (sys.float_info.min <= v * v < math.inf):
            err(
                f"{sec}.{key}",
                f"a standard deviation whose variance {v * v!r} is not a positive normal "
                f"number (it must lie in [{math.sqrt(sys.float_info.min):.3g}, "
                f"{math.sqrt(sys.float_info.max):.3g}]), got {value!r}",
            )
        return v

    def section(key, required=True):
        s = d.get(key)
        if s is None:
            if required:
                err(key, "missing (required section)")
            return {}
        if not isinstance(s, dict):
            err(key, f"must be an object, got {type(s).__name__}")
        return s

    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object at the top level")
    unknown = sorted(set(d) - _TOP_KEYS)
    if unknown:
        err(unknown[0], f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    if "format" in d and d["format"] != LOG_FORMAT:
        err("format", f"expected {LOG_FORMAT!r}, got {d['format']!r}")
    if "version" in d and (
        type(d["version"]) is not type(LOG_VERSION) or d["version"] != LOG_VERSION
    ):
        err("version", f"unsupported version {d['version']!r} (this reader: {LOG_VERSION})")

    m = section("motion")
    name = m.get("model")
    if not isinstance(name, str) or name not in MOTION_MODELS:
        err("motion.model", f"unknown motion model {name!r}; known: {', '.join(MOTION_MODELS)}")
    cols, spec = MOTION_MODELS[name]
    extra = sorted(set(m) - set(spec) - {"model"})
    if extra:
        err(f"motion.{extra[0]}", f"unknown parameter of {name!r} (known: {sorted(spec)})")
    params = {}
    for k, default in spec.items():
        if k not in m:
            if default is None:
                err(f"motion.{k}", f"missing (required by {name!r})")
            params[k] = float(default)
        else:
            params[k] = num("motion", k, m[k], positive=k in _POSITIVE_PARAMS)

    s = section("sensor", required=False)
    extra = sorted(set(s) - _SENSOR_KEYS)
    if extra:
        err(f"sensor.{extra[0]}", f"unknown key (known: {sorted(_SENSOR_KEYS)})")
    if s.get("model", "range_bearing") != "range_bearing":
        err("sensor.model", f"unknown sensor model {s['model']!r}; known: range_bearing")
    max_range = s.get("max_range")
    max_range = (
        math.inf
        if max_range is None
        else num("sensor", "max_range", max_range, positive=True, allow_inf=True)
    )
    min_range = num("sensor", "min_range", s.get("min_range", 0.0), nonneg=True)
    if min_range >= max_range:
        err("sensor.min_range", f"must be < max_range ({max_range}), got {min_range}")
    if "half_fov" in s and "field_of_view" in s:
        err("sensor.half_fov", "give either half_fov or field_of_view, not both")
    if "field_of_view" in s:
        half_fov = 0.5 * num("sensor", "field_of_view", s["field_of_view"], positive=True)
    else:
        half_fov = num("sensor", "half_fov", s.get("half_fov", math.pi), positive=True)
    if half_fov > math.pi + 1e-12:
        err("sensor.half_fov", f"must be <= pi (field_of_view <= 2 pi), got {half_fov}")
    half_fov = min(half_fov, math.pi)
    bearing_offset = num("sensor", "bearing_offset", s.get("bearing_offset", 0.0))

    n = section("noise")
    extra = sorted(set(n) - {"nominal_dt", "control", "observation"})
    if extra:
        err(f"noise.{extra[0]}", "unknown key (known: nominal_dt, control, observation)")
    if "nominal_dt" not in n:
        err("noise.nominal_dt", "missing (the control period the control sigmas refer to)")
    nominal_dt = num("noise", "nominal_dt", n["nominal_dt"], positive=True)
    ctrl = n.get("control")
    if not isinstance(ctrl, dict):
        err("noise.control", f"must be an object with keys {list(cols)}, got {ctrl!r}")
    if set(ctrl) != set(cols):
        err(
            "noise.control",
            f"must have exactly the keys {list(cols)} of {name!r}, got {sorted(ctrl)}",
        )
    control_std = tuple(num("noise.control", c, ctrl[c], positive=True, sigma=True) for c in cols)
    obs = n.get("observation")
    if not isinstance(obs, dict) or set(obs) != {"range", "bearing"}:
        err("noise.observation", f"must be an object with keys range, bearing, got {obs!r}")
    obs_std = (
        num("noise.observation", "range", obs["range"], positive=True, sigma=True),
        num("noise.observation", "bearing", obs["bearing"], positive=True, sigma=True),
    )

    ip = section("initial_pose", required=False)
    extra = sorted(set(ip) - {"t", "pose", "std"})
    if extra:
        err(f"initial_pose.{extra[0]}", "unknown key (known: t, pose, std)")

    def triple(key, default, nonneg):
        v = ip.get(key, default)
        if not isinstance(v, list | tuple) or len(v) != 3:
            err(f"initial_pose.{key}", f"must be a list of 3 numbers, got {v!r}")
        return tuple(num(f"initial_pose.{key}", str(i), x, nonneg=nonneg) for i, x in enumerate(v))

    pose0 = triple("pose", [0.0, 0.0, 0.0], False)
    std0 = triple("std", [0.0, 0.0, 0.0], True)
    t0 = num("initial_pose", "t", ip["t"]) if "t" in ip else None

    f = section("filter", required=False)
    extra = sorted(set(f) - _FILTER_KEYS)
    if extra:
        err(f"filter.{extra[0]}", f"unknown key (known: {sorted(_FILTER_KEYS)})")
    for k, most in (("capacity", MAX_CAPACITY), ("max_steps", MAX_STEPS)):
        if k in f and (isinstance(f[k], bool) or not isinstance(f[k], int) or f[k] < 1):
            err(f"filter.{k}", f"must be a positive integer, got {f[k]!r}")
        if k in f and f[k] > most:
            err(
                f"filter.{k}",
                f"must be at most {most} (the filter's state grows with it), got {f[k]!r}",
            )
    if "max_dt" in f:
        num("filter", "max_dt", f["max_dt"], positive=True)
    fmin = num("filter", "min_range", f.get("min_range", 0.0), nonneg=True)
    fmax = num("filter", "max_range", f.get("max_range", math.inf), positive=True, allow_inf=True)
    if fmin >= fmax:
        err("filter.min_range", f"must be < filter.max_range ({fmax}), got {fmin}")
    ga = num("filter", "gate_accept", f.get("gate_accept", 0.0), nonneg=True)
    gn = num("filter", "gate_new", f.get("gate_new", math.inf), nonneg=True, allow_inf=True)
    if "gate_accept" in f and "gate_new" in f and gn < ga:
        err("filter.gate_new", f"must be >= gate_accept ({ga}), got {gn}")

    meta = d.get("meta", {})
    if not isinstance(meta, dict):
        err("meta", f"must be an object, got {type(meta).__name__}")
    if where == "LogConfig":
        return None
    return LogConfig(
        motion=name,
        motion_params=params,
        nominal_dt=nominal_dt,
        control_std=control_std,
        obs_std=obs_std,
        max_range=max_range,
        min_range=min_range,
        half_fov=half_fov,
        bearing_offset=bearing_offset,
        initial_pose=pose0,
        initial_std=std0,
        initial_time=t0,
        filter=dict(f),
        meta=dict(meta),
    )


def read_log_config(path: str | os.PathLike) -> LogConfig:
    """Read and validate ``log.json`` (a folder or the file itself)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "log.json")
    obj = read_json(path, "log.json")
    return _config_from_dict(obj, path)


# -- CSV tables --------------------------------------------------------------------------------


def _check_times(path: str, t: np.ndarray, lines: np.ndarray, strict: bool) -> None:
    d = np.diff(t)
    bad = (d <= 0) if strict else (d < 0)
    if np.any(bad):
        i = int(np.argmax(bad)) + 1
        what = "strictly increasing" if strict else "non-decreasing (sorted)"
        raise ValueError(
            f"{path}:{lines[i]}: times must be {what}: t={float(t[i])!r} after "
            f"t={float(t[i - 1])!r} (line {lines[i - 1]})"
        )


def _fmt(v) -> str:
    return repr(float(v))  # shortest round-trip form: write -> read is exact


def _write_csv(path: str, header: list[str], columns: list[np.ndarray], kinds: list[str]) -> None:
    n = len(columns[0]) if columns else 0
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(",".join(header) + "\n")
            for r in range(n):
                fields = []
                for col, kind in zip(columns, kinds):
                    v = col[r]
                    if kind == "int":
                        fields.append("" if v < 0 else str(int(v)))
                    elif isinstance(v, float | np.floating) and math.isnan(v):
                        fields.append("")
                    else:
                        fields.append(_fmt(v))
                fh.write(",".join(fields) + "\n")


# -- the log -----------------------------------------------------------------------------------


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


# -- replay: merging the streams into epochs ----------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogEpochs:
    """A log merged by time into filter epochs.

    - `measurements`: padded `Measurements` (``K`` epochs of ``S`` steps and ``M`` slots);
    - `t` ``(K,)``: the time of each epoch (its scan, or the end of its steps);
    - `is_scan` ``(K,)``: False for prediction-only epochs inserted by ``max_steps``;
    - `dropped_obs`: observations left out by the range limits (not used);
    - `step_start`, `step_end` ``(K, S)``: the time span of each control step (NaN for the
      ``dt = 0`` padding), so that a per-step estimate can be placed in time;
    - `t0`: the time of the initial pose.
    """

    measurements: Measurements
    t: np.ndarray
    is_scan: np.ndarray
    dropped_obs: int
    step_start: np.ndarray | None = None
    step_end: np.ndarray | None = None
    t0: float | None = None


def _start_time(log: Log) -> float:
    if log.config.initial_time is not None:
        return float(log.config.initial_time)
    first = float(log.obs_t[0])
    if len(log.control_t):
        first = min(first, float(log.control_t[0]))
    return first


MAX_DT = 60.0
"""The longest control step (s) `log_epochs` accepts by default: a longer one is a gap in the
log (a lost stream, a wrong time unit) that a filter would bridge with one huge prediction."""


def log_epochs(
    log: Log,
    *,
    max_steps: int | None = None,
    min_range: float | None = None,
    max_range: float | None = None,
    max_dt: float | None = None,
    time_tol: float = 1e-9,
) -> LogEpochs:
    """Merge a log's streams by time into padded `Measurements`.

    Every scan time is one epoch. Its steps are the pieces of the piecewise-constant control
    signal since the previous scan (or the start): a new piece begins at every control time, and
    the last one is cut at the scan time, so the filter predicts with the actual ``dt`` to each
    scan. Before the first control the vehicle does not move. Pieces no longer than
    `time_tol` seconds (timestamp round-off) are dropped. Epochs are padded to the largest number
    of steps ``S`` with ``dt = 0`` steps (exact no-ops for the EKF with the library's models and
    `WhiteControlNoise`) and to the largest number of observations ``M`` with ``valid = False``.

    `max_steps` bounds ``S``: a longer interval is split, its earlier chunks becoming epochs
    without observations. Bearings are shifted by ``-bearing_offset`` and wrapped. Only
    observations with ``min_range <= range <= max_range`` are used (default: the log's
    ``filter`` section, else all; the others are counted in `LogEpochs.dropped_obs`). ``ids``
    are the known ids (``-1`` where unknown) and ``heading`` is 0 (no heading sensor).

    A control step longer than `max_dt` seconds (default: the log's ``filter.max_dt``, else
    `MAX_DT`, 60 s) is refused, naming the interval: it is a gap in the log, not a step.
    """
    cfg = log.config
    if max_steps is not None and (
        isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1
    ):
        raise ValueError(f"log_epochs: max_steps must be a positive integer, got {max_steps!r}")
    lo = float(cfg.filter.get("min_range", 0.0) if min_range is None else min_range)
    hi = float(cfg.filter.get("max_range", math.inf) if max_range is None else max_range)
    if not (lo >= 0 and hi > 0 and lo < hi) or math.isnan(lo) or math.isnan(hi):
        raise ValueError(
            f"log_epochs: the range limits must satisfy 0 <= min_range < max_range, got "
            f"min_range={lo!r}, max_range={hi!r} (every observation would be dropped)"
        )
    max_dt = float(cfg.filter.get("max_dt", MAX_DT) if max_dt is None else max_dt)
    if not max_dt > 0:
        raise ValueError(f"log_epochs: max_dt must be > 0 seconds, got {max_dt!r}")
    ct = np.asarray(log.control_t, dtype=float)
    cu = np.asarray(log.controls, dtype=float)
    obs_t = np.asarray(log.obs_t, dtype=float)
    scans = np.unique(obs_t)
    K0 = len(scans)
    t0 = _start_time(log)
    if scans[0] < t0 - time_tol:
        raise ValueError(
            f"{_where(log, 'observations.csv')}: the first scan (t={scans[0]!r}) is before the "
            f"initial pose time {t0!r}"
        )
    t_end = scans[-1]
    inner = ct[(ct > t0) & (ct < t_end)]
    bps = np.unique(np.concatenate([[t0], inner, scans[scans > t0]]))
    starts, ends = bps[:-1], bps[1:]
    ci = np.searchsorted(ct, starts, side="right") - 1  # the control holding over each piece
    dt = ends - starts
    keep = (ci >= 0) & (dt > time_tol)
    starts, ends, dt, ci = starts[keep], ends[keep], dt[keep], ci[keep]
    if np.any(dt > max_dt):
        i = int(np.argmax(dt > max_dt))
        raise ValueError(
            f"{_where(log, 'controls.csv')}: a control step of {dt[i]!r} s, from t={starts[i]!r} "
            f"to t={ends[i]!r}, is longer than max_dt = {max_dt!r} s (a gap in the log: the "
            "filter would predict over it in one step); raise filter.max_dt in log.json "
            "(replay --max-dt) if it is real"
        )
    scan_of = np.searchsorted(scans, ends, side="left")  # the first scan at or after the end
    counts = np.bincount(scan_of, minlength=K0)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(dt)) - first[scan_of]
    if max_steps is None:
        S = max(int(counts.max(initial=0)), 1)
        chunks = np.ones(K0, dtype=np.int64)
    else:
        S = int(max_steps)
        chunks = np.maximum(1, -(-counts // S))
    offset = np.concatenate([[0], np.cumsum(chunks)[:-1]])
    K = int(chunks.sum())
    epoch_of_step = offset[scan_of] + rank // S
    slot_of_step = rank % S
    c = cu.shape[1]
    dtype = jnp.zeros(()).dtype  # JAX's default float (float64 under x64)
    controls = np.zeros((K, S, c))
    dts = np.zeros((K, S))
    controls[epoch_of_step, slot_of_step] = cu[ci]
    dts[epoch_of_step, slot_of_step] = dt
    step_start = np.full((K, S), np.nan)
    step_end = np.full((K, S), np.nan)
    step_start[epoch_of_step, slot_of_step] = starts
    step_end[epoch_of_step, slot_of_step] = ends
    times = np.zeros(K)
    is_scan = np.zeros(K, dtype=bool)
    last = offset + chunks - 1
    times[last] = scans
    is_scan[last] = True
    if K > K0:  # inserted epochs end at their last step
        inserted = ~is_scan
        end_of = np.full(K, -np.inf)
        np.maximum.at(end_of, epoch_of_step, ends)
        times[inserted] = end_of[inserted]

    # Observations.
    z = np.asarray(log.obs, dtype=float)
    real = ~np.isnan(z[:, 0])
    bearing = np.where(real, z[:, 1] - cfg.bearing_offset, 0.0)
    out = (bearing < -np.pi) | (bearing >= np.pi)  # wrap, leaving in-range values untouched
    bearing = np.where(out, (bearing + np.pi) % (2 * np.pi) - np.pi, bearing)
    ok = real & (z[:, 0] >= lo) & (z[:, 0] <= hi)
    dropped = int(np.sum(real & ~ok))
    scan_idx = np.searchsorted(scans, obs_t[ok])
    ep = last[scan_idx]
    per = np.bincount(ep, minlength=K)
    M = max(int(per.max(initial=0)), 1)
    start_of = np.concatenate([[0], np.cumsum(per)[:-1]])
    order = np.argsort(ep, kind="stable")
    ep_sorted = ep[order]
    slot = np.empty(len(ep), dtype=np.int64)
    slot[order] = np.arange(len(ep)) - start_of[ep_sorted]
    zz = np.zeros((K, M, 2))
    valid = np.zeros((K, M), dtype=bool)
    ids = np.full((K, M), -1, dtype=np.int32)
    zz[ep, slot, 0] = z[ok, 0]
    zz[ep, slot, 1] = bearing[ok]
    valid[ep, slot] = True
    if log.obs_ids is not None:
        ids[ep, slot] = np.asarray(log.obs_ids)[ok]
    meas = Measurements(
        controls=jnp.asarray(controls, dtype),
        dt=jnp.asarray(dts, dtype),
        z=jnp.asarray(zz, dtype),
        valid=jnp.asarray(valid),
        ids=jnp.asarray(ids),
        heading=jnp.zeros(K, dtype),
    )
    return LogEpochs(
        measurements=meas,
        t=times,
        is_scan=is_scan,
        dropped_obs=dropped,
        step_start=step_start,
        step_end=step_end,
        t0=float(t0),
    )


# -- logs of simulated runs ---------------------------------------------------------------------


def simulation_log(scenario, sim, *, with_ids: bool = True) -> Log:
    """The generic log of one simulated run (`jaxslam.simulate` output, no batch axis): the
    scenario's bicycle, sensor and noise (control sigmas per ``scenario.dt``), its start pose,
    the noisy controls at their step times, every epoch's observations (with the true ids if
    `with_ids`; an epoch without any is written as an empty scan), the true poses as ground truth
    and the true landmarks; the recommended filter settings are the scenario's gates and twice
    as many landmark slots as landmarks (room for spurious nearest-neighbour landmarks)."""
    p = scenario.params
    meas, truth = sim.measurements, sim.truth
    cfg = LogConfig(
        motion="bicycle",
        motion_params={"wheelbase": float(p["wheelbase"])},
        nominal_dt=float(p["dt"]),
        control_std=(float(p["sigma_v"]), math.radians(p["sigma_steer_deg"])),
        obs_std=(float(p["sigma_range"]), math.radians(p["sigma_bearing_deg"])),
        max_range=float(p["max_range"]),
        half_fov=math.radians(p["half_fov_deg"]),
        initial_pose=tuple(float(v) for v in p["start_pose"]),
        initial_time=0.0,
        filter={
            "capacity": 2 * int(scenario.num_landmarks),  # room for spurious NN landmarks
            "gate_accept": float(p["gate_accept"]),
            "gate_new": float(p["gate_new"]),
        },
        meta={"source": "jaxslam.simulate"},
    )
    dt = np.asarray(meas.dt, dtype=float)
    controls = np.asarray(meas.controls, dtype=float).reshape(-1, 2)
    t_epoch = np.asarray(truth.t, dtype=float)
    # step start times, accumulated from each epoch's start (no drift over the run)
    t_prev = np.concatenate([[0.0], t_epoch[:-1]])
    within = np.concatenate([np.zeros((dt.shape[0], 1)), np.cumsum(dt, axis=1)[:, :-1]], axis=1)
    t_steps = (t_prev[:, None] + within).ravel()
    keep = dt.ravel() > 0
    valid = np.asarray(meas.valid)
    z = np.asarray(meas.z, dtype=float)
    ids = np.asarray(meas.ids)
    obs_t, obs, obs_ids = [], [], []
    for k in range(len(t_epoch)):
        sel = np.nonzero(valid[k])[0]
        if len(sel) == 0:
            obs_t.append(t_epoch[k])
            obs.append([math.nan, math.nan])
            obs_ids.append(-1)
            continue
        obs_t.extend([t_epoch[k]] * len(sel))
        obs.extend(z[k, sel].tolist())
        obs_ids.extend(ids[k, sel].tolist())
    lm = np.asarray(scenario.landmarks, dtype=float)
    return Log(
        config=cfg,
        control_t=t_steps[keep],
        controls=controls[keep],
        obs_t=np.asarray(obs_t),
        obs=np.asarray(obs, dtype=float),
        obs_ids=np.asarray(obs_ids, dtype=np.int64) if with_ids else None,
        groundtruth_t=t_epoch,
        groundtruth=np.asarray(truth.pose, dtype=float),
        landmarks=lm,
        landmark_ids=np.arange(len(lm)),
    )
