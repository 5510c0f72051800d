"""Scale: sharding over local devices, multi-process runs, chunk checkpoints that survive a kill.

Each test runs fresh processes (device count and jax.distributed are fixed at start-up)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import jax.random as jr
import numpy as np
import pytest

import jaxslam as js


def small_config(tmp_path):
    """A short course (~200 m) so these tests spend their time on what they test."""
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg = {"landmarks": lm.tolist(), "waypoints": wp.tolist(), "loops": 1}
    path = tmp_path / "small.json"
    path.write_text(json.dumps(cfg))
    return path, js.Scenario.from_dict(cfg)


def cli(*args, env=None, env_replace=None, **kw):
    e = dict(os.environ if env_replace is None else env_replace)
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "jaxslam", *map(str, args)],
        capture_output=True,
        text=True,
        env=e,
        timeout=600,
        **kw,
    )


def reference(scn, runs, association="known"):
    f = js.EKFSLAM.from_scenario(scn, association=association)
    return js.montecarlo(f, scn.noise(), scn, runs=runs, key=jr.key(0), chunk_size=runs)


def on_four_devices(cfg, body):
    """Run `body` (Python, with `scn` the scenario of `cfg`) in a fresh process with four
    virtual CPU devices; returns its last line of output."""
    code = f"""
import json, jax
jax.config.update("jax_enable_x64", True)
import jax.random as jr, numpy as np, jaxslam as js
assert len(jax.local_devices()) == 4, jax.local_devices()
scn = js.Scenario.from_dict(json.load(open({str(cfg)!r})))
{body}
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.slow  # the default tier's CLI test below checks a sharded chunk too
def test_sharded_over_devices_equals_unsharded(tmp_path):
    cfg, scn = small_config(tmp_path)
    line = on_four_devices(
        cfg,
        """
f = js.EKFSLAM.from_scenario(scn, association="nn")
a = js.montecarlo(f, scn.noise(), scn, runs=8, key=jr.key(0), chunk_size=8)
b = js.montecarlo(f, scn.noise(), scn, runs=8, key=jr.key(0), chunk_size=8, devices=jax.local_devices()[:1])
np.testing.assert_allclose(a.anees_pose, b.anees_pose, rtol=1e-12)
np.testing.assert_allclose(a.per_run["ate"], b.per_run["ate"], rtol=1e-12)
print("ok", a.summary()["anees_pose"])
""",
    )
    ref = reference(scn, 8, association="nn")
    assert np.isclose(float(line.split()[-1]), ref.summary()["anees_pose"], rtol=1e-12)


@pytest.mark.slow
def test_sharded_study_with_leading_blocks_equals_unsharded(tmp_path):
    """The EKF's phase schedule is agreed over the sharded runs axis (a cross-device max)."""
    cfg, scn = small_config(tmp_path)
    line = on_four_devices(
        cfg,
        """
g = js.EKFSLAM.from_scenario(scn, association="nn", blocks=(8,))
c = js.montecarlo(g, scn.noise(), scn, runs=8, key=jr.key(0), chunk_size=8)
print("ok", c.summary()["anees_pose"], c.per_run["ate"].tolist())
""",
    )
    ref = reference(scn, 8, association="nn")
    anees, ate = line.split(" ", 2)[1:]
    assert np.isclose(float(anees), ref.summary()["anees_pose"], rtol=1e-10)
    np.testing.assert_allclose(json.loads(ate), ref.per_run["ate"], rtol=1e-10)


