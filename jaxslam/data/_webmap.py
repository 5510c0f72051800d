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
