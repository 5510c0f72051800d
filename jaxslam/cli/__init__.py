"""The ``jaxslam`` command line (``python -m jaxslam`` or the ``jaxslam`` script).

A subcommand is one module here (``HELP``, ``OUTPUTS``, ``add_arguments``, ``run``) over a job
of `jaxslam.jobs`; the shared options are in `_options`."""

from ._exit import (
    EXIT_BAD_INPUT as EXIT_BAD_INPUT,
    EXIT_FAILED as EXIT_FAILED,
    EXIT_INTERNAL as EXIT_INTERNAL,
    EXIT_OK as EXIT_OK,
)
from ._main import (
    build_parser as build_parser,
    check_output as check_output,
    commands as commands,
    main as main,
)
