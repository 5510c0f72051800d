"""jaxslam.evaluation: full-rate estimates, alignment, ATE/RPE (against evo), map matching,
NEES against ground truth, and the montecarlo per-run figures."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import evaluation as E
from jaxslam.data import read_log, simulation_log, write_log
from jaxslam.jobs import replay

try:
    from evo_check import evo_metric
except ImportError:  # e.g. --import-mode=importlib: the tests folder is not on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from evo_check import evo_metric

BLIND = (60.0, 70.0)  # seconds of the simulated log without any scan


def _rot(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


# -- alignment and matching -----------------------------------------------------------------------


def test_umeyama_recovers_a_known_rigid_motion():
    rng = np.random.default_rng(0)
    est = rng.normal(size=(50, 2)) * 30
    theta, t = 2.7, np.array([12.0, -7.5])  # beyond pi/2: an arctan of a ratio would fold it
    ref = est @ _rot(theta).T + t
    A = E.align(ref, est, "se2")
    assert A.theta == pytest.approx(theta, abs=1e-12)
    np.testing.assert_allclose(A.t, t, atol=1e-11)
    np.testing.assert_allclose(A.apply_xy(est), ref, atol=1e-11)
    # with noise: the least-squares optimum, Horn's closed form in jaxslam.metrics agrees
    noisy = ref + rng.normal(size=ref.shape)
    A = E.align(noisy, est, "se2")
    th2, t2 = js.metrics.align_rigid(jnp.asarray(noisy), jnp.asarray(est))
    assert A.theta == pytest.approx(float(th2), abs=1e-12)
    np.testing.assert_allclose(A.t, np.asarray(t2), atol=1e-10)
    cost = lambda th: np.sum(  # noqa: E731 - the alignment's cost, translation optimal
        (noisy - noisy.mean(0) - (est - est.mean(0)) @ _rot(th).T) ** 2
    )
    assert cost(A.theta) <= min(cost(A.theta + d) for d in (-1e-4, 1e-4))
    # a mirrored point set is fitted by a rotation, never a reflection
    mirrored = est * np.array([1.0, -1.0])
    A = E.align(mirrored, est, "se2")
    assert np.linalg.det(A.R) == pytest.approx(1.0)
    # "first" puts the first pose on the first fix
    poses = np.c_[est, rng.uniform(-3, 3, len(est))]
    gt = np.c_[ref, E._wrap(poses[:, 2] + theta)]
    A = E.align(gt, poses, "first")
    np.testing.assert_allclose(A.apply_pose(poses), gt, atol=1e-10)
    with pytest.raises(ValueError, match="heading"):
        E.align(ref, poses, "first")


def test_map_assignment_counts_are_exact(tmp_path):
    rng = np.random.default_rng(1)
    true = rng.uniform(-50, 50, size=(20, 2))
    true = true[np.argsort(true[:, 0])]
    keep = np.r_[0:17]  # landmarks 17, 18, 19 are never mapped: missed
    est = true[keep].copy()
    moved = np.array([1, 4, 7, 10, 13])
    shift = rng.normal(size=(5, 2))
    shift *= 0.5 / np.linalg.norm(shift, axis=1, keepdims=True)  # 0.5 m: within the gate
    est[moved] += shift
    far = np.array([3, 15])
    est[far] += np.array([5.0, 0.0])  # 5 m: beyond the gate, a missed and a spurious one
    clutter = np.array([[200.0, 200.0], [-200.0, 150.0], [150.0, -180.0], [-170.0, -190.0]])
    est = np.concatenate([est, clutter])
    order = rng.permutation(len(est))
    est = est[order]
    # the estimated map lives in another frame; its alignment is known
    A = E.Alignment(0.4, (3.0, -1.0), "se2", 0)
    est_frame = (est - np.asarray(A.t)) @ _rot(A.theta)  # the inverse of A
    m = E.map_error(true, est_frame, alignment=A, gate=2.0)
    assert (m["matched"], m["missed"], m["spurious"]) == (15, 5, 6)
    assert m["method"] == "assignment" and m["gate"] == 2.0
    assert m["rmse"] == pytest.approx(math.sqrt(5 * 0.25 / 15), rel=1e-9)
    # by id: the same counts, whatever the gate
    ids = np.r_[keep, -1, -1, -1, -1][order]
    m = E.map_error(true, est_frame, alignment=A, true_ids=np.arange(20), est_ids=ids)
    assert (m["matched"], m["missed"], m["spurious"]) == (17, 3, 4) and m["method"] == "ids"
    # map-only alignment from a wrong start finds the map's own frame
    wrong = E.Alignment(0.43, (2.0, -0.2), "se2", 0)
    assert E.map_error(true, est_frame, alignment=wrong, gate=2.0)["matched"] < 15
    m = E.map_error(true, est_frame, alignment=wrong, gate=2.0, realign=True)
    assert (m["matched"], m["missed"], m["spurious"]) == (15, 5, 6)
    assert m["alignment"]["method"] == "map"
    assert m["alignment"]["theta"] == pytest.approx(0.4, abs=0.02)
    with pytest.raises(ValueError, match="gate"):
        E.map_error(true, est_frame, alignment=A, gate=0.0)
    # a run that mapped nothing: every true landmark missed, its map.csv the header alone
    m = E.map_error(true, np.zeros((0, 2)), alignment=A)
    assert (m["matched"], m["missed"], m["spurious"], m["rmse"]) == (0, 20, 0, None)
    (tmp_path / "map.csv").write_text("id,x,y,var_x,cov_xy,var_y,true_id\n")
    xy, ids = E.read_map_csv(tmp_path / "map.csv")
    assert xy.shape == (0, 2) and ids.shape == (0,)


# -- RPE, NEES --------------------------------------------------------------------------------------


def _se3(pose):
    """4x4 homogeneous matrices of planar poses (an independent route to the RPE)."""
    T = np.zeros((len(pose), 4, 4))
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3] = pose[:, 0], pose[:, 1]
    return T


def test_rpe_matches_its_definition():
    rng = np.random.default_rng(2)
    n = 400
    t = np.cumsum(rng.uniform(0.05, 0.3, n))
    heading = np.cumsum(rng.normal(0, 0.05, n))
    step = rng.uniform(0.1, 0.6, n)
    ref = np.c_[
        np.cumsum(step * np.cos(heading)), np.cumsum(step * np.sin(heading)), E._wrap(heading)
    ]
    est = ref + rng.normal(0, [0.2, 0.2, 0.02], size=ref.shape)
    for delta, unit in ((5.0, "m"), (2.0, "s")):
        r = E.rpe(ref, est, delta=delta, unit=unit, t=t)
        # pairs by the definition: from i, the first j whose path/time from i reaches delta
        cum = (
            np.r_[0, np.cumsum(np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1))]
            if unit == "m"
            else t
        )
        pairs, i = [], 0
        while True:
            later = np.nonzero(cum[i + 1 :] - cum[i] >= delta * (1 - 1e-9))[0]
            if not len(later):
                break
            j = i + 1 + int(later[0])
            pairs.append((i, j))
            i = j
        assert r["pairs"] == len(pairs)
        I, J = np.array(pairs).T
        Q, P = _se3(ref), _se3(est)
        Erel = np.linalg.inv(np.linalg.inv(Q[I]) @ Q[J]) @ (np.linalg.inv(P[I]) @ P[J])
        trans = np.linalg.norm(Erel[:, :3, 3], axis=1)
        rot = np.degrees(
            np.arccos(np.clip((np.trace(Erel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
        )
        assert r["translation"]["rmse"] == pytest.approx(np.sqrt(np.mean(trans**2)), rel=1e-10)
        assert r["rotation_deg"]["max"] == pytest.approx(rot.max(), rel=1e-7)
        # the vmappable version in jaxslam.metrics, as montecarlo uses it
        tj, rj = js.metrics.rpe_errors(jnp.asarray(ref), jnp.asarray(est), I, J)
        np.testing.assert_allclose(tj, trans, rtol=1e-10)
        np.testing.assert_allclose(np.degrees(rj), rot, rtol=1e-6, atol=1e-9)
    # positions only: evo's point distance
    r = E.rpe(ref[:, :2], est, delta=5.0, unit="m")
    assert r["relation"] == "point_distance" and r["rotation_deg"] is None
    I, J = E.rpe_pairs(ref, 5.0, "m")
    d = np.abs(
        np.linalg.norm(ref[J, :2] - ref[I, :2], axis=1)
        - np.linalg.norm(est[J, :2] - est[I, :2], axis=1)
    )
    assert r["translation"]["mean"] == pytest.approx(d.mean(), rel=1e-12)


def test_nees_against_ground_truth_and_degenerate_covariances():
    rng = np.random.default_rng(3)
    n = 30
    A = rng.normal(size=(n, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    est = rng.normal(size=(n, 3))
    ref = est + rng.normal(size=(n, 3))
    cov[4] = -np.eye(3)  # not positive definite: no NEES, counted
    r = E.nees(ref, est, cov)
    e = ref - est
    e[:, 2] = E._wrap(e[:, 2])
    want = np.array([e[k] @ np.linalg.solve(cov[k], e[k]) for k in range(n)])
    ok = np.arange(n) != 4
    assert r["dof"] == 3 and r["pairs"] == n - 1 and r["degenerate"] == 1
    np.testing.assert_allclose(r["values"][ok], want[ok], rtol=1e-10)
    assert r["band"] == pytest.approx([0.2157952826, 9.3484036045], rel=1e-9)
    r2 = E.nees(ref[:, :2], est, cov)  # positions only: the 2x2 block, 2 dof
    want2 = np.array([e[k, :2] @ np.linalg.solve(cov[k, :2, :2], e[k, :2]) for k in range(n)])
    assert r2["dof"] == 2
    np.testing.assert_allclose(r2["values"][ok], want2[ok], rtol=1e-10)
    # degenerate: an eigenvalue below 1e-12 (or not positive definite), against eigvalsh
    covs = np.concatenate([cov, 1e-30 * np.eye(3)[None], np.diag([1.0, 1.0, 1e-13])[None]])
    got = np.asarray(js.metrics.degenerate_covariance(jnp.asarray(covs)))
    want_d = np.linalg.eigvalsh(covs).min(axis=1) <= 1e-12
    np.testing.assert_array_equal(got, want_d)
    assert got[-2] and got[-1] and got[4] and not got[0]


# -- full-rate estimates ----------------------------------------------------------------------------


def test_step_estimates_are_the_ekfs_prediction():
    scn = js.scenarios.loop()
    data = jax.tree.map(lambda a: a[:25], js.simulate(jr.key(0), scn).measurements)
    ekf = js.EKFSLAM.from_scenario(scn)
    noise = scn.noise()
    predict, update = eqx.filter_jit(ekf.predict), eqx.filter_jit(ekf.update)
    state = ekf.init(noise, jnp.zeros(3), jnp.zeros((3, 3)))
    preds, posts = [], []
    for k in range(25):
        mk = jax.tree.map(lambda a: a[k], data)
        pred = predict(state, noise, mk.controls, mk.dt)
        state, _ = update(pred, noise, mk)
        preds.append((pred.mean[:3], pred.cov[:3, :3]))
        posts.append((state.mean[:3], state.cov[:3, :3]))
    pose, cov = (jnp.stack(a) for a in zip(*posts))
    P, C = js.filters.step_estimates(ekf.motion, noise, pose, cov, data)
    for k, (m, c) in enumerate(preds):  # the last step of an epoch is its prediction
        np.testing.assert_allclose(P[k, -1], m, rtol=0, atol=1e-12)
        np.testing.assert_allclose(C[k, -1], c, rtol=0, atol=1e-15)
    # a step at a time: the first step of epoch 10 from the estimate after epoch 9
    u, dt = data.controls[10, 0], data.dt[10, 0]
    Fx, Fu = ekf.motion.jacobians(pose[9], u, dt)
    np.testing.assert_allclose(P[10, 0], ekf.motion(pose[9], u, dt), atol=1e-14)
    want = Fx @ cov[9] @ Fx.T + Fu @ noise.Q @ Fu.T
    np.testing.assert_allclose(C[10, 0], want, rtol=1e-12, atol=1e-18)


def _blind_log(tmp_path_factory):
    """A simulated log whose scans in `BLIND` are missing altogether (as in a real log that
    writes no row for a scan without detections)."""
    scn = js.scenarios.loop()
    sim = js.simulate(jr.key(3), scn)
    log = simulation_log(scn, sim)
    keep = ~((log.obs_t > BLIND[0]) & (log.obs_t < BLIND[1]))
    log = dataclasses.replace(
        log, obs_t=log.obs_t[keep], obs=log.obs[keep], obs_ids=log.obs_ids[keep]
    )
    d = tmp_path_factory.mktemp("blindlog")
    write_log(d, log)
    return scn, sim, d


@pytest.fixture(scope="module")
def blind_run(tmp_path_factory):
    scn, sim, d = _blind_log(tmp_path_factory)
    out = tmp_path_factory.mktemp("blindout")
    s = replay.replay_job(d, out)
    return scn, sim, d, out, s


def test_full_rate_estimates_cover_a_blind_stretch(blind_run):
    scn, sim, d, out, s = blind_run
    log = read_log(d)
    tum = np.loadtxt(out / "trajectory.tum")
    t = tum[:, 0]
    assert len(t) == len(log.control_t) + 1  # the start and every control step
    inside = (t > BLIND[0]) & (t < BLIND[1])
    assert inside.sum() == pytest.approx(10.0 / scn.params["dt"], abs=2)
    ev = json.loads((out / "evaluation.json").read_text())
    # every fix counts, also the 49 inside the blind stretch, where the filter drifts most
    assert ev["groundtruth"]["used"] == ev["ate"]["pairs"] == len(log.groundtruth_t)
    assert ev["groundtruth"]["excluded"] == {"before_start": 0, "after_end": 0}
    gt_blind = (log.groundtruth_t > BLIND[0]) & (log.groundtruth_t < BLIND[1])
    assert ev["ate"]["blind"]["pairs"] >= gt_blind.sum() - 1
    assert ev["blind_stretches"]["count"] >= 1 and ev["blind_stretches"]["seconds"] >= 10.0
    # inside the stretch the estimate is the filter's own: the last update propagated with
    # the controls since (plain numpy EKF time update, independent of propagate_pose)
    est = E.Estimates.load(out / "estimates.npz")
    r0 = int(np.nonzero((est.t <= BLIND[0]) & (est.kind == E.UPDATE))[0][-1])
    x, P = est.pose[r0].copy(), est.pose_cov[r0].copy()
    motion, noise = log.config.motion_model(), log.config.noise()
    Q = np.asarray(noise.Q)
    for r in range(r0 + 1, r0 + 200):
        dt = est.t[r] - est.t[r - 1]
        u = est.next_control[r - 1]
        Fx, Fu = (np.asarray(a) for a in motion.jacobians(jnp.asarray(x), jnp.asarray(u), dt))
        x = np.asarray(motion(jnp.asarray(x), jnp.asarray(u), dt))
        P = Fx @ P @ Fx.T + Fu @ Q @ Fu.T
        assert est.kind[r] == E.PREDICTION
        np.testing.assert_allclose(est.pose[r], x, atol=1e-9)
        np.testing.assert_allclose(est.pose_cov[r], P, rtol=1e-9, atol=1e-15)
    # at a fix between rows: the row before it propagated over the rest of its step
    tq = np.array([est.t[r0 + 5] + 0.01])
    p, c, ok = est.at(tq, motion, noise)
    u = est.next_control[r0 + 5]
    want = np.asarray(motion(jnp.asarray(est.pose[r0 + 5]), jnp.asarray(u), 0.01))
    assert ok[0]
    np.testing.assert_allclose(p[0], want, atol=1e-12)
    Fx, Fu = (
        np.asarray(a) for a in motion.jacobians(jnp.asarray(est.pose[r0 + 5]), jnp.asarray(u), 0.01)
    )
    want_c = Fx @ est.pose_cov[r0 + 5] @ Fx.T + Fu @ Q @ Fu.T
    np.testing.assert_allclose(c[0], want_c, rtol=1e-10, atol=1e-16)
    p, _, ok = est.at(np.array([est.t[0] - 1.0, est.t[-1] + 1.0, est.t[7]]), motion, noise)
    assert list(ok) == [False, False, True]
    np.testing.assert_array_equal(p[2], est.pose[7])


def test_ate_and_rpe_equal_evos(blind_run):
    pytest.importorskip("evo", reason="evo is the cross-check (pip install 'jaxslam[test]')")
    _, _, _, out, _ = blind_run
    ev = json.loads((out / "evaluation.json").read_text())
    # the fixes are scan times, so evo associates them with rows of the full-rate trajectory
    for est_file in ("trajectory.tum", "trajectory_at_groundtruth.tum"):
        st = evo_metric(out / "groundtruth.tum", out / est_file)
        for k in ("rmse", "mean", "median", "std", "min", "max"):
            assert ev["ate"][k] == pytest.approx(st[k], abs=1e-6), (est_file, k)
    for r in ev["rpe"]:
        if r["unit"] != "m":
            continue
        st = evo_metric(
            out / "groundtruth.tum", out / "trajectory_at_groundtruth.tum", rpe=r["delta"]
        )
        assert r["translation"]["rmse"] == pytest.approx(st["rmse"], abs=1e-6)
        assert r["translation"]["max"] == pytest.approx(st["max"], abs=1e-6)
        st = evo_metric(
            out / "groundtruth.tum",
            out / "trajectory_at_groundtruth.tum",
            rpe=r["delta"],
            relation="rotation_angle_deg",
        )
        assert r["rotation_deg"]["rmse"] == pytest.approx(st["rmse"], abs=1e-6)
    # our reader of the written files gives the same numbers as the in-memory evaluation
    t_ref, ref = E.read_tum(out / "groundtruth.tum")
    t_est, est = E.read_tum(out / "trajectory_at_groundtruth.tum")
    np.testing.assert_array_equal(t_ref, t_est)
    assert E.ate(ref, est)["rmse"] == pytest.approx(ev["ate"]["rmse"], abs=1e-7)


def test_evaluate_cli_reproduces_the_replays_evaluation(blind_run, tmp_path, capsys):
    from jaxslam import cli

    _, _, d, out, s = blind_run
    assert cli.main(["evaluate", str(out), "--log", str(d), "--out", str(tmp_path)]) == 0
    a = json.loads((out / "evaluation.json").read_text())
    b = json.loads((tmp_path / "evaluation.json").read_text())
    assert a == b
    assert (tmp_path / "errors.png").stat().st_size > 0
    assert s["ate_vs_groundtruth"] == a["ate"]["rmse"] and s["ate_pairs"] == a["ate"]["pairs"]
    assert s["landmarks_matched"] == a["map"]["trajectory_alignment"]["matched"]
    assert "ATE" in capsys.readouterr().out
    assert cli.main(["evaluate", str(tmp_path / "nothing"), "--log", str(d)]) == 2
    assert "estimates.npz: no such file" in capsys.readouterr().err


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case, match",
    [
        ("nan", r"groundtruth.csv:4: column `x` is not finite"),
        ("duplicate", r"groundtruth.csv:5: times must be strictly increasing"),
        ("unsorted", r"groundtruth.csv:5: times must be strictly increasing"),
        ("disjoint", r"groundtruth.csv: no fix inside the log's span .* do not overlap"),
        ("landmark_ids", r"landmarks.csv:4: duplicate landmark id"),
    ],
)
def test_bad_groundtruth_and_maps_are_refused(blind_run, tmp_path, case, match):
    import shutil

    _, _, d, _, _ = blind_run
    log = tmp_path / "log"
    shutil.copytree(d, log)
    name = "landmarks.csv" if case == "landmark_ids" else "groundtruth.csv"
    lines = (log / name).read_text().splitlines()
    if case == "nan":
        f = lines[3].split(",")
        lines[3] = ",".join([f[0], "nan", *f[2:]])
    elif case == "duplicate":
        lines[4] = lines[3]
    elif case == "unsorted":
        lines[3], lines[4] = lines[4], lines[3]
    elif case == "disjoint":
        lines = [lines[0]] + [
            ",".join([repr(float(ln.split(",")[0]) + 1e4), *ln.split(",")[1:]]) for ln in lines[1:]
        ]
    else:
        lines[3] = lines[2]
    (log / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=match):
        read_log(log)


# -- Monte Carlo ----------------------------------------------------------------------------------


def test_montecarlo_reports_rpe_per_run_and_nees_aggregates():
    scn = js.scenarios.loop()
    ekf = js.EKFSLAM.from_scenario(scn)
    res = js.montecarlo(ekf, scn.noise(), scn, runs=3, key=jr.key(5))
    pr, ex = res.per_run, res.example
    truth, pose = np.asarray(ex["truth"]), np.asarray(ex["pose"])
    # run 0's per-run RPE equals the evaluation module's on its path (pairs along the truth)
    for name, delta, unit in (("10m", 10.0, "m"), ("1s", 1.0, "s")):
        r = E.rpe(truth, pose, delta=delta, unit=unit, t=scn.epoch_times)
        assert res.rpe_pairs[name] == r["pairs"]
        assert pr[f"rpe_translation_{name}"][0] == pytest.approx(r["translation"]["rmse"], rel=1e-9)
        assert pr[f"rpe_rotation_deg_{name}"][0] == pytest.approx(
            r["rotation_deg"]["rmse"], rel=1e-7
        )
    a = E.ate(truth, pose)
    assert pr["ate"][0] == pytest.approx(a["rmse"], rel=1e-9)
    s = res.summary()
    assert s["rpe"]["10m"]["pairs"] == res.rpe_pairs["10m"]
    assert s["rpe"]["10m"]["translation_rmse"] == pytest.approx(pr["rpe_translation_10m"].mean())
    assert s["anees_pose_median"] == pytest.approx(np.median(res.anees_pose))
    assert s["nees_degenerate_fraction"] == 0.0 and "nees_degenerate_fraction" in s["definitions"]
