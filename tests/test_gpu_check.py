"""experiments/gpu_check.py, the accelerator check, runs correctly on the CPU at small sizes (so
that it works the first time a GPU is there), and its float32-against-float64 comparison fails
where the two disagree. Two fresh processes compile the three studies: the slow tier."""

import copy
import importlib.util
import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # two processes, each compiling three studies (~50 s)

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "..", "experiments", "gpu_check.py")


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check")
    p = subprocess.run(
        [sys.executable, SCRIPT, "--small", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    with open(out / "gpu_check.json") as f:
        return json.load(f), p.stdout


def test_small_check_runs_and_agrees_on_the_cpu(report):
    r, stdout = report
    assert r["ok"] and all(c["ok"] for c in r["checks"])
    assert len(r["checks"]) == 7
    for dtype in ("float64", "float32"):
        m = r[dtype]
        assert m["dtype"] == dtype and m["device"].startswith("cpu")
        assert m["main"]["runs"] == 64 and m["main"]["run_epochs_per_second"] > 0
        assert not any(m["main"]["failed"]) and not any(m["fastslam"]["failed"])
        assert 0 < m["capacity"][0]["roofline_fraction"] and 0 < m["fastslam"]["roofline_fraction"]
        assert m["fastslam"]["particles"] == 16
    # float32 computed in float32: the capacity row's bytes follow the dtype
    c64, c32 = r["float64"]["capacity"][0], r["float32"]["capacity"][0]
    assert c32["covariance_bytes_per_second"] / c32["run_epochs_per_second"] == pytest.approx(
        0.5 * c64["covariance_bytes_per_second"] / c64["run_epochs_per_second"]
    )
    assert "FAIL" not in stdout and "roofline fraction" in stdout


def test_the_comparison_fails_where_float32_disagrees(report):
    gc = _module()
    r, _ = report
    bad = copy.deepcopy(r["float32"])
    bad["main"]["anees_pose_mean"] *= 1.5
    bad["main"]["ate"] = [a * 1.5 + 1.0 for a in r["float64"]["main"]["ate"]]  # a bias
    bad["fastslam"]["failed"][0] = True
    failed = {c["check"] for c in gc.compare(r["float64"], bad, small=True) if not c["ok"]}
    assert failed == {
        "main: time-averaged NEES, relative",
        "main: mean ATE, float32 - float64 (m)",
        "fastslam: runs failing in float32 only",
    }
    assert all(c["ok"] for c in gc.compare(r["float64"], r["float64"], small=True))
