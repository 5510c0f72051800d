"""The ``jaxslam`` command line: ``montecarlo`` (the main job), ``simulate``, ``filter``."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from ._text import INT_ID_MAX

# EKF-SLAM variants (SLAM_REFERENCE §6) and the particle filters.
EKF_VARIANTS = {
    "ekf": {},
    "iekf": {},  # + iterations
    "ekf-fej": {"linearization": "fej"},
    "ekf-ideal": {"linearization": "ideal"},
}
FILTERS = [*EKF_VARIANTS, "fastslam1", "fastslam2"]


# -- argument types: a bad value is an argparse error (exit code 2) naming the option ----------

SEED_MAX = 2**63 - 1


def _int_in(lo: int, hi: int | None = None, what: str = "an integer"):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v

    return parse


def _float_in(lo: float = -math.inf, hi: float = math.inf, *, open_lo=False, what="a number"):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if math.isnan(v) or v < lo or (open_lo and v == lo) or v > hi or math.isinf(v):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return v

    return parse


_positive_int = _int_in(1, what="a positive integer")
_nonneg_int = _int_in(0, what="an integer >= 0")
_seed = _int_in(0, SEED_MAX, what="an integer in [0, 2**63 - 1]")
_positive_float = _float_in(0.0, open_lo=True, what="a finite number > 0")
_nonneg_float = _float_in(0.0, what="a finite number >= 0")
_fraction = _float_in(0.0, 1.0, open_lo=True, what="a number in (0, 1]")


def _scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario (default: the embedded loop)")
    g.add_argument("--landmarks", metavar="CSV", help="landmark CSV with header x,y")
    g.add_argument("--waypoints", metavar="CSV", help="waypoint CSV with header x,y")
    g.add_argument("--config", metavar="JSON", help="JSON object overriding scenario parameters")
    g.add_argument("--loops", type=_positive_int, help="loops of the waypoint list (default 1)")


def _scenario_argv(args) -> list[str]:
    """The `_scenario_args` options of `args` as a command line (for a subprocess)."""
    argv = []
    for name in ("landmarks", "waypoints", "config", "loops"):
        value = getattr(args, name, None)
        if value is not None:
            argv += [f"--{name}", str(value)]
    return argv


def _filter_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("filter")
    g.add_argument(
        "--filter",
        default="ekf",
        choices=FILTERS,
        help="the SLAM filter (default ekf): EKF-SLAM, the iterated EKF, first-estimates "
        "Jacobians (FEJ), Jacobians at the truth (ideal, simulation only), FastSLAM 1.0/2.0",
    )
    g.add_argument(
        "--iterations",
        type=_positive_int,
        help="measurement-update iterations of --filter iekf (default 3)",
    )
    g.add_argument(
        "--particles", type=_positive_int, default=100, help="FastSLAM particles (default 100)"
    )
    g.add_argument(
        "--resample",
        default="systematic",
        choices=["systematic", "stratified", "multinomial", "residual"],
        help="FastSLAM resampling scheme",
    )
    g.add_argument(
        "--resample-threshold",
        type=_fraction,
        default=0.75,
        help="resample when N_eff < threshold x particles (default 0.75)",
    )
    g.add_argument("--association", default="nn", choices=["known", "nn"])
    g.add_argument("--update", default="batch", choices=["batch", "sequential"])
    g.add_argument(
        "--capacity", type=_positive_int, help="landmark slots (default: number of landmarks)"
    )
    g.add_argument("--heading-sensor", action="store_true", help="fuse a known heading (0.01 deg)")
    g.add_argument(
        "--inflate-noise", action="store_true", help="filter noise 2Q, 8R (the reference option)"
    )
    g.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    g.add_argument(
        "--blocks",
        type=_blocks_arg,
        default=0,
        metavar="K|B1,B2,...",
        help="EKFs: grow the state through K evenly spaced leading blocks of slots (or these "
        "sizes): faster where most slots are empty, K more copies of the epoch to compile "
        "(default 0: the whole state throughout)",
    )


def _blocks_arg(text: str):
    if text == "auto":
        return text
    try:
        return int(text) if "," not in text else tuple(int(b) for b in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of blocks or comma-separated block sizes, got {text!r}"
        ) from None


def _build_scenario(args):
    from . import scenarios
    from .data import load_scenario
    from .sim import Scenario
    from .sim._scenario import read_json_object

    overrides = {}
    if args.config:
        overrides.update(read_json_object(args.config))
    if args.loops is not None:
        overrides["loops"] = args.loops
    if (args.landmarks is None) != (args.waypoints is None):
        raise ValueError("--landmarks and --waypoints go together")
    if args.landmarks:
        lm = overrides.pop("landmarks", None)
        wp = overrides.pop("waypoints", None)
        if lm is not None or wp is not None:
            raise ValueError("landmarks/waypoints given both in --config and as CSV")
        return load_scenario(args.landmarks, args.waypoints, **overrides)
    if "landmarks" in overrides or "waypoints" in overrides:
        return Scenario.from_dict({**scenarios.loop().config, **overrides})
    return scenarios.loop(**overrides)


def _build_filter(args, scenario):
    from .filters import EKFSLAM, FastSLAM

    iterations = getattr(args, "iterations", None)
    if iterations is not None and args.filter != "iekf":
        raise ValueError("--iterations goes with --filter iekf")
    if args.filter in EKF_VARIANTS:
        kw = dict(EKF_VARIANTS[args.filter])
        if args.filter == "iekf":
            kw["iterations"] = 3 if iterations is None else iterations
        return EKFSLAM.from_scenario(
            scenario,
            capacity=args.capacity,
            association=args.association,
            update_mode=args.update,
            heading_sensor=args.heading_sensor,
            blocks=getattr(args, "blocks", 0),
            **kw,
        )
    if getattr(args, "blocks", 0):
        raise ValueError("--blocks is only implemented for the EKFs")
    if args.heading_sensor:
        raise ValueError("--heading-sensor is only implemented for the EKFs")
    return FastSLAM.from_scenario(
        scenario,
        capacity=args.capacity,
        num_particles=args.particles,
        version=1 if args.filter == "fastslam1" else 2,
        association=args.association,
        resample=args.resample,
        resample_threshold=args.resample_threshold,
    )


def _filter_noise(args, scenario):
    noise = scenario.noise()
    return noise.scale(control=2.0, obs=8.0) if args.inflate_noise else noise


class _Progress:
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


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    if v is None:
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} is not an integer") from None


def _cpu_devices_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cpu-devices",
        type=_positive_int,
        metavar="N",
        help="on a CPU, split the runs over N devices, one per core (default: the cores this "
        "process may use, os.sched_getaffinity; 1 under --distributed; JAX_NUM_CPU_DEVICES or "
        "XLA_FLAGS=--xla_force_host_platform_device_count, where set, win)",
    )


COMPILE_CACHE_ENV = "JAXSLAM_COMPILE_CACHE"
_CACHE_OFF = ("off", "none", "0", "false", "no", "")
_CACHE_MIN_COMPILE_SECONDS = 0.5  # quicker programs are not stored


def default_compile_cache_dir() -> str:
    """``$XDG_CACHE_HOME/jaxslam/xla`` (``~/.cache/jaxslam/xla`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxslam", "xla")


def _compile_cache_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--compile-cache",
        metavar="DIR|off",
        help="JAX's persistent compilation cache: a later process with the same programs loads "
        f"them instead of compiling (default: ${COMPILE_CACHE_ENV}, else JAX's own "
        "JAX_COMPILATION_CACHE_DIR where set, else ~/.cache/jaxslam/xla; 'off' disables it)",
    )


def _set_compile_cache(args) -> str | None:
    """Point JAX's persistent compilation cache at the directory the options name (see
    `_compile_cache_args`), before anything compiles; returns it, or ``None`` when off. Like
    `_set_cpu_devices`, only the CLI sets this global option, never the library.

    The cache is JAX's (``jax.config``'s ``jax_compilation_cache_dir``): an entry is keyed by
    the program, the compile options, the devices and the jax/jaxlib versions, so a changed
    study, device count or install compiles afresh. Programs that compile in under
    `_CACHE_MIN_COMPILE_SECONDS` are not stored. Delete the directory to empty it."""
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


def _set_cpu_devices(args) -> None:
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


def cmd_montecarlo(args) -> int:
    import jax.random as jr

    from . import __version__, plot
    from ._io import write_json, write_npz
    from .montecarlo import montecarlo

    if args.runs < 1:
        raise ValueError(f"--runs must be >= 1, got {args.runs}")
    import jax

    if args.distributed or args.coordinator:
        env = os.environ
        kw = {
            k: v
            for k, v in dict(
                coordinator_address=args.coordinator or env.get("JAX_COORDINATOR_ADDRESS"),
                num_processes=args.num_processes
                if args.num_processes is not None
                else _env_int("JAX_NUM_PROCESSES"),
                process_id=args.process_id
                if args.process_id is not None
                else _env_int("JAX_PROCESS_ID"),
            ).items()
            if v is not None
        }
        jax.distributed.initialize(**kw)
    lead = jax.process_index() == 0
    checkpoint = args.checkpoint or os.path.join(args.out, "chunks")
    scenario = _build_scenario(args)
    filt = _build_filter(args, scenario)
    params = _filter_noise(args, scenario)
    res = montecarlo(
        filt,
        params,
        scenario,
        runs=args.runs,
        key=jr.key(args.seed),
        chunk_size=args.chunk_size,
        progress=None if (args.quiet or not lead) else _Progress("montecarlo"),
        checkpoint_dir=checkpoint,
        resume=args.resume,
        overwrite=args.overwrite,
    )
    if not lead:  # process 0 writes the outputs
        return 0
    summary = {
        "jaxslam_version": __version__,
        "command": "montecarlo",
        "filter": args.filter,
        **(
            {
                "particles": args.particles,
                "resample": args.resample,
                "resample_threshold": args.resample_threshold,
            }
            if args.filter.startswith("fastslam")
            else {}
        ),
        **({"iterations": filt.iterations} if args.filter == "iekf" else {}),
        "association": args.association,
        "update": args.update,
        "heading_sensor": args.heading_sensor,
        "inflate_noise": args.inflate_noise,
        "seed": args.seed,
        "dtype": "float32" if args.float32 else "float64",
        "scenario": scenario.config,
        "processes": jax.process_count(),
        "filter_noise_std": {
            "control": np.asarray(params.control_std).tolist(),
            "obs": np.asarray(params.obs_std).tolist(),
        },
        **res.summary(),
    }
    out = args.out
    os.makedirs(out, exist_ok=True)
    write_json(os.path.join(out, "summary.json"), summary)
    ex = res.example
    write_npz(
        os.path.join(out, "results.npz"),
        times=res.times,
        anees_pose=res.anees_pose,
        anees_position=res.anees_position,
        nees_band=np.asarray(res.band(3)),
        rmse_position=res.rmse_position,
        rmse_heading=res.rmse_heading,
        **{f"run_{k}": np.asarray(v) for k, v in res.per_run.items()},
        **{f"example_{k}": np.asarray(v) for k, v in ex.items()},
    )
    plot.nees(
        res.times,
        res.anees_pose,
        res.band(3),
        os.path.join(out, "nees.png"),
        title=f"Average pose NEES, {res.good_runs} runs ({args.filter}, {args.association})",
    )
    plot.slam_map(
        os.path.join(out, "map.png"),
        true_landmarks=np.asarray(scenario.landmarks),
        est_means=ex["map_mean"],
        est_covs=ex["map_cov"],
        est_active=ex["map_active"],
        true_path=ex["truth"],
        est_path=ex["pose"],
        title="Run 0: true and estimated map and path",
    )
    s = summary

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    print(
        f"{s['runs']} runs x {s['epochs']} epochs: ANEES(pose) mean {fmt(s['anees_pose'], '.3g')}"
        f", median {fmt(s['anees_pose_median'], '.3f')}, degenerate covariance in "
        f"{fmt(s['nees_degenerate_fraction'] and 100 * s['nees_degenerate_fraction'], '.2g')}% "
        f"of run-epochs (band {s['nees_band'][0]:.3f}..{s['nees_band'][1]:.3f}, "
        f"{fmt(s['fraction_inside_band'] and 100 * s['fraction_inside_band'], '.1f')}% of epochs "
        f"inside), RMSE pos {fmt(s['rmse_position'], '.3f')} m, heading "
        f"{fmt(s['rmse_heading'] and math.degrees(s['rmse_heading']), '.3f')} deg, ATE "
        f"{fmt(s['ate'], '.3f')} m, failed "
        f"{s['failed_runs']}; compile {s['compile_seconds']:.1f} s, run {s['run_seconds']:.1f} s "
        f"on {s['devices']} {jax.devices()[0].platform.upper()} device(s) "
        f"({fmt(s['run_epochs_per_second'], '.0f')} run-epochs/s, {s['resumed_runs']} runs "
        f"resumed). -> {out}/"
    )
    failed = s["failed_runs"] / s["runs"]
    if failed > args.max_failed:
        print(
            f"jaxslam: study failed: {s['failed_runs']} of {s['runs']} runs failed "
            f"({', '.join(s['failure_reasons'])}), more than --max-failed {args.max_failed:g}",
            file=sys.stderr,
        )
        return EXIT_FAILED
    return EXIT_OK


def cmd_simulate(args) -> int:
    import jax.random as jr

    from ._io import write_npz
    from .sim import simulate

    scenario = _build_scenario(args)
    d = simulate(jr.key(args.seed), scenario)
    m, t = d.measurements, d.truth
    write_npz(
        args.out,
        controls=np.asarray(m.controls),
        dt=np.asarray(m.dt),
        z=np.asarray(m.z),
        valid=np.asarray(m.valid),
        ids=np.asarray(m.ids),
        heading=np.asarray(m.heading),
        t=np.asarray(t.t),
        truth_pose=np.asarray(t.pose),
        landmarks=np.asarray(scenario.landmarks),
        start_pose=np.asarray(scenario.params["start_pose"]),
    )
    dest = args.out
    if args.log is not None:
        from .data import simulation_log, validate_log, write_log

        write_log(args.log, simulation_log(scenario, d))
        validate_log(args.log)
        dest += f" and the log folder {args.log}"
    print(
        f"simulated {scenario.num_epochs} epochs ({scenario.num_epochs * scenario.steps_per_epoch} steps) -> {dest}"
    )
    return 0


def load_measurements_npz(path: str):
    """Read a measurements ``.npz`` (the keys `jaxslam simulate` writes), checking every array."""
    import jax.numpy as jnp

    from .sim import Measurements

    if not os.path.lexists(path):
        raise FileNotFoundError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, not an .npz file")
    f = {}
    try:
        with open(path, "rb") as fh:  # closed even if np.load fails
            z = np.load(fh)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single array (.npy), not an .npz archive of named arrays")
            with z:
                for k in z.files:
                    try:
                        f[k] = z[k]
                    except Exception as e:  # noqa: BLE001 - e.g. an object array
                        raise ValueError(f"array `{k}` cannot be read: {e}") from None
    except Exception as e:  # noqa: BLE001 - a zero-length, truncated or foreign file
        raise ValueError(f"{path}: not a readable .npz file ({e})") from None
    for k in ("controls", "z", "valid", "dt"):
        if k not in f:
            raise ValueError(f"{path}: missing array `{k}`")

    def floats(k):
        a = f[k]
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{path}: `{k}` must be numbers, got dtype {a.dtype}")
        return np.asarray(a, dtype=float)

    controls, z, dt = floats("controls"), floats("z"), floats("dt")
    valid = f["valid"]
    if controls.ndim != 3 or controls.shape[2] != 2:
        raise ValueError(f"{path}: `controls` must be (K, S, 2), got {controls.shape}")
    K, S = controls.shape[:2]
    if z.ndim != 3 or z.shape[2] != 2 or z.shape[0] != K:
        raise ValueError(f"{path}: `z` must be (K={K}, M, 2), got {z.shape}")
    if valid.shape != z.shape[:2]:
        raise ValueError(f"{path}: `valid` must be {z.shape[:2]}, got {valid.shape}")
    if valid.dtype != np.bool_ and not (
        np.issubdtype(valid.dtype, np.integer) and np.isin(valid, (0, 1)).all()
    ):
        raise ValueError(f"{path}: `valid` must be boolean (or 0/1), got dtype {valid.dtype}")
    if dt.shape != (K, S):
        raise ValueError(f"{path}: `dt` must be ({K}, {S}) (step lengths), got {dt.shape}")
    ids = f["ids"] if "ids" in f else np.full(z.shape[:2], -1)
    if ids.shape != z.shape[:2] or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(
            f"{path}: `ids` must be integers of shape {z.shape[:2]}, got {ids.dtype} {ids.shape}"
        )
    if ids.size and (ids.min() < -1 or ids.max() > INT_ID_MAX):
        k = int(np.argmax(((ids < -1) | (ids > INT_ID_MAX)).any(axis=-1)))
        raise ValueError(
            f"{path}: `ids` at epoch {k}: an id must be -1 (unknown) or in [0, {INT_ID_MAX}]"
        )
    heading = floats("heading") if "heading" in f else np.zeros(K)
    if heading.shape != (K,):
        raise ValueError(f"{path}: `heading` must be ({K},), got {heading.shape}")
    for k, shape in (("start_pose", (3,)), ("t", (K,))):
        if k in f and (floats(k).shape != shape or not np.isfinite(floats(k)).all()):
            raise ValueError(f"{path}: `{k}` must be {shape} finite numbers, got {f[k].shape}")
    valid = valid.astype(bool)
    bad = [
        ("controls", ~np.isfinite(controls).all(axis=(1, 2)), "NaN/inf"),
        ("dt", ~np.isfinite(dt).all(axis=-1), "NaN/inf"),
        ("dt", (dt < 0).any(axis=-1), "a negative step length"),
        ("z", (valid & ~np.isfinite(z).all(axis=-1)).any(axis=-1), "NaN/inf"),
        ("z", (valid & (z[..., 0] < 0)).any(axis=-1), "a negative range"),
        ("heading", ~np.isfinite(heading), "NaN/inf"),
    ]
    for name, rows, what in bad:
        if rows.any():
            k = int(np.argmax(rows))
            raise ValueError(f"{path}: `{name}` has {what} at epoch {k}")
    meas = Measurements(
        jnp.asarray(controls),
        jnp.asarray(dt),
        jnp.asarray(z),
        jnp.asarray(valid),
        jnp.asarray(ids.astype(np.int32)),
        jnp.asarray(heading),
    )
    return meas, f


def cmd_filter(args) -> int:
    from ._io import write_npz
    from .filters import run_filter

    meas, f = load_measurements_npz(args.data)
    scenario = _build_scenario(args)
    if (
        args.association == "known"
        and not (np.asarray(meas.ids)[np.asarray(meas.valid)] >= 0).all()
    ):
        raise ValueError("--association known needs `ids` >= 0 for every valid observation")
    id_table = None
    if args.association == "known":  # slot = id: ids with holes are mapped to dense slots
        import equinox as eqx
        import jax.numpy as jnp

        from .filters import compact_ids

        slots, id_table = compact_ids(meas.ids)
        if id_table is not None:
            meas = eqx.tree_at(lambda m: m.ids, meas, jnp.asarray(slots))
    cap = args.capacity
    if cap is None:
        cap = int(max(scenario.num_landmarks, np.asarray(meas.ids).max(initial=-1) + 1, 1))
        if args.association == "nn":
            cap = max(cap, int(np.asarray(meas.valid).sum(axis=1).max(initial=0)) * 8, 64)
    args.capacity = cap
    if args.filter == "ekf-ideal":
        raise ValueError(
            "--filter ekf-ideal needs the true course at every control step, "
            "which only a simulated study has: use `jaxslam montecarlo --filter ekf-ideal`"
        )
    filt = _build_filter(args, scenario)
    pose0 = np.asarray(f["start_pose"], dtype=float) if "start_pose" in f else np.zeros(3)
    import jax.random as jr

    key = jr.key(args.seed) if filt.needs_key else None
    tr = run_filter(
        filt, _filter_noise(args, scenario), meas, init_pose=pose0, key=key, throw=False
    )
    from ._solution import RESULTS, result_name

    means, covs, active, ids = filt.map_estimate(tr.final_state)
    if id_table is not None:  # the data's own ids
        ids = np.asarray(ids)
        ids = np.where(ids >= 0, id_table[np.maximum(ids, 0)], ids)
    write_npz(
        args.out,
        t=np.asarray(f["t"]) if "t" in f else np.arange(1, meas.num_epochs + 1, dtype=float),
        pose=np.asarray(tr.pose),
        pose_cov=np.asarray(tr.pose_cov),
        nis=np.asarray(tr.info.nis),
        assoc=np.asarray(tr.info.assoc),
        loglik=np.asarray(tr.info.loglik),
        map_mean=np.asarray(means),
        map_cov=np.asarray(covs),
        map_active=np.asarray(active),
        map_ids=np.asarray(ids),
    )
    code = int(tr.result._value)
    if code != 0:
        msg = RESULTS._index_to_message[code]
        print(f"jaxslam: warning: filter failed ({result_name(code)}): {msg}", file=sys.stderr)
    print(
        f"filtered {meas.num_epochs} epochs, {int(np.asarray(active).sum())} landmarks -> {args.out}"
    )
    return 0 if code == 0 else 1


def cmd_tune(args) -> int:
    from .tuning import tune_job

    if args.log is not None:
        return _tune_log(args)
    if args.fit_noise != "all" or args.log_config is not None:
        raise ValueError("--fit-noise and --log-config need a LOG folder")
    if args.seconds is not None:
        raise ValueError("--seconds goes with a LOG to tune on")
    scenario = _build_scenario(args)
    t0 = time.perf_counter()
    report = tune_job(
        scenario,
        runs=args.runs,
        seed=args.seed,
        out_dir=args.out,
        association=args.association or "known",
        capacity=args.capacity,
        start_factor=args.start_factor,
        fit_steering_bias=args.fit_steering_bias,
        fit_range_bias=args.fit_range_bias,
        fit_wheelbase=args.fit_wheelbase,
        steering_bias_deg=args.steering_bias_deg,
        range_bias=args.range_bias,
        loss=args.loss,
        solver=args.solver,
        max_steps=args.max_steps,
    )
    print(f"tuned in {time.perf_counter() - t0:.1f} s -> {args.out}/tune.json, tune.png")
    for k in ("true", "initial", "fitted"):
        if k in report:
            print(f"  {k:>8}: {report[k]}")
    if not report.get("success", True):
        print(f"jaxslam: the fit did not converge: {report.get('result')}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _tune_log(args) -> int:
    from .replay import tune_log

    if args.landmarks or args.waypoints or args.config or args.loops is not None:
        raise ValueError("scenario options do not apply when tuning on a log")
    if args.loss != "nll" or args.fit_range_bias or args.fit_wheelbase:
        raise ValueError(
            "on a log only --loss nll and --fit-steering-bias are available (no ground truth)"
        )
    t0 = time.perf_counter()
    r = tune_log(
        args.log,
        args.out,
        seconds=args.seconds,
        association=args.association or "nn",
        capacity=args.capacity,
        fit_steering_bias=args.fit_steering_bias,
        fit_noise=args.fit_noise,
        config=args.log_config,
        solver=args.solver,
        max_steps=args.max_steps,
    )
    print(f"tuned in {time.perf_counter() - t0:.1f} s -> {args.out}/log.json, tune.json")
    for k in ("initial", "fitted"):
        print(f"  {k:>8}: {r[k]}")
    print(
        f"  NIS per dof on the fitted segment: {r['nis_per_dof_before']:.3f} -> "
        f"{r['nis_per_dof_after']:.3f}"
    )
    return 0 if r["success"] else 1


def cmd_bench(args) -> int:
    import jax

    from . import __version__, bench
    from ._io import write_json

    unknown = sorted(set(args.gradient_modes) - set(bench.GRADIENT_MODES))
    if unknown:
        raise ValueError(
            f"unknown --gradient-modes {unknown}; choose from {list(bench.GRADIENT_MODES)}"
        )
    if args.gradient_runs < 0:
        raise ValueError(f"--gradient-runs must be >= 0, got {args.gradient_runs}")
    # In-process compile times are first compiles: no persistent cache (not even one set
    # through JAX_COMPILATION_CACHE_DIR); `fresh_process_compile` measures the cache.
    jax.config.update("jax_enable_compilation_cache", False)
    scenario = _build_scenario(args)
    device = jax.devices()[0]
    print(
        f"jaxslam {__version__} on {jax.device_count()} {device.platform} device(s) "
        f"({device.device_kind}), {os.cpu_count()} CPU cores, "
        f"{'float32' if args.float32 else 'float64'}"
    )
    mc = []
    for b in args.blocks:
        mc += bench.montecarlo_rates(scenario, args.runs, blocks=b)
    print(f"Monte Carlo main job ({scenario.num_epochs} epochs, NN association):")
    print(f"{'runs':>6} {'blocks':>6} {'compile s':>10} {'run s':>8} {'run-epochs/s':>13} {'x':>6}")
    base = {r["runs"]: r["run_epochs_per_second"] for r in mc if not r["blocks"]}
    for r in mc:
        x = r["run_epochs_per_second"] / base[r["runs"]] if r["runs"] in base else float("nan")
        print(
            f"{r['runs']:>6} {len(r['blocks']):>6} {r['compile_seconds']:>10.2f} "
            f"{r['run_seconds']:>8.2f} {r['run_epochs_per_second']:>13,.0f} {x:>6.2f}"
        )
    fresh = None
    if not args.no_fresh_process:
        argv = _scenario_argv(args) + (["--float32"] if args.float32 else [])
        argv += ["--cpu-devices", str(jax.device_count())]
        fresh = bench.fresh_process_compile(min(args.runs), argv)
        print(
            f"Main job in a new process (jaxslam montecarlo --runs {fresh['runs']}): compile "
            f"{fresh['empty_cache_compile_seconds']:.2f} s with an empty persistent compilation "
            f"cache, {fresh['warm_cache_compile_seconds']:.2f} s with the one it filled"
        )
    rows = []
    print(
        f"Capacity scaling ({args.epochs} epochs, run_filter; each device filters its runs in "
        "vmapped groups):"
    )
    print(
        f"{'capacity':>8} {'n':>5} {'runs':>5} {'dev':>3} {'group':>5} {'compile s':>9} "
        f"{'run-epochs/s':>13} {'XLA peak MB':>11} {'roofline':>8}"
    )
    for cap in args.capacity:
        for runs in args.capacity_runs:
            r = bench.capacity_row(scenario, cap, runs, min(args.epochs, scenario.num_epochs))
            rows.append(r)
            peak = "-" if r["xla_peak_bytes"] is None else f"{r['xla_peak_bytes'] / 2**20:.1f}"
            print(
                f"{cap:>8} {r['state_dim']:>5} {runs:>5} {r['devices']:>3} {r['group']:>5} "
                f"{r['compile_seconds']:>9.2f} {r['run_epochs_per_second']:>13,.0f} {peak:>11} "
                f"{r['roofline_fraction']:>8.0%}"
            )
    dyn = None
    if args.dynamax:
        dyn = bench.dynamax_rates(scenario, args.runs)
        print(
            "EKF-SLAM vs dynamax extended_kalman_filter (known association, whole map in the state):"
        )
        print(
            f"{'runs':>6} {'epochs':>6} {'jaxslam':>11} {'dynamax':>11} {'x':>6} "
            f"{'same size':>11} {'x':>6}"
        )
        for r in dyn:
            same = r.get("dynamax_same_size_run_epochs_per_second")
            print(
                f"{r['runs']:>6} {r['epochs']:>6} {r['jaxslam_run_epochs_per_second']:>11,.0f} "
                f"{r['dynamax_run_epochs_per_second']:>11,.0f} {r['ratio_dynamax']:>6.1f} "
                + (f"{same:>11,.0f} {r['ratio_dynamax_same_size']:>6.1f}" if same else "")
            )
    grad = None
    if args.gradient_runs:
        grad = bench.gradient_cost(scenario, args.gradient_runs, args.gradient_modes)
        print(
            f"Gradient of the innovation NLL against the forward pass ({args.gradient_runs} "
            f"runs x {scenario.num_epochs} epochs, known association, seven parameters):"
        )
        print("\n".join(bench.gradient_table(grad)))
    out = {
        "jaxslam_version": __version__,
        "device": {"platform": device.platform, "kind": device.device_kind},
        "devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "dtype": "float32" if args.float32 else "float64",
        "scenario": scenario.config,
        "montecarlo": mc,
        "main_job_new_process": fresh,
        "capacity_scaling": rows,
        "dynamax": dyn,
        "gradient": grad,
    }
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "bench.json"), out)
    print(f"-> {args.out}/bench.json")
    return 0


def cmd_convert(args) -> int:
    from .replay import convert_victoria_park

    info = convert_victoria_park(args.data, args.out)
    print(f"wrote {args.out}: {info}")
    return 0


def cmd_replay(args) -> int:
    from .replay import replay_job

    s = replay_job(
        args.log,
        args.out,
        filter=args.filter,
        association=args.association,
        capacity=args.capacity,
        gate_accept=args.gate_accept,
        gate_new=args.gate_new,
        update=args.update,
        max_steps=args.max_steps,
        min_range=args.min_range,
        max_range=args.max_range,
        max_dt=args.max_dt,
        num_particles=args.particles,
        seed=args.seed,
        plots=not args.no_plots,
        config=args.config,
        seconds=args.seconds,
        blocks=args.blocks,
    )
    keys = (
        "seconds",
        "realtime_factor",
        "landmarks",
        "nis_mean",
        "ate_vs_groundtruth",
        "ate_pairs",
        "landmark_rmse",
        "result",
    )
    print(", ".join(f"{k} {s.get(k)}" for k in keys), f"-> {args.out}/")
    return 0 if not s.get("result") else 1


def cmd_evaluate(args) -> int:
    from .evaluation import evaluate_run

    r = evaluate_run(
        args.run,
        args.log,
        out_dir=args.out,
        config=args.config,
        plots=not args.no_plots,
        alignment=args.align,
        nees_alignment=args.nees_align,
        gate=args.gate,
    )
    parts = []
    if "ate" in r:
        a = r["ate"]
        parts.append(f"ATE {a['rmse']:.3f} m ({a['pairs']} fixes, {r['alignment']['method']})")
        n = r["nees"]
        if n["mean"] is not None:
            parts.append(
                f"NEES {n['mean']:.2f} ({n['dof']} dof, {100 * n['fraction_inside']:.0f}% in band)"
            )
    if "map" in r:
        m = r["map"]["trajectory_alignment"]
        rm = "n/a" if m["rmse"] is None else f"{m['rmse']:.3f} m"
        parts.append(
            f"map {rm}: {m['matched']} matched, {m['missed']} missed, {m['spurious']} spurious"
        )
    print(", ".join(parts), f"-> {args.out or args.run}/evaluation.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxslam", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    mc = sub.add_parser("montecarlo", help="Monte Carlo consistency study (the main job)")
    _scenario_args(mc)
    _filter_args(mc)
    mc.add_argument("--runs", type=_positive_int, default=100)
    mc.add_argument("--seed", type=_seed, default=0)
    mc.add_argument(
        "--chunk-size", type=_positive_int, help="runs per compiled chunk (memory bound)"
    )
    mc.add_argument("--out", default="out", help="output folder (default ./out)")
    mc.add_argument("--quiet", action="store_true", help="no progress bar")
    mc.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="folder for finished chunks, each written atomically (default OUT/chunks)",
    )
    mc.add_argument(
        "--resume", action="store_true", help="continue an interrupted study from its chunks"
    )
    mc.add_argument(
        "--max-failed",
        type=_float_in(0.0, 1.0, what="a fraction in [0, 1]"),
        default=0.1,
        metavar="FRACTION",
        help="exit with code 1 when more than this fraction of the runs failed (default 0.1)",
    )
    mc.add_argument(
        "--overwrite",
        action="store_true",
        help="delete the chunks of another or unfinished study in the checkpoint folder and "
        "start afresh (without it such a folder is refused)",
    )
    d = mc.add_argument_group(
        "multi-host (jax.distributed; or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID; on SLURM/TPU pods plain --distributed auto-detects)"
    )
    d.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize()")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    d.add_argument("--num-processes", type=_positive_int)
    d.add_argument("--process-id", type=_nonneg_int)
    _cpu_devices_args(mc)
    _compile_cache_args(mc)
    mc.set_defaults(func=cmd_montecarlo)

    si = sub.add_parser("simulate", help="simulate one run to an .npz")
    _scenario_args(si)
    si.add_argument("--float32", action="store_true")
    si.add_argument("--seed", type=_seed, default=0)
    si.add_argument("--out", default="sim.npz")
    si.add_argument(
        "--log",
        metavar="DIR",
        help="also write the run as a log folder (controls, observations with ids, ground "
        "truth, landmarks: replay it with `jaxslam replay DIR`)",
    )
    _compile_cache_args(si)
    si.set_defaults(func=cmd_simulate)

    fi = sub.add_parser("filter", help="run a SLAM filter over measurements in an .npz")
    _scenario_args(fi)
    _filter_args(fi)
    fi.add_argument("--data", required=True, help="measurements .npz (see README)")
    fi.add_argument("--seed", type=_seed, default=0, help="PRNG seed of particle filters")
    fi.add_argument("--out", default="est.npz")
    _compile_cache_args(fi)
    fi.set_defaults(func=cmd_filter)
    tu = sub.add_parser(
        "tune",
        help="fit noise (and model) parameters by gradient, on simulated runs or a log",
        description="Without LOG: simulate runs of a scenario and fit from a wrong start. With "
        "LOG (a log folder): fit the log's noise sigmas from its own values on the log and "
        "write them as OUT/log.json (replay with --config OUT/log.json).",
    )
    tu.add_argument("log", nargs="?", help="a log folder to tune on (default: simulate)")
    tu.add_argument(
        "--seconds", type=_positive_float, help="LOG: fit on the first SECONDS of the log"
    )
    tu.add_argument(
        "--capacity", type=_positive_int, help="LOG: landmark slots (default: the log's)"
    )
    tu.add_argument(
        "--fit-noise",
        default="all",
        choices=["all", "control", "observation"],
        help="LOG: which sigmas to fit (the others are held at the log's values)",
    )
    tu.add_argument(
        "--log-config", help="LOG: start from this log.json instead of the log's (continue a fit)"
    )
    _scenario_args(tu)
    tu.add_argument("--runs", type=_positive_int, default=50)
    tu.add_argument("--seed", type=_seed, default=0)
    tu.add_argument(
        "--association",
        choices=["known", "nn"],
        help="default: known for simulated runs, nn for a log",
    )
    tu.add_argument(
        "--start-factor", type=_positive_float, default=3.0, help="initial sigmas x this"
    )
    tu.add_argument("--fit-steering-bias", action="store_true")
    tu.add_argument("--fit-range-bias", action="store_true")
    tu.add_argument("--fit-wheelbase", action="store_true")
    tu.add_argument("--steering-bias-deg", type=float, default=0.0, help="true bias simulated")
    tu.add_argument("--range-bias", type=float, default=0.0, help="true range bias simulated")
    tu.add_argument("--loss", default="nll", help="nll (innovation likelihood), pose or nees")
    tu.add_argument("--solver", default="bfgs", choices=["bfgs", "lm"])
    tu.add_argument(
        "--max-iterations",
        "--max-steps",
        dest="max_steps",
        type=_positive_int,
        default=100,
        help="solver iterations (--max-steps: the old name; replay's --max-steps is control "
        "steps per scan)",
    )
    tu.add_argument("--out", default="tune_out")
    _compile_cache_args(tu)
    tu.set_defaults(func=cmd_tune)

    be = sub.add_parser(
        "bench",
        help="benchmark: Monte Carlo throughput, compile time, capacity scaling, roofline",
        description="Timings of this machine, measured side by side in one process (the "
        "numpy comparison is experiments/bench_montecarlo.py). Writes OUT/bench.json.",
    )
    _scenario_args(be)
    be.add_argument("--runs", type=_positive_int, nargs="+", default=[1, 10, 100, 1000])
    be.add_argument(
        "--blocks",
        type=_nonneg_int,
        nargs="+",
        default=[0, 3],
        help="main job with each number of EKF leading blocks (default 0 3, side by side)",
    )
    be.add_argument("--capacity", type=_positive_int, nargs="+", default=[35, 100, 300, 1000])
    be.add_argument("--capacity-runs", type=_positive_int, nargs="+", default=[1, 100])
    be.add_argument("--epochs", type=_positive_int, default=50, help="epochs of the capacity study")
    be.add_argument(
        "--gradient-runs",
        type=_nonneg_int,
        default=10,
        help="runs of the gradient-vs-forward row (jaxslam.bench.gradient_cost; 0 skips it)",
    )
    be.add_argument(
        "--gradient-modes",
        nargs="+",
        default=["reverse, remat", "reverse, nested remat"],
        help="how the gradient row differentiates: any of jaxslam.bench.GRADIENT_MODES ('reverse, "
        "remat', 'reverse, remat, autodiff', 'reverse, nested remat', 'reverse, no remat', "
        "'reverse, no remat, autodiff')",
    )
    be.add_argument("--float32", action="store_true", help="compute in float32")
    be.add_argument(
        "--dynamax",
        action="store_true",
        help="also time dynamax's extended_kalman_filter on the same runs (pip install "
        "'jaxslam[bench]')",
    )
    be.add_argument(
        "--no-fresh-process",
        action="store_true",
        help="skip timing the main job's compile in two new processes (empty, then warm "
        "persistent compilation cache)",
    )
    be.add_argument("--out", default="bench_out")
    _cpu_devices_args(be)
    be.set_defaults(func=cmd_bench)

    co = sub.add_parser("convert", help="convert a dataset to the generic log format")
    co.add_argument("dataset", choices=["victoria-park"])
    co.add_argument("--data", required=True, help="folder with aa3_dr.mat, aa3_gpsx.mat, ...")
    co.add_argument("--out", required=True, help="log folder to write")
    co.set_defaults(func=cmd_convert)

    rp = sub.add_parser("replay", help="replay a log folder with a SLAM filter")
    rp.add_argument("log", help="log folder (log.json, controls.csv, observations.csv, ...)")
    rp.add_argument("--filter", default="ekf", choices=["ekf", "fastslam2"])
    rp.add_argument("--association", default="nn", choices=["known", "nn", "jcbb"])
    rp.add_argument("--capacity", type=_positive_int)
    rp.add_argument("--particles", type=_positive_int, default=100)
    rp.add_argument("--seed", type=_seed, default=0)
    rp.add_argument("--update", default="batch", choices=["batch", "sequential"])
    rp.add_argument(
        "--gate-accept", type=_nonneg_float, help="NIS gate to associate (default: log's, 4)"
    )
    rp.add_argument(
        "--gate-new", type=_nonneg_float, help="NIS gate for a new landmark (log's, 25)"
    )
    rp.add_argument(
        "--max-steps", type=_positive_int, help="control steps per scan (default: the log's)"
    )
    rp.add_argument(
        "--min-range", type=_nonneg_float, help="use only observations at least this far"
    )
    rp.add_argument(
        "--max-range", type=_positive_float, help="use only observations at most this far"
    )
    rp.add_argument(
        "--max-dt",
        type=_positive_float,
        help="the longest control step accepted, in seconds (default: the log's filter.max_dt, "
        "else 60): a longer one is refused as a gap in the log",
    )
    rp.add_argument(
        "--seconds", type=_positive_float, help="replay only the first SECONDS of the log"
    )
    rp.add_argument(
        "--blocks",
        type=_blocks_arg,
        default="auto",
        metavar="auto|K|B1,B2,...",
        help="EKF: grow the state through K evenly spaced leading blocks of slots (or these "
        "sizes) as landmarks are mapped (default auto: one per 64 slots of capacity, at most "
        "7, where the log is long enough to repay the compile; 0: the whole state throughout)",
    )
    rp.add_argument("--config", metavar="JSON", help="a log.json replacing the log's own")
    rp.add_argument("--no-plots", action="store_true", help="skip map.png and nis.png")
    rp.add_argument("--out", default="replay_out")
    _compile_cache_args(rp)
    rp.set_defaults(func=cmd_replay)

    ev = sub.add_parser(
        "evaluate",
        help="evaluate a replay's estimates against a log's ground truth and landmarks",
        description="Reads RUN/estimates.npz and RUN/map.csv (as `jaxslam replay` writes them) "
        "and the log's groundtruth.csv and landmarks.csv; writes evaluation.json (ATE, RPE, "
        "map error with matched/missed/spurious counts, NEES against the ground truth, each "
        "with its definition), errors.png, groundtruth.tum and trajectory_at_groundtruth.tum.",
    )
    ev.add_argument("run", help="a replay's output folder")
    ev.add_argument("--log", required=True, help="the log folder replayed")
    ev.add_argument("--config", metavar="JSON", help="the log.json replayed, if not the log's")
    ev.add_argument(
        "--align",
        default="se2",
        choices=["se2", "first", "none"],
        help="alignment for the ATE and the map (default se2: Umeyama, no scale, as evo --align)",
    )
    ev.add_argument(
        "--nees-align",
        default="none",
        choices=["se2", "first", "none"],
        help="alignment for the NEES and errors.png (default none: the log's frame is the "
        "ground truth's)",
    )
    ev.add_argument(
        "--gate", type=_positive_float, default=2.0, help="map matching gate in metres (default 2)"
    )
    ev.add_argument("--no-plots", action="store_true", help="skip errors.png")
    ev.add_argument("--out", help="output folder (default: RUN)")
    ev.set_defaults(func=cmd_evaluate)
    return p


# The outputs of each command: (attribute, "dir" or "file", option), checked before any work.
_OUTPUTS = {
    "montecarlo": [("out", "dir", "--out"), ("checkpoint", "dir", "--checkpoint")],
    "simulate": [("out", "file", "--out"), ("log", "dir", "--log")],
    "filter": [("out", "file", "--out")],
    "tune": [("out", "dir", "--out")],
    "bench": [("out", "dir", "--out")],
    "convert": [("out", "dir", "--out")],
    "replay": [("out", "dir", "--out")],
    "evaluate": [("out", "dir", "--out")],
}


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


EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
"""Exit codes: success; a filter or study that ran and failed; bad arguments or input
(argparse's convention); an internal error (a bug: please report it with the traceback)."""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        for attr, kind, option in _OUTPUTS.get(args.command, []):
            if getattr(args, attr, None) is not None:
                check_output(getattr(args, attr), kind, option)
        import jax

        if not getattr(args, "float32", False):
            jax.config.update("jax_enable_x64", True)
        if hasattr(args, "cpu_devices"):
            _set_cpu_devices(args)
        if hasattr(args, "compile_cache"):
            _set_compile_cache(args)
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
