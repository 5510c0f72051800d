"""Benchmark: tuning on a 2-minute log, side by side in one run.

    python experiments/bench_tuning.py [--seconds 120] [--repeats 3] [--out DIR]

The log: the reference loop simulated once (seed 3) and written as a log without ids, its first
`--seconds` (about 5000 control rows and 560 scans for 120 s), nearest-neighbour association
at the reference gates. Three measurements:

1. **Gradient modes** on the log's measurements, w.r.t. the four noise sigmas and w.r.t. those
   plus the speed scale and steering bias: one forward pass of `innovation_nll`; its gradient
   in reverse mode with the default rematerialisation (what BFGS uses by default); and in
   forward mode (``jax.jacfwd``, no rematerialisation). Best of `--repeats` after compiling,
   as ratios to the forward pass.
2. **Solvers**: BFGS on `innovation_nll` against Levenberg-Marquardt on
   `innovation_residuals`, from every sigma x3, on 4 simulated runs of 300 epochs with known
   and with nearest-neighbour association: steps to convergence, the final loss, wall time.
3. **The job**: ``jaxslam tune LOG --seconds S/2`` (fit on the first half, replay and check on
   the whole) as a user runs it, in fresh processes with the persistent compile cache in a
   fresh folder: the first call (cold cache) and the second (warm). Wall time.

Writes ``bench_tuning.json`` into `--out` (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jaxslam as js  # noqa: E402
from jaxslam import tuning as jt  # noqa: E402
from jaxslam.data import read_log, simulation_log, write_log  # noqa: E402
from jaxslam.jobs.replay import ReplayOptions, _setup  # noqa: E402


def _best(fn, repeats):
    out = fn()
    jax.block_until_ready(out)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def gradient_modes(log_dir, repeats):
    log = read_log(log_dir)
    _, filt, noise, ep, _, pose0, cov0, _ = _setup(log, ReplayOptions(blocks=0))
    meas = ep.measurements
    rows = {}
    for label, where in (
        ("4 sigmas", lambda p: p.noise),
        (
            "4 sigmas + speed scale + steering bias",
            lambda p: (p.noise, p.speed_scale, p.steering_bias),
        ),
    ):
        params = jt.ModelParams(noise)
        false = jax.tree.map(lambda _: False, params)
        spec = eqx.tree_at(where, false, replace_fn=lambda n: jax.tree.map(lambda _: True, n))
        y, frozen = eqx.partition(params, spec)
        x0, unravel = ravel_pytree(y)

        def nll(x, ce):
            p = eqx.combine(unravel(x), frozen)
            return jt.innovation_nll(
                filt, p, meas, init_pose=pose0, init_cov=cov0, checkpoint_every=ce
            )

        fwd = jax.jit(lambda x: nll(x, None))
        rev = jax.jit(jax.grad(lambda x: nll(x, "auto")))
        jfw = jax.jit(jax.jacfwd(lambda x: nll(x, None)))
        t_f = _best(lambda: fwd(x0), repeats)
        t_r = _best(lambda: rev(x0), repeats)
        t_j = _best(lambda: jfw(x0), repeats)
        g_r, g_j = np.asarray(rev(x0)), np.asarray(jfw(x0))
        rows[label] = {
            "parameters": int(x0.size),
            "forward_s": t_f,
            "reverse_remat_s": t_r,
            "forward_mode_s": t_j,
            "reverse_over_forward": t_r / t_f,
            "forward_mode_over_forward": t_j / t_f,
            "gradients_agree_rtol": float(np.max(np.abs(g_r - g_j) / (np.abs(g_j) + 1e-12))),
        }
        print(f"  {label}: {json.dumps(rows[label])}", flush=True)
    return {"epochs": int(meas.num_epochs), "capacity": filt.capacity, "modes": rows}


def solvers():
    scn = js.scenarios.loop()
    data = jax.tree.map(lambda a: a[:, :300], jt.simulate_runs(jr.key(0), scn, 4))
    pose0 = jnp.asarray(scn.params["start_pose"])
    start = scn.noise().scale(control=9, obs=9)  # every sigma x3
    out = {}
    for assoc in ("known", "nn"):
        filt = js.EKFSLAM.from_scenario(scn, association=assoc)
        for name, solver in (
            ("bfgs", optx.BFGS(rtol=1e-6, atol=1e-6)),
            ("lm", optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)),
        ):
            t0 = time.perf_counter()
            r = jt.fit(filt, start, data, solver=solver, init_pose=pose0, max_steps=100)
            ratio = np.r_[
                np.asarray(r.params.noise.control_std) / np.asarray(scn.noise().control_std),
                np.asarray(r.params.noise.obs_std) / np.asarray(scn.noise().obs_std),
            ]
            out[f"{assoc}/{name}"] = {
                "steps": r.num_steps,
                "converged": r.success,
                "loss": r.loss,
                "seconds": time.perf_counter() - t0,
                "fitted_over_true": ratio.round(4).tolist(),
            }
            print(f"  {assoc}/{name}: {json.dumps(out[f'{assoc}/{name}'])}", flush=True)
    return out


def job(log_dir, seconds, tmp):
    cache = os.path.join(tmp, "xla_cache")
    env = dict(os.environ, JAXSLAM_COMPILE_CACHE=cache)
    out = {}
    for name in ("cold cache", "warm cache"):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "jaxslam", "tune", str(log_dir), "--seconds", str(seconds / 2)]
        cmd += ["--out", os.path.join(tmp, f"tune_{name.split()[0]}")]
        p = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        r = json.loads(open(os.path.join(tmp, f"tune_{name.split()[0]}", "tune.json")).read())
        out[name] = {
            "wall_s": wall,
            "exit": p.returncode,
            "iterations": r["iterations"],
            "fit_s": r["fit_seconds"],
            "verdict": r["holdout"]["verdict"],
        }
        print(f"  {name}: {json.dumps(out[name])}", flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    tmp = a.out or tempfile.mkdtemp(prefix="bench_tuning_")
    os.makedirs(tmp, exist_ok=True)
    scn = js.scenarios.loop()
    log = simulation_log(scn, js.simulate(jr.key(3), scn), with_ids=False).head(a.seconds)
    log_dir = os.path.join(tmp, "log")
    write_log(log_dir, dataclasses.replace(log))
    print(f"log: {len(log.control_t)} control rows, {len(np.unique(log.obs_t))} scans", flush=True)
    result = {"log_seconds": a.seconds, "control_rows": int(len(log.control_t))}
    print("gradient modes:", flush=True)
    result["gradient"] = gradient_modes(log_dir, a.repeats)
    print("solvers:", flush=True)
    result["solvers"] = solvers()
    print("the tune job:", flush=True)
    result["job"] = job(log_dir, a.seconds, tmp)
    with open(os.path.join(tmp, "bench_tuning.json"), "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"-> {tmp}/bench_tuning.json")


if __name__ == "__main__":
    main()
