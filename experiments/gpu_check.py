"""The accelerator check: throughput, roofline and float32 against float64, in one short script.

    python experiments/gpu_check.py [--small] [--out DIR]

On whatever device JAX finds first (a GPU where there is one; the CPU otherwise), for float64
and then float32, each in a process of its own (JAX's x64 switch is process-wide):

- ``main job``: `jaxslam.montecarlo` (simulation, EKF-SLAM with NN association and the metrics)
  on the embedded loop, 10,000 runs (``--small``: 64);
- ``capacity``: the capacity study's rows (`jaxslam.bench.capacity_row`: EKF-SLAM, NN, 1000 runs
  x 50 epochs at capacities 100 and 300; ``--small``: 8 runs at capacity 35), with the fraction
  of the memory roofline (an epoch reads and writes the covariance once, against a measured
  read-modify-write pass over an array as big as the runs' covariances);
- ``fastslam``: `jaxslam.montecarlo` with FastSLAM 2.0, 1000 particles x 100 runs (``--small``:
  16 x 4), with the fraction of the roofline that rewriting every particle's map once per epoch
  (``2 x 6 x capacity`` numbers per particle) would reach.

Then it compares float32 with float64 (the same seeds; an association may flip between them, so
the checks are on what the runs average to) and exits 1 where a check fails:

- no run fails in float32 that did not fail in float64 (non-finite values, capacity exceeded);
- main job: the time-averaged NEES (pose) agrees within 5 % relative (``--small``: 15 %);
- main job and fastslam: the per-run ATE (SE(2)-aligned, `jaxslam.montecarlo`'s ``ate``)
  agrees on average: the mean of the paired differences float32 - float64 is within 2 % (EKF)
  or 5 % (FastSLAM) of the float64 mean plus 4 standard errors of that mean (``--small``:
  5 % and 10 %). A flipped association or resampling step makes a run take another course;
  the standard error admits that, a bias of float32 shows beyond it;
- capacity: the mean final position agrees within 0.05 m (``--small``: 0.5 m) and the mean
  number of landmarks mapped within 2 %.

It prints a table and writes ``gpu_check.json`` into `--out` (default ``gpu_check_out``).
tests/test_gpu_check.py runs it with ``--small`` on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

FULL = dict(
    runs=10_000, cap_runs=1000, cap_epochs=50, capacities=[100, 300], particles=1000, fs_runs=100
)
SMALL = dict(runs=64, cap_runs=8, cap_epochs=20, capacities=[35], particles=16, fs_runs=4)
TOLERANCES = {  # (full, small)
    "main_anees_rel": (0.05, 0.15),
    "main_ate_rel": (0.02, 0.05),
    "capacity_pose_m": (0.05, 0.5),
    "capacity_landmarks_rel": (0.02, 0.02),
    "fastslam_ate_rel": (0.05, 0.10),
}


def _measure(dtype: str, small: bool) -> dict:
    """One precision's measurements, in this process (x64 set from `dtype` first)."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import jax.numpy as jnp
    import jax.random as jr
    import numpy as np

    import jaxslam as js
    from jaxslam import bench

    size = SMALL if small else FULL
    device = jax.devices()[0]
    scn = js.scenarios.loop()
    noise = scn.noise()
    out = {"dtype": dtype, "device": f"{device.platform}: {device.device_kind}"}

    ekf = js.EKFSLAM.from_scenario(scn, association="nn")
    res = js.montecarlo(ekf, noise, scn, runs=size["runs"], key=jr.key(0), devices=[device])
    out["main"] = {
        "runs": res.runs,
        "epochs": res.epochs,
        "compile_seconds": res.compile_seconds,
        "run_seconds": res.run_seconds,
        "run_epochs_per_second": res.runs * res.epochs / res.run_seconds,
        "failed": res.per_run["failed"].tolist(),
        "anees_pose_mean": float(np.mean(res.anees_pose)),
        "rmse_position_mean": float(np.mean(res.rmse_position)),
        "ate": res.per_run["ate"].tolist(),
    }

    out["capacity"] = [
        bench.capacity_row(
            scn, capacity=c, runs=size["cap_runs"], epochs=size["cap_epochs"], devices=[device]
        )
        for c in size["capacities"]
    ]

    fs = js.FastSLAM.from_scenario(scn, association="nn", num_particles=size["particles"])
    t0 = time.perf_counter()
    fres = js.montecarlo(fs, noise, scn, runs=size["fs_runs"], key=jr.key(1), devices=[device])
    wall = time.perf_counter() - t0
    pe = fres.runs * fres.epochs * size["particles"] / fres.run_seconds
    itemsize = jnp.zeros((), float).dtype.itemsize
    per_particle = 2 * 6 * fs.capacity * itemsize  # read + write of a map (mean 2, cov 4)
    bw = bench.pass_bandwidth(
        (size["fs_runs"], size["particles"], 6 * fs.capacity), devices=[device]
    )
    out["fastslam"] = {
        "runs": fres.runs,
        "particles": size["particles"],
        "capacity": fs.capacity,
        "epochs": fres.epochs,
        "compile_seconds": fres.compile_seconds,
        "run_seconds": fres.run_seconds,
        "wall_seconds": wall,
        "particle_epochs_per_second": pe,
        "map_bytes_per_second": per_particle * pe,
        "pass_bandwidth_bytes_per_second": bw,
        "roofline_fraction": per_particle * pe / bw,
        "failed": fres.per_run["failed"].tolist(),
        "rmse_position_mean": float(np.mean(fres.rmse_position)),
        "ate": fres.per_run["ate"].tolist(),
    }
    return out


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def _paired(a32, a64, failed32, failed64):
    """The mean of the per-run differences float32 - float64 over the runs that failed in
    neither, its standard error and the float64 mean."""
    import numpy as np

    ok = ~(np.asarray(failed32) | np.asarray(failed64))
    d = np.asarray(a32)[ok] - np.asarray(a64)[ok]
    se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0
    return float(d.mean()), float(se), float(np.mean(np.asarray(a64)[ok]))


