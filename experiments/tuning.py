"""Experiment: recover the noise sigmas (sigma_V, sigma_G, sigma_r, sigma_b) and a steering bias
of the reference simulator on the reference map by maximising the EKF's innovation likelihood
over simulated runs, from a x3 wrong start (Abbeel et al. 2005).

    python experiments/tuning.py [--data ../shared/data/bailey_webmap] [--runs 50] [--out DIR]

The truth is the reference simulator (one loop of the map) with its default noise plus a constant
steering offset (default 1 deg) in the filter's controls. The filter starts from every sigma x3
and no bias; BFGS fits the four log-sigmas and the bias on `--runs` runs. The untuned, tuned and
true-parameter filters are then compared on `--runs` fresh runs: average pose NEES against its
chi-square band and position RMSE, over the whole loop and over the first `--window` seconds
(EKF-SLAM is known to turn over-confident once its heading uncertainty grows, Bailey et al. 2006,
so even the true parameters leave the band late in the loop).

Writes DIR/tuning.png, DIR/results.md and DIR/results.json. Acceptance (printed): every fitted
sigma within 10 % of the truth, and the tuned filter's average pose NEES inside the band where
the untuned one is not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
import jaxslam.plot as jplot  # noqa: E402
import jaxslam.tuning as jt  # noqa: E402
from jaxslam.jobs.tune import reference_dict  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
NAMES = ("sigma_v", "sigma_steer_deg", "sigma_range", "sigma_bearing_deg")


def summarise(c, times, band, window):
    a, r = c["anees"], c["rmse"]
    w = times <= window
    return {
        "anees_pose": float(np.mean(a)),
        "anees_pose_window": float(np.mean(a[w])),
        "fraction_inside_band": js.metrics.fraction_inside(a, band),
        "fraction_inside_band_window": js.metrics.fraction_inside(a[w], band),
        "rmse_position": float(np.sqrt(np.mean(r**2))),
        "rmse_position_window": float(np.sqrt(np.mean(r[w] ** 2))),
    }


def figure(path, res, times, curves, band, window):
    plt = jplot.plt
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.5))
    h = res.loss_history
    axes[0].plot(np.arange(len(h)), h, "o-", ms=3)
    axes[0].set_xlabel("BFGS step")
    axes[0].set_ylabel("innovation NLL (mean over runs)")
    axes[0].set_title("loss")
    axes[0].grid(alpha=0.3)
    for label, c in curves.items():
        axes[1].plot(times, c["anees"], lw=1, label=label)
        axes[2].plot(times, c["rmse"], lw=1, label=label)
    axes[1].axhspan(band[0], band[1], color="tab:green", alpha=0.2, label="95% band")
    axes[1].axhline(3, color="k", lw=0.5, ls="--")
    axes[1].axvline(window, color="0.5", lw=0.8, ls=":")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("time (s)")
    axes[1].set_ylabel("average pose NEES (3 dof)")
    axes[1].set_title("consistency (fresh runs)")
    axes[1].legend(fontsize=8)
    axes[1].grid(alpha=0.3, which="both")
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("position RMSE (m)")
    axes[2].set_title("accuracy (fresh runs)")
    axes[2].legend(fontsize=8)
    axes[2].grid(alpha=0.3)
    jplot._save(fig, path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--association", default="known", choices=["known", "nn"])
    p.add_argument("--steering-bias-deg", type=float, default=1.0)
    p.add_argument("--start-factor", type=float, default=3.0)
    p.add_argument("--window", type=float, default=60.0, help="seconds of the early window")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--out", default="tuning_out")
    args = p.parse_args(argv)
    t_all = time.perf_counter()

    scn = js.data.load_webmap(args.data, loops=1)
    filt = js.EKFSLAM.from_scenario(scn, association=args.association)
    pose0 = np.asarray(scn.params["start_pose"])
    bias = math.radians(args.steering_bias_deg)
    true = jt.ModelParams.from_filter(filt, scn.noise(), steering_bias=bias)
    f = math.log(args.start_factor)
    init = jt.ModelParams(
        js.NoiseParams(true.noise.log_control_std + f, true.noise.log_obs_std + f),
        wheelbase=true.wheelbase,
    )
    print(
        f"{jax.devices()[0].device_kind}, {os.cpu_count()} cores, float64; {scn.num_epochs} "
        f"epochs, {args.runs} runs, {args.association} association, capacity {filt.capacity}"
    )
    key = jr.key(args.seed)
    data = jt.simulate_runs(key, scn, args.runs, steering_bias=bias)
    fresh = jt.simulate_runs(jr.fold_in(key, 1), scn, args.runs, steering_bias=bias)

    t0 = time.perf_counter()

    def progress(k, loss):
        print(f"  step {k:3d}  loss {loss:.6f}  ({time.perf_counter() - t0:.0f} s)", flush=True)

    res = jt.fit(
        filt,
        init,
        data,
        tune=lambda q: (q.noise, q.steering_bias),
        max_steps=args.max_steps,
        init_pose=pose0,
        progress=progress,
    )
    print(
        f"fit: {res.message}, {res.num_steps} steps, {res.seconds:.1f} s "
        f"(first step incl. compilation {res.first_step_seconds:.1f} s)"
    )

    band = js.metrics.nees_band(args.runs, 3)
    times = scn.epoch_times
    curves = {
        "untuned (x3, no bias)": jt.consistency(filt, init, fresh, init_pose=pose0),
        "tuned": jt.consistency(filt, res.params, fresh, init_pose=pose0),
        "true parameters": jt.consistency(filt, true, fresh, init_pose=pose0),
    }
    summ = {k: summarise(c, times, band, args.window) for k, c in curves.items()}
    T, I, F = (reference_dict(q) for q in (true, init, res.params))
    rel = {k: F[k] / T[k] - 1 for k in NAMES}
    sigmas_ok = all(abs(v) < 0.10 for v in rel.values())

    def inside(s, key):
        return band[0] <= s[key] <= band[1]

    u, t = summ["untuned (x3, no bias)"], summ["tuned"]
    nees_ok_window = inside(t, "anees_pose_window") and not inside(u, "anees_pose_window")
    nees_ok_loop = inside(t, "anees_pose") and not inside(u, "anees_pose")

    os.makedirs(args.out, exist_ok=True)
    figure(os.path.join(args.out, "tuning.png"), res, times, curves, band, args.window)
    lines = [
        f"# Tuning on the reference map: {args.runs} runs, {scn.num_epochs} epochs (one loop), "
        f"{args.association} association",
        "",
        f"BFGS from every sigma x{args.start_factor:g} and zero steering bias: {res.message}, "
        f"{res.num_steps} steps, {res.seconds:.0f} s (first step incl. compilation "
        f"{res.first_step_seconds:.0f} s); total wall time "
        f"{time.perf_counter() - t_all:.0f} s on {os.cpu_count()} cores.",
        "",
        "| parameter | true | initial | fitted | fitted / true - 1 |",
        "| --- | --- | --- | --- | --- |",
    ]
    for k in (*NAMES, "steering_bias_deg"):
        r = f"{100 * rel[k]:+.2f} %" if k in rel else f"{F[k] - T[k]:+.4f} (abs)"
        lines.append(f"| {k} | {T[k]:.4f} | {I[k]:.4f} | {F[k]:.4f} | {r} |")
    lines += [
        "",
        f"Consistency on {args.runs} fresh runs; 95% band of the average pose NEES "
        f"[{band[0]:.3f}, {band[1]:.3f}]:",
        "",
        f"| filter | ANEES (loop) | inside band (loop) | ANEES (first {args.window:g} s) | "
        f"inside band (first {args.window:g} s) | RMSE pos loop (m) | RMSE pos first "
        f"{args.window:g} s (m) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, s in summ.items():
        lines.append(
            f"| {name} | {s['anees_pose']:.3f} | {100 * s['fraction_inside_band']:.0f} % | "
            f"{s['anees_pose_window']:.3f} | {100 * s['fraction_inside_band_window']:.0f} % | "
            f"{s['rmse_position']:.3f} | {s['rmse_position_window']:.3f} |"
        )
    lines += [
        "",
        f"Acceptance: every sigma within 10 %: **{sigmas_ok}**; tuned ANEES inside the band "
        f"where the untuned one is not: first {args.window:g} s **{nees_ok_window}**, whole "
        f"loop **{nees_ok_loop}** (the true-parameter filter: "
        f"{summ['true parameters']['anees_pose']:.3f} over the loop).",
    ]
    md = "\n".join(lines) + "\n"
    out = {
        "runs": args.runs,
        "epochs": scn.num_epochs,
        "association": args.association,
        "true": T,
        "initial": I,
        "fitted": F,
        "relative_error": rel,
        "fit_result": res.message,
        "iterations": res.num_steps,
        "fit_seconds": res.seconds,
        "first_step_seconds": res.first_step_seconds,
        "loss_history": [float(x) for x in res.loss_history],
        "nees_band": list(band),
        "window_seconds": args.window,
        "summary": summ,
        "accept_sigmas": sigmas_ok,
        "accept_nees_window": nees_ok_window,
        "accept_nees_loop": nees_ok_loop,
        "wall_seconds": time.perf_counter() - t_all,
        "cores": os.cpu_count(),
    }
    with open(os.path.join(args.out, "results.md"), "w", encoding="utf-8") as fh:
        fh.write(md)
    with open(os.path.join(args.out, "results.json"), "w", encoding="utf-8") as fh:
        json.dump(out, fh, indent=2)
    print(md)
    return 0 if sigmas_ok and nees_ok_window else 1


if __name__ == "__main__":
    raise SystemExit(main())
