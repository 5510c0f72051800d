"""``log.json``: the configuration of a log folder (`LogConfig`) and its schema.

`SCHEMA` declares every key of the file: its section, how a value is checked (type and bounds),
its default and the `LogConfig` field it fills. The allowed keys of each section, the
validation of a file (`read_log_config`, and of every `LogConfig` built in code) and
`LogConfig.to_dict` are all derived from it, so a new key is one `Key` in the table plus its
`LogConfig` field. The ``motion`` section is the motion model's own: its names, parameters and
control columns come from `jaxslam.models.motion_model_registry`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from .._text import read_json
from ..models import (
    AbstractMotionModel,
    LoggedMotionModel,
    NoiseParams,
    RangeBearing,
    RangeBias,
    SpeedCalibration,
    SteeringBias,
    WhiteControlNoise,
    motion_model_registry,
)

LOG_FORMAT = "jaxslam-log"
LOG_VERSION = 1

MAX_CAPACITY = 100_000
"""The most landmark slots a ``log.json`` may ask for (an EKF covariance of 80 GB)."""
MAX_STEPS = 100_000
"""The most control steps per epoch a ``log.json`` may ask for."""
UNCALIBRATED = {"speed_scale": 1.0, "speed_bias": 0.0, "steering_bias": 0.0, "range_bias": 0.0}
"""The ``calibration`` section's keys and their defaults (no calibration)."""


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

    - `motion`: a registered motion model (`jaxslam.models.motion_model_registry`) and its
      parameters: ``bicycle`` {``wheelbase``}, ``unicycle`` {} or ``acfr_ute`` {``L``, ``H``,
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
    - `calibration` (optional; `jaxslam tune` writes it): systematic errors of the controls
      and observations, undone by the models (`jaxslam.models.SpeedCalibration`,
      `SteeringBias`, `RangeBias`): ``speed_scale`` and ``speed_bias`` (``v_logged =
      speed_scale v + speed_bias``), ``steering_bias`` (rad, added to the second control:
      steering angle or turn rate) and ``range_bias`` (m, added to the ranges). Defaults 1, 0,
      0, 0 (none); left out of the file while at their defaults.

    The keys, their checks and defaults are declared in `SCHEMA`.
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
    speed_scale: float = 1.0
    speed_bias: float = 0.0
    steering_bias: float = 0.0
    range_bias: float = 0.0

    def __post_init__(self):
        models = motion_model_registry()
        if self.motion not in models:
            raise ValueError(
                f"LogConfig: motion: unknown motion model {self.motion!r}; known: "
                f"{', '.join(models)}"
            )
        if len(self.control_std) != len(self.control_columns) or len(self.obs_std) != 2:
            raise ValueError(
                f"LogConfig: need {len(self.control_columns)} control sigmas "
                f"{self.control_columns} and 2 observation sigmas, got {self.control_std}, "
                f"{self.obs_std}"
            )
        _config_from_dict(self.to_dict(), "LogConfig")  # the same checks as for log.json

    @property
    def logged_motion(self) -> LoggedMotionModel:
        """The registry entry of the motion model (`jaxslam.models.motion_model_registry`)."""
        return motion_model_registry()[self.motion]

    @property
    def control_columns(self) -> tuple[str, ...]:
        return self.logged_motion.controls

    def base_motion_model(self) -> AbstractMotionModel:
        """The motion model itself (control noise per step, as in the simulator)."""
        return self.logged_motion.from_params(self.motion_params)

    @property
    def calibrated(self) -> bool:
        """Whether the `calibration` section sets anything."""
        return self.calibration != UNCALIBRATED

    @property
    def calibration(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in UNCALIBRATED}

    def motion_model(self) -> AbstractMotionModel:
        """The motion model with its control noise scaled to each step's length, and the
        speed and steering calibration undone (`SpeedCalibration`, `SteeringBias`) where the
        log has one."""
        model = self.base_motion_model()
        if (self.speed_scale, self.speed_bias) != (1.0, 0.0):
            model = SpeedCalibration(model, self.speed_scale, self.speed_bias)
        if self.steering_bias != 0.0:
            model = SteeringBias(model, self.steering_bias)
        return WhiteControlNoise(model, self.nominal_dt)

    def sensor(self) -> RangeBearing | RangeBias:
        """The range-bearing sensor, its range bias undone (`RangeBias`) where the log has
        one."""
        sensor = RangeBearing(self.max_range, self.half_fov)
        return sensor if self.range_bias == 0.0 else RangeBias(sensor, self.range_bias)

    def noise(self) -> NoiseParams:
        return NoiseParams.from_std(control=list(self.control_std), obs=list(self.obs_std))

    @property
    def initial_cov(self) -> np.ndarray:
        return np.diag(np.square(self.initial_std))

    def to_dict(self) -> dict[str, Any]:
        """The ``log.json`` object: every key of `SCHEMA` that fills a field, in table order
        (optional keys left out while unset or empty)."""
        return SCHEMA.written(self)

    def replace(self, **changes) -> LogConfig:
        return dataclasses.replace(self, **changes)


def read_log_config(path: str | os.PathLike) -> LogConfig:
    """Read and validate ``log.json`` (a folder or the file itself)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, "log.json")
    obj = read_json(path, "log.json")
    return _config_from_dict(obj, path)


# -- the schema ---------------------------------------------------------------------------------


class _Invalid(Exception):
    """A value that breaks the schema: its dotted key path and what is wrong."""

    def __init__(self, key: str, msg: str):
        super().__init__(key, msg)
        self.key, self.msg = key, msg


REQUIRED = object()
"""`Key.default` of a key the file must give."""
OPTIONAL = object()
"""`Key.default` of a key that is simply absent when not given (its field keeps its default)."""
_ABSENT = object()


def _float(value, cfg):
    return float(value)


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of ``log.json``.

    - `name`: the key within its section.
    - `check`: ``check(path, value, context) -> value``: validates the file's value, raising
      `_Invalid` with `path` (the dotted key), and returns what the field holds; `context`
      carries what earlier keys found (the motion model's registry entry, for the control
      sigmas). A nested object is a `section` instead.
    - `section`: the `Section` this key's object is checked against.
    - `default`: used where the key is absent, checked like a given value; `REQUIRED`: absent
      is an error (`missing` says so); `OPTIONAL`: absent leaves the field at its default.
    - `null_is_absent`: a JSON ``null`` counts as absent.
    - `field`: the `LogConfig` field the value fills (a tuple: the value is a tuple of them);
      None: none (a key only checked, a nested section whose keys fill fields, a constant).
    - `write`: ``write(value, config)``: the value as `LogConfig.to_dict` writes it (None: not
      written); for a key without a field, a constant. A field that is None or empty is left
      out of the file.
    - `alias`: ``(other key, factor)``: the value may be given as ``other`` instead, which is
      checked and multiplied by ``factor`` (not both).
    - `then`: ``then(path, values, given) -> value``, run right after this key: a check
      against keys read before it (`values`: the section so far, `given`: the section's
      object), returning this key's value (possibly clipped).
    """

    name: str
    check: Callable[[str, Any, dict[str, Any]], Any] | None = None
    section: Section | None = None
    default: Any = OPTIONAL
    missing: str = "missing"
    null_is_absent: bool = False
    field: str | tuple[str, ...] | None = None
    write: Callable[[Any, LogConfig], Any] | None = _float
    alias: tuple[str, float] | None = None
    then: Callable[[str, dict[str, Any], dict[str, Any]], Any] | None = None


@dataclasses.dataclass(frozen=True)
class Section:
    """A JSON object of ``log.json``: its keys, checked and written in this order.

    - `listing`: how an unknown key's message lists the known ones: ``"list"`` (a sorted
      Python list), ``"names"`` (comma-separated, sorted) or ``"table"`` (comma-separated in
      the order of `listed`, default the keys').
    - `keep_raw`: the section's `LogConfig` field (its key's `field`) holds the object as
      given, once its keys are checked (``filter``: settings for whoever replays the log).
    - `omit_default`: `LogConfig.to_dict` leaves the section out while every key is at its
      default (``calibration``).
    """

    keys: tuple[Key, ...]
    listing: str = "list"
    listed: tuple[str, ...] | None = None
    keep_raw: bool = False
    omit_default: bool = False

    def allowed(self) -> set[str]:
        return {k.name for k in self.keys} | {k.alias[0] for k in self.keys if k.alias}

    def known(self) -> str:
        if self.listing == "table":
            return ", ".join(self.listed or tuple(k.name for k in self.keys))
        if self.listing == "names":
            return ", ".join(sorted(self.allowed()))
        return str(sorted(self.allowed()))

    def read(self, prefix: str, given: Any, context: dict, fields: dict[str, Any]) -> dict:
        """Check the object `given` at key path `prefix` and put what it holds into `fields`
        (`LogConfig` keyword arguments); returns the values by key."""
        if not isinstance(given, dict):
            raise _Invalid(prefix, f"must be an object, got {type(given).__name__}")
        unknown = sorted(set(given) - self.allowed())
        if unknown:
            raise _Invalid(_join(prefix, unknown[0]), f"unknown key (known: {self.known()})")
        values: dict[str, Any] = {}
        for key in self.keys:
            path = _join(prefix, key.name)
            raw = given.get(key.name, _ABSENT)
            if raw is None and key.null_is_absent:
                raw = _ABSENT
            if key.alias is not None:
                other, factor = key.alias
                if other in given:
                    if key.name in given:
                        raise _Invalid(path, f"give either {key.name} or {other}, not both")
                    value = factor * key.check(_join(prefix, other), given[other], context)
                    values[key.name] = value
                    self._store(key, path, value, values, given, fields)
                    continue
            if raw is _ABSENT:
                if key.default is REQUIRED:
                    raise _Invalid(path, key.missing)
                if key.default is OPTIONAL:
                    continue
                raw = key.default
            if key.section is not None:
                value = key.section.read(path, raw, context, fields)
                if key.section.keep_raw:
                    value = dict(raw)
            else:
                value = key.check(path, raw, context)
            values[key.name] = value
            self._store(key, path, value, values, given, fields)
        return values

    @staticmethod
    def _store(key, path, value, values, given, fields):
        if key.then is not None:
            value = values[key.name] = key.then(path, values, given)
        if isinstance(key.field, tuple):
            fields.update(zip(key.field, value))
        elif key.field is not None:
            fields[key.field] = value

    def written(self, cfg: LogConfig) -> dict[str, Any]:
        """The object `cfg` writes for this section (`LogConfig.to_dict`)."""
        d: dict[str, Any] = {}
        for key in self.keys:
            if key.section is not None and not key.section.keep_raw:
                sub = key.section.written(cfg)
                if key.section.omit_default and all(
                    sub.get(k.name) == k.default for k in key.section.keys
                ):
                    continue
                d[key.name] = sub
            elif key.write is None:
                continue
            elif key.field is None:
                d[key.name] = key.write(None, cfg)
            else:
                if isinstance(key.field, tuple):
                    value = tuple(getattr(cfg, f) for f in key.field)
                else:
                    value = getattr(cfg, key.field)
                if value is not None and not (isinstance(value, dict) and not value):
                    d[key.name] = key.write(value, cfg)
        return d


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _config_from_dict(d: Any, where: str) -> LogConfig | None:
    """Validate a ``log.json`` object against `SCHEMA` (every error names `where` and the key
    path); `where == "LogConfig"` only checks (`LogConfig.__post_init__`)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object at the top level")
    fields: dict[str, Any] = {}
    try:
        SCHEMA.read("", d, {}, fields)
    except _Invalid as e:
        raise ValueError(f"{where}: {e.key}: {e.msg}") from None
    if where == "LogConfig":
        return None
    return LogConfig(**fields)


# -- checks of one value ------------------------------------------------------------------------


def number(*, positive=False, nonneg=False, allow_inf=False, sigma=False):
    """A JSON number (not a bool), finite unless `allow_inf`, with the given bounds; `sigma`:
    a standard deviation whose variance is a positive normal float. The value as a float."""

    def check(path, value, context=None):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _Invalid(path, f"must be a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond float's range
            raise _Invalid(path, f"must be finite, got {value!r}") from None
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise _Invalid(path, f"must be finite, got {value!r}")
        if positive and not v > 0:
            raise _Invalid(path, f"must be > 0, got {value!r}")
        if nonneg and not v >= 0:
            raise _Invalid(path, f"must be >= 0, got {value!r}")
        if sigma and not (sys.float_info.min <= v * v < math.inf):
            raise _Invalid(
                path,
                f"a standard deviation whose variance {v * v!r} is not a positive normal "
                f"number (it must lie in [{math.sqrt(sys.float_info.min):.3g}, "
                f"{math.sqrt(sys.float_info.max):.3g}]), got {value!r}",
            )
        return v

    return check


def count(most: int):
    """A positive JSON integer of at most `most`, kept as given (a bound on the filter's
    state)."""

    def check(path, value, context):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise _Invalid(path, f"must be a positive integer, got {value!r}")
        if value > most:
            raise _Invalid(
                path, f"must be at most {most} (the filter's state grows with it), got {value!r}"
            )
        return value

    return check


def triple(*, nonneg=False):
    """A list of 3 numbers (entry ``i`` checked as ``path.i``), as a tuple of floats."""
    entry = number(nonneg=nonneg)

    def check(path, value, context):
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise _Invalid(path, f"must be a list of 3 numbers, got {value!r}")
        return tuple(entry(f"{path}.{i}", x) for i, x in enumerate(value))

    return check


def _format(path, value, context):
    if value != LOG_FORMAT:
        raise _Invalid(path, f"expected {LOG_FORMAT!r}, got {value!r}")
    return value


def _version(path, value, context):
    if type(value) is not type(LOG_VERSION) or value != LOG_VERSION:
        raise _Invalid(path, f"unsupported version {value!r} (this reader: {LOG_VERSION})")
    return value


def _object(path, value, context):
    if not isinstance(value, dict):
        raise _Invalid(path, f"must be an object, got {type(value).__name__}")
    return dict(value)


def _motion(path, value, context):
    """``(name, parameters)`` of a registered motion model, absent parameters at their
    defaults; its registry entry goes into `context` (for the control sigmas)."""
    m = _object(path, value, context)
    models = motion_model_registry()
    name = m.get("model")
    if not isinstance(name, str) or name not in models:
        raise _Invalid(
            f"{path}.model", f"unknown motion model {name!r}; known: {', '.join(models)}"
        )
    entry = models[name]
    extra = sorted(set(m) - set(entry.params) - {"model"})
    if extra:
        raise _Invalid(
            f"{path}.{extra[0]}", f"unknown parameter of {name!r} (known: {sorted(entry.params)})"
        )
    params = {}
    for k, default in entry.params.items():
        if k not in m:
            if default is None:
                raise _Invalid(f"{path}.{k}", f"missing (required by {name!r})")
            params[k] = float(default)
        else:
            params[k] = number(positive=k in entry.positive)(f"{path}.{k}", m[k])
    context["motion"] = entry
    return name, params


def _write_motion(value, cfg):
    name, params = value
    return {"model": name, **{k: float(v) for k, v in params.items()}}


def _control_sigmas(path, value, context):
    """One sigma per control column of the motion model."""
    entry = context["motion"]
    cols = entry.controls
    if not isinstance(value, dict):
        raise _Invalid(path, f"must be an object with keys {list(cols)}, got {value!r}")
    if set(value) != set(cols):
        raise _Invalid(
            path, f"must have exactly the keys {list(cols)} of {entry.name!r}, got {sorted(value)}"
        )
    sigma = number(positive=True, sigma=True)
    return tuple(sigma(f"{path}.{c}", value[c]) for c in cols)


def _observation_sigmas(path, value, context):
    """The range and bearing sigmas."""
    if not isinstance(value, dict) or set(value) != {"range", "bearing"}:
        raise _Invalid(path, f"must be an object with keys range, bearing, got {value!r}")
    sigma = number(positive=True, sigma=True)
    return tuple(sigma(f"{path}.{c}", value[c]) for c in ("range", "bearing"))


def _sensor_model(path, value, context):
    if value != "range_bearing":
        raise _Invalid(path, f"unknown sensor model {value!r}; known: range_bearing")
    return value


# -- checks across keys (`Key.then`) --------------------------------------------------------------


def _min_below_max_range(path, values, given):
    """``sensor.min_range < max_range`` (run after ``min_range``)."""
    lo, hi = values["min_range"], values["max_range"]
    if lo >= hi:
        raise _Invalid(path, f"must be < max_range ({hi}), got {lo}")
    return lo


def _max_above_min_range(path, values, given):
    """``filter.min_range < filter.max_range`` (run after ``max_range``, reported at
    ``min_range``)."""
    lo, hi = values["min_range"], values["max_range"]
    if lo >= hi:
        raise _Invalid(path.replace("max_range", "min_range"), f"must be < {path} ({hi}), got {lo}")
    return hi


def _half_fov_at_most_pi(path, values, given):
    half_fov = values["half_fov"]
    if half_fov > math.pi + 1e-12:
        raise _Invalid(path, f"must be <= pi (field_of_view <= 2 pi), got {half_fov}")
    return min(half_fov, math.pi)


def _gate_new_above_gate_accept(path, values, given):
    """``gate_new >= gate_accept`` where the file gives both."""
    ga, gn = values["gate_accept"], values["gate_new"]
    if "gate_accept" in given and "gate_new" in given and gn < ga:
        raise _Invalid(path, f"must be >= gate_accept ({ga}), got {gn}")
    return gn


def _json_float(v, cfg):
    return None if math.isinf(v) else float(v)


def _floats(v, cfg):
    return [float(x) for x in v]


def _as_given(v, cfg):
    return v


# -- the table ----------------------------------------------------------------------------------

SENSOR = Section(
    keys=(
        Key("model", _sensor_model, default="range_bearing", write=None),
        Key(
            "max_range",
            number(positive=True, allow_inf=True),
            default=math.inf,
            null_is_absent=True,
            field="max_range",
            write=_json_float,
        ),
        Key(
            "min_range",
            number(nonneg=True),
            default=0.0,
            field="min_range",
            then=_min_below_max_range,
        ),
        Key(
            "half_fov",
            number(positive=True),
            default=math.pi,
            field="half_fov",
            alias=("field_of_view", 0.5),
            then=_half_fov_at_most_pi,
        ),
        Key("bearing_offset", number(), default=0.0, field="bearing_offset"),
    ),
)
NOISE = Section(
    keys=(
        Key(
            "nominal_dt",
            number(positive=True),
            default=REQUIRED,
            missing="missing (the control period the control sigmas refer to)",
            field="nominal_dt",
        ),
        Key(
            "control",
            _control_sigmas,
            default=None,
            field="control_std",
            write=lambda v, cfg: {c: float(s) for c, s in zip(cfg.control_columns, v)},
        ),
        Key(
            "observation",
            _observation_sigmas,
            default=None,
            field="obs_std",
            write=lambda v, cfg: {"range": float(v[0]), "bearing": float(v[1])},
        ),
    ),
    listing="table",
)
INITIAL_POSE = Section(
    keys=(
        Key("pose", triple(), default=[0.0, 0.0, 0.0], field="initial_pose", write=_floats),
        Key(
            "std", triple(nonneg=True), default=[0.0, 0.0, 0.0], field="initial_std", write=_floats
        ),
        Key("t", number(), field="initial_time"),
    ),
    listing="table",
    listed=("t", "pose", "std"),
)
FILTER = Section(
    keys=(
        Key("capacity", count(MAX_CAPACITY)),
        Key("max_steps", count(MAX_STEPS)),
        Key("max_dt", number(positive=True)),
        Key("min_range", number(nonneg=True), default=0.0),
        Key(
            "max_range",
            number(positive=True, allow_inf=True),
            default=math.inf,
            then=_max_above_min_range,
        ),
        Key("gate_accept", number(nonneg=True), default=0.0),
        Key(
            "gate_new",
            number(nonneg=True, allow_inf=True),
            default=math.inf,
            then=_gate_new_above_gate_accept,
        ),
    ),
    keep_raw=True,
)
CALIBRATION = Section(
    keys=(
        Key("speed_scale", number(positive=True), default=1.0, field="speed_scale"),
        Key("speed_bias", number(), default=0.0, field="speed_bias"),
        Key("steering_bias", number(), default=0.0, field="steering_bias"),
        Key("range_bias", number(), default=0.0, field="range_bias"),
    ),
    listing="table",
    omit_default=True,
)
_SECTION = {"default": REQUIRED, "missing": "missing (required section)", "null_is_absent": True}
_OPTIONAL_SECTION = {"default": {}, "null_is_absent": True}
SCHEMA = Section(
    keys=(
        Key("format", _format, write=lambda v, cfg: LOG_FORMAT),
        Key("version", _version, write=lambda v, cfg: LOG_VERSION),
        Key("motion", _motion, field=("motion", "motion_params"), write=_write_motion, **_SECTION),
        Key("sensor", section=SENSOR, **_OPTIONAL_SECTION),
        Key("noise", section=NOISE, **_SECTION),
        Key("initial_pose", section=INITIAL_POSE, **_OPTIONAL_SECTION),
        Key(
            "filter",
            section=FILTER,
            field="filter",
            write=lambda v, cfg: dict(v),
            **_OPTIONAL_SECTION,
        ),
        Key("calibration", section=CALIBRATION, **_OPTIONAL_SECTION),
        Key("meta", _object, default={}, field="meta", write=_as_given),
    ),
    listing="names",
)
"""The schema of ``log.json``: its top-level keys, the nested objects `Section` s of `Key` s."""