def compare(f64: dict, f32: dict, small: bool) -> list[dict]:
    """The float32-against-float64 checks: name, value, tolerance, pass."""
    tol = {k: v[1 if small else 0] for k, v in TOLERANCES.items()}
    checks = []

    def check(name, value, limit):
        checks.append({"check": name, "value": value, "tolerance": limit, "ok": value <= limit})

    for part in ("main", "fastslam"):
        new = sum(a and not b for a, b in zip(f32[part]["failed"], f64[part]["failed"]))
        check(f"{part}: runs failing in float32 only", new, 0)
    m32, m64 = f32["main"], f64["main"]
    check(
        "main: time-averaged NEES, relative",
        _rel(m32["anees_pose_mean"], m64["anees_pose_mean"]),
        tol["main_anees_rel"],
    )
    for part in ("main", "fastslam"):
        d, se, mean = _paired(
            f32[part]["ate"], f64[part]["ate"], f32[part]["failed"], f64[part]["failed"]
        )
        check(
            f"{part}: mean ATE, float32 - float64 (m)",
            abs(d),
            tol[f"{part}_ate_rel"] * mean + 4 * se,
        )
    for c32, c64 in zip(f32["capacity"], f64["capacity"]):
        d = max(abs(a - b) for a, b in zip(c32["final_pose_mean"][:2], c64["final_pose_mean"][:2]))
        check(f"capacity {c64['capacity']}: mean final position (m)", d, tol["capacity_pose_m"])
        check(
            f"capacity {c64['capacity']}: landmarks mapped, relative",
            _rel(c32["landmarks_mapped_mean"], c64["landmarks_mapped_mean"]),
            tol["capacity_landmarks_rel"],
        )
    return checks


def _table(results: dict) -> list[str]:
    lines = [f"device: {results['float64']['device']}", ""]
    lines.append(f"{'':<28}{'float64':>14}{'float32':>14}")
    r64, r32 = results["float64"], results["float32"]

    def row(label, get, fmt="{:>14.4g}"):
        lines.append(f"{label:<28}" + "".join(fmt.format(get(r)) for r in (r64, r32)))

    m = r64["main"]
    row(f"main job ({m['runs']} runs), r-ep/s", lambda r: r["main"]["run_epochs_per_second"])
    row("  compile (s)", lambda r: r["main"]["compile_seconds"])
    for i, c in enumerate(r64["capacity"]):
        row(
            f"capacity {c['capacity']} ({c['runs']} runs), r-ep/s",
            lambda r, i=i: r["capacity"][i]["run_epochs_per_second"],
        )
        row("  roofline fraction", lambda r, i=i: r["capacity"][i]["roofline_fraction"])
    f = r64["fastslam"]
    row(
        f"FastSLAM 2.0 {f['particles']} x {f['runs']}, p-ep/s",
        lambda r: r["fastslam"]["particle_epochs_per_second"],
    )
    row("  roofline fraction", lambda r: r["fastslam"]["roofline_fraction"])
    lines.append("")
    for c in results["checks"]:
        mark = "ok  " if c["ok"] else "FAIL"
        lines.append(f"{mark} {c['check']}: {c['value']:.3g} (tolerance {c['tolerance']:g})")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--small", action="store_true", help="small sizes (a CPU check of the script)")
    p.add_argument("--out", default="gpu_check_out")
    p.add_argument("--measure", choices=["float32", "float64"], help=argparse.SUPPRESS)
    p.add_argument("--to", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.measure:  # a child: one precision
        with open(args.to, "w") as f:
            json.dump(_measure(args.measure, args.small), f)
        return 0
    os.makedirs(args.out, exist_ok=True)
    results = {"small": args.small, "sizes": SMALL if args.small else FULL}
    with tempfile.TemporaryDirectory() as tmp:
        for dtype in ("float64", "float32"):
            to = os.path.join(tmp, f"{dtype}.json")
            cmd = [sys.executable, os.path.abspath(__file__), "--measure", dtype, "--to", to]
            subprocess.run(cmd + (["--small"] if args.small else []), check=True)
            with open(to) as f:
                results[dtype] = json.load(f)
    results["checks"] = compare(results["float64"], results["float32"], args.small)
    results["ok"] = all(c["ok"] for c in results["checks"])
    from jaxslam._io import write_json

    write_json(os.path.join(args.out, "gpu_check.json"), results)
    print("\n".join(_table(results)))
    return 0 if results["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
