"""Benchmark: the jobs a user waits on, against a plain-numpy script, side by side in one run.

    python experiments/bench_small_jobs.py [--log LOG] [--seconds S] [--victoria-park DIR]
                                           [--repeats 3] [--out DIR]

Each command runs in a fresh process and is timed wall to wall, as a user runs it (the best of
`--repeats`, interleaved):

- start-up: ``python -c pass`` (the interpreter), ``python -c "import jax"``, ``jaxslam
  --help``, an argument error (``jaxslam replay LOG --filter bogus``), ``python -c "import
  jaxslam"`` and ``import jaxslam`` then its first name (``jaxslam.EKFSLAM``: the library);
- on each log: ``experiments/numpy_replay.py LOG`` (the same EKF-SLAM, NN association, with its
  map plot), ``jaxslam replay LOG`` with plots on a cold compile (``--compile-cache off``) and
  with the persistent cache warm (a second call on the same cache), the same without plots, and
  ``jaxslam evaluate`` of the warm replay's folder (numpy only: nothing to compile);
- each figure of a replay drawn alone, in this process (`jaxslam.plot`): map.png, nis.png,
  errors.png.

Logs: `--log` (default: the embedded loop simulated as a log, the first `--seconds`, default
125), and, with `--victoria-park DIR` (the raw ACFR files), the first `--seconds` of Victoria
Park converted with ``jaxslam convert``. It prints the times and the ratios to the numpy
script and writes ``bench_small_jobs.json`` into `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
JAXSLAM = [sys.executable, "-m", "jaxslam"]


def _wall(cmd, *, env=None, ok=(0,)) -> float:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if p.returncode not in ok:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return wall


def _best(rows: dict[str, list[float]]) -> dict[str, float]:
    return {k: min(v) for k, v in rows.items()}


def startup(repeats: int, log_dir: str) -> dict[str, float]:
    cmds = {
        "python -c pass": [sys.executable, "-c", "pass"],
        "import jax": [sys.executable, "-c", "import jax"],
        "jaxslam --help": [*JAXSLAM, "--help"],
        "argument error": [*JAXSLAM, "replay", log_dir, "--filter", "bogus"],
        "import jaxslam": [sys.executable, "-c", "import jaxslam"],
        "import jaxslam; jaxslam.EKFSLAM": [
            sys.executable,
            "-c",
            "import jaxslam; jaxslam.EKFSLAM",
        ],
    }
    rows = {k: [] for k in cmds}
    for _ in range(repeats):
        for k, cmd in cmds.items():
            rows[k].append(_wall(cmd, ok=(2,) if k == "argument error" else (0,)))
    return _best(rows)


def jobs(repeats: int, log_dir: str, seconds: float | None, tmp: str) -> dict[str, float]:
    cut = [] if seconds is None else ["--seconds", str(seconds)]
    cache = os.path.join(tmp, "cache")
    rows = {
        k: []
        for k in (
            "numpy script",
            "replay, cold compile",
            "replay, warm cache",
            "replay --no-plots, warm cache",
            "evaluate, warm cache",
        )
    }
    out = os.path.join(tmp, "replay")
    _wall([*JAXSLAM, "replay", log_dir, *cut, "--out", out, "--compile-cache", cache])  # warm it
    for _ in range(repeats):
        rows["numpy script"].append(
            _wall(
                [
                    sys.executable,
                    os.path.join(HERE, "numpy_replay.py"),
                    log_dir,
                    *cut,
                    "--out",
                    os.path.join(tmp, "np"),
                ]
            )
        )
        rows["replay, cold compile"].append(
            _wall(
                [
                    *JAXSLAM,
                    "replay",
                    log_dir,
                    *cut,
                    "--out",
                    os.path.join(tmp, "cold"),
                    "--compile-cache",
                    "off",
                ]
            )
        )
        rows["replay, warm cache"].append(
            _wall([*JAXSLAM, "replay", log_dir, *cut, "--out", out, "--compile-cache", cache])
        )
        rows["replay --no-plots, warm cache"].append(
            _wall(
                [
                    *JAXSLAM,
                    "replay",
                    log_dir,
                    *cut,
                    "--no-plots",
                    "--out",
                    os.path.join(tmp, "np_plots"),
                    "--compile-cache",
                    cache,
                ]
            )
        )
        rows["evaluate, warm cache"].append(
            _wall(
                [
                    *JAXSLAM,
                    "evaluate",
                    out,
                    "--log",
                    log_dir,
                    "--out",
                    os.path.join(tmp, "ev"),
                ]
            )
        )
    return _best(rows)


def figures(repeats: int, log_dir: str, seconds: float | None) -> dict[str, float]:
    """Each figure of a replay drawn alone (best of `repeats`), in this process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxslam import plot
    from jaxslam.data import read_log
    from jaxslam.evaluation import evaluate_log
    from jaxslam.jobs.replay import ReplayOptions, nis_statistics, replay

    log = read_log(log_dir)
    log = log if seconds is None else log.head(seconds)
    res = replay(log, ReplayOptions())
    act = res.map_active.astype(bool)
    ev = evaluate_log(res.estimates, log, map_xy=res.map_mean[act], map_ids=res.map_ids[act])
    ga = res.settings["gate_accept"]
    expected = nis_statistics(res, ga)["nis_mean_consistent_gated"]
    tmp = tempfile.mkdtemp()
    draw = {
        "map.png": lambda p: plot.slam_map(
            p,
            true_landmarks=log.landmarks,
            est_means=res.map_mean,
            est_covs=res.map_cov,
            est_active=res.map_active,
            est_path=res.estimates.pose[:, :2],
            extra_path=ev.groundtruth[:, :2] if len(ev.t) else None,
        ),
        "nis.png": lambda p: plot.update_nis(
            p, res.t, res.nis, res.assoc >= 0, gate=ga, expected=expected
        ),
        "errors.png": lambda p: plot.errors(p, ev),
    }
    rows = {k: [] for k in draw}
    for _ in range(repeats + 1):  # the first draws load fonts and the Agg canvas
        for k, fn in draw.items():
            t0 = time.perf_counter()
            fn(os.path.join(tmp, k))
            rows[k].append(time.perf_counter() - t0)
    shutil.rmtree(tmp, ignore_errors=True)
    best = {k: min(v[1:]) for k, v in rows.items()}
    best["first figure, cold"] = rows["map.png"][0]
    best["landmarks on map"] = int(act.sum())
    best["scans"] = int(len(res.t))
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--log", help="a log folder (default: the embedded loop simulated as a log)")
    p.add_argument("--seconds", type=float, default=125.0, help="the first SECONDS of each log")
    p.add_argument("--victoria-park", metavar="DIR", help="the raw ACFR Victoria Park files")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench_out")
    args = p.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="bench_small_jobs_")
    logs = {}
    if args.log:
        logs[os.path.basename(os.path.normpath(args.log))] = args.log
    else:
        sim = os.path.join(tmp, "simlog")
        code = (
            "import jax; jax.config.update('jax_enable_x64', True)\n"
            "import jax.random as jr, jaxslam as js\n"
            "from jaxslam.data import simulation_log, write_log\n"
            "scn = js.scenarios.loop()\n"
            f"write_log({sim!r}, simulation_log(scn, js.simulate(jr.key(3), scn)))\n"
        )
        subprocess.run([sys.executable, "-c", code], check=True)
        logs["simulated loop"] = sim
    if args.victoria_park:
        vp = os.path.join(tmp, "victoria_park")
        subprocess.run(
            [*JAXSLAM, "convert", "victoria-park", "--data", args.victoria_park, "--out", vp],
            check=True,
            capture_output=True,
        )
        logs["Victoria Park"] = vp
    report = {"machine": f"{os.cpu_count()} CPU cores", "seconds": args.seconds}
    report["startup"] = startup(args.repeats, next(iter(logs.values())))
    print(f"start-up (fresh process, wall, best of {args.repeats}):")
    for k, v in report["startup"].items():
        print(f"  {k:38s} {v:7.3f} s")
    for name, log_dir in logs.items():
        rows = jobs(args.repeats, log_dir, args.seconds, tempfile.mkdtemp(dir=tmp))
        figs = figures(args.repeats, log_dir, args.seconds)
        report[name] = {"jobs": rows, "figures": figs}
        base = rows["numpy script"]
        print(
            f"\n{name}, first {args.seconds:g} s ({figs['scans']} scans, "
            f"{figs['landmarks on map']} landmarks), wall, best of {args.repeats}:"
        )
        for k, v in rows.items():
            print(f"  {k:38s} {v:7.3f} s  {v / base:5.2f}x the numpy script")
        for k in ("map.png", "nis.png", "errors.png", "first figure, cold"):
            print(f"  figure {k:31s} {figs[k]:7.3f} s")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "bench_small_jobs.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
