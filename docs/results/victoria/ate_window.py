"""ATE of replays over the GPS fixes of the first T seconds, rigidly aligned on that window
only (Horn/Umeyama, no scale), as in report.md's windowed table.

    python ate_window.py LOGDIR T REPLAY_OUT [REPLAY_OUT ...]

LOGDIR holds groundtruth.csv; each REPLAY_OUT holds a replay's trajectory.tum. Fixes are used
where the trajectory has an estimate within 1 s on both sides.
"""

import argparse
import os

import numpy as np


def window_ate(groundtruth, tum, seconds):
    t = tum[:, 0]
    j = np.clip(np.searchsorted(t, groundtruth[:, 0]), 1, len(t) - 1)
    use = (groundtruth[:, 0] >= t[0]) & (groundtruth[:, 0] <= min(t[-1], seconds))
    use &= t[j] - t[j - 1] <= 1.0
    g = groundtruth[use, 1:3]
    e = np.stack([np.interp(groundtruth[use, 0], t, tum[:, k]) for k in (1, 2)], axis=1)
    me, mg = e.mean(0), g.mean(0)
    U, _, Vt = np.linalg.svd((e - me).T @ (g - mg))
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    aligned = (Vt.T @ D @ U.T @ (e - me).T).T + mg
    return float(np.sqrt(np.mean(np.sum((aligned - g) ** 2, axis=1)))), int(use.sum())


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("log")
    p.add_argument("seconds", type=float)
    p.add_argument("replays", nargs="+")
    a = p.parse_args()
    gt = np.loadtxt(os.path.join(a.log, "groundtruth.csv"), delimiter=",", skiprows=1)
    for d in a.replays:
        ate, n = window_ate(gt, np.loadtxt(os.path.join(d, "trajectory.tum")), a.seconds)
        print(f"{d}: ATE(t < {a.seconds:g}) {ate:.2f} m over {n} fixes")


if __name__ == "__main__":
    main()
