"""A stationary vehicle re-observing landmarks (Julier & Uhlmann 2001).

    python experiments/stationary.py [--runs 200] [--epochs 500] [--landmarks 6]
        [--heading-std-deg 5] [--pos-std 0.1] [--variants standard fej ideal iekf]
        [--seed 0] [--out results/stationary]

The vehicle (the reference bicycle) stands still at the origin, heading 0: every control is
``(V, G) = (0, 0)`` and the filter's control noise is negligible (sigma 1e-9 per step; an exactly
zero sigma is not accepted by `NoiseParams`). A handful of landmarks around it (ranges 6-25 m,
bearings within +-80 deg) are observed every epoch (8 steps of 0.025 s) with the reference
noise (0.1 m, 1 deg), known association. The filter starts from a non-zero pose covariance
``diag(pos_std^2, pos_std^2, heading_std^2)`` and an initial estimate drawn from it. The
measurements are built by hand (`jaxslam.Measurements`) and every run draws its own initial
error and observation noise; `run_filter` is vmapped over the runs.

Nothing the vehicle sees fixes the global frame, so the heading variance should stay at its
initial value forever, and the pose NEES should stay chi-square(3). The standard EKF gains
spurious information (its heading variance falls) and becomes over-confident; FEJ and the ideal
EKF (Jacobians at the truth, `IdealTruth` with the constant true pose) should not. ``iekf`` is
the iterated EKF (3 iterations), a further standard-linearisation variant.

Writes heading.png (filter heading variance over time against the initial value, and the Monte
Carlo variance of the true heading error), nees.png (average pose NEES with the 95 % band) and
results.md into the output folder.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
import jaxslam.plot as jplot  # noqa: E402

STEPS = 8  # control steps per epoch
DT = 0.025  # s
STYLE = {"standard": "-", "fej": (0, (5, 3)), "ideal": "-", "iekf": "-"}
WIDTH = {"standard": 1.4, "fej": 2.6, "ideal": 1.2, "iekf": 1.4}
LABELS = {
    "standard": "standard EKF",
    "fej": "FEJ-EKF",
    "ideal": "ideal EKF (Jacobians at the truth)",
    "iekf": "iterated EKF (3 iterations)",
}


def landmarks_around(n):
    """``n`` landmarks spread in bearing over +-80 deg at ranges 6..25 m (deterministic): the
    built-in `jaxslam.scenarios.stationary`'s."""
    return np.asarray(js.scenarios.stationary(num_landmarks=n).landmarks)


