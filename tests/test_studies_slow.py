"""Long Monte Carlo studies (slow tier: ``pytest -m slow``)."""

import jax.random as jr
import numpy as np
import pytest

import jaxslam as js

pytestmark = pytest.mark.slow


def test_ekf_slam_becomes_overconfident_over_two_loops(webmap_dir):
    """Published behaviour (Bailey et al. 2006): consistent at first, over-confident later; a
    heading sensor keeps it consistent for long."""
    scn = js.data.load_webmap(webmap_dir, loops=2)
    runs = 50
    plain = js.montecarlo(
        js.EKFSLAM.from_scenario(scn, association="known"),
        scn.noise(),
        scn,
        runs=runs,
        key=jr.key(0),
    )
    lo, hi = plain.band()
    a = plain.anees_pose
    first_minute = a[:300]
    assert np.mean((first_minute >= lo) & (first_minute <= hi)) > 0.7
    assert np.mean(a[-500:]) > hi, "EKF-SLAM should be over-confident by the end of two loops"
    hs = js.montecarlo(
        js.EKFSLAM.from_scenario(scn, association="known", heading_sensor=True),
        scn.noise(),
        scn,
        runs=runs,
        key=jr.key(0),
    )
    assert np.mean(hs.anees_pose[-500:]) < np.mean(a[-500:])
    assert plain.failed_runs == 0 and hs.failed_runs == 0