@pytest.mark.slow
def test_bench_capacity_row_splits_runs_over_devices_in_groups(tmp_path):
    """`bench.capacity_row` shares the runs over the devices that divide them, each device
    filtering whole vmapped groups (its share padded with copies of run 0): what it computes
    is what one vmapped batch on one device computes."""
    cfg, _ = small_config(tmp_path)
    line = on_four_devices(
        cfg,
        """
from jaxslam import bench
rows = [
    bench.capacity_row(scn, 8, 9, 5, group=2),
    bench.capacity_row(scn, 8, 9, 5, group=9, devices=jax.local_devices()[:1]),
]
keys = ("devices", "group", "padded_runs", "landmarks_mapped_mean", "final_pose_mean")
print(json.dumps([{k: r[k] for k in keys} for r in rows]))
""",
    )
    a, b = json.loads(line)
    # 3 of the 4 devices divide 9 runs; a share of 3 runs is 2 groups of 2, 1 of them padding.
    assert (a["devices"], a["group"], a["padded_runs"]) == (3, 2, 3)
    assert (b["devices"], b["group"], b["padded_runs"]) == (1, 9, 0)
    assert a["landmarks_mapped_mean"] == b["landmarks_mapped_mean"] > 0
    np.testing.assert_allclose(a["final_pose_mean"], b["final_pose_mean"], rtol=1e-12)


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_cli_splits_runs_over_the_cores_and_resumes_on_another_count(tmp_path):
    """The CLI gives JAX one CPU device per core (``--cpu-devices``; default the cores this
    process may use); the chunks of a study do not depend on the device count, so a study
    checkpointed on one device resumes on several to the same result."""
    cfg, _ = small_config(tmp_path)
    out = tmp_path / "mc"
    common = ("montecarlo", "--config", cfg, "--runs", 5, "--chunk-size", 3, "--quiet")
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    r = cli(*common, "--cpu-devices", 1, "--out", out, env_replace=env)
    assert r.returncode == 0, r.stderr[-3000:]
    first = json.loads((out / "summary.json").read_text())
    assert first["devices"] == 1 and first["resumed_runs"] == 0
    (out / "chunks" / "chunk-00000003-00000005.npz").unlink()  # 2 runs, padded to 3
    r = cli(*common, "--cpu-devices", 3, "--resume", "--out", out, env_replace=env)
    assert r.returncode == 0, r.stderr[-3000:]
    again = json.loads((out / "summary.json").read_text())
    assert again["devices"] == 3 and again["resumed_runs"] == 3
    for k in ("anees_pose", "rmse_position", "ate", "nis_mean"):
        np.testing.assert_allclose(again[k], first[k], rtol=1e-12, err_msg=k)
    # Without the flag: one device per core this process may use, unless JAX's own are set.
    code = (
        "import sys, jax; from jaxslam.cli import build_parser; "
        "from jaxslam.cli._options import set_cpu_devices; "
        "set_cpu_devices(build_parser().parse_args(sys.argv[1:])); print(jax.device_count())"
    )
    for extra, want in (({}, len(os.sched_getaffinity(0))), ({"JAX_NUM_CPU_DEVICES": "3"}, 3)):
        r = subprocess.run(
            [sys.executable, "-c", code, "montecarlo"],
            capture_output=True,
            text=True,
            env={**env, **extra},
            timeout=120,
        )
        assert r.returncode == 0 and int(r.stdout.split()[-1]) == want, r.stderr[-3000:]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    cfg, scn = small_config(tmp_path)
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxslam",
                "montecarlo",
                "--config",
                str(cfg),
                "--runs",
                "6",
                "--chunk-size",
                "2",
                "--association",
                "known",
                "--quiet",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                "--out",
                str(tmp_path / f"o{i}"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    s = json.loads((tmp_path / "o0" / "summary.json").read_text())
    assert not (tmp_path / "o1" / "summary.json").exists()  # process 0 writes the outputs
    ref = reference(scn, 6).summary()
    for k in ("anees_pose", "rmse_position", "ate", "nis_mean", "rmse_landmarks"):
        np.testing.assert_allclose(s[k], ref[k], rtol=1e-10, err_msg=k)
    r = np.load(tmp_path / "o0" / "results.npz")
    np.testing.assert_allclose(r["run_ate"], reference(scn, 6).per_run["ate"], rtol=1e-10)


@pytest.mark.slow
def test_killed_study_resumes_to_the_same_result(tmp_path):
    cfg, scn = small_config(tmp_path)
    out = tmp_path / "mc"
    args = [
        sys.executable,
        "-m",
        "jaxslam",
        "montecarlo",
        "--config",
        str(cfg),
        "--runs",
        "12",
        "--chunk-size",
        "2",
        "--association",
        "known",
        "--quiet",
        "--out",
        str(out),
    ]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = out / "chunks"
    t0 = time.time()
    while time.time() - t0 < 300:
        done = list(chunks.glob("chunk-*.npz")) if chunks.exists() else []
        if len(done) >= 2 or p.poll() is not None:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = sorted(x.name for x in chunks.glob("chunk-*.npz"))
    assert before, "no chunk was written before the kill"
    for f in chunks.glob("chunk-*.npz"):
        np.load(f)["good"]  # every finished chunk is complete and readable
    r = cli(
        "montecarlo",
        "--config",
        cfg,
        "--runs",
        12,
        "--chunk-size",
        2,
        "--association",
        "known",
        "--quiet",
        "--resume",
        "--out",
        out,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["resumed_runs"] == 2 * len(before) or s["resumed_runs"] == 12
    ref = reference(scn, 12).summary()
    for k in ("anees_pose", "rmse_position", "ate", "nis_mean"):
        np.testing.assert_allclose(s[k], ref[k], rtol=1e-10, err_msg=k)
    # A different study refuses to mix with these chunks.
    r = cli(
        "montecarlo",
        "--config",
        cfg,
        "--runs",
        12,
        "--chunk-size",
        2,
        "--seed",
        1,
        "--association",
        "known",
        "--quiet",
        "--resume",
        "--out",
        out,
    )
    assert r.returncode == 2 and "different study" in r.stderr


@pytest.mark.slow
def test_a_repeated_study_reuses_its_compiled_program(tmp_path):
    """`js.montecarlo` keeps the executables of this process keyed by the lowered program: the
    same study again (or with other filter noise or keys, which are arguments) reuses one; a
    change that alters the program (the simulator's noise is a constant of it) or the
    arguments' structure compiles anew. Results are what a fresh compilation gives."""
    import importlib

    import equinox as eqx

    mc = importlib.import_module("jaxslam.montecarlo")  # the module, not the function

    _, scn = small_config(tmp_path)
    f = js.EKFSLAM.from_scenario(scn, association="known")
    noise = scn.noise()

    def run(params=noise, sim_noise=None, seed=0):
        return js.montecarlo(f, params, scn, runs=4, key=jr.key(seed), sim_noise=sim_noise)

    a = run()
    held = set(mc._COMPILED)
    b = run()
    other = eqx.tree_at(lambda n: n.log_obs_std, noise, noise.log_obs_std + 0.3)
    c = run(params=other, seed=1)
    assert set(mc._COMPILED) == held  # no new executable
    np.testing.assert_array_equal(a.anees_pose, b.anees_pose)
    mc._COMPILED.clear()
    c_fresh = run(params=other, seed=1)
    np.testing.assert_array_equal(c.anees_pose, c_fresh.anees_pose)
    assert not np.array_equal(c.anees_pose, a.anees_pose)
    assert len(mc._COMPILED) == 3  # the simulator's program, the filter's and the metrics'
    d = run(sim_noise=other)
    assert len(mc._COMPILED) == 4  # the simulator's noise changed its program only
    assert not np.array_equal(d.anees_pose, a.anees_pose)
    # a filter differing only in a static field the metrics do not read (its leading blocks)
    # lowers the metrics' program to the same text, but that executable takes other pytrees
    grown = js.EKFSLAM.from_scenario(scn, association="known", blocks=1)
    e = js.montecarlo(grown, noise, scn, runs=4, key=jr.key(0))
    assert len(mc._COMPILED) == 6  # its filter's program and its metrics'
    np.testing.assert_allclose(e.anees_pose, a.anees_pose, rtol=1e-9)


def test_default_chunks_keep_cpu_filter_states_in_cache(webmap):
    """On a CPU a chunk's filter states stay near 4 MiB (at least 32 runs), bounded above by
    the memory budget; a FastSLAM state bigger than that gets the floor."""
    import jax

    from jaxslam.montecarlo import default_chunk_size

    assert jax.default_backend() == "cpu"
    for cap in (35, 70, 300):
        f = js.EKFSLAM.from_scenario(webmap, capacity=cap)
        n = 3 + 2 * cap
        size = default_chunk_size(f, webmap.noise(), webmap)
        assert 32 <= size <= 1024
        state_bytes = 8 * (n * n + n) + 5 * cap + 5  # mean, cov, active, slot_id, counters
        assert size == max(32, 4 * 2**20 // state_bytes)
    fs = js.FastSLAM.from_scenario(webmap, num_particles=1000)
    assert default_chunk_size(fs, webmap.noise(), webmap) == 32
    assert default_chunk_size(fs, webmap.noise(), webmap, budget=2**26) < 32


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_results_do_not_depend_on_the_chunking(tmp_path):
    """Every run is the same in any chunking: its counts (decisions, landmarks, failures)
    exactly, its statistics (ATE, RPE, NIS sums: reductions XLA vectorises with the chunk) and
    the averages over runs (summed chunk by chunk) to rounding, 1e-12 relative (the stated
    tolerance)."""
    _, scn = small_config(tmp_path)
    f = js.EKFSLAM.from_scenario(scn, association="known")
    a = js.montecarlo(f, scn.noise(), scn, runs=12, key=jr.key(0), chunk_size=12)
    b = js.montecarlo(f, scn.noise(), scn, runs=12, key=jr.key(0), chunk_size=5)
    for k, v in a.per_run.items():
        if np.issubdtype(v.dtype, np.floating):
            np.testing.assert_allclose(b.per_run[k], v, rtol=1e-12, atol=0, err_msg=k)
        else:
            np.testing.assert_array_equal(b.per_run[k], v, err_msg=k)
    np.testing.assert_allclose(b.anees_pose, a.anees_pose, rtol=1e-12)
    np.testing.assert_allclose(b.rmse_position, a.rmse_position, rtol=1e-12)


def test_a_checkpoint_folder_is_never_silently_overwritten(tmp_path):
    _, scn = small_config(tmp_path)
    f = js.EKFSLAM.from_scenario(scn, association="known")
    ck = tmp_path / "chunks"
    kw = dict(runs=6, chunk_size=2, checkpoint_dir=ck)
    ref = js.montecarlo(f, scn.noise(), scn, key=jr.key(0), **kw)
    # a finished run of the same study is simply computed again
    again = js.montecarlo(f, scn.noise(), scn, key=jr.key(0), **kw)
    assert again.computed_runs == 6
    # an unfinished one is refused: resume it, or overwrite it
    (ck / "chunk-00000002-00000004.npz").unlink()
    with pytest.raises(
        ValueError, match=r"unfinished run of this study \(2 of 3 chunks\).*--resume"
    ):
        js.montecarlo(f, scn.noise(), scn, key=jr.key(0), **kw)
    # a zero-length or truncated chunk counts as unfinished and is computed again
    (ck / "chunk-00000000-00000002.npz").write_bytes(b"")
    data = (ck / "chunk-00000004-00000006.npz").read_bytes()
    (ck / "chunk-00000004-00000006.npz").write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="cannot be read.*computing it again"):
        res = js.montecarlo(f, scn.noise(), scn, key=jr.key(0), resume=True, **kw)
    assert res.computed_runs == 6
    np.testing.assert_array_equal(res.anees_pose, ref.anees_pose)
    # another study's chunks are refused without --overwrite, and replaced with it
    with pytest.raises(ValueError, match="different study.*--overwrite"):
        js.montecarlo(f, scn.noise(), scn, key=jr.key(1), **kw)
    res = js.montecarlo(f, scn.noise(), scn, key=jr.key(1), overwrite=True, **kw)
    assert res.computed_runs == 6 and not np.array_equal(res.anees_pose, ref.anees_pose)
    # a truncated study record is named
    (ck / "study.json").write_text('{"fingerprint": "ab')
    with pytest.raises(ValueError, match=r"study.json: not a readable study record"):
        js.montecarlo(f, scn.noise(), scn, key=jr.key(1), resume=True, **kw)
