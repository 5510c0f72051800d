"""`jaxslam.bench` as a package: its public names, the EKF option its autodiff gradient modes use,
and the scenario options its fresh-process probe reads (nothing here compiles a filter)."""

import json

import numpy as np
import pytest

import jaxslam as js
from jaxslam import bench
from jaxslam.data import scenario_from_options


def test_public_names():
    assert sorted(bench.__all__) == [
        "GRADIENT_MODES",
        "KnownMapEKF",
        "capacity_row",
        "dynamax_rates",
        "fresh_process_compile",
        "gradient_cost",
        "gradient_table",
        "montecarlo_rates",
        "pass_bandwidth",
    ]
    assert all(callable(getattr(bench, n)) for n in bench.__all__ if n != "GRADIENT_MODES")
    assert [rules for _, rules in bench.GRADIENT_MODES.values()] == [True, False, True, True, False]


def test_reverse_mode_option():
    """``reverse_mode="autodiff"``: a run set up for reverse mode keeps the plain kernels (JAX
    differentiates them); the default turns the hand-written reverse rules on."""
    scn = js.scenarios.loop()
    rules = js.EKFSLAM.from_scenario(scn)
    assert rules.reverse_mode == "rules" and not rules.reverse_kernels
    assert rules.for_reverse_mode().reverse_kernels
    plain = js.EKFSLAM.from_scenario(scn, reverse_mode="autodiff")
    assert plain.for_reverse_mode() is plain and not plain.reverse_kernels
    with pytest.raises(ValueError, match="reverse_mode must be one of"):
        js.EKFSLAM.from_scenario(scn, reverse_mode="never")


def test_scenario_options(tmp_path):
    loop = js.scenarios.loop()
    assert scenario_from_options().config == loop.config
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"speed": 2.0}))
    s = scenario_from_options(config=cfg, loops=2)
    assert s.config == js.scenarios.loop(speed=2.0, loops=2).config
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg.write_text(json.dumps({"landmarks": lm.tolist(), "waypoints": wp.tolist()}))
    np.testing.assert_array_equal(scenario_from_options(config=cfg).landmarks, lm)
    for name, a in (("lm.csv", lm), ("wp.csv", wp)):
        (tmp_path / name).write_text(
            "x,y\n" + "\n".join(f"{float(x)!r},{float(y)!r}" for x, y in a)
        )
    s = scenario_from_options(landmarks=tmp_path / "lm.csv", waypoints=tmp_path / "wp.csv")
    np.testing.assert_array_equal(s.landmarks, lm)
    with pytest.raises(ValueError, match="landmarks and waypoints go together"):
        scenario_from_options(landmarks=tmp_path / "lm.csv")
    with pytest.raises(ValueError, match="given both in the config and as CSV"):
        scenario_from_options(
            landmarks=tmp_path / "lm.csv", waypoints=tmp_path / "wp.csv", config=cfg
        )
