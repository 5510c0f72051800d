"""FastSLAM 1.0 and 2.0 consistency on the reference map, against EKF-SLAM on the same runs.

    python experiments/fastslam_consistency.py [--data ../shared/data/bailey_webmap]
        [--runs 50] [--loops 2] [--particles 10 100 1000] [--out results/fastslam_consistency]

For FastSLAM 1.0 and 2.0 with each particle count (known association, systematic resampling
when N_eff < 0.75 P) and for EKF-SLAM, on the same simulated runs (the same study key): average
pose NEES over time with the 95 % band, position RMSE, N_eff and the number of distinct ancestors
of the initial particles over time. Writes nees.png, rmse.png, neff.png, ancestors.png and
results.md into the output folder.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.random as jr  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402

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
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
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
    t = scn.epoch_times

    def figure(fname, ylabel, series, log=False, hband=None):
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for name, y in series.items():
            ax.plot(t, y, lw=0.9, label=name)
        if hband is not None:
            ax.axhspan(*hband, color="tab:green", alpha=0.2, label="95% band")
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, ncol=2)
        with js._io.atomic_path(os.path.join(args.out, fname)) as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
        plt.close(fig)

    figure(
        "nees.png",
        "average pose NEES (3 dof)",
        {k: v.anees_pose for k, v in studies.items()},
        log=True,
        hband=band,
    )
    figure("rmse.png", "position RMSE (m)", {k: v.rmse_position for k, v in studies.items()})
    pf = {k: v for k, v in studies.items() if "neff" in v.series}
    figure(
        "neff.png",
        "mean N_eff / particles",
        {k: v.series["neff"] / int(k.split(", ")[1].split()[0]) for k, v in pf.items()},
    )
    figure(
        "ancestors.png",
        "distinct ancestors of the initial particles",
        {k: v.series["distinct_ancestors"] for k, v in pf.items()},
        log=True,
    )

    rows = [
        "| filter | ANEES pose | fraction of epochs in band | time NEES leaves band for good (s) | RMSE pos (m) | RMSE heading (deg) | mean N_eff | resample fraction | distinct ancestors at end | run s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in studies.items():
        s = r.summary()
        inside = (r.anees_pose >= band[0]) & (r.anees_pose <= band[1])
        leave = t[np.nonzero(inside)[0][-1]] if inside.any() else 0.0
        pfx = (
            f"{s['mean_neff']:.1f} | {s['resample_fraction']:.3f} | {s['distinct_ancestors_final']:.1f}"
            if "mean_neff" in s
            else "– | – | –"
        )
        rows.append(
            f"| {name} | {s['anees_pose']:.2f} | {s['fraction_inside_band']:.2f} | {leave:.1f} | "
            f"{s['rmse_position']:.2f} | {np.degrees(s['rmse_heading']):.2f} | {pfx} | {r.run_seconds:.1f} |"
        )
    text = (
        f"# FastSLAM consistency ({args.runs} runs, {args.loops} loops of the reference map, known association)\n\n"
        f"95 % band of the average pose NEES: [{band[0]:.3f}, {band[1]:.3f}]. Total wall time {total:.0f} s.\n\n"
        + "\n".join(rows)
        + "\n\n![NEES](nees.png)\n![RMSE](rmse.png)\n![N_eff](neff.png)\n![ancestors](ancestors.png)\n"
    )
    with js._io.atomic_path(os.path.join(args.out, "results.md")) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
    print(text)


if __name__ == "__main__":
    main()
