"""FastSLAM 1.0 and 2.0 consistency on the reference map, against EKF-SLAM on the same runs.

    python experiments/fastslam_consistency.py [--data ../shared/data/bailey_webmap]
        [--runs 50] [--loops 2] [--particles 10 100 1000] [--out results/fastslam_consistency]

For FastSLAM 1.0 and 2.0 with each particle count (known association, systematic resampling
when N_eff < 0.75 P) and for EKF-SLAM, on the same simulated runs (the same study key): average
pose NEES over time with the 95 % band, position RMSE, N_eff and the number of distinct ancestors
of the initial particles over time. Writes nees.png, rmse.png, neff.png, ancestors.png,
results.md and the per-epoch series (series.npz, from which ``--replot`` redraws the figures and
the table without running anything) into the output folder.
"""

from __future__ import annotations

import argparse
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


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--loops", type=int, default=2)
    p.add_argument("--particles", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/fastslam_consistency")
    p.add_argument(
        "--replot", action="store_true", help="redraw from <out>/series.npz (no computation)"
    )
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if args.replot:
        report(args.out, **load_series(args.out))
        return
    scn = js.data.load_webmap(args.data, loops=args.loops)
    key = jr.key(args.seed)
    noise = scn.noise()
    studies = {}
    t_all = time.perf_counter()
    ekf = js.EKFSLAM.from_scenario(scn, association="known")
    studies["EKF-SLAM"] = js.montecarlo(ekf, noise, scn, runs=args.runs, key=key)
    print("EKF-SLAM done", flush=True)
    for version in (1, 2):
        for P in args.particles:
            f = js.FastSLAM.from_scenario(
                scn, num_particles=P, version=version, association="known"
            )
            name = f"FastSLAM {version}.0, {P} particles"
            studies[name] = js.montecarlo(f, noise, scn, runs=args.runs, key=key)
            print(name, "done", f"{studies[name].run_seconds:.1f} s", flush=True)
    total = time.perf_counter() - t_all
    band = next(iter(studies.values())).band(3)
    series = {}
    for name, r in studies.items():
        d = {
            "anees_pose": r.anees_pose,
            "rmse_position": r.rmse_position,
            "rmse_heading": r.rmse_heading,
            "run_seconds": np.asarray(r.run_seconds),
            "compile_seconds": np.asarray(r.compile_seconds),
            "good_runs": np.asarray(r.good_runs),
        }
        d.update({k: v for k, v in r.series.items()})
        series[name] = d
    flat = {f"{name}/{k}": v for name, d in series.items() for k, v in d.items()}
    meta = dict(runs=args.runs, loops=args.loops, total=total, band=np.asarray(band))
    with js.io.atomic_path(os.path.join(args.out, "series.npz")) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, times=scn.epoch_times, **meta, **flat)
    report(args.out, scn.epoch_times, series, **meta)


def load_series(out):
    z = np.load(os.path.join(out, "series.npz"))
    series = {}
    for k in z.files:
        if "/" in k:
            name, field = k.split("/", 1)
            series.setdefault(name, {})[field] = z[k]
    meta = {k: z[k].item() if z[k].ndim == 0 else z[k] for k in ("runs", "loops", "total", "band")}
    return dict(t=z["times"], series=series, **meta)


def _style(name):
    """EKF-SLAM black; colour by particle count, solid for FastSLAM 1.0, dashed for 2.0."""
    if not name.startswith("FastSLAM"):
        return dict(color="black", lw=1.2, ls="-")
    P = int(name.split(", ")[1].split()[0])
    colours = {10: "tab:orange", 100: "tab:blue", 1000: "tab:red", 10000: "tab:purple"}
    return dict(color=colours.get(P, "tab:gray"), lw=0.9, ls="-" if " 1.0" in name else "--")


def _smooth(y, n):
    """Centred moving average over `n` epochs (shorter windows at the ends)."""
    if n <= 1:
        return y
    k = np.ones(n)
    return np.convolve(y, k, "same") / np.convolve(np.ones_like(y), k, "same")


def _leaves(t, a, band, hold):
    """(first time the NEES is outside the band for `hold` consecutive epochs, last epoch inside
    the band)."""
    inside = (a >= band[0]) & (a <= band[1])
    last = t[np.nonzero(inside)[0][-1]] if inside.any() else 0.0
    out = (~inside).astype(int)
    run = np.convolve(out, np.ones(hold, int), "valid")
    first = t[np.argmax(run == hold)] if np.any(run == hold) else np.nan
    return first, last


