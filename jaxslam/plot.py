"""Figures (matplotlib only, imported lazily: ``import jaxslam.plot``).

The figures are `matplotlib.figure.Figure` objects drawn without pyplot: nothing here touches
the user's backend or pyplot's figure list, and a file is rendered by Agg whatever the
backend (a notebook's interactive one included)."""

from __future__ import annotations

import os
import sys

import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ._io import atomic_path


def save(fig, path) -> None:
    """Write `fig` atomically (format from the extension, PNG by default, 120 dpi) and close
    it."""
    # A figure with a layout engine (``layout="constrained"``) is laid out as it draws; any
    # other is cropped to its artists (``bbox_inches="tight"``, which draws it twice).
    tight = "tight" if fig.get_layout_engine() is None else None
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches=tight, format=os.path.splitext(path)[1][1:] or "png")
    pyplot = sys.modules.get("matplotlib.pyplot")
    if pyplot is not None and fig.canvas.manager is not None:  # a figure of pyplot's
        pyplot.close(fig)


def nees(times, anees, band, path, *, title="Average pose NEES", label="filter", dof=3):
    """Average NEES over time with its chi-square band."""
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.subplots()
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
    """Points of the ``nsigma`` covariance ellipse of a 2-D Gaussian: ``(n, 2)``, or
    ``(..., n, 2)`` for stacked means ``(..., 2)`` and covariances ``(..., 2, 2)``."""
    mean, cov = np.asarray(mean), np.asarray(cov)
    w, V = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    w = np.sqrt(np.clip(w, 0, None))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])  # (2, n)
    return mean[..., None, :] + nsigma * np.swapaxes(V @ (w[..., :, None] * circle), -1, -2)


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
    fig = Figure(figsize=(7, 7), layout="constrained")
    ax = fig.subplots()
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
        if est_covs is not None and len(m):
            # one artist for all ellipses (an artist per ellipse is a draw call per ellipse)
            ellipses = ellipse_points(m, np.asarray(est_covs)[act])
            ax.add_collection(LineCollection(ellipses, colors="b", linewidths=0.6))
            ax.update_datalim(ellipses.reshape(-1, 2))
            ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title + " (ellipses: 2 sigma)" if est_covs is not None else title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, path)


def update_nis(path, t, nis, updated, *, gate, expected):
    """The ``nis.png`` of a replay: the NIS of each observation that updated the filter
    (`updated`, ``(T, M)``, over `nis` ``(T, M)`` at times `t`), its running mean over
    epochs, the association gate and the mean a consistent filter's gated NIS has."""
    t, nis, updated = np.asarray(t), np.asarray(nis), np.asarray(updated, bool)
    k, slot = np.nonzero(updated)
    fig = Figure(figsize=(9, 4), layout="constrained")
    ax = fig.subplots()
    ax.plot(t[k], nis[k, slot], ".", ms=1.0, color="tab:blue", alpha=0.4, label="NIS")
    m = updated.sum(axis=1)
    per = np.where(m > 0, np.where(updated, nis, 0).sum(axis=1) / np.maximum(m, 1), np.nan)
    ok = np.isfinite(per)
    if ok.sum() > 0:
        w = max(1, min(100, int(ok.sum()) // 20))
        run = np.convolve(per[ok], np.ones(w) / w, mode="same")
        ax.plot(t[ok], run, color="tab:red", lw=1.2, label=f"mean over {w} epochs")
    ax.axhline(gate, color="k", lw=0.8, ls=":", label=f"gate {gate:g}")
    ax.axhline(expected, color="tab:green", lw=1, ls="--", label=f"consistent mean {expected:.2f}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NIS (2 dof)")
    ax.set_title("Innovation consistency of the updates")
    ax.legend(loc="upper right", fontsize=8)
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
    fig = Figure(figsize=(9, 1.9 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True)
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
        if len(ev.blind):  # one artist for all the stretches, full height
            spans = [[(b0, 0), (b1, 0), (b1, 1), (b0, 1)] for b0, b1 in ev.blind]
            ax.add_collection(
                PolyCollection(
                    spans, transform=ax.get_xaxis_transform(), facecolors="0.6", alpha=0.3, lw=0
                ),
                autolim=False,
            )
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
    fig = Figure(figsize=(12, 4), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    h = np.asarray(loss_history)
    a1.plot(np.arange(len(h)), h, "o-", ms=3)
    a1.set_xlabel("solver step")
    a1.xaxis.set_major_locator(MaxNLocator(integer=True))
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
