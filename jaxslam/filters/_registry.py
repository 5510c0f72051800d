"""The filters by name: one table that the CLI, `replay`, `tune` and `montecarlo` read.

A name stands for a filter class and the options that make the variant (``"ekf-fej"`` is
`EKFSLAM` with ``linearization="fej"``). `make_filter` builds one from a scenario (the
simulator's vehicle, sensor and gates) or from explicit models; the CLI's ``--filter`` choices
are `filter_names()`. A new variant is one `register_filter` call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from ._base import AbstractFilter
from ._ekf import EKFSLAM
from ._fastslam import FastSLAM
from ._resampling import RESAMPLERS


@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """A named filter: its class, the fixed options that make the variant, the defaults of
    the options a user may set, and whether it needs the simulation's truth."""

    name: str
    cls: type[AbstractFilter]
    fixed: Mapping[str, Any]
    defaults: Mapping[str, Any]
    description: str
    simulation_only: bool = False


FILTERS: dict[str, FilterSpec] = {}


def register_filter(spec: FilterSpec) -> FilterSpec:
    """Add `spec` to the table under ``spec.name`` (a name may be registered once)."""
    if spec.name in FILTERS:
        raise ValueError(f"a filter named {spec.name!r} is already registered")
    FILTERS[spec.name] = spec
    return spec


def filter_names(*, simulation: bool = True) -> tuple[str, ...]:
    """The registered names; ``simulation=False`` leaves out those that need the truth."""
    return tuple(n for n, s in FILTERS.items() if simulation or not s.simulation_only)


def resampler_names() -> tuple[str, ...]:
    """The names `FastSLAM(resample=...)` takes (`jaxslam.filters.resampling.RESAMPLERS`)."""
    return tuple(RESAMPLERS)


_EKF_OPTIONS = ("association", "update_mode", "heading_sensor", "heading_std", "blocks", "truth")
_FASTSLAM_OPTIONS = (
    "association",
    "num_particles",
    "resample",
    "resample_threshold",
    "resample_gradient",
    "soft_alpha",
)


def _options_of(cls) -> set[str]:
    """The keyword options a registered class takes: the shipped filters' lists (the EKF's
    `iterations` only through a variant's defaults), else its constructor's keywords."""
    if issubclass(cls, EKFSLAM):
        return {*_EKF_OPTIONS, "gate_accept", "gate_new"}
    if issubclass(cls, FastSLAM):
        return {*_FASTSLAM_OPTIONS, "gate_accept", "gate_new"}
    import inspect

    params = inspect.signature(cls.__init__).parameters.values()
    return {p.name for p in params if p.kind == p.KEYWORD_ONLY}


def make_filter(
    name: str,
    scenario=None,
    *,
    motion=None,
    sensor=None,
    capacity: int | None = None,
    **options: Any,
) -> AbstractFilter:
    """The filter registered as `name`.

    **Arguments:**

    - `name`: one of `filter_names()` (``"ekf"``, ``"iekf"``, ``"ekf-fej"``, ``"ekf-ideal"``,
      ``"fastslam1"``, ``"fastslam2"``).
    - `scenario`: a `jaxslam.Scenario`: the filter the reference simulator runs on it
      (``Cls.from_scenario``: its vehicle, sensor, gates and default capacity). Without it,
      give `motion`, `sensor` and `capacity`.
    - `options`: the class's keyword arguments (`EKFSLAM` or `FastSLAM`); an option the named
      filter does not take (``blocks`` for a FastSLAM, ``iterations`` for the EKF) is refused.
      ``None`` values are left at their defaults.

    **Returns:** the filter (an `AbstractFilter`).
    """
    if name not in FILTERS:
        raise ValueError(f"unknown filter {name!r}: choose one of {', '.join(FILTERS)}")
    spec = FILTERS[name]
    options = {k: v for k, v in options.items() if v is not None}
    allowed = set(spec.defaults) | _options_of(spec.cls)
    extra = sorted(set(options) - allowed)
    if extra:
        raise ValueError(f"filter {name!r} does not take {', '.join(extra)}")
    if "truth" in options and not spec.simulation_only:
        raise ValueError(f"filter {name!r} does not take truth")
    if spec.simulation_only and scenario is None and "truth" not in options:
        raise ValueError(f"filter {name!r} needs the truth: build it from a simulated scenario")
    kw = {**spec.defaults, **options, **spec.fixed}
    if scenario is not None:
        return spec.cls.from_scenario(scenario, capacity=capacity, **kw)
    if motion is None or sensor is None or capacity is None:
        raise ValueError(f"make_filter({name!r}): give a scenario, or motion, sensor and capacity")
    return spec.cls(motion, sensor, capacity, **kw)


for _spec in (
    FilterSpec("ekf", EKFSLAM, {}, {}, "EKF-SLAM"),
    FilterSpec("iekf", EKFSLAM, {}, {"iterations": 3}, "the iterated EKF (Gauss-Newton update)"),
    FilterSpec("ekf-fej", EKFSLAM, {"linearization": "fej"}, {}, "first-estimates Jacobians"),
    FilterSpec(
        "ekf-ideal",
        EKFSLAM,
        {"linearization": "ideal"},
        {},
        "Jacobians at the truth (an oracle: simulation only)",
        simulation_only=True,
    ),
    FilterSpec("fastslam1", FastSLAM, {"version": 1}, {}, "FastSLAM 1.0"),
    FilterSpec("fastslam2", FastSLAM, {"version": 2}, {}, "FastSLAM 2.0"),
):
    register_filter(_spec)
del _spec
