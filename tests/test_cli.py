"""The command line as a user runs it: outputs exist, are complete and agree with the API."""

import json
import re

import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.cli import main

SUMMARY_KEYS = {
    "jaxslam_version",
    "scenario",
    "runs",
    "epochs",
    "compile_seconds",
    "run_seconds",
    "run_epochs_per_second",
    "anees_pose",
    "nees_band",
    "fraction_inside_band",
    "rmse_position",
    "rmse_heading",
    "rmse_landmarks",
    "ate",
    "nis_mean",
    "failed_runs",
}


def test_montecarlo_writes_summary_results_and_figures(tmp_path, webmap_dir):
    out = tmp_path / "mc"
    rc = main(
        [
            "montecarlo",
            "--runs",
            "6",
            "--loops",
            "1",
            "--association",
            "known",
            "--quiet",
            "--landmarks",
            str(webmap_dir / "landmarks.csv"),
            "--waypoints",
            str(webmap_dir / "waypoints.csv"),
            "--chunk-size",
            "4",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(s)
    assert s["runs"] == 6 and s["failed_runs"] == 0
    assert s["scenario"]["loops"] == 1 and len(s["scenario"]["landmarks"]) == 35
    np.testing.assert_allclose(s["nees_band"], js.metrics.nees_band(6, 3))
    assert 1.5 < s["nis_mean"] < 2.5  # 2-dof NIS of a (nearly) consistent filter
    r = np.load(out / "results.npz")
    assert r["anees_pose"].shape == (s["epochs"],) and r["times"].shape == (s["epochs"],)
    assert np.isclose(np.nanmean(r["anees_pose"]), s["anees_pose"])
    for png in ("nees.png", "map.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The chunked study equals the same runs done in one chunk (chunking does not change results).
    scn = js.data.load_webmap(webmap_dir, loops=1)
    res = js.montecarlo(
        js.EKFSLAM.from_scenario(scn, association="known"),
        scn.noise(),
        scn,
        runs=6,
        key=jr.key(0),
        chunk_size=6,
    )
    np.testing.assert_allclose(res.anees_pose, r["anees_pose"], rtol=1e-10)


def test_simulate_then_filter_roundtrip(tmp_path):
    sim, est = tmp_path / "sim.npz", tmp_path / "est.npz"
    assert main(["simulate", "--seed", "3", "--out", str(sim)]) == 0
    assert main(["filter", "--data", str(sim), "--association", "known", "--out", str(est)]) == 0
    e, d = np.load(est), np.load(sim)
    scn = js.scenarios.loop()
    data = js.simulate(jr.key(3), scn)
    np.testing.assert_array_equal(d["z"], data.measurements.z)
    tr = js.run_filter(
        js.EKFSLAM.from_scenario(scn, association="known"), scn.noise(), data.measurements
    )
    np.testing.assert_allclose(e["pose"], tr.pose, atol=1e-12)
    np.testing.assert_array_equal(e["map_active"], tr.final_state.active)
    np.testing.assert_allclose(e["map_mean"], tr.final_state.mean[3:].reshape(-1, 2), atol=1e-12)


def test_filter_reports_bad_data_with_its_location(tmp_path, capsys):
    sim = tmp_path / "sim.npz"
    main(["simulate", "--out", str(sim)])
    d = dict(np.load(sim))
    d["controls"][7, 1, 0] = np.nan
    bad = tmp_path / "bad.npz"
    np.savez(bad, **d)
    assert main(["filter", "--data", str(bad), "--out", str(tmp_path / "e.npz")]) == 2
    assert re.search("`controls` has NaN/inf at epoch 7", capsys.readouterr().err)
    d = dict(np.load(sim))
    del d["z"]
    np.savez(bad, **d)
    assert main(["filter", "--data", str(bad)]) == 2
    assert re.search("missing array `z`", capsys.readouterr().err)


def test_unknown_option_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["montecarlo", "--runz", "3"])
    assert e.value.code == 2
    assert "unrecognized arguments: --runz" in capsys.readouterr().err


def test_bad_config_is_reported_with_line(tmp_path, capsys):
    j = tmp_path / "c.json"
    j.write_text('{"loops": 1,\n "max_range": -3}')
    assert main(["simulate", "--config", str(j), "--out", str(tmp_path / "s.npz")]) == 2
    assert "max_range` must be > 0" in capsys.readouterr().err


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_montecarlo_fastslam_reports_particle_statistics(tmp_path):
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"landmarks": lm.tolist(), "waypoints": wp.tolist()}))
    out = tmp_path / "fs"
    rc = main(
        [
            "montecarlo",
            "--filter",
            "fastslam2",
            "--particles",
            "20",
            "--resample",
            "stratified",
            "--association",
            "known",
            "--runs",
            "2",
            "--config",
            str(cfg),
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["filter"] == "fastslam2" and s["particles"] == 20 and s["resample"] == "stratified"
    assert 1.0 <= s["mean_neff"] <= 20.0
    assert 0.0 <= s["resample_fraction"] <= 1.0
    assert 1.0 <= s["distinct_ancestors_final"] <= 20.0
    assert s["failed_runs"] == 0


def test_montecarlo_ekf_ideal_agrees_with_the_api(tmp_path):
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"landmarks": lm.tolist(), "waypoints": wp.tolist()}))
    out = tmp_path / "ideal"
    args = ["montecarlo", "--filter", "ekf-ideal", "--association", "known", "--runs", "2"]
    assert main([*args, "--config", str(cfg), "--quiet", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["filter"] == "ekf-ideal" and s["failed_runs"] == 0 and "iterations" not in s
    scn = js.sim.Scenario.create(lm, wp)
    f = js.EKFSLAM.from_scenario(scn, association="known", linearization="ideal")
    res = js.montecarlo(f, scn.noise(), scn, runs=2, key=jr.key(0))
    with np.load(out / "results.npz") as r:
        np.testing.assert_allclose(r["anees_pose"], res.anees_pose, rtol=1e-10)


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["--filter", "iekf"], {"iterations": 3, "linearization": "standard"}),
        (["--filter", "iekf", "--iterations", "5"], {"iterations": 5}),
        (["--filter", "ekf-fej"], {"iterations": 1, "linearization": "fej"}),
        (
            ["--filter", "ekf-ideal", "--heading-sensor"],
            {"linearization": "ideal", "heading_sensor": True},
        ),
    ],
)
def test_filter_flags_build_the_variant(argv, expect):
    from jaxslam.cli import build_parser
    from jaxslam.cli._options import build_filter as _build_filter

    args = build_parser().parse_args(["montecarlo", *argv])
    f = _build_filter(args, js.scenarios.loop())
    for k, v in expect.items():
        got = f.linearization.name if k == "linearization" else getattr(f, k)
        assert got == v, k
    assert (f.truth is not None) == isinstance(f.linearization, js.filters.Ideal)


