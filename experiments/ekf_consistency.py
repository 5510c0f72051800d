"""EKF-SLAM consistency on the reference map: the standard EKF and the published fixes
(Bailey et al., IROS 2006; Huang et al. 2008).

    python experiments/ekf_consistency.py [--data ../shared/data/bailey_webmap] [--runs 50]
        [--scenario NAME] [--loops 2] [--association known] [--iterations 3]
        [--variants standard heading steer2 iekf fej ideal] [--seed 0]
        [--out results/ekf_consistency]

`--scenario NAME` studies a built-in scenario instead of the reference map (`circle`: the
unicycle circle of Huang et al., 8 turns by default; `--loops` overrides its turns). Every
variant filters the same simulated runs (the same study key; the scenario's true noise, zero
initial covariance, its start), with `jaxslam.montecarlo`:

- ``standard``: the reference EKF (batch update, Cholesky form);
- ``heading``: with the known-heading sensor (``heading_sensor=True``, sigma 0.01 deg);
- ``steer2``: "stabilising noise": the filter's steering sigma doubled (``NoiseParams.scale``
  multiplies covariances, so the steering variance x4); the simulation keeps the true noise;
- ``iekf``: the iterated EKF (``iterations`` Gauss-Newton iterations per update);
- ``fej``: first-estimates Jacobians;
- ``ideal``: Jacobians at the true state (`IdealTruth` from the scenario).

For each: the average pose NEES over time against the 95 % chi-square band of the number of
good runs, the time at which the NEES leaves the band for good (the last epoch inside it) and
the true heading uncertainty at that time, measured as the Monte Carlo RMS of the heading error
over the runs (`MonteCarloResult.rmse_heading`; the spread of the true error, not the filter's
own variance). Writes nees.png (NEES over time, log scale, with the band), heading.png (RMS
heading error over time), results.md and results.json into the output folder.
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
# One CPU device per core this process may use (as the CLI does): studies shard runs over them.
CORES = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count())
jax.config.update("jax_num_cpu_devices", len(CORES))

import jax.random as jr  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
import jaxslam.plot as jplot  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
LABELS = {
    "standard": "standard EKF",
    "heading": "EKF + heading sensor",
    "steer2": "EKF, filter steering sigma x2",
    "iekf": "iterated EKF",
    "fej": "FEJ-EKF",
    "ideal": "ideal EKF (Jacobians at the truth)",
}


def leave_index(anees, band):
    """Index of the last epoch inside the band (None if never inside); the NEES is outside
    the band for good after it (if it is not the last epoch)."""
    inside = (anees >= band[0]) & (anees <= band[1])
    idx = np.nonzero(inside)[0]
    return int(idx[-1]) if idx.size else None


def smooth(y, w):
    """Centred moving average over ``w`` epochs (shrinking at the ends)."""
    if w <= 1:
        return np.asarray(y, float)
    k = np.ones(w)
    num = np.convolve(np.nan_to_num(y), k, mode="same")
    den = np.convolve(np.isfinite(y).astype(float), k, mode="same")
    return num / np.maximum(den, 1e-12)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--scenario", default=None, help="a built-in scenario instead of --data")
    p.add_argument("--loops", type=int, default=None, help="default: 2 of the reference map")
    p.add_argument("--association", default="known", choices=["known", "nn"])
    p.add_argument("--iterations", type=int, default=3, help="IEKF iterations")
    p.add_argument(
        "--variants", nargs="+", default=list(LABELS), choices=list(LABELS), metavar="VARIANT"
    )
    p.add_argument(
        "--smooth-s", type=float, default=5.0, help="moving-average window (s) of the smoothed NEES"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/ekf_consistency")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()

    if args.scenario is None:
        loops = 2 if args.loops is None else args.loops
        scn = js.data.load_webmap(args.data, loops=loops)
        where = f"{loops} loops of the reference map"
    else:
        extra = {} if args.loops is None else {"loops": args.loops}
        scn = js.scenarios.by_name(args.scenario, **extra)
        where = (
            f"{scn.params['loops']} loops of the {args.scenario} scenario ({scn.params['motion']})"
        )
    noise = scn.noise()
    key = jr.key(args.seed)
    assoc = args.association

    def setup(v):
        params = noise
        kw = dict(association=assoc)
        if v == "heading":
            kw["heading_sensor"] = True
        elif v == "steer2":
            params = noise.scale(control=np.array([1.0, 4.0]))  # sigma_G x2
        elif v == "iekf":
            kw["iterations"] = args.iterations
        elif v in ("fej", "ideal"):
            kw["linearization"] = v
        return js.EKFSLAM.from_scenario(scn, **kw), params

    studies = {}
    for v in args.variants:
        filt, params = setup(v)
        studies[v] = js.montecarlo(filt, params, scn, runs=args.runs, key=key)
        r = studies[v]
        print(
            f"{LABELS[v]}: compile {r.compile_seconds:.1f} s, {args.runs} runs "
            f"{r.run_seconds:.1f} s, failed {r.failed_runs}",
            flush=True,
        )
    total = time.perf_counter() - t_all
    t = scn.epoch_times
    w = max(int(round(args.smooth_s / (t[1] - t[0]))), 1)

    # -- the table ---------------------------------------------------------------------------------
    rows = [
        "| filter | good runs | band | ANEES pose (all epochs) | fraction of epochs in band | "
        "NEES leaves the band for good at (s) | RMS heading error then (deg) | "
        f"same for the {args.smooth_s:g} s moving average of the NEES: (s) | (deg) | "
        "ANEES pose, last 10 % | RMS heading error at the end (deg) | RMSE position (m) | "
        "compile + run s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    out = {}
    for v, r in studies.items():
        band = r.band(3)
        s = r.summary()
        li = leave_index(r.anees_pose, band)
        K = len(t)
        if li is None:
            leave, hd, leave_s = float("nan"), float("nan"), "never inside"
        elif li == K - 1:
            leave, hd, leave_s = float(t[li]), math.degrees(r.rmse_heading[li]), "stays inside"
        else:
            leave, hd = float(t[li]), math.degrees(r.rmse_heading[li])
            leave_s = f"{leave:.1f}"
        ls_ = leave_index(smooth(r.anees_pose, w), band)
        if ls_ is None:
            sm_leave, sm_hd = float("nan"), float("nan")
            sm_s = "never inside | –"
        elif ls_ == K - 1:
            sm_leave, sm_hd = float("nan"), float("nan")
            sm_s = "stays inside | –"
        else:
            sm_leave, sm_hd = float(t[ls_]), math.degrees(r.rmse_heading[ls_])
            sm_s = f"{sm_leave:.1f} | {sm_hd:.2f}"
        tail = float(np.nanmean(r.anees_pose[-max(K // 10, 1) :]))
        hd_end = math.degrees(r.rmse_heading[-1])
        hd_s = f"{hd:.2f}" if np.isfinite(hd) else "–"
        rows.append(
            f"| {LABELS[v]} | {r.good_runs} | [{band[0]:.2f}, {band[1]:.2f}] | "
            f"{s['anees_pose']:.2f} | {s['fraction_inside_band']:.2f} | {leave_s} | {hd_s} | {sm_s} | "
            f"{tail:.2f} | {hd_end:.2f} | {s['rmse_position']:.2f} | "
            f"{r.compile_seconds + r.run_seconds:.0f} |"
        )
        out[v] = {
            "label": LABELS[v],
            "good_runs": r.good_runs,
            "band": list(band),
            "anees_pose": s["anees_pose"],
            "fraction_inside_band": s["fraction_inside_band"],
            "leave_time_s": leave if np.isfinite(leave) else None,
            "leaves_for_good": li is not None and li < K - 1,
            "rms_heading_deg_at_leave": hd if np.isfinite(hd) else None,
            "smoothed_leave_time_s": sm_leave if np.isfinite(sm_leave) else None,
            "rms_heading_deg_at_smoothed_leave": sm_hd if np.isfinite(sm_hd) else None,
            "anees_pose_last10pct": tail,
            "rms_heading_deg_end": hd_end,
            "rmse_position": s["rmse_position"],
            "compile_seconds": r.compile_seconds,
            "run_seconds": r.run_seconds,
        }

    # -- figures -----------------------------------------------------------------------------------
    band = next(iter(studies.values())).band(3)
    fig, ax = plt.subplots(figsize=(11, 5.5))
    for i, (v, r) in enumerate(studies.items()):
        ax.plot(t, r.anees_pose, color=f"C{i}", lw=0.4, alpha=0.35)
        ax.plot(t, smooth(r.anees_pose, w), color=f"C{i}", lw=1.5, label=LABELS[v])
        li = leave_index(r.anees_pose, r.band(3))
        if li is not None and li < len(t) - 1:
            ax.axvline(t[li], color=f"C{i}", ls=":", lw=1.0)
    ax.axhspan(*band, color="tab:green", alpha=0.2, label=f"95% band ({args.runs} runs)")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("average pose NEES (3 dof)")
    ax.set_title(
        f"EKF-SLAM consistency, {args.runs} runs, {where}, "
        f"{assoc} association\n(thin: per epoch; thick: {args.smooth_s:g} s moving average; "
        "dotted: the per-epoch NEES leaves the band for good)",
        fontsize=10,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2)
    jplot.save(fig, os.path.join(args.out, "nees.png"))

    fig, axs = plt.subplots(1, 2, figsize=(15, 5))
    for i, (v, r) in enumerate(studies.items()):
        axs[0].plot(t, np.degrees(r.rmse_heading), color=f"C{i}", lw=0.9, label=LABELS[v])
        li = leave_index(r.anees_pose, r.band(3))
        if li is not None and li < len(t) - 1:
            axs[0].plot(t[li], np.degrees(r.rmse_heading[li]), "o", color=f"C{i}", ms=6)
        axs[1].plot(t, r.rmse_position, color=f"C{i}", lw=0.9, label=LABELS[v])
    axs[0].set_ylabel("RMS heading error over the runs (deg)")
    axs[0].set_title("true heading uncertainty (dots: where the NEES leaves the band)", fontsize=9)
    axs[0].set_yscale("log")
    axs[1].set_ylabel("RMS position error over the runs (m)")
    axs[1].set_title("position RMSE", fontsize=9)
    for ax in axs:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    jplot.save(fig, os.path.join(args.out, "heading.png"))

    # -- text --------------------------------------------------------------------------------------
    def verdict(v):
        o = out[v]
        if o["leave_time_s"] is None:
            return f"{o['label']}: never inside the band"
        if not o["leaves_for_good"]:
            return f"{o['label']}: inside the band at the end (ANEES {o['anees_pose']:.2f})"
        return (
            f"{o['label']}: leaves the band for good at {o['leave_time_s']:.0f} s "
            f"(RMS heading error {o['rms_heading_deg_at_leave']:.2f} deg), late ANEES "
            f"{o['anees_pose_last10pct']:.1f}"
        )

    text = (
        f"# EKF-SLAM consistency and its fixes ({args.runs} runs, {where}, {assoc} "
        "association)\n\n"
        "Every variant filters the same simulated runs (seed "
        f"{args.seed}; the scenario's true noise; zero initial covariance). 'Leaves the band for good' is "
        "the last epoch at which the average pose NEES is inside its 95 % band; the heading "
        "uncertainty there is the Monte Carlo RMS heading error over the runs (the true error's "
        "spread, `MonteCarloResult.rmse_heading`). The IEKF uses "
        f"{args.iterations} iterations; 'steering sigma x2' inflates only the filter's steering "
        f"noise. Total wall time {total:.0f} s.\n\n"
        + "\n".join(rows)
        + "\n\n**What the figures show (Bailey et al. 2006; Huang et al. 2008).** "
        + "; ".join(verdict(v) for v in studies)[0].upper()
        + "; ".join(verdict(v) for v in studies)[1:]
        + ". Published behaviour (Bailey et al. 2006): the standard EKF becomes over-confident "
        "once the true heading uncertainty exceeds a limit; a heading sensor keeps it "
        "consistent for long; stabilising noise and the iterated EKF do not fix it; FEJ "
        "(Huang et al. 2008) and the ideal EKF are much better.\n\n"
        "![NEES](nees.png)\n![heading](heading.png)\n"
    )
    js.io.write_text(os.path.join(args.out, "results.md"), text)
    with js.io.atomic_path(os.path.join(args.out, "results.json")) as tmp:
        with open(tmp, "w") as f:
            json.dump(
                {"runs": args.runs, "scenario": where, "association": assoc, "variants": out},
                f,
                indent=2,
            )
    print(text)
    print(f"total wall time {total:.1f} s")


if __name__ == "__main__":
    main()
