"""The filter registry (`jaxslam.filters.make_filter`): names build the class with the variant's
options, options a filter does not take are refused by name, and a registered class of one's
own is built with its constructor's keywords."""

import jax
import pytest

import jaxslam as js
from jaxslam.filters import FILTERS, FilterSpec, make_filter, register_filter

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def scn():
    return js.scenarios.loop()


@pytest.mark.parametrize(
    "name, cls, attrs",
    [
        ("ekf", js.EKFSLAM, {"iterations": 1}),
        ("iekf", js.EKFSLAM, {"iterations": 3}),
        ("ekf-fej", js.EKFSLAM, {"iterations": 1}),
        ("ekf-ideal", js.EKFSLAM, {"iterations": 1}),
        ("fastslam1", js.FastSLAM, {"version": 1}),
        ("fastslam2", js.FastSLAM, {"version": 2}),
    ],
)
def test_each_name_builds_its_variant(scn, name, cls, attrs):
    f = make_filter(name, scn, association="known")
    assert type(f) is cls and isinstance(f.association, js.filters.Known)
    assert f.capacity == scn.num_landmarks  # from_scenario's default for known association
    for k, v in attrs.items():
        assert getattr(f, k) == v, k
    if cls is js.EKFSLAM:
        want = {"ekf": "standard", "iekf": "standard", "ekf-fej": "fej", "ekf-ideal": "ideal"}
        assert f.linearization.name == want[name]
        assert (f.truth is not None) == (name == "ekf-ideal")


def test_explicit_models_and_the_refusals(scn):
    f = make_filter("fastslam2", motion=scn.motion_model(), sensor=scn.sensor(), capacity=7)
    assert f.capacity == 7 and f.num_particles == 100
    assert make_filter("iekf", scn, iterations=5).iterations == 5
    with pytest.raises(ValueError, match="unknown filter 'ukf'"):
        make_filter("ukf", scn)
    with pytest.raises(ValueError, match="filter 'fastslam1' does not take blocks"):
        make_filter("fastslam1", scn, blocks=3)
    with pytest.raises(ValueError, match="filter 'ekf' does not take iterations"):
        make_filter("ekf", scn, iterations=2)
    with pytest.raises(ValueError, match="needs the truth"):
        make_filter("ekf-ideal", motion=scn.motion_model(), sensor=scn.sensor(), capacity=5)
    with pytest.raises(ValueError, match="give a scenario, or motion, sensor and capacity"):
        make_filter("ekf", motion=scn.motion_model())
    with pytest.raises(ValueError, match="already registered"):
        register_filter(FilterSpec("ekf", js.EKFSLAM, {}, {}, "again"))


def test_a_class_of_ones_own_takes_its_constructor_keywords(scn):
    class Own:
        def __init__(self, motion, sensor, capacity, *, spread=1.0):
            self.motion, self.sensor, self.capacity, self.spread = motion, sensor, capacity, spread

        @classmethod
        def from_scenario(cls, scenario, capacity=None, **kw):
            return cls(scenario.motion_model(), scenario.sensor(), capacity or 3, **kw)

    register_filter(FilterSpec("own", Own, {}, {"spread": 2.0}, "a filter of one's own"))
    try:
        assert make_filter("own", scn).spread == 2.0
        assert make_filter("own", scn, spread=4.0).spread == 4.0
        with pytest.raises(ValueError, match="filter 'own' does not take association"):
            make_filter("own", scn, association="nn")
        assert "own" in js.filters.filter_names()
    finally:
        del FILTERS["own"]
    assert "own" not in js.filters.filter_names()


def test_the_command_lines_names_are_the_registries():
    """`jaxslam._names` (the CLI's choices before JAX loads) lists what the registries hold."""
    from jaxslam import _names
    from jaxslam.jobs import tune

    assert tuple(FILTERS) == _names.FILTERS
    assert js.filters.filter_names(simulation=False) == _names.LOG_FILTERS
    assert tuple(js.filters.RESAMPLERS) == _names.RESAMPLERS
    assert tuple(js.filters.ASSOCIATIONS) == _names.ASSOCIATIONS
    assert tuple(tune.SOLVERS) == _names.SOLVERS
