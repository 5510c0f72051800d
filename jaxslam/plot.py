"""Figures (matplotlib only, imported lazily: ``import jaxslam.plot``)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import atomic_path  # noqa: E402


def save(fig, path) -> None:
    """Write `fig` atomically (format from the extension, PNG by default, 120 dpi) and close
    it."""
    with atomic_path(path) as tmp:
        fig.savefig(
            tmp, dpi=120, bbox_inches="tight", format=os.path.splitext(path)[1][1:] or "png"
        )
    plt.close(fig)


def nees(times, anees, band, path, *, title="Average pose NEES", label="filter", dof=3):
    """Average NEES over time with its chi-square band."""
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(times, anees, lw=1, label=label)
    ax.axhspan(band[0], band[1], color="tab:green", alpha=0.2, label="95% band")
    ax.axhline(dof, color="k", lw=0.5, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"average NEES ({dof} dof)")
    ax.set_title(title)
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3, which="both")
    save(fig, path)


def ellipse_points(mean, cov, nsigma=2.0, n=48):
    """Points of the ``nsigma`` covariance ellipse of a 2-D Gaussian."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.sqrt(np.clip(w, 0, None))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (mean[:, None] + nsigma * V @ (w[:, None] * circle)).T


def slam_map(
    path,
    *,
    true_landmarks=None,
    est_means=None,
    est_covs=None,
    est_active=None,
    true_path=None,
    est_path=None,
    extra_path=None,
    extra_label="GPS",
    title="Map",
):
    """True and estimated landmarks (with 2-sigma ellipses) and paths."""
    fig, ax = plt.subplots(figsize=(7, 7))
    if true_path is not None:
        ax.plot(true_path[:, 0], true_path[:, 1], color="0.5", lw=1, label="true path")
    if extra_path is not None:
        ax.plot(
            extra_path[:, 0], extra_path[:, 1], ".", color="tab:green", ms=1.5, label=extra_label
        )
    if est_path is not None:
        ax.plot(est_path[:, 0], est_path[:, 1], color="tab:red", lw=1, label="estimated path")
    if true_landmarks is not None:
        ax.plot(true_landmarks[:, 0], true_landmarks[:, 1], "k+", ms=8, label="true landmarks")
    if est_means is not None:
        act = np.ones(len(est_means), bool) if est_active is None else np.asarray(est_active)
        m = np.asarray(est_means)[act]
        ax.plot(m[:, 0], m[:, 1], "b.", ms=4, label="estimated landmarks")
        if est_covs is not None:
            for mu, P in zip(m, np.asarray(est_covs)[act]):
                e = ellipse_points(mu, P)
                ax.plot(e[:, 0], e[:, 1], "b-", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title + " (ellipses: 2 sigma)" if est_covs is not None else title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, path)


def errors(path, evaluation, *, title=""):
    """Position (x, y) and, where the ground truth has one, heading error of the aligned
    estimate at every ground-truth fix against time, with the filter's ±2σ, and the blind
    stretches (no detection) shaded (`jaxslam.evaluation.Evaluation`)."""
    ev = evaluation
    G, P, C, t = ev.groundtruth, ev.pose, ev.pose_cov, ev.t
    heading = G.shape[1] == 3
    rows = 3 if heading else 2
    fig, axes = plt.subplots(rows, 1, figsize=(9, 1.9 * rows + 0.6), sharex=True)
    e = G[:, :2] - P[:, :2]
    series = [(e[:, 0], C[:, 0, 0], "x error (m)"), (e[:, 1], C[:, 1, 1], "y error (m)")]
    if heading:
        dh = (G[:, 2] - P[:, 2] + np.pi) % (2 * np.pi) - np.pi
        series.append((np.degrees(dh), np.degrees(1.0) ** 2 * C[:, 2, 2], "heading error (deg)"))
    # no line across a gap in the ground truth (more than 5 median intervals without a fix)
    gap = np.diff(t) > 5 * np.median(np.diff(t)) if len(t) > 2 else np.zeros(0, bool)
    cut = np.nonzero(gap)[0] + 1
    tt = np.insert(t, cut, np.nan)
    for ax, (err, var, label) in zip(axes, series):
        s2 = np.insert(2 * np.sqrt(np.clip(var, 0, None)), cut, np.nan)
        ax.fill_between(tt, -s2, s2, color="tab:blue", alpha=0.2, lw=0, label="filter ±2σ")
        ax.plot(tt, np.insert(err, cut, np.nan), color="tab:red", lw=0.8, label="error")
        for b0, b1 in ev.blind:
            ax.axvspan(b0, b1, color="0.6", alpha=0.3, lw=0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if len(ev.blind):
        axes[0].axvspan(np.nan, np.nan, color="0.6", alpha=0.3, label="no detections")
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time (s)")
    a = ev.report.get("ate", {})
    head = (
        f"ATE {a['rmse']:.3f} m over {a['pairs']} fixes ({ev.report['alignment']['method']} "
        f"alignment); errors below with alignment {ev.report['nees']['alignment']['method']}"
        if a
        else ""
    )
    fig.suptitle(f"{title}: {head}" if title else head, fontsize=10)
    fig.tight_layout()
    save(fig, path)


def tuning(
    path,
    loss_history,
    times,
    series: dict[str, np.ndarray],
    band=None,
    *,
    ylabel="average pose NEES (3 dof)",
    reference=3.0,
    title="",
):
    """The ``tune.png`` of `jaxslam tune`: the loss per solver step, and consistency curves (NEES with its chi-square
    `band`, or NIS) before and after tuning."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
    h = np.asarray(loss_history)
    a1.plot(np.arange(len(h)), h, "o-", ms=3)
    a1.set_xlabel("solver step")
    a1.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    a1.set_ylabel("loss")
    a1.set_title("loss")
    a1.grid(alpha=0.3)
    for label, a in series.items():
        a2.plot(times, a, lw=1, label=label)
    if band is not None:
        a2.axhspan(band[0], band[1], color="tab:green", alpha=0.2, label="95% band")
    a2.axhline(reference, color="k", lw=0.5, ls="--")
    a2.set_yscale("log")
    a2.set_xlabel("time (s)")
    a2.set_ylabel(ylabel)
    a2.set_title("before and after tuning")
    a2.legend(loc="best", fontsize=8)
    a2.grid(alpha=0.3, which="both")
    if title:
        fig.suptitle(title)
    save(fig, path)