def measurements(key, sensor, pose, lms, K, obs_std):
    """One run's hand-built `Measurements`: zero controls, every landmark observed each epoch."""
    L = lms.shape[0]
    z_true = jax.vmap(sensor, (None, 0))(pose, lms)  # (L, 2)
    noise = jr.normal(key, (K, L, 2)) * obs_std
    z = z_true[None] + noise
    z = z.at[..., 1].set(js.wrap_angle(z[..., 1]))
    return js.Measurements(
        controls=jnp.zeros((K, STEPS, 2)),
        dt=jnp.full((K, STEPS), DT),
        z=z,
        valid=jnp.ones((K, L), bool),
        ids=jnp.broadcast_to(jnp.arange(L, dtype=jnp.int32), (K, L)),
        heading=jnp.zeros(K),
    )


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--epochs", type=int, default=500, help="observation epochs (0.2 s each)")
    p.add_argument("--landmarks", type=int, default=6)
    p.add_argument("--heading-std-deg", type=float, default=5.0)
    p.add_argument("--pos-std", type=float, default=0.1, help="initial x, y std (m)")
    p.add_argument(
        "--variants", nargs="+", default=["standard", "fej", "ideal", "iekf"], choices=list(LABELS)
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/stationary")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()

    K, R = args.epochs, args.runs
    pose_true = jnp.zeros(3)
    lms = jnp.asarray(landmarks_around(args.landmarks))
    motion, sensor = js.Bicycle(4.0), js.RangeBearing(30.0, math.pi / 2)
    obs_std = jnp.array([0.1, math.radians(1.0)])
    params = js.NoiseParams.from_std(control=[1e-9, 1e-9], obs=obs_std)
    P0 = jnp.diag(
        jnp.array([args.pos_std**2, args.pos_std**2, math.radians(args.heading_std_deg) ** 2])
    )
    truth = js.filters.IdealTruth(jnp.broadcast_to(pose_true, (K * STEPS + 1, 3)), lms)

    def make(variant):
        kw = dict(association="known")
        if variant == "iekf":
            kw["iterations"] = 3
        elif variant == "ideal":
            kw.update(linearization="ideal", truth=truth)
        else:
            kw["linearization"] = variant
        return js.EKFSLAM(motion, sensor, args.landmarks, **kw)

    keys = jr.split(jr.key(args.seed), R)

    def one(filt, key):
        k_init, k_obs = jr.split(key)
        pose0 = pose_true + jnp.sqrt(jnp.diag(P0)) * jr.normal(k_init, (3,))
        data = measurements(k_obs, sensor, pose_true, lms, K, obs_std)
        tr = js.run_filter(
            filt,
            params,
            data,
            init_pose=pose0,
            init_cov=P0,
            saveat=js.SaveAt(pose=True, info=False),
            throw=False,
        )
        err = js.metrics.pose_error(jnp.broadcast_to(pose_true, tr.pose.shape), tr.pose)
        return {
            "err": err,
            "nees": js.metrics.nees(err, tr.pose_cov),
            "var": jnp.diagonal(tr.pose_cov, axis1=-2, axis2=-1),
            "ok": tr.result == js.RESULTS.successful,
        }

    out = {}
    for v in args.variants:
        filt = make(v)
        t0 = time.perf_counter()
        r = jax.jit(jax.vmap(lambda k, f=filt: one(f, k)))(keys)
        r = jax.tree.map(np.asarray, r)
        r["seconds"] = time.perf_counter() - t0
        out[v] = r
        print(f"{LABELS[v]}: {R} runs x {K} epochs in {r['seconds']:.1f} s", flush=True)

    t = np.arange(1, K + 1) * STEPS * DT
    var0 = float(P0[2, 2])
    deg2 = (180 / math.pi) ** 2

    # -- heading variance --------------------------------------------------------------------------
    fig, axs = plt.subplots(1, 2, figsize=(14, 5))
    for i, (v, r) in enumerate(out.items()):
        ok = r["ok"]
        hv = r["var"][ok, :, 2] * deg2
        axs[0].plot(
            t,
            hv.mean(0),
            color=f"C{i}",
            lw=WIDTH[v],
            ls=STYLE[v],
            label=f"{LABELS[v]}: filter variance",
        )
        axs[0].fill_between(t, *np.percentile(hv, [5, 95], axis=0), color=f"C{i}", alpha=0.15, lw=0)
        mc = np.mean(r["err"][ok, :, 2] ** 2, axis=0) * deg2
        axs[0].plot(t, mc, color=f"C{i}", lw=0.8, ls="--", label=f"{LABELS[v]}: MC error variance")
        axs[1].plot(
            t, hv.mean(0) / (var0 * deg2), color=f"C{i}", lw=WIDTH[v], ls=STYLE[v], label=LABELS[v]
        )
    for ax in axs:
        ax.axhline(
            var0 * deg2 if ax is axs[0] else 1.0, color="k", ls=":", lw=1.2, label="initial value"
        )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3, which="both")
    axs[0].set_ylabel("heading variance (deg^2)")
    axs[0].set_title(
        "filter heading variance (mean over runs, 5-95 % shaded) and the Monte Carlo\n"
        "mean squared heading error (dashed)",
        fontsize=9,
    )
    axs[0].legend(fontsize=7)
    axs[1].set_ylabel("mean filter heading variance / initial heading variance")
    axs[1].set_title(
        "heading variance relative to its initial value (1 = no information)", fontsize=9
    )
    axs[1].legend(fontsize=8)
    jplot.save(fig, os.path.join(args.out, "heading.png"))

    # -- NEES ------------------------------------------------------------------------------------
    bands = {}
    fig, ax = plt.subplots(figsize=(9, 5))
    for i, (v, r) in enumerate(out.items()):
        ok = r["ok"] & np.all(np.isfinite(r["nees"]), axis=1)
        bands[v] = js.metrics.nees_band(max(int(ok.sum()), 1), 3)
        ax.plot(t, r["nees"][ok].mean(0), color=f"C{i}", lw=WIDTH[v], ls=STYLE[v], label=LABELS[v])
    band = bands[args.variants[0]]
    ax.axhspan(*band, color="tab:green", alpha=0.2, label=f"95% band ({R} runs)")
    ax.axhline(3.0, color="k", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("average pose NEES (3 dof)")
    ax.set_title(
        f"stationary vehicle, {args.landmarks} landmarks re-observed every 0.2 s, {R} runs",
        fontsize=10,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    jplot.save(fig, os.path.join(args.out, "nees.png"))

    # -- table -----------------------------------------------------------------------------------
    total = time.perf_counter() - t_all
    rows = [
        "| filter | good runs | final heading std, filter (deg) | final / initial heading "
        "variance | final RMS heading error (deg) | ANEES pose, last 10 % of epochs | "
        "ANEES pose, all epochs | fraction of epochs in band | run s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for v, r in out.items():
        ok = r["ok"] & np.all(np.isfinite(r["nees"]), axis=1)
        hv = r["var"][ok, -1, 2]
        anees = r["nees"][ok].mean(0)
        tail = anees[-max(K // 10, 1) :].mean()
        frac = js.metrics.fraction_inside(anees, bands[v])
        rms = math.degrees(math.sqrt(np.mean(r["err"][ok, -1, 2] ** 2)))
        summary[v] = (hv.mean() / var0, tail)
        rows.append(
            f"| {LABELS[v]} | {int(ok.sum())} | {math.degrees(math.sqrt(hv.mean())):.3f} | "
            f"{hv.mean() / var0:.3g} | {rms:.3f} | {tail:.2f} | {anees.mean():.2f} | "
            f"{frac:.2f} | {r['seconds']:.1f} |"
        )
    lines = []
    for v, (ratio, tail) in summary.items():
        state = "keeps" if ratio > 0.95 else "loses"
        cons = "inside" if bands[v][0] <= tail <= bands[v][1] else "outside"
        lines.append(
            f"the {LABELS[v]} {state} its heading variance (final/initial {ratio:.3g}) and its "
            f"late NEES is {tail:.2f}, {cons} the band"
        )
    text = (
        f"# Stationary vehicle re-observing landmarks ({R} Monte Carlo runs)\n\n"
        f"The vehicle stands still at the origin for {K} epochs ({t[-1]:.0f} s; zero controls, "
        f"filter control noise sigma 1e-9) and observes {args.landmarks} landmarks every 0.2 s "
        "(range-bearing, sigma 0.1 m and 1 deg, known association). Initial pose covariance "
        f"diag({args.pos_std} m, {args.pos_std} m, {args.heading_std_deg} deg)^2; each run "
        "draws its initial estimate from it and its own observation noise. 95 % band of the "
        f"average pose NEES: [{band[0]:.3f}, {band[1]:.3f}]. Total wall time {total:.0f} s.\n\n"
        + "\n".join(rows)
        + "\n\n**What the figures show (Julier & Uhlmann 2001).** Landmark observations from a "
        "vehicle that does not move carry no information about the global heading (nor x, y), "
        "so an estimator cannot reduce the heading error below its initial spread (the dashed "
        "Monte Carlo curves in `heading.png`: flat at the sample variance of the initial draw "
        "for FEJ and ideal; for the standard and iterated EKF the true error even grows, "
        "as the over-confident filter moves its heading estimate on noise) and a consistent "
        "filter "
        "should keep its heading variance there too. FEJ and ideal coincide: for a vehicle "
        "that never moves, a filter that gains no information about the pose never changes its "
        "pose estimate or covariance, so their pose NEES is exactly that of the initial error. "
        + "; ".join(lines)[0].upper()
        + "; ".join(lines)[1:]
        + ". This is Julier & Uhlmann's (2001) result: the standard EKF, linearising each "
        "update at the current estimate, gains spurious heading information and turns "
        "over-confident (`nees.png`); evaluating the Jacobians at the first estimates (FEJ) or at "
        "the truth (ideal) keeps the unobservable directions unobservable.\n\n"
        "![heading](heading.png)\n![NEES](nees.png)\n"
    )
    js.io.write_text(os.path.join(args.out, "results.md"), text)
    print(text)
    print(f"total wall time {total:.1f} s")


if __name__ == "__main__":
    main()
