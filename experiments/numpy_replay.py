"""A plain-numpy EKF-SLAM replay of a log folder, with its map plot: the baseline that
``experiments/bench_small_jobs.py`` times ``jaxslam replay`` against.

    python experiments/numpy_replay.py LOG [--seconds S] [--out DIR] [--no-plots]

What a user would write in a script, without jaxslam: read ``log.json``, ``controls.csv`` and
``observations.csv`` with numpy; at every scan, predict through the zero-order-held controls
since the last one (the log's motion model: ``bicycle``, ``unicycle`` or ``acfr_ute``, with the
white-noise convention ``Q nominal_dt / dt`` of `jaxslam.models.WhiteControlNoise`), associate
each observation by nearest neighbour (the NIS gates of the log, 4 and 25 by default), update
with the associated ones in one batch and add the new ones; then plot the map and the path
(Agg). The filter's linear algebra is that of tests/numpy_reference.py (``ekf_update``,
``ekf_augment``, ``nn_associate``), the independent reference of the test suite; the dynamic
state grows with the map, as the MATLAB simulators' does.

It prints the wall time of its parts and the number of landmarks and the final pose, and
writes ``numpy_replay.json`` (and ``map.png``) into `--out`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

T_START = time.perf_counter()

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
import numpy_reference as ref  # noqa: E402


def _motion(cfg):
    """(f(pose, u, dt), jacobians(pose, u, dt) -> (Fx, Fu)) of the log's motion model."""
    name = cfg["model"]
    if name == "bicycle":
        wb = cfg.get("wheelbase", 4.0)
        return (lambda x, u, dt: ref.bicycle(x, u, dt, wb)), (
            lambda x, u, dt: ref.bicycle_jacobians(x, u, dt, wb)
        )
    if name == "unicycle":
        return ref.unicycle, ref.unicycle_jacobians
    if name == "acfr_ute":
        L, H, a, b = (cfg.get(k, d) for k, d in (("L", 2.83), ("H", 0.76), ("a", 0.95), ("b", 0.5)))

        def rates(x, u):
            tan = np.tan(u[1])
            vc = u[0] / (1 - H / L * tan)
            w = vc * tan / L
            s, c = np.sin(x[2]), np.cos(x[2])
            return vc, w, tan, s, c

        def f(x, u, dt):
            vc, w, _, s, c = rates(x, u)
            return np.array(
                [
                    x[0] + dt * (vc * c - w * ((a + L) * s + b * c)),
                    x[1] + dt * (vc * s + w * ((a + L) * c - b * s)),
                    ref.wrap(x[2] + dt * w),
                ]
            )

        def jac(x, u, dt):
            vc, w, tan, s, c = rates(x, u)
            Fx = np.eye(3)
            Fx[0, 2] = dt * (-vc * s - w * ((a + L) * c - b * s))
            Fx[1, 2] = dt * (vc * c - w * ((a + L) * s + b * c))
            d = 1 - H / L * tan
            sec2 = 1 + tan**2
            dvc = np.array([1 / d, u[0] * H / L * sec2 / d**2])  # d vc / d (v, steer)
            dw = (dvc * tan + vc * np.array([0.0, sec2])) / L
            Fu = np.zeros((3, 2))
            Fu[0] = dt * (dvc * c - dw * ((a + L) * s + b * c))
            Fu[1] = dt * (dvc * s + dw * ((a + L) * c - b * s))
            Fu[2] = dt * dw
            return Fx, Fu

        return f, jac
    raise SystemExit(f"numpy_replay: motion model {name!r} is not implemented here")


def read(log_dir, seconds=None):
    with open(os.path.join(log_dir, "log.json")) as fh:
        cfg = json.load(fh)

    def table(name):
        with open(os.path.join(log_dir, name)) as fh:
            lines = [ln for ln in fh if ln.strip() and not ln.startswith("#")]
        head = lines[0].strip().split(",")
        rows = [ln.rstrip("\n").split(",") for ln in lines[1:]]
        cols = {
            h: np.array([float(r[i]) if r[i] else np.nan for r in rows]) for i, h in enumerate(head)
        }
        return cols

    c = table("controls.csv")
    o = table("observations.csv")
    names = [k for k in c if k != "t"][:2]
    controls = (c["t"], np.stack([c[names[0]], c[names[1]]], axis=1))
    off = cfg.get("sensor", {}).get("bearing_offset", 0.0)
    obs = (o["t"], np.stack([o["range"], ref.wrap(o["bearing"] - off)], axis=1))
    if seconds is not None:
        t0 = min(controls[0][0], obs[0][0])
        keep = controls[0] <= t0 + seconds
        controls = (controls[0][keep], controls[1][keep])
        keep = obs[0] <= t0 + seconds
        obs = (obs[0][keep], obs[1][keep])
    return cfg, controls, obs


