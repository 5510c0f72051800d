"""The options several subcommands share, their types (a bad value is an argparse error,
exit code 2, naming the option) and the process-wide setup only the CLI does (CPU devices,
the persistent compilation cache)."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from .. import _names

# -- argument types: a bad value is an argparse error (exit code 2) naming the option ----------

SEED_MAX = 2**63 - 1


def int_in(lo: int, hi: int | None = None, what: str = "an integer"):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v

    return parse


def float_in(lo: float = -math.inf, hi: float = math.inf, *, open_lo=False, what="a number"):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if math.isnan(v) or v < lo or (open_lo and v == lo) or v > hi or math.isinf(v):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v

    return parse


positive_int = int_in(1, what="a positive integer")
nonneg_int = int_in(0, what="an integer >= 0")
seed = int_in(0, SEED_MAX, what="an integer in [0, 2**63 - 1]")
positive_float = float_in(0.0, open_lo=True, what="a finite number > 0")
nonneg_float = float_in(0.0, what="a finite number >= 0")
fraction = float_in(0.0, 1.0, open_lo=True, what="a number in (0, 1]")


def filter_choices(*, simulation: bool = True) -> tuple[str, ...]:
    """The ``--filter`` choices: `jaxslam.filters.filter_names` where the registry is loaded (a
    program that registered a filter of its own before calling `jaxslam.cli.main`), else the
    built-in names, without importing JAX."""
    filters = sys.modules.get("jaxslam.filters")
    if filters is not None:
        return filters.filter_names(simulation=simulation)
    return _names.FILTERS if simulation else _names.LOG_FILTERS


def resampler_choices() -> tuple[str, ...]:
    """The ``--resample`` choices, as `filter_choices`."""
    filters = sys.modules.get("jaxslam.filters")
    return filters.resampler_names() if filters is not None else _names.RESAMPLERS


def scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario (default: the embedded loop)")
    g.add_argument(
        "--scenario",
        metavar="NAME|JSON",
        help="a built-in scenario (loop, circle, figure_eight, stationary) or a JSON file of a "
        "whole scenario (landmarks, waypoints or program, parameters)",
    )
    g.add_argument("--landmarks", metavar="CSV", help="landmark CSV with header x,y")
    g.add_argument("--waypoints", metavar="CSV", help="waypoint CSV with header x,y")
    g.add_argument("--config", metavar="JSON", help="JSON object overriding scenario parameters")
    g.add_argument("--loops", type=positive_int, help="loops of the waypoint list (default 1)")


def scenario_argv(args) -> list[str]:
    """The `scenario_args` options of `args` as a command line (for a subprocess)."""
    argv = []
    for name in ("scenario", "landmarks", "waypoints", "config", "loops"):
        value = getattr(args, name, None)
        if value is not None:
            argv += [f"--{name}", str(value)]
    return argv


def filter_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("filter")
    g.add_argument(
        "--filter",
        default="ekf",
        choices=filter_choices(),
        help="the SLAM filter (default ekf): EKF-SLAM, the iterated EKF, first-estimates "
        "Jacobians (FEJ), Jacobians at the truth (ideal, simulation only), FastSLAM 1.0/2.0",
    )
    g.add_argument(
        "--iterations",
        type=positive_int,
        help="measurement-update iterations of --filter iekf (default 3)",
    )
    g.add_argument(
        "--particles", type=positive_int, default=100, help="FastSLAM particles (default 100)"
    )
    g.add_argument(
        "--resample",
        default="systematic",
        choices=resampler_choices(),
        help="FastSLAM resampling scheme",
    )
    g.add_argument(
        "--resample-threshold",
        type=fraction,
        default=0.75,
        help="resample when N_eff < threshold x particles (default 0.75)",
    )
    g.add_argument(
        "--association",
        default="nn",
        choices=_names.ASSOCIATIONS,
        help="data association: the true ids, nearest neighbour, or joint compatibility branch "
        "and bound (EKFs only) (default nn)",
    )
    g.add_argument("--update", default="batch", choices=_names.UPDATES)
    g.add_argument(
        "--capacity", type=positive_int, help="landmark slots (default: number of landmarks)"
    )
    g.add_argument("--heading-sensor", action="store_true", help="fuse a known heading (0.01 deg)")
    g.add_argument(
        "--inflate-noise", action="store_true", help="filter noise 2Q, 8R (the reference option)"
    )
    g.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    g.add_argument(
        "--blocks",
        type=blocks_arg,
        default=0,
        metavar="K|B1,B2,...",
        help="EKFs: grow the state through K evenly spaced leading blocks of slots (or these "
        "sizes): faster where most slots are empty, K more copies of the epoch to compile "
        "(default 0: the whole state throughout)",
    )


def blocks_arg(text: str):
    if text == "auto":
        return text
    try:
        return int(text) if "," not in text else tuple(int(b) for b in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of blocks or comma-separated block sizes, got {text!r}"
        ) from None


def build_scenario(args):
    """The scenario the options name (`jaxslam.data.scenario_from_options`): the embedded loop
    or the ``--scenario`` (a built-in's name or a whole scenario's JSON), a ``--config`` JSON
    over it, or the ``--landmarks``/``--waypoints`` CSV files."""
    from ..data import scenario_from_options

    if (args.landmarks is None) != (args.waypoints is None):
        raise ValueError("--landmarks and --waypoints go together")
    return scenario_from_options(
        scenario=args.scenario,
        landmarks=args.landmarks,
        waypoints=args.waypoints,
        config=args.config,
        loops=args.loops,
    )


def build_filter(args, scenario):
    """The filter the options name (`jaxslam.filters.make_filter`), on `scenario`."""
    from ..filters import make_filter

    iterations = getattr(args, "iterations", None)
    if iterations is not None and args.filter != "iekf":
        raise ValueError("--iterations goes with --filter iekf")
    ekf = args.filter.startswith("ekf") or args.filter == "iekf"
    if not ekf and getattr(args, "blocks", 0):
        raise ValueError("--blocks is only implemented for the EKFs")
    if not ekf and args.heading_sensor:
        raise ValueError("--heading-sensor is only implemented for the EKFs")
    common = dict(capacity=args.capacity, association=args.association)
    if ekf:
        return make_filter(
            args.filter,
            scenario,
            **common,
            update_mode=args.update,
            heading_sensor=args.heading_sensor,
            blocks=getattr(args, "blocks", 0),
            iterations=iterations,
        )
    return make_filter(
        args.filter,
        scenario,
        **common,
        num_particles=args.particles,
        resample=args.resample,
        resample_threshold=args.resample_threshold,
    )


def filter_noise(args, scenario):
    noise = scenario.noise()
    return noise.scale(control=2.0, obs=8.0) if args.inflate_noise else noise


class Progress:
    def __init__(self, label: str):
        self.label = label
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def __call__(self, done: int, total: int) -> None:
        width = 30
        fill = int(width * done / total)
        el = time.perf_counter() - self.t0
        eta = el / done * (total - done) if done else float("nan")
        msg = (
            f"{self.label} [{'#' * fill}{'.' * (width - fill)}] {done}/{total} runs, "
            f"{el:.1f}s, eta {eta:.1f}s"
        )
        print(
            ("\r" if self.tty else "") + msg,
            end="" if self.tty else "\n",
            file=sys.stderr,
            flush=True,
        )
        if self.tty and done == total:
            print(file=sys.stderr)


def env_int(name: str) -> int | None:
    v = os.environ.get(name)
    if v is None:
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} is not an integer") from None


def cpu_devices_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cpu-devices",
        type=positive_int,
        metavar="N",
        help="on a CPU, split the runs over N devices, one per core (default: the cores this "
        "process may use, os.sched_getaffinity; 1 under --distributed; JAX_NUM_CPU_DEVICES or "
        "XLA_FLAGS=--xla_force_host_platform_device_count, where set, win)",
    )


COMPILE_CACHE_ENV = "JAXSLAM_COMPILE_CACHE"
_CACHE_OFF = ("off", "none", "0", "false", "no", "")
_CACHE_MIN_COMPILE_SECONDS = 0.0  # store every program, the small ones too


def default_compile_cache_dir() -> str:
    """``$XDG_CACHE_HOME/jaxslam/xla`` (``~/.cache/jaxslam/xla`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxslam", "xla")


def compile_cache_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--compile-cache",
        metavar="DIR|off",
        help="JAX's persistent compilation cache: a later process with the same programs loads "
        f"them instead of compiling (default: ${COMPILE_CACHE_ENV}, else JAX's own "
        "JAX_COMPILATION_CACHE_DIR where set, else ~/.cache/jaxslam/xla; 'off' disables it)",
    )


def set_compile_cache(args) -> str | None:
    """Point JAX's persistent compilation cache at the directory the options name (see
    `compile_cache_args`), before anything compiles; returns it, or ``None`` when off. Like
    `set_cpu_devices`, only the CLI sets this global option, never the library.

    The cache is JAX's (``jax.config``'s ``jax_compilation_cache_dir``): an entry is keyed by
    the program, the compile options, the devices and the jax/jaxlib versions, so a changed
    study, device count or install compiles afresh. Every program is stored
    (`_CACHE_MIN_COMPILE_SECONDS`): a replay's set-up and read-outs are some thirty small
    programs of 20-30 ms each, which together cost more than the filter's. Delete the directory
    to empty it."""
    import jax

    setting = args.compile_cache
    if setting is None:
        setting = os.environ.get(COMPILE_CACHE_ENV)
    if setting is None:
        if jax.config.jax_compilation_cache_dir:  # configured through JAX itself
            return jax.config.jax_compilation_cache_dir
        setting = default_compile_cache_dir()
    if setting.strip().lower() in _CACHE_OFF:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.path.abspath(os.path.expanduser(setting))
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:  # e.g. a read-only home: compile every time, say so once
        print(f"jaxslam: no compilation cache at {path} ({e}); compiling afresh", file=sys.stderr)
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_SECONDS)
    return path


def set_cpu_devices(args) -> None:
    """Give JAX one CPU device per core before it starts, so that the commands that split runs
    over devices (montecarlo, bench) use every core: XLA runs a CPU device's program on one
    thread. Only the CLI does this; the library never sets global JAX options. A process
    whose JAX has already started (the CLI called in-process) keeps its devices."""
    import jax

    n = args.cpu_devices
    if n is not None and n < 1:
        raise ValueError(f"--cpu-devices must be >= 1, got {n}")
    if n is None:
        flags = os.environ.get("XLA_FLAGS", "")
        if "JAX_NUM_CPU_DEVICES" in os.environ or "force_host_platform_device_count" in flags:
            return
        if getattr(args, "distributed", False) or getattr(args, "coordinator", None):
            return
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:
        if args.cpu_devices is not None and len(jax.devices("cpu")) != args.cpu_devices:
            raise ValueError(
                f"--cpu-devices {args.cpu_devices}: JAX has already started "
                f"in this process with {len(jax.devices('cpu'))} CPU device(s)"
            ) from None