def test_tune_iterations_flag_and_its_old_name():
    """`tune --max-iterations` (solver steps; `--max-steps` is its old name) and `replay
    --max-steps` (control steps per scan) stay apart."""
    from jaxslam.cli import build_parser

    p = build_parser()
    assert p.parse_args(["tune"]).max_steps == 100
    assert p.parse_args(["tune", "--max-iterations", "7"]).max_steps == 7
    assert p.parse_args(["tune", "--max-steps", "9"]).max_steps == 9
    assert p.parse_args(["replay", "LOG", "--max-steps", "12"]).max_steps == 12


def test_variant_options_are_checked(capsys):
    assert main(["montecarlo", "--filter", "ekf", "--iterations", "3", "--runs", "1"]) == 2
    assert re.search("--iterations goes with --filter iekf", capsys.readouterr().err)


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
@pytest.mark.parametrize("blocks", [["0"], ["0", "1"]])
def test_bench_writes_a_complete_report(tmp_path, blocks):
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"landmarks": lm.tolist(), "waypoints": wp.tolist()}))
    out = tmp_path / "bench"
    argv = ["bench", "--config", str(cfg), "--runs", "2", "--capacity", "8", "--blocks", *blocks]
    # the two new processes (~20 s) and the gradient row (two gradient compiles) in the slow
    # tier only
    slow = len(blocks) > 1
    argv += ["--gradient-runs", "2"] if slow else ["--no-fresh-process", "--gradient-runs", "0"]
    assert main([*argv, "--capacity-runs", "3", "--epochs", "4", "--out", str(out)]) == 0
    b = json.loads((out / "bench.json").read_text())
    if slow:
        f = b["main_job_new_process"]
        assert f["runs"] == 2
        assert f["empty_cache_compile_seconds"] > 0 and f["warm_cache_compile_seconds"] > 0
        # gradient vs forward: one level of segments and nested ones, the same gradient
        g = b["gradient"]
        assert list(g) == ["forward", "reverse, remat", "reverse, nested remat"]
        nested = g["reverse, nested remat"]
        assert nested["reference"] == "reverse, remat" and nested["finite"]
        assert nested["max_relative_difference"] < 1e-9
        assert all(r["time_ratio"] > 1 and r["memory_ratio"] > 1 for r in list(g.values())[1:])
    else:
        assert b["main_job_new_process"] is None and b["gradient"] is None
    rows = b["montecarlo"]
    assert len(rows) == len(blocks)
    for mc in rows:
        assert mc["runs"] == 2 and mc["run_epochs_per_second"] > 0 and mc["compile_seconds"] > 0
    assert [r["blocks"] for r in rows] == [[], [12]][: len(blocks)]  # capacity 24
    (row,) = b["capacity_scaling"]
    assert row["state_dim"] == 19 and row["runs"] == 3 and row["epochs"] == 4
    assert row["xla_peak_bytes"] is None or row["xla_peak_bytes"] > 3 * 19 * 19 * 8
    assert 0 < row["roofline_fraction"] < 100 and b["dtype"] == "float64"


