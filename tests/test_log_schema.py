"""The ``log.json`` schema table drives reading, checking and writing (`jaxslam.data.LogConfig`),
and a motion model registered in its own module is readable from a log by its name."""

import copy
import json
import math
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.data import Log, LogConfig, read_log, read_log_config, write_log
from jaxslam.data._log_config import SCHEMA, UNCALIBRATED, Section
from jaxslam.models import (
    AbstractMotionModel,
    AcfrUte,
    Bicycle,
    Unicycle,
    motion_model_registry,
    register_motion_model,
    unregister_motion_model,
)

# Every key of the table with a valid value that is not its default (a key added to the table
# must be added here: `test_the_full_example_names_every_key`).
FULL = {
    "format": "jaxslam-log",
    "version": 1,
    "motion": {"model": "acfr_ute", "L": 2.5, "H": 0.5, "a": 1.0, "b": 0.25},
    "sensor": {
        "model": "range_bearing",
        "max_range": 60.0,
        "min_range": 0.5,
        "half_fov": 1.5,
        "bearing_offset": 0.25,
    },
    "noise": {
        "nominal_dt": 0.05,
        "control": {"v": 0.3, "steer": 0.02},
        "observation": {"range": 0.2, "bearing": 0.01},
    },
    "initial_pose": {"t": 1.5, "pose": [1.0, -2.0, 0.5], "std": [0.1, 0.2, 0.03]},
    "filter": {
        "capacity": 50,
        "max_steps": 8,
        "max_dt": 2.0,
        "min_range": 1.0,
        "max_range": 30.0,
        "gate_accept": 3.0,
        "gate_new": 20.0,
    },
    "calibration": {
        "speed_scale": 1.01,
        "speed_bias": 0.02,
        "steering_bias": 0.003,
        "range_bias": -0.1,
    },
    "meta": {"source": "test"},
}
ALIASES = {("sensor", "field_of_view")}  # read-only spellings of another key


def sections():
    """``(path, Section, the FULL object at that path)`` of every section of the table."""
    out = [("", SCHEMA, FULL)]
    for key in SCHEMA.keys:
        if key.section is not None:
            out.append((key.name, key.section, FULL[key.name]))
    return out


def config_from(d, tmp_path) -> LogConfig:
    p = tmp_path / "log.json"
    p.write_text(json.dumps(d))
    return read_log_config(p)


def test_the_full_example_names_every_key():
    for path, sec, obj in sections():
        table = {k.name for k in sec.keys}
        aliases = {k.alias[0] for k in sec.keys if k.alias}
        assert aliases == {a for s, a in ALIASES if s == path}
        assert sec.allowed() == table | aliases
        assert set(obj) == table, path or "top level"


def test_round_trip_through_to_dict(tmp_path):
    cfg = config_from(FULL, tmp_path)
    d = cfg.to_dict()
    again = config_from(d, tmp_path)
    assert again == cfg and again.to_dict() == d
    # every key that fills a field is written, with the value given
    expect = copy.deepcopy(FULL)
    del expect["sensor"]["model"]  # checked, not kept
    assert d == expect
    assert list(d) == [k.name for k in SCHEMA.keys]  # in table order
    assert (cfg.max_range, cfg.min_range, cfg.half_fov, cfg.bearing_offset) == (60, 0.5, 1.5, 0.25)
    assert (cfg.initial_time, cfg.initial_pose, cfg.initial_std) == (
        1.5,
        (1, -2, 0.5),
        (0.1, 0.2, 0.03),
    )
    assert cfg.control_std == (0.3, 0.02) and cfg.obs_std == (0.2, 0.01)
    assert cfg.filter == FULL["filter"] and cfg.meta == FULL["meta"]


def test_defaults_fill_the_fields_and_optional_keys_are_not_written(tmp_path):
    minimal = {k: FULL[k] for k in ("motion", "noise")}
    cfg = config_from(minimal, tmp_path)
    assert (cfg.max_range, cfg.min_range, cfg.half_fov, cfg.bearing_offset) == (
        math.inf,
        0.0,
        math.pi,
        0.0,
    )
    assert cfg.initial_time is None and cfg.filter == {} and cfg.meta == {}
    d = cfg.to_dict()
    assert "filter" not in d and "meta" not in d and "t" not in d["initial_pose"]
    assert d["sensor"]["max_range"] is None  # inf as JSON null, read back as inf
    assert config_from(d, tmp_path) == cfg


def test_field_of_view_is_twice_half_fov(tmp_path):
    d = copy.deepcopy(FULL)
    del d["sensor"]["half_fov"]
    d["sensor"]["field_of_view"] = 2.0
    cfg = config_from(d, tmp_path)
    assert cfg.half_fov == 1.0 and cfg.to_dict()["sensor"]["half_fov"] == 1.0


@pytest.mark.parametrize("path", [p for p, _, _ in sections()] + ["motion"])
def test_an_unknown_key_is_refused_naming_it(path, tmp_path):
    d = copy.deepcopy(FULL)
    (d[path] if path else d)["colour"] = "red"
    name = f"{path}.colour" if path else "colour"
    with pytest.raises(ValueError, match=f"log.json: {name}: unknown") as e:
        config_from(d, tmp_path)
    if path != "motion":  # the motion model's parameters are the registry's
        sec = dict((p, s) for p, s, _ in sections())[path]
        assert all(k in str(e.value) for k in sec.allowed())


def test_config_built_in_code_is_checked_by_the_same_table():
    cfg = LogConfig(
        motion="bicycle",
        motion_params={"wheelbase": 2.0},
        nominal_dt=0.1,
        control_std=(0.1, 0.2),
        obs_std=(0.1, 0.01),
    )
    with pytest.raises(ValueError, match="LogConfig: filter.capacity: must be a positive integer"):
        cfg.replace(filter={"capacity": 0})
    with pytest.raises(ValueError, match=r"LogConfig: initial_pose.std.1: must be >= 0"):
        cfg.replace(initial_std=(0.0, -1.0, 0.0))


