"""Loaders for data a user brings: each takes a path."""

from ._csv import read_xy_csv as read_xy_csv
from ._epochs import LogEpochs as LogEpochs, log_epochs as log_epochs
from ._log import (
    Log as Log,
    read_log as read_log,
    validate_log as validate_log,
    write_log as write_log,
)
from ._log_config import LogConfig as LogConfig, read_log_config as read_log_config
from ._simlog import simulation_log as simulation_log
from ._victoria import victoria_park_log as victoria_park_log
from ._webmap import (
    load_scenario as load_scenario,
    load_webmap as load_webmap,
    scenario_from_options as scenario_from_options,
)
