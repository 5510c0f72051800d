"""The convergence properties of EKF-SLAM (Dissanayake et al. 2001; the tutorial's convergence section) on the reference map.

    python experiments/convergence.py [--data ../shared/data/bailey_webmap] [--loops 2]
        [--pos-std 1.0] [--cases standard:0 standard:1 fej:1 ideal:1] [--seed 0]
        [--out results/convergence]

One simulated run of the reference map (default 2 loops, known association, batch Cholesky
update, the reference noise), filtered by EKF-SLAM started from a *non-zero* initial pose
covariance ``P0 = diag(pos_std^2, pos_std^2, heading_std^2)``; the initial estimate is drawn from
``N(truth, P0)``, so the filter is correctly initialised. Each case ``LIN:HEADING_DEG`` is a
linearisation (``standard``, ``fej``, ``ideal``) and an initial heading std in degrees; all cases
filter the same simulated data. The landmark covariance block is recorded at every epoch with
``SaveAt(fn=...)``. The three properties of the linear-Gaussian problem (Dissanayake et al.
2001) are checked:

1. the determinant of the map covariance (log-det over the fixed set of all mapped landmarks,
   once all are in the map), of each landmark's 2x2 block and of each landmark-pair 4x4 block
   never increases;
2. the landmark estimates become fully correlated (correlation matrix early and late);
3. each landmark's covariance is bounded below by (and tends to) the vehicle covariance at the
   time of the first observation.  With a heading uncertainty the bound of landmark ``i`` is the
   vehicle covariance carried rigidly to the landmark, ``B_i = J_i P_v J_i^T`` with
   ``J_i = [[1, 0, -(y_i - y_v)], [0, 1, x_i - x_v]]`` (the common, unobservable uncertainty of
   the map frame: global x, y and heading); ``P_v`` is the predicted vehicle covariance at the
   first observation epoch and ``(x_v, y_v)`` the estimated vehicle position there, ``(x_i,
   y_i)`` the final landmark estimate. In the linear case (no heading) it is the vehicle
   position covariance itself, also drawn.

Writes into the output folder: landmark_std.png (each landmark's std against its bound, first
case), bound_ratio.png (every landmark's covariance relative to its bound, every case),
determinants.png (log-dets over time, first case; whole-map log-det for every case),
correlation.png (correlation matrices early / late, first case, and the mean |correlation| over
time, every case) and results.md.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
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

HERE = pathlib.Path(__file__).resolve().parent


def run_case(scn, data, linearization, pose0, P0):
    """Filter `data` once; returns the recorded landmark blocks, the pose track, the predicted
    vehicle covariance and mean at the first epoch, and the wall time."""
    ekf = js.EKFSLAM.from_scenario(scn, association="known", linearization=linearization)
    N = ekf.capacity

    def record(filt, state, info):  # the landmark block only: O(N^2) per epoch
        return {"Pmm": state.cov[3:, 3:], "m": state.mean[3:].reshape(N, 2), "act": state.active}

    t0 = time.perf_counter()
    tr = js.run_filter(
        ekf,
        scn.noise(),
        data.measurements,
        init_pose=pose0,
        init_cov=P0,
        saveat=js.SaveAt(pose=True, info=False, fn=record),
    )
    ex = jax.tree.map(np.asarray, tr.extra)
    seconds = time.perf_counter() - t0
    # The predicted vehicle covariance at the first observation epoch (epoch 0 here: the
    # first landmarks are seen at once), from the filter's own public triple.
    st = ekf.init(scn.noise(), pose0, P0)
    m0 = jax.tree.map(lambda a: a[0], data.measurements)
    st = ekf.predict(st, scn.noise(), m0.controls, m0.dt)
    Pv, xv = np.asarray(st.cov[:3, :3]), np.asarray(st.mean[:3])
    return ex, np.asarray(tr.pose), np.asarray(tr.pose_cov), Pv, xv, seconds


def blocks(Pmm, idx):
    """(K, 2n, 2n) blocks of the landmark covariance for slots ``idx`` (x, y interleaved)."""
    cols = (2 * np.asarray(idx)[:, None] + np.arange(2)).reshape(-1)
    return Pmm[:, cols[:, None], cols[None, :]]


def max_increase(x):
    """The largest one-epoch increase of a series (NaN while a block does not exist)."""
    dx = np.diff(x, axis=0)
    dx = dx[np.isfinite(dx)]
    return float(dx.max()) if dx.size else float("nan")


def analyse(ex, Pv, xv, pairs_too):
    K = ex["act"].shape[0]
    act = ex["act"]
    mapped = np.nonzero(act[-1])[0]
    first = np.array([np.argmax(act[:, j]) for j in mapped])
    order = mapped[np.argsort(first, kind="stable")]
    first = np.sort(first)
    n = len(order)
    B = blocks(ex["Pmm"], order)  # (K, 2n, 2n) in first-observation order
    lm = np.stack([B[:, 2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(n)], 1)
    alive = np.arange(K)[:, None] >= first[None, :]
    lam = np.linalg.eigvalsh(lm)  # (K, n, 2)
    std_max = np.where(alive, np.sqrt(np.maximum(lam[..., -1], 0)), np.nan)
    # the bound B_i = J_i Pv J_i^T at the final landmark estimate
    d = ex["m"][-1][order] - xv[:2]
    J = np.zeros((n, 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = 1.0
    J[:, 0, 2] = -d[:, 1]
    J[:, 1, 2] = d[:, 0]
    bound = J @ Pv @ J.transpose(0, 2, 1)
    bstd_max = np.sqrt(np.linalg.eigvalsh(bound)[:, -1])
    bstd_pos = math.sqrt(np.linalg.eigvalsh(Pv[:2, :2])[-1])
    # generalised eigenvalues of (P_ii, B_i): < 1 means below the bound in some direction
    Linv = np.linalg.inv(np.linalg.cholesky(bound))
    gen = np.linalg.eigvalsh(Linv[None] @ lm @ np.swapaxes(Linv, -1, -2)[None])
    gen_min = np.where(alive, gen[..., 0], np.nan)
    # the same bound with J at each landmark's first estimate (where FEJ linearises)
    d1 = ex["m"][first, order] - xv[:2]
    J1 = J.copy()
    J1[:, 0, 2] = -d1[:, 1]
    J1[:, 1, 2] = d1[:, 0]
    L1 = np.linalg.inv(np.linalg.cholesky(J1 @ Pv @ J1.transpose(0, 2, 1)))
    gen1 = np.linalg.eigvalsh(L1[None] @ lm @ np.swapaxes(L1, -1, -2)[None])
    gen_min_first = np.where(alive, gen1[..., 0], np.nan)
    ld1 = np.where(alive, np.linalg.slogdet(lm)[1], np.nan)
    out = dict(order=order, first=first, n=n, alive=alive, std_max=std_max)
    out.update(bstd_max=bstd_max, bstd_pos=bstd_pos, gen_min=gen_min, ld1=ld1)
    out["gen_min_first"] = gen_min_first
    if pairs_too:
        pa = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
        cols = (2 * pa[:, :, None] + np.arange(2)).reshape(len(pa), 4)
        pb = B[:, cols[:, :, None], cols[:, None, :]]  # (K, pairs, 4, 4)
        alive2 = np.arange(K)[:, None] >= np.maximum(first[pa[:, 0]], first[pa[:, 1]])[None]
        out["ld2"] = np.where(alive2, np.linalg.slogdet(pb)[1], np.nan)
        out["pairs"] = pa
        out["inc2"] = max_increase(out["ld2"])
    k_all = int(first[-1])
    ldall = np.full(K, np.nan)
    ldall[k_all:] = np.linalg.slogdet(B[k_all:])[1]
    # P_mm tends to singular: the share of its trace in the 3 largest eigenvalues (the common
    # x, y, heading error of the map frame) tends to 1
    ev = np.linalg.eigvalsh(B[k_all:])
    top3 = np.full(K, np.nan)
    top3[k_all:] = ev[:, -3:].sum(-1) / ev.sum(-1)
    out["top3"] = top3
    out.update(k_all=k_all, ldall=ldall, inc1=max_increase(ld1), incall=max_increase(ldall))
    # correlation coefficients
    sd = np.sqrt(np.maximum(np.diagonal(B, axis1=1, axis2=2), 1e-300))
    corr = B / (sd[:, :, None] * sd[:, None, :])
    iu = np.triu_indices(n, 1)
    both = alive[:, iu[0]] & alive[:, iu[1]]
    res = {}
    for name, c in (("x", 0), ("y", 1)):
        cc = corr[:, c::2, c::2]
        res[name] = np.where(both, np.abs(cc[:, iu[0], iu[1]]), np.nan)
    with np.errstate(all="ignore"):
        out["mean_cx"] = np.nanmean(res["x"], axis=1)
        out["mean_cy"] = np.nanmean(res["y"], axis=1)
        out["min_cx"] = np.nanmin(res["x"], axis=1)
    out["cxu"] = res["x"]
    # the correlation matrix reordered as (x_1..x_n, y_1..y_n)
    perm = np.concatenate([np.arange(0, 2 * n, 2), np.arange(1, 2 * n, 2)])
    out["corr"] = corr[:, perm[:, None], perm[None, :]]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--data", default=str(HERE.parent.parent / "shared" / "data" / "bailey_webmap"))
    p.add_argument("--loops", type=int, default=2)
    p.add_argument("--pos-std", type=float, default=1.0, help="initial x, y std (m)")
    p.add_argument(
        "--cases",
        nargs="+",
        default=["standard:0", "standard:1", "fej:1", "ideal:1"],
        help="LINEARIZATION:INITIAL_HEADING_STD_DEG; the first case is plotted in full",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/convergence")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()

    scn = js.data.load_webmap(args.data, loops=args.loops)
    k_sim, k_init = jr.split(jr.key(args.seed))
    data = js.simulate(k_sim, scn)
    unit = np.asarray(jr.normal(k_init, (3,)))  # the same initial-error draw for every case
    start = np.asarray(scn.params["start_pose"], float)
    t = scn.epoch_times
    K = len(t)
    truth = np.asarray(data.truth.pose)

    cases = {}
    for spec in args.cases:
        lin, _, hdeg = spec.partition(":")
        hdeg = float(hdeg or 0.0)
        P0 = np.diag([args.pos_std**2, args.pos_std**2, math.radians(hdeg) ** 2])
        pose0 = start + np.sqrt(np.diag(P0)) * unit
        pose0[2] = float(js.wrap_angle(pose0[2]))
        name = f"{lin} EKF, heading std {hdeg:g} deg"
        ex, pose, pose_cov, Pv, xv, sec = run_case(
            scn, data, lin, jnp.asarray(pose0), jnp.asarray(P0)
        )
        A = analyse(ex, Pv, xv, pairs_too=not cases)
        err = js.metrics.pose_error(jnp.asarray(truth), jnp.asarray(pose))
        A["nees"] = np.asarray(js.metrics.nees(err, jnp.asarray(pose_cov)))
        A["max_head_err"] = math.degrees(float(np.max(np.abs(np.asarray(err)[:, 2]))))
        A.update(Pv=Pv, seconds=sec, lin=lin, hdeg=hdeg)
        cases[name] = A
        del ex
        print(f"{name}: filtered {K} epochs in {sec:.1f} s", flush=True)

    names = list(cases)
    A = cases[names[0]]
    n = A["n"]
    cmap = plt.get_cmap("viridis")
    colors = [cmap(i / max(n - 1, 1)) for i in range(n)]

    # -- figure 1: landmark std against the bound (first case) -------------------------------------
    fig, ax = plt.subplots(figsize=(9, 5.5))
    show = np.unique(np.linspace(0, n - 1, min(n, 8)).round().astype(int))
    for i in show:
        ax.plot(t, A["std_max"][:, i], color=colors[i], lw=1.0, label=f"landmark #{i + 1}")
        ax.axhline(A["bstd_max"][i], color=colors[i], ls="--", lw=0.8)
    ax.axhline(A["bstd_pos"], color="k", ls=":", lw=1.2, label="vehicle position std at 1st obs.")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("landmark std, sqrt(largest eigenvalue of its 2x2 block) (m)")
    ax.set_title(
        f"{names[0]}: landmark std (solid) and its lower bound J P_v J^T (dashed, same colour)\n"
        f"(landmarks numbered in order of first observation; {len(show)} of {n} shown)",
        fontsize=9,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    jplot.save(fig, os.path.join(args.out, "landmark_std.png"))

    # -- figure 2: every landmark relative to its bound, every case ----------------------------------
    nc = len(cases)
    fig, axs = plt.subplots(1, nc, figsize=(4.2 * nc + 1, 4.6), sharey=True, squeeze=False)
    lo = min(np.nanmin(c["gen_min"]) for c in cases.values())
    hi = max(np.nanmax(c["gen_min"]) for c in cases.values())
    for ax, (name, C) in zip(axs[0], cases.items()):
        for i in range(C["n"]):
            ax.plot(t, C["gen_min"][:, i], color=colors[i % n], lw=0.6)
        ax.axhline(1.0, color="r", lw=1.5, label="the bound")
        ax.set_yscale("log")
        ax.set_ylim(min(lo, 0.9) / 1.1, hi * 1.1)
        ax.set_xlabel("time (s)")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, loc="upper right")
    axs[0, 0].set_ylabel("smallest eigenvalue of B_i^-1/2 P_ii B_i^-1/2\n(< 1: below the bound)")
    fig.suptitle(
        "each landmark's covariance P_ii relative to its lower bound B_i = J_i P_v J_i^T "
        "(one line per landmark)",
        fontsize=10,
    )
    jplot.save(fig, os.path.join(args.out, "bound_ratio.png"))

    # -- figure 3: determinants --------------------------------------------------------------------
    fig, axs = plt.subplots(1, 3, figsize=(16, 4.8))
    for i in range(n):
        axs[0].plot(t, A["ld1"][:, i], color=colors[i], lw=0.7)
    axs[0].set_title(f"{names[0]}:\nlog det of each landmark's 2x2 block", fontsize=9)
    npair = A["pairs"].shape[0]
    sel = np.unique(np.linspace(0, npair - 1, min(npair, 40)).round().astype(int))
    for q in sel:
        axs[1].plot(t, A["ld2"][:, q], color=colors[A["pairs"][q, 0]], lw=0.6)
    axs[1].set_title(
        f"{names[0]}:\nlog det of landmark-pair 4x4 blocks ({len(sel)} of {npair} pairs)",
        fontsize=9,
    )
    for name, C in cases.items():
        axs[2].plot(t, C["ldall"], lw=1.2, label=name)
    axs[2].set_title(
        f"log det of the map covariance over all {n} mapped landmarks\n"
        f"(from t = {t[A['k_all']]:.1f} s, when the last one is mapped)",
        fontsize=9,
    )
    axs[2].legend(fontsize=7)
    for ax in axs:
        ax.set_xlabel("time (s)")
        ax.set_ylabel("log det (natural log of m^(2 x landmarks))")
        ax.grid(alpha=0.3)
    jplot.save(fig, os.path.join(args.out, "determinants.png"))

    # -- figure 4: correlations --------------------------------------------------------------------
    k_early = int(min(A["first"][min(n - 1, max(n // 3, 1))], K - 1))
    fig = plt.figure(figsize=(18, 5.6), layout="constrained")
    gs = fig.add_gridspec(1, 3, width_ratios=[1, 1, 1.25])
    for col, (k, label) in enumerate(((k_early, "early"), (K - 1, "final"))):
        ax = fig.add_subplot(gs[0, col])
        c = A["corr"][k].copy()
        a2 = np.concatenate([A["alive"][k], A["alive"][k]])
        c[~a2, :] = np.nan
        c[:, ~a2] = np.nan
        im = ax.imshow(c, vmin=-1, vmax=1, cmap="RdBu_r", interpolation="nearest")
        ax.axhline(n - 0.5, color="k", lw=0.8)
        ax.axvline(n - 0.5, color="k", lw=0.8)
        ax.set_title(
            f"{names[0]}\ncorrelation matrix of the landmarks, {label}: t = {t[k]:.1f} s "
            f"({int(A['alive'][k].sum())} mapped)",
            fontsize=9,
        )
        ticks = [n // 2, n + n // 2]
        ax.set_xticks(ticks, ["x of landmarks 1..n", "y of landmarks 1..n"], fontsize=8)
        ax.set_yticks(ticks, ["x 1..n", "y 1..n"], fontsize=8, rotation=90, va="center")
        fig.colorbar(im, ax=ax, shrink=0.8, label="correlation coefficient")
    ax = fig.add_subplot(gs[0, 2])
    for ci, (name, C) in enumerate(cases.items()):
        col = f"C{ci}"
        ax.plot(t, C["mean_cx"], color=col, lw=1.3, label=f"{name}: mean |rho| x-x")
        ax.plot(t, C["mean_cy"], color=col, lw=1.0, ls="--", label="  mean |rho| y-y")
        ax.plot(t, C["min_cx"], color=col, lw=0.6, ls=":", label="  min |rho| x-x")
    for ci, (name, C) in enumerate(cases.items()):
        ax.plot(
            t,
            C["top3"],
            color=f"C{ci}",
            lw=2.2,
            alpha=0.5,
            label="share of tr P_mm in its top 3 eigenvalues (thick)" if ci == 0 else None,
        )
    ax.axvline(t[k_early], color="grey", ls=":", lw=1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|correlation coefficient| between landmarks")
    ax.set_title(
        "correlation between landmark coordinates over time (mapped landmarks)", fontsize=9
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5, ncol=2, loc="lower right")
    jplot.save(fig, os.path.join(args.out, "correlation.png"))

    # -- table -------------------------------------------------------------------------------------
    total = time.perf_counter() - t_all
    rows = ["| quantity | " + " | ".join(names) + " |", "|---|" + "---|" * nc]

    def row(label, f):
        rows.append(f"| {label} | " + " | ".join(f(C) for C in cases.values()) + " |")

    def q3(a):
        return "{:.3f} / {:.3f} / {:.3f}".format(*np.nanpercentile(a, [0, 50, 100]))

    row("landmarks mapped", lambda C: f"{C['n']}")
    row(
        "predicted vehicle std at 1st obs. x, y (m), heading (deg)",
        lambda C: "{:.3f}, {:.3f}, {:.3f}".format(
            *np.sqrt(np.diag(C["Pv"]))[:2], math.degrees(math.sqrt(C["Pv"][2, 2]))
        ),
    )
    row(
        "final landmark std sqrt(lambda_max) (m): min / median / max",
        lambda C: q3(C["std_max"][-1]),
    )
    row(
        "bound std sqrt(lambda_max(J P_v J^T)) (m): min / median / max", lambda C: q3(C["bstd_max"])
    )
    row(
        "final std / bound std: min / median / max",
        lambda C: q3(C["std_max"][-1] / C["bstd_max"]),
    )
    row(
        "smallest generalised eigenvalue of (P_ii, B_i), all landmarks and epochs",
        lambda C: f"{np.nanmin(C['gen_min']):.3f}",
    )
    row(
        "same, bound with J at each landmark's first estimate",
        lambda C: f"{np.nanmin(C['gen_min_first']):.3f}",
    )
    row(
        "landmarks that go below their bound (generalised eigenvalue < 0.99)",
        lambda C: f"{int(np.sum(np.nanmin(C['gen_min'], axis=0) < 0.99))} of {C['n']}",
    )
    row("largest one-epoch increase of log det, 2x2 blocks", lambda C: f"{C['inc1']:.1e}")
    row(
        "largest one-epoch increase of log det, 4x4 pair blocks (all pairs)",
        lambda C: f"{C['inc2']:.1e}" if "inc2" in C else "-",
    )
    row(
        "largest one-epoch increase of log det, whole map (fixed set)",
        lambda C: f"{C['incall']:.1e}",
    )
    row(
        "log det of the whole map: when complete -> final",
        lambda C: f"{C['ldall'][C['k_all']]:.1f} -> {C['ldall'][-1]:.1f}",
    )
    row(
        f"mean abs corr. of landmark x-coords: t = {t[k_early]:.0f} s -> final",
        lambda C: f"{C['mean_cx'][k_early]:.3f} -> {C['mean_cx'][-1]:.3f}",
    )
    row(
        f"mean abs corr. of landmark y-coords: t = {t[k_early]:.0f} s -> final",
        lambda C: f"{C['mean_cy'][k_early]:.3f} -> {C['mean_cy'][-1]:.3f}",
    )
    row("min abs corr. of landmark x-coords, final", lambda C: f"{C['min_cx'][-1]:.3f}")
    row(
        "share of tr P_mm in its 3 largest eigenvalues: when complete -> final",
        lambda C: f"{C['top3'][C['k_all']]:.3f} -> {C['top3'][-1]:.3f}",
    )
    row("mean pose NEES of the run (3 expected)", lambda C: f"{np.nanmean(C['nees']):.1f}")
    row("largest heading error of the run (deg)", lambda C: f"{C['max_head_err']:.1f}")
    row("filter run time (s, incl. compilation)", lambda C: f"{C['seconds']:.1f}")

    def below(C):
        return int(np.sum(np.nanmin(C["gen_min"], axis=0) < 0.99))

    verdicts = " ".join(
        f"*{name}*: {below(C)} of {C['n']} landmarks below the bound (smallest generalised "
        f"eigenvalue {np.nanmin(C['gen_min']):.3f}, median final std / bound "
        f"{np.median(C['std_max'][-1] / C['bstd_max']):.3f})."
        for name, C in cases.items()
    )
    text = (
        f"# Convergence properties of EKF-SLAM ({args.loops} loops of the reference map, "
        "one simulated run, known association)\n\n"
        f"Seed {args.seed}; {K} epochs ({t[-1]:.0f} s); all cases filter the same data. "
        f"Initial pose covariance diag({args.pos_std} m, {args.pos_std} m, heading std)^2 with "
        "the heading std of each case; the initial estimate is drawn from it (the same unit "
        "draw for every case). Bound of landmark i: B_i = J_i P_v J_i^T, P_v the predicted "
        "vehicle covariance at the first observation epoch (t = "
        f"{t[0]:.1f} s), J_i at the final landmark estimate. Total wall time {total:.0f} s.\n\n"
        + "\n".join(rows)
        + "\n\n"
        "**What the figures show (Dissanayake et al. 2001; the tutorial's convergence section).** "
        "(1) `determinants.png`: the log-determinant of every landmark's 2x2 block, of every "
        "landmark-pair 4x4 block and of the whole map block (the fixed set of all mapped "
        "landmarks, from the epoch the last one is added) never increases (largest one-epoch "
        f"increase {A['inc1']:.1e} / {A['inc2']:.1e} / {A['incall']:.1e}): the EKF leaves P_mm "
        "untouched in prediction and only subtracts W S W^T in updates; the big drop near "
        "t = 220 s is the loop closure. "
        "(2) `correlation.png`: early in the run only landmarks seen close together are strongly "
        f"correlated; by the end, in the first case ({names[0]}), nearly every x-coordinate is "
        f"strongly correlated with every other (mean |rho| x-x {A['mean_cx'][-1]:.3f}, y-y "
        f"{A['mean_cy'][-1]:.3f}; x-y correlations stay small because P0 is diagonal) and "
        f"{A['top3'][-1]:.3f} of the trace of P_mm lies in its 3 largest eigenvalues: the map "
        "error becomes one common error of the map frame (P_mm tends to singular) and the "
        "relative map becomes exact. The coefficients rise towards 1 but are not 1 after these "
        "loops (the relative map is still converging). With a heading uncertainty the common "
        "error is a rotation about the start as well as a translation, so the limit is a rank-3 "
        "matrix, not all +-1: pairwise x-x coefficients of landmarks on opposite sides of the "
        "start can go to 0 (the consistent FEJ / ideal cases), while the top-3 share still tends "
        "to 1. The standard EKF with heading uncertainty looks *more* correlated only because "
        "it has (spuriously) lost most of its heading uncertainty. "
        "(3) `landmark_std.png`, `bound_ratio.png`: each landmark's std falls towards the "
        "bound set by the vehicle covariance at the first observation, carried rigidly to the "
        "landmark. "
        + verdicts
        + " A landmark covariance below its bound means the filter has gained information about "
        "the unobservable global frame (x, y, heading) of the map, which no relative measurement "
        "can give: the spurious heading information of the standard EKF's linearisation "
        "(Julier & Uhlmann 2001; Huang et al. 2008). With translation-only "
        "initial uncertainty the standard EKF keeps the bound, as in the linear case. "
        "The FEJ EKF's unobservable directions are those of the system linearised at its first "
        "estimates: measured with J at each landmark's first estimate it never goes below the "
        "bound (row 'same, bound with J at each landmark's first estimate'); the landmarks "
        "it puts below the bound at the final estimates are the last ones mapped before the "
        "loop closure, whose first estimates are metres off. The ideal EKF keeps the bound.\n\n"
        "![landmark std](landmark_std.png)\n![bound ratio](bound_ratio.png)\n"
        "![determinants](determinants.png)\n![correlation](correlation.png)\n"
    )
    js.io.write_text(os.path.join(args.out, "results.md"), text)
    print(text)
    print(f"total wall time {total:.1f} s")


if __name__ == "__main__":
    main()
