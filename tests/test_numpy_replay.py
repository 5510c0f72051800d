"""experiments/numpy_replay.py, the plain-numpy baseline of the small-jobs benchmark, is the
same filter as ``jaxslam replay``: on a simulated log it gives the same pose at every scan and
the same map, to rounding (Victoria Park's first 30 s, the ACFR ute's model with the script's
hand-written Jacobians, are checked in tests/test_victoria.py with its converted log)."""

import pathlib
import sys

import jax
import jax.random as jr
import numpy as np

import jaxslam as js
from jaxslam.data import read_log, simulation_log, write_log
from jaxslam.jobs.replay import ReplayOptions, replay

jax.config.update("jax_enable_x64", True)

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "experiments"))
import numpy_replay  # noqa: E402


def agree_with_numpy_replay(log_dir, seconds):
    cfg, controls, obs = numpy_replay.read(log_dir, seconds)
    x, _, path = numpy_replay.replay(cfg, controls, obs)
    res = replay(read_log(log_dir).head(seconds), ReplayOptions(blocks=0))
    assert path.shape == res.pose.shape  # one row per scan
    np.testing.assert_allclose(path[:, :2], res.pose[:, :2], rtol=0, atol=1e-8)
    np.testing.assert_allclose(js.wrap_angle(path[:, 2] - res.pose[:, 2]), 0.0, atol=1e-9)
    mapped = res.map_mean[res.map_active.astype(bool)]
    assert len(mapped) == (len(x) - 3) // 2 > 5
    np.testing.assert_allclose(x[3:].reshape(-1, 2), mapped, rtol=0, atol=1e-8)


def test_same_filter_on_a_simulated_log(tmp_path):
    scn = js.scenarios.loop()
    write_log(tmp_path / "log", simulation_log(scn, js.simulate(jr.key(3), scn)))
    agree_with_numpy_replay(tmp_path / "log", 40.0)
