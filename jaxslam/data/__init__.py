"""Loaders for data a user brings: each takes a path."""

from ._csv import read_xy_csv as read_xy_csv
from ._webmap import load_scenario as load_scenario, load_webmap as load_webmap