def report(out, t, series, runs, loops, total, band):
    band = tuple(float(b) for b in band)
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    win = max(1, int(round(5.0 / dt)))  # 5 s moving average for the noisy particle series

    def figure(
        fname, ylabel, key, log=False, hband=None, smooth=1, scale=None, ymax=None, ymin=None
    ):
        fig, ax = plt.subplots(figsize=(10, 5))
        for name, d in series.items():
            if key not in d:
                continue
            y = np.asarray(d[key], dtype=float)
            if scale is not None:
                y = y / scale(name)
            ax.plot(t, _smooth(y, smooth), label=name, **_style(name))
        if hband is not None:
            ax.axhspan(*hband, color="tab:green", alpha=0.25, label="95% band", zorder=0)
        if log:
            ax.set_yscale("log")
        if ymin is not None:
            ax.set_ylim(bottom=ymin)
        if ymax is not None and ax.get_ylim()[1] > ymax:  # single-particle collapses: clip
            ax.set_ylim(top=ymax)
            ax.text(
                0.01,
                0.98,
                f"clipped at {ymax:.0e} (larger values off the scale)",
                transform=ax.transAxes,
                fontsize=8,
                va="top",
            )
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.set_xlim(t[0], t[-1])
        ax.grid(alpha=0.3, which="major")
        ax.legend(fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.12))
        ax.set_title(
            f"{runs} runs, {loops} loop(s) of the reference map, known association", fontsize=9
        )
        jplot.save(fig, os.path.join(out, fname))

    particles = lambda name: int(name.split(", ")[1].split()[0])
    figure(
        "nees.png",
        "average pose NEES (3 dof)",
        "anees_pose",
        log=True,
        hband=band,
        ymax=1e6,
        ymin=1.0,
    )
    figure("rmse.png", "position RMSE (m)", "rmse_position")
    figure(
        "neff.png",
        "mean N_eff / particles (5 s moving average)",
        "neff",
        smooth=win,
        scale=particles,
    )
    figure(
        "ancestors.png",
        "distinct ancestors of the initial particles",
        "distinct_ancestors",
        log=True,
    )

    rows = [
        "| filter | ANEES pose | median NEES over time | fraction of epochs in band "
        "| first out of band for 5 s (s) | last in band (s) | RMSE pos (m) | RMSE heading (deg) "
        "| mean N_eff / P | resample fraction | distinct ancestors at end | run s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, d in series.items():
        a = np.asarray(d["anees_pose"])
        inside = (a >= band[0]) & (a <= band[1])
        first, last = _leaves(t, a, band, win)
        rmse_pos = float(np.sqrt(np.nanmean(np.asarray(d["rmse_position"]) ** 2)))
        rmse_h = float(np.degrees(np.sqrt(np.nanmean(np.asarray(d["rmse_heading"]) ** 2))))
        if "neff" in d:
            P = particles(name)
            pfx = (
                f"{np.nanmean(d['neff']) / P:.3f} | {np.nanmean(d['resampled']):.3f} | "
                f"{float(d['distinct_ancestors'][-1]):.1f}"
            )
        else:
            pfx = "– | – | –"
        rows.append(
            f"| {name} | {np.nanmean(a):.3g} | {np.nanmedian(a):.3g} | {inside.mean():.2f} | "
            f"{first:.1f} | {last:.1f} | {rmse_pos:.2f} | {rmse_h:.2f} | {pfx} | "
            f"{float(d['run_seconds']):.1f} |"
        )
    text = (
        f"# FastSLAM consistency ({runs} runs, {loops} loops of the reference map, known association)\n\n"
        f"95 % band of the average pose NEES: [{band[0]:.3f}, {band[1]:.3f}]. Total wall time "
        f"{total:.0f} s (compilation included; `run s` excludes it).\n\n"
        "ANEES pose: the average pose NEES averaged over time (dominated by its largest values); "
        "first out of band for 5 s: the first time the average NEES stays outside the band for "
        "5 s; last in band: the last epoch inside the band.\n\n"
        + "\n".join(rows)
        + "\n\n![NEES](nees.png)\n![RMSE](rmse.png)\n![N_eff](neff.png)\n![ancestors](ancestors.png)\n"
    )
    js.io.write_text(os.path.join(out, "results.md"), text)
    print(text)


if __name__ == "__main__":
    main()
