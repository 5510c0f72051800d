"""The CLI's exit codes."""

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
"""Exit codes: success; a filter or study that ran and failed; bad arguments or input
(argparse's convention); an internal error (a bug: please report it with the traceback)."""