# -- the motion-model registry --------------------------------------------------------------------


def test_the_shipped_models_are_registered_in_order():
    reg = motion_model_registry()
    assert list(reg)[:3] == ["bicycle", "unicycle", "acfr_ute"]
    assert reg["bicycle"].model is Bicycle and reg["bicycle"].controls == ("v", "steer")
    assert reg["unicycle"].model is Unicycle and reg["unicycle"].controls == ("v", "omega")
    assert reg["acfr_ute"].model is AcfrUte and reg["acfr_ute"].positive == {"L"}
    with pytest.raises(TypeError):
        reg["x"] = reg["bicycle"]  # a read-only view


@pytest.fixture
def toy():
    """A motion model registered by a test, unregistered afterwards."""

    @register_motion_model(
        "toy_drift", controls=("v", "omega"), params={"gain": 1.0, "lag": None}, positive=("gain",)
    )
    class ToyDrift(AbstractMotionModel):
        """A unicycle whose turn rate is scaled by `gain` (`lag` unused)."""

        gain: float
        lag: float
        control_dim: ClassVar[int] = 2

        def __call__(self, pose, control, dt):
            v, w = control[0], control[1]
            return jnp.stack(
                [
                    pose[0] + v * dt * jnp.cos(pose[2]),
                    pose[1] + v * dt * jnp.sin(pose[2]),
                    pose[2] + self.gain * w * dt,
                ]
            )

    try:
        yield ToyDrift
    finally:
        unregister_motion_model("toy_drift")
    assert "toy_drift" not in motion_model_registry()


def toy_json(**motion):
    d = copy.deepcopy(FULL)
    d["motion"] = {"model": "toy_drift", "lag": 0.5, **motion}
    d["noise"]["control"] = {"v": 0.3, "omega": 0.02}
    return d


def test_a_registered_model_is_read_from_a_log_by_its_name(toy, tmp_path):
    cfg = config_from(toy_json(gain=2.0), tmp_path)
    assert cfg.motion == "toy_drift" and cfg.control_columns == ("v", "omega")
    model = cfg.base_motion_model()
    assert isinstance(model, toy) and (model.gain, model.lag) == (2.0, 0.5)
    assert cfg.motion_model().model.model.model == model  # inside FULL's calibration
    assert cfg.replace(**UNCALIBRATED).motion_model().model == model
    assert config_from(toy_json(), tmp_path).motion_params == {"gain": 1.0, "lag": 0.5}
    with pytest.raises(ValueError, match="motion.lag: missing \\(required by 'toy_drift'\\)"):
        config_from({**toy_json(), "motion": {"model": "toy_drift"}}, tmp_path)
    with pytest.raises(ValueError, match="motion.gain: must be > 0"):
        config_from(toy_json(gain=-1.0), tmp_path)
    with pytest.raises(
        ValueError, match="noise.control: must have exactly the keys \\['v', 'omega'"
    ):
        config_from({**toy_json(), "noise": FULL["noise"]}, tmp_path)
    with pytest.raises(ValueError, match="known: bicycle, unicycle, acfr_ute, toy_drift"):
        config_from({**toy_json(), "motion": {"model": "tank"}}, tmp_path)


def test_a_registered_model_round_trips_a_log_folder(toy, tmp_path):
    cfg = config_from(toy_json(gain=0.5), tmp_path)
    log = Log(
        config=cfg,
        control_t=np.array([1.5, 2.0, 2.5]),
        controls=np.array([[1.0, 0.1], [1.0, 0.2], [1.0, 0.0]]),
        obs_t=np.array([2.0, 2.6]),
        obs=np.array([[5.0, 0.1], [6.0, -0.2]]),
    )
    write_log(tmp_path / "log", log)
    assert (tmp_path / "log" / "controls.csv").read_text().splitlines()[0] == "t,v,omega"
    back = read_log(tmp_path / "log")
    assert back.config == cfg
    np.testing.assert_array_equal(back.controls, log.controls)


def test_registration_is_checked(toy):
    with pytest.raises(ValueError, match="'toy_drift' is already the log name of"):
        register_motion_model("toy_drift", controls=("v", "omega"))(toy)
    with pytest.raises(ValueError, match="takes 2 controls, 1 control columns given"):
        register_motion_model("toy_one", controls=("v",))(toy)
    with pytest.raises(ValueError, match="positive parameters \\['scale'\\]"):
        register_motion_model("toy_two", controls=("v", "w"), positive=("scale",))(toy)
    with pytest.raises(TypeError, match="not an AbstractMotionModel"):
        register_motion_model("toy_three", controls=())(dict)
    assert not {"toy_one", "toy_two", "toy_three"} & set(motion_model_registry())


def test_sections_list_known_keys_as_before():
    """The unknown-key messages list the known keys as the reader always has (sorted, or in
    the documented order for ``noise`` and ``initial_pose``)."""
    known = {p: s.known() for p, s, _ in sections()}
    assert known["noise"] == "nominal_dt, control, observation"
    assert known["initial_pose"] == "t, pose, std"
    assert known[""] == (
        "calibration, filter, format, initial_pose, meta, motion, noise, sensor, version"
    )
    assert known["calibration"] == "speed_scale, speed_bias, steering_bias, range_bias"
    assert known["sensor"] == str(
        sorted(["bearing_offset", "field_of_view", "half_fov", "max_range", "min_range", "model"])
    )
    assert isinstance(SCHEMA, Section)