def augment(x, P, z, R):
    """Append a landmark from observation `z` at the current pose: the sparse form of
    ``Y blkdiag(P, R) Y^T`` (`numpy_reference.ekf_augment` is the dense one, O(n^3))."""
    Gv, Gz = ref.inverse_range_bearing_jacobians(x[:3], z)
    n = len(x)
    Pn = np.empty((n + 2, n + 2))
    Pn[:n, :n] = P
    Pfx = Gv @ P[:3, :]
    Pn[n:, :n] = Pfx
    Pn[:n, n:] = Pfx.T
    Pn[n:, n:] = Gv @ P[:3, :3] @ Gv.T + Gz @ R @ Gz.T
    return np.concatenate([x, ref.inverse_range_bearing(x[:3], z)]), Pn


def replay(cfg, controls, obs):
    f, jac = _motion(cfg["motion"])
    noise = cfg["noise"]
    sig_u = np.array(list(noise["control"].values()), float)
    R = np.diag(np.array(list(noise["observation"].values()), float) ** 2)
    nominal = noise.get("nominal_dt", 0.025)
    fcfg = cfg.get("filter", {})
    gate_accept, gate_new = fcfg.get("gate_accept", 4.0), fcfg.get("gate_new", 25.0)
    r_min, r_max = fcfg.get("min_range", 0.0), fcfg.get("max_range", np.inf)
    init = cfg.get("initial_pose", {})
    x = np.array(init.get("pose", [0.0, 0.0, 0.0]), float)
    P = np.diag(np.array(init.get("std", [0.0, 0.0, 0.0]), float) ** 2)
    tc, uc = controls
    to, zo = obs
    scan_t, first = np.unique(to, return_index=True)
    bounds = np.append(first, len(to))
    t_prev = min(tc[0], scan_t[0])
    path = []
    for k, ts in enumerate(scan_t):
        # the pieces of the zero-order-held controls between the last scan and this one
        lo, hi = np.searchsorted(tc, t_prev, "right"), np.searchsorted(tc, ts, "left")
        edges = np.concatenate([[t_prev], tc[lo:hi], [ts]])
        for j, dt in enumerate(np.diff(edges)):
            c = lo - 1 + j  # the control in force from edges[j]
            if dt <= 0 or c < 0:  # before the first control the vehicle does not move
                continue
            Fx, Fu = jac(x[:3], uc[c], dt)
            Q = np.diag(sig_u**2) * nominal / dt
            x[:3] = f(x[:3], uc[c], dt)
            P[:3, :] = Fx @ P[:3, :]
            P[:, :3] = P[:, :3] @ Fx.T
            P[:3, :3] += Fu @ Q @ Fu.T
        t_prev = ts
        z = zo[bounds[k] : bounds[k + 1]]
        z = z[np.isfinite(z[:, 0]) & (z[:, 0] >= r_min) & (z[:, 0] <= r_max)]
        if len(z):
            z_a, idx, z_new, _ = ref.nn_associate(x, P, z, R, gate_accept, gate_new)
            if len(idx):
                x, P = ref.ekf_update(x, P, z_a, idx, R)
            for zn in z_new:
                x, P = augment(x, P, zn, R)
        path.append(x[:3].copy())
    return x, P, np.array(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("log")
    p.add_argument("--seconds", type=float)
    p.add_argument("--out", default="numpy_replay_out")
    p.add_argument("--no-plots", action="store_true")
    args = p.parse_args(argv)
    times = {"imports": time.perf_counter() - T_START}
    t0 = time.perf_counter()
    cfg, controls, obs = read(args.log, args.seconds)
    times["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    x, P, path = replay(cfg, controls, obs)
    times["filter"] = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    if not args.no_plots:
        t0 = time.perf_counter()
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 7))
        ax.plot(path[:, 0], path[:, 1], "r-", lw=1, label="estimated path")
        ax.plot(x[3::2], x[4::2], "b.", ms=4, label="estimated landmarks")
        ax.set_aspect("equal")
        ax.legend()
        fig.savefig(os.path.join(args.out, "map.png"), dpi=120)
        plt.close(fig)
        times["plot"] = time.perf_counter() - t0
    times["wall"] = time.perf_counter() - T_START
    out = {
        "landmarks": int((len(x) - 3) // 2),
        "scans": int(len(path)),
        "final_pose": x[:3].tolist(),
        "seconds": times,
    }
    with open(os.path.join(args.out, "numpy_replay.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
