"""The ``jaxslam`` command line. Each subcommand is one public module of this package with
``HELP`` (and optionally ``DESCRIPTION`` and ``ORDER``, its place in the help), ``OUTPUTS``
(the paths it writes, checked before any work), ``add_arguments(parser)`` and
``run(args) -> exit code``: a new subcommand is one new file, found by `commands`."""

from __future__ import annotations

import importlib
import os
import sys

from . import _options
from ._exit import EXIT_BAD_INPUT, EXIT_INTERNAL


def commands() -> dict[str, object]:
    """The subcommand modules by name, in their ``ORDER`` (then by name)."""
    import pkgutil

    here = os.path.dirname(__file__)
    mods = [
        importlib.import_module(f"{__package__}.{m.name}")
        for m in pkgutil.iter_modules([here])
        if not m.name.startswith("_")
    ]
    mods.sort(key=lambda m: (getattr(m, "ORDER", 100), m.__name__))
    return {m.__name__.rsplit(".", 1)[1]: m for m in mods}


def build_parser():
    import argparse

    p = argparse.ArgumentParser(
        prog="jaxslam",
        description="jaxslam: EKF-SLAM and FastSLAM, Monte Carlo studies, log replay, tuning.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name, cmd in commands().items():
        sp = sub.add_parser(name, help=cmd.HELP, description=getattr(cmd, "DESCRIPTION", None))
        cmd.add_arguments(sp)
        sp.set_defaults(func=cmd.run, outputs=cmd.OUTPUTS)
    return p


def check_output(path: str, kind: str, option: str = "output") -> None:
    """Refuse, before any work, an output `path` that cannot be written: a folder (`kind`
    ``"dir"``) that is an existing file, a file that is an existing folder, or a place this
    process may not write (permissions, a read-only file system)."""
    path = os.fspath(path)
    if os.path.lexists(path):
        if kind == "dir" and not os.path.isdir(path):
            raise ValueError(f"{option} {path}: an existing file, not a folder")
        if kind == "file" and os.path.isdir(path):
            raise ValueError(f"{option} {path}: an existing folder, not a file")
        if kind == "file" and not os.path.exists(path):
            raise ValueError(f"{option} {path}: a broken symbolic link")
    where = os.path.abspath(path) if kind == "dir" else os.path.dirname(os.path.abspath(path))
    while not os.path.exists(where):  # the nearest folder that exists
        parent = os.path.dirname(where)
        if parent == where:
            break
        where = parent
    if not os.path.isdir(where):
        raise ValueError(f"{option} {path}: {where} is a file, not a folder")
    if not os.access(where, os.W_OK | os.X_OK):
        raise ValueError(
            f"{option} {path}: cannot write in {where} (permissions or a read-only file system)"
        )


def main(argv: list[str] | None = None) -> int:
    """Run ``jaxslam ARGV`` (default ``sys.argv[1:]``) and return its exit code (`EXIT_OK`,
    `EXIT_FAILED`, `EXIT_BAD_INPUT`, `EXIT_INTERNAL`; 130 when interrupted)."""
    args = build_parser().parse_args(argv)
    try:
        for attr, kind, option in args.outputs:
            if getattr(args, attr, None) is not None:
                check_output(getattr(args, attr), kind, option)
        import jax

        if not getattr(args, "float32", False):
            jax.config.update("jax_enable_x64", True)
        if hasattr(args, "cpu_devices"):
            _options.set_cpu_devices(args)
        if hasattr(args, "compile_cache"):
            _options.set_compile_cache(args)
        return args.func(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"jaxslam: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(
            "jaxslam: interrupted (finished chunks are kept: --resume continues)", file=sys.stderr
        )
        return 130
    except Exception:  # noqa: BLE001 - anything else is a bug of ours
        import traceback

        traceback.print_exc()
        print(
            "jaxslam: internal error (exit code 3): the traceback above is a bug, please report it",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
