"""Many observations at once: EKF-SLAM's joint update against GTSAM's iSAM2, side by side.

    python experiments/bench_dense.py [--landmarks 200] [--loops 2] [--repeats 3] [--no-isam2] [--save]

One simulated run of the unicycle circle (`jaxslam.scenarios.circle`) with `--landmarks`
landmarks on its ring, an 8 m all-round sensor and an observation every 0.1 s step, with ids
(known association): about 50 observations per step, a ``3 + 2 N``-dim state. It prints:

- ``EKF-SLAM``: `jaxslam.run_filter` over the whole run (one joint update per step),
  warm, the best of `--repeats`, in steps per second;
- ``iSAM2`` (needs ``pip install gtsam``): GTSAM's incremental smoother on the same data, one
  ``update`` per step with that step's odometry factor (the step's control through the
  unicycle, covariance ``F_u Q F_u^T`` with the lateral variance floored at 1e-6 m^2: it
  is exactly zero for a unicycle) and its bearing-range factors, then the newest pose's
  estimate; new landmarks start at their inverse observation;
- each estimator's final-pose error and landmark RMSE against the truth, and the steps/s
  ratios.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
from jaxslam import scenarios  # noqa: E402


def _timed(fn, repeats):
    out = fn()
    jax.block_until_ready(out)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return out, best


def ekf(scn, sim, repeats):
    filt = js.EKFSLAM.from_scenario(scn, association="known")
    noise = scn.noise()
    run = eqx.filter_jit(lambda m: js.run_filter(filt, noise, m, throw=False))
    tr, seconds = _timed(lambda: run(sim.measurements), repeats)
    means, _, active, _ = filt.map_estimate(tr.final_state)
    return np.asarray(tr.pose), np.asarray(means), np.asarray(active), seconds, tr.result


def isam2(scn, sim):
    import gtsam

    meas = sim.measurements
    z, valid, ids = (np.asarray(a) for a in (meas.z, meas.valid, meas.ids))
    controls, dt = np.asarray(meas.controls), np.asarray(meas.dt)
    noise = scn.noise()
    Q, R = np.asarray(noise.Q), np.asarray(noise.R)
    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    meas_noise = gtsam.noiseModel.Gaussian.Covariance(np.diag([R[1, 1], R[0, 0]]))  # bearing, range
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    start = gtsam.Pose2(*np.asarray(scn.start_pose, float))
    graph.add(gtsam.PriorFactorPose2(X(0), start, gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    values.insert(X(0), start)
    isam.update(graph, values)
    pose, seen = start, set()
    poses = np.zeros((len(z), 3))
    t0 = time.perf_counter()
    for k in range(len(z)):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        rel, cov = np.zeros(3), np.zeros((3, 3))
        for (v, w), h in zip(controls[k], dt[k]):  # the step's controls from the identity
            c, s = np.cos(rel[2]), np.sin(rel[2])
            Fx = np.array([[1, 0, -v * h * s], [0, 1, v * h * c], [0, 0, 1]])
            Fu = np.array([[h * c, 0], [h * s, 0], [0, h]])
            cov = Fx @ cov @ Fx.T + Fu @ Q @ Fu.T
            rel = rel + np.array([v * h * c, v * h * s, w * h])
        odo = gtsam.Pose2(*rel)
        cov = cov + 1e-6 * np.eye(3)
        graph.add(
            gtsam.BetweenFactorPose2(X(k), X(k + 1), odo, gtsam.noiseModel.Gaussian.Covariance(cov))
        )
        pose = pose.compose(odo)
        values.insert(X(k + 1), pose)
        for (r, b), ok, i in zip(z[k], valid[k], ids[k]):
            if not ok:
                continue
            graph.add(gtsam.BearingRangeFactor2D(X(k + 1), L(int(i)), gtsam.Rot2(b), r, meas_noise))
            if i not in seen:
                seen.add(int(i))
                a = pose.theta() + b
                values.insert(
                    L(int(i)), np.array([pose.x() + r * np.cos(a), pose.y() + r * np.sin(a)])
                )
        isam.update(graph, values)
        pose = isam.calculateEstimatePose2(X(k + 1))
        poses[k] = pose.x(), pose.y(), pose.theta()
    seconds = time.perf_counter() - t0
    for _ in range(3):  # (not timed) relinearise what the last steps' updates left
        isam.update()
    est = isam.calculateEstimate()
    lm = np.full((scn.num_landmarks, 2), np.nan)
    for i in seen:
        lm[i] = est.atPoint2(L(i))
    return poses, lm, seconds


def _errors(pose, lm, truth, landmarks):
    d = pose[-1, :2] - truth[-1, :2]
    ok = ~np.isnan(lm[:, 0])
    rmse = np.sqrt(np.mean(np.sum((lm[ok] - landmarks[ok]) ** 2, axis=1)))
    return float(np.hypot(*d)), float(rmse), int(ok.sum())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--landmarks", type=int, default=200)
    p.add_argument("--loops", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-isam2", action="store_true")
    p.add_argument("--save", action="store_true", help="write bench_dense_ekf.npz (the estimates)")
    args = p.parse_args(argv)

    scn = scenarios.circle(
        num_landmarks=args.landmarks, max_range=8.0, obs_every=1, loops=args.loops
    )
    sim = eqx.filter_jit(js.simulate)(jr.key(0), scn)
    meas = sim.measurements
    K = meas.num_epochs
    truth, landmarks = np.asarray(sim.truth.pose), np.asarray(scn.landmarks)
    print(
        f"circle: {args.landmarks} landmarks, {K} steps, {float(meas.valid.sum(1).mean()):.1f} "
        f"observations per step (of {meas.z.shape[1]} slots), state {3 + 2 * args.landmarks}"
    )
    pose, means, active, seconds, result = ekf(scn, sim, args.repeats)
    rate = {"ekf": K / seconds}
    err, rmse, n = _errors(pose, np.where(active[:, None], means, np.nan), truth, landmarks)
    print(
        f"EKF-SLAM: {rate['ekf']:.0f} steps/s ({seconds:.3f} s), final pose error {err:.3f} m, "
        f"landmark RMSE {rmse:.3f} m ({n} mapped), {result}"
    )
    np.savez("bench_dense_ekf.npz", pose=pose, means=means) if args.save else None
    if not args.no_isam2:
        pose, lm, seconds = isam2(scn, sim)
        rate["isam2"] = K / seconds
        err, rmse, n = _errors(pose, lm, truth, landmarks)
        print(
            f"iSAM2: {rate['isam2']:.0f} steps/s ({seconds:.3f} s), final pose error {err:.3f} m, "
            f"landmark RMSE {rmse:.3f} m ({n} mapped)"
        )
        print(f"  EKF-SLAM / iSAM2: {rate['ekf'] / rate['isam2']:.2f}x steps/s")


if __name__ == "__main__":
    main()
