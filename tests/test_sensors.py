"""Sensors as users have them: missed detections, false alarms, a minimum range and outliers in
the simulator, with static shapes; the association outcomes measured against the truth."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.filters import DISCARDED, DROPPED, INVALID, NEW
from jaxslam.montecarlo import association_outcomes
from jaxslam.sim import Scenario
from jaxslam.sim._scenario import clutter_slots_for, poisson_tail

jax.config.update("jax_enable_x64", True)

RUNS = 100
SENSOR = dict(
    detection_prob=0.7, clutter_rate=1.5, min_range=1.5, outlier_prob=0.1, outlier_scale=6.0
)


def _runs(scn, runs=RUNS, seed=0):
    data = jax.vmap(lambda k: js.simulate(k, scn))(jr.split(jr.key(seed), runs))
    return jax.tree.map(np.asarray, data.measurements)


def _true_obs(scn):
    """Numpy: the true range and bearing of every landmark at every epoch, and which ones the
    sensor's range, minimum range and field of view let through."""
    S = scn.steps_per_epoch
    P = np.asarray(scn.course_poses)[S::S][: scn.num_epochs]
    d = np.asarray(scn.landmarks)[None] - P[:, None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    b = (np.arctan2(d[..., 1], d[..., 0]) - P[:, None, 2] + np.pi) % (2 * np.pi) - np.pi
    p = scn.params
    vis = (r < p["max_range"]) & (r >= p["min_range"])
    vis &= np.abs(b) < math.radians(p["half_fov_deg"]) if p["half_fov_deg"] < 180 else True
    return r, b, vis


@pytest.fixture(scope="module")
def noisy():
    scn = js.scenarios.circle(**SENSOR)
    return scn, _runs(scn)


def test_detections_and_false_alarms_have_the_configured_rates(noisy):
    scn, m = noisy
    _, _, vis = _true_obs(scn)
    real = m.valid & (m.ids >= 0)
    clutter = m.valid & (m.ids < 0)
    # Every detection is of a visible landmark; each visible one is seen with probability p_d.
    k = np.nonzero(real)
    assert vis[k[1], m.ids[k]].all()
    n_vis = RUNS * vis.sum()
    p_hat = real.sum() / n_vis
    p = SENSOR["detection_prob"]
    assert abs(p_hat - p) < 4 * math.sqrt(p * (1 - p) / n_vis), p_hat
    # A Poisson number of false alarms per scan: its mean and variance are the rate.
    per_scan = clutter.sum(-1).ravel()
    lam, n = SENSOR["clutter_rate"], per_scan.size
    assert abs(per_scan.mean() - lam) < 4 * math.sqrt(lam / n), per_scan.mean()
    assert abs(per_scan.var() - lam) < 0.05 * lam
    # False alarms fill the last slots only, and are uniform in range and bearing.
    assert not clutter[..., : scn.landmark_slots].any()
    zr, zb = m.z[clutter][:, 0], m.z[clutter][:, 1]
    lo, hi = SENSOR["min_range"], scn.params["max_range"]
    assert zr.min() >= lo and zr.max() <= hi
    se = (hi - lo) / math.sqrt(12 * zr.size)
    assert abs(zr.mean() - (lo + hi) / 2) < 4 * se
    assert abs(np.var(zr) - (hi - lo) ** 2 / 12) < 0.05 * (hi - lo) ** 2 / 12
    assert abs(zb.mean()) < 4 * math.pi / math.sqrt(3 * zb.size)
    # The slots hold the draws: the Poisson tail beyond them is below 1e-6 per scan.
    assert (
        scn.clutter_slots == clutter_slots_for(lam) and poisson_tail(lam, scn.clutter_slots) < 1e-6
    )


def test_outliers_inflate_the_noise_of_the_configured_fraction(noisy):
    scn, m = noisy
    r_true, b_true, _ = _true_obs(scn)
    real = m.valid & (m.ids >= 0)
    run, ep, _ = np.nonzero(real)
    ids = m.ids[real]
    e_r = (m.z[real][:, 0] - r_true[ep, ids]) / scn.params["sigma_range"]
    q, s = SENSOR["outlier_prob"], SENSOR["outlier_scale"]
    var = 1 - q + q * s * s  # the mixture's variance in units of sigma^2
    # The variance of a sample variance of this mixture: (E e^4 - var^2) / n, E e^4 = 3(1-q+qs^4).
    se = math.sqrt((3 * (1 - q + q * s**4) - var**2) / e_r.size)
    assert abs(np.mean(e_r**2) - var) < 4 * se, np.mean(e_r**2)
    # Nothing nearer than the minimum range is seen.
    assert r_true[ep, ids].min() >= SENSOR["min_range"]


def test_the_perfect_sensor_is_the_reference_and_its_draws_are_untouched():
    """The perfect sensor sees exactly the visible landmarks; switching on false alarms adds
    slots after them and leaves every landmark detection as it was (its own keys)."""
    base = js.scenarios.circle()
    m0 = _runs(base, runs=4)
    _, _, vis = _true_obs(base)
    assert (m0.valid.sum(-1) == vis.sum(-1)[None]).all()
    cl = js.scenarios.circle(clutter_rate=0.5)
    m1 = _runs(cl, runs=4)
    L = base.max_obs
    assert cl.landmark_slots == L and cl.max_obs == L + cl.clutter_slots
    for a, b in (
        (m0.z, m1.z[..., :L, :]),
        (m0.valid, m1.valid[..., :L]),
        (m0.controls, m1.controls),
    ):
        np.testing.assert_array_equal(a, b)


def test_known_association_ignores_false_alarms():
    """Under known association a false alarm (id -1) updates nothing: the EKF's estimates with
    clutter equal those without it, run by run."""
    base, cl = js.scenarios.circle(loops=1), js.scenarios.circle(loops=1, clutter_rate=1.0)
    params = base.noise()
    out = []
    for scn in (base, cl):
        filt = js.EKFSLAM.from_scenario(scn, association="known")
        m = js.simulate(jr.key(3), scn).measurements
        tr = js.run_filter(filt, params, m)
        out.append(tr)
        assert int(tr.final_state.dropped) == 0
    false_alarms = np.asarray(m.valid) & (np.asarray(m.ids) < 0)
    assert false_alarms.sum() > 50
    assert (np.asarray(out[1].info.assoc)[false_alarms] == DISCARDED).all()
    np.testing.assert_allclose(out[1].pose, out[0].pose, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out[1].pose_cov, out[0].pose_cov, rtol=0, atol=1e-12)


def test_association_outcomes_partition_the_detections():
    """Each case by hand: a re-sighting paired right, paired wrong, discarded, started twice; a
    first sighting started, merged into a landmark, refused for capacity; false alarms
    rejected, paired, started; an empty slot."""
    #              right wrong disc  dup  | new  merge drop | fa-rej fa-pair fa-new | empty
    assoc = [3, 1, DISCARDED, NEW, NEW, 2, DROPPED, DISCARDED, 0, NEW, INVALID]
    expected = [3, 3, 3, 3, NEW, NEW, NEW, INVALID, INVALID, INVALID, INVALID]
    ids = [7, 7, 7, 7, 9, 9, 9, -1, -1, -1, -1]
    valid = [True] * 10 + [False]
    got = association_outcomes(*(jnp.asarray(a) for a in (assoc, expected, valid, ids)))
    got = {k: int(v) for k, v in got.items()}
    assert got == dict(
        assoc_real=7,
        assoc_right=2,
        assoc_wrong=2,
        assoc_missed=3,
        assoc_clutter=3,
        assoc_spurious=2,
    )


def test_a_clutter_study_reports_the_outcomes():
    """NN on a cluttered circle: the summary's fractions are the counts' ratios, correct +
    wrong + missed = 1, and some false alarms start landmarks (they are not near any)."""
    scn = js.scenarios.circle(loops=2, clutter_rate=0.3, detection_prob=0.9)
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    res = js.montecarlo(filt, scn.noise(), scn, runs=8, key=jr.key(0))
    a = res.summary()["association"]
    assert abs(a["correct"] + a["wrong"] + a["missed"] - 1) < 1e-12
    pr = res.per_run
    assert a["false_alarms"] == int(pr["assoc_clutter"].sum()) > 0
    assert a["spurious"] == pr["assoc_spurious"].sum() / pr["assoc_clutter"].sum() > 0.5
    assert a["correct"] > 0.7


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(detection_prob=0.0), "detection_prob"),
        (dict(detection_prob=1.5), "detection_prob must be in"),
        (dict(min_range=40.0), "min_range .* must be below max_range"),
        (dict(outlier_prob=1.0), "outlier_prob must be in"),
        (dict(outlier_scale=0.5), "outlier_scale must be >= 1"),
        (dict(clutter_rate=3.0, clutter_slots=2), "more false alarms than slots"),
        (dict(clutter_slots=3), "clutter_rate is 0"),
        (dict(clutter_rate=1.0, clutter_slots=1.5), "clutter_slots"),
        (dict(clutter_rate=-1.0), "clutter_rate"),
    ],
)
def test_bad_sensor_parameters_are_refused_by_name(kwargs, match):
    wp, lm = js.scenarios.loop_geometry()
    with pytest.raises(ValueError, match=match):
        Scenario.create(lm, wp, **kwargs)