@pytest.mark.slow  # 35-39 s of three CLI processes: the default tier stays well under 15 min
def test_compile_cache_is_filled_then_used_and_can_be_off(tmp_path):
    """`--compile-cache DIR`: the first process stores its compiled programs there, a second
    one with the same study loads them (JAX logs each hit under JAX_LOG_COMPILES) and gives
    the same results; ``off`` (the test suite's default, through JAXSLAM_COMPILE_CACHE) neither
    reads nor writes one, even with JAX's own JAX_COMPILATION_CACHE_DIR set (which the flag
    overrides)."""
    import os
    import subprocess
    import sys

    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"landmarks": lm.tolist(), "waypoints": wp.tolist()}))
    cache = tmp_path / "cache"
    env = {**os.environ, "JAX_LOG_COMPILES": "1", "JAX_COMPILATION_CACHE_DIR": str(cache)}

    def run(name, *flags):
        argv = ["montecarlo", "--runs", "2", "--config", cfg, "--quiet", "--out", tmp_path / name]
        p = subprocess.run(
            [sys.executable, "-m", "jaxslam", *map(str, argv), *flags],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert p.returncode == 0, p.stderr
        return p.stderr.count("Persistent compilation cache hit")

    assert run("off") == 0 and not cache.exists()  # JAXSLAM_COMPILE_CACHE=off (conftest)
    assert run("first", "--compile-cache", cache) == 0
    stored = sorted(f.name for f in cache.iterdir() if f.name.endswith("-cache"))
    assert stored  # the filter's program at least (it compiles in more than 0.5 s)
    assert run("second", "--compile-cache", cache) >= len(stored)
    for name in ("second", "off"):
        a = np.load(tmp_path / "first" / "results.npz")
        b = np.load(tmp_path / name / "results.npz")
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_info_lists_what_is_registered(capsys):
    """`jaxslam info --json` reports the registries themselves: a filter variant registered at
    run time is listed, and is a --filter choice of a freshly built parser."""
    from jaxslam.cli import build_parser
    from jaxslam.filters import FILTERS, FilterSpec, register_filter

    spec = register_filter(
        FilterSpec("ekf-joseph", js.EKFSLAM, {"form": "joseph"}, {}, "the Joseph-form update")
    )
    try:
        assert main(["info", "--json"]) == 0
        got = json.loads(capsys.readouterr().out)
        assert got["filters"] == list(js.filters.filter_names()) and "ekf-joseph" in got["filters"]
        assert got["resamplers"] == list(js.filters.RESAMPLERS)
        assert got["motion_models"] == list(js.models.motion_model_registry())
        args = build_parser().parse_args(["montecarlo", "--filter", "ekf-joseph"])
        assert args.filter == "ekf-joseph"
        f = js.make_filter("ekf-joseph", js.scenarios.loop())
        assert f.form == "joseph" and spec.cls is js.EKFSLAM
    finally:
        del FILTERS["ekf-joseph"]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["montecarlo", "--filter", "ekf-joseph"])
