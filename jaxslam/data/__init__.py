"""Loaders for data a user brings: each takes a path."""

from ._csv import read_xy_csv as read_xy_csv
from ._log import (
    Log as Log,
    LogConfig as LogConfig,
    LogEpochs as LogEpochs,
    log_epochs as log_epochs,
    read_log as read_log,
    read_log_config as read_log_config,
    simulation_log as simulation_log,
    validate_log as validate_log,
    write_log as write_log,
)
from ._victoria import victoria_park_log as victoria_park_log
from ._webmap import load_scenario as load_scenario, load_webmap as load_webmap
