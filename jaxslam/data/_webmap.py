"""Scenarios from files: landmark and waypoint CSVs, the reference example map, a study's
scenario options."""

from __future__ import annotations

import os

from ..sim import Scenario
from ._csv import read_xy_csv


def load_scenario(landmarks: str | os.PathLike, waypoints: str | os.PathLike, **params) -> Scenario:
    """A `Scenario` from a landmark CSV and a waypoint CSV (header ``x,y``), with the reference
    simulator's parameters overridable by keyword."""
    return Scenario.create(read_xy_csv(landmarks), read_xy_csv(waypoints), **params)


def load_webmap(folder: str | os.PathLike, **params) -> Scenario:
    """The reference simulator's example map (Bailey & Nieto's ``example_webmap``) from a folder
    holding ``landmarks.csv`` and ``waypoints.csv`` (e.g. ``../shared/data/bailey_webmap``)."""
    folder = os.fspath(folder)
    return load_scenario(
        os.path.join(folder, "landmarks.csv"), os.path.join(folder, "waypoints.csv"), **params
    )


def scenario_from_options(
    *,
    scenario: str | os.PathLike | None = None,
    landmarks: str | os.PathLike | None = None,
    waypoints: str | os.PathLike | None = None,
    config: str | os.PathLike | None = None,
    loops: int | None = None,
) -> Scenario:
    """The scenario a study's scenario options name: the embedded loop
    (`jaxslam.scenarios.loop`) or `scenario` (a built-in's name, `jaxslam.scenarios.BUILT_IN`,
    or the path of a JSON object of a whole scenario, `Scenario.from_dict`'s form), a JSON
    object of parameters over it (`config`, a path; it may give its own ``landmarks`` and
    ``waypoints``), or the `landmarks` and `waypoints` CSV files (with `config`'s parameters);
    `loops` repeats the waypoint list (or the control program)."""
    from .. import scenarios
    from .._text import read_json_object

    overrides = dict(read_json_object(config)) if config else {}
    if loops is not None:
        overrides["loops"] = loops
    if (landmarks is None) != (waypoints is None):
        raise ValueError("scenario_from_options: landmarks and waypoints go together")
    if scenario is not None:
        if landmarks is not None:
            raise ValueError(
                "scenario_from_options: a scenario and landmark/waypoint files are two "
                "scenarios: give one"
            )
        text = os.fspath(scenario)
        if text in scenarios.BUILT_IN:
            base = scenarios.by_name(text)
        elif text.endswith(".json") or os.path.exists(text):
            base = Scenario.from_dict(read_json_object(text))
        else:
            raise ValueError(
                f"unknown scenario {text!r}: neither a built-in ({', '.join(scenarios.BUILT_IN)}) "
                "nor a JSON file"
            )
        return base.replace(**overrides) if overrides else base
    if landmarks:
        if "landmarks" in overrides or "waypoints" in overrides:
            raise ValueError(
                "scenario_from_options: landmarks/waypoints given both in the config and as CSV"
            )
        return load_scenario(landmarks, waypoints, **overrides)
    if "landmarks" in overrides or "waypoints" in overrides:
        return Scenario.from_dict({**scenarios.loop().config, **overrides})
    return scenarios.loop(**overrides)
