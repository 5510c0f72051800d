"""experiments/bench_dense.py, EKF-SLAM against iSAM2 on a scan of many observations, runs at a
small size and reports estimators that work: the EKF's and iSAM2's final pose within a few
centimetres of the truth (iSAM2 only where gtsam, the benchmark extra, is installed)."""

import importlib.util
import os
import re

import pytest

pytestmark = pytest.mark.slow  # a compile and, with gtsam, an incremental smoother (~20 s)

SCRIPT = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "experiments", "bench_dense.py"
)


def test_bench_dense_small(capsys, tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_dense", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.chdir(tmp_path)
    try:
        import gtsam  # noqa: F401

        extra = []
    except ImportError:
        extra = ["--no-isam2"]
    mod.main(["--landmarks", "40", "--loops", "1", "--repeats", "1", "--save", *extra])
    out = capsys.readouterr().out
    assert "observations per step" in out and (tmp_path / "bench_dense_ekf.npz").exists()
    errors = [float(e) for e in re.findall(r"final pose error ([0-9.]+) m", out)]
    assert len(errors) == (1 if extra else 2), out
    assert all(e < 0.1 for e in errors), out
    assert re.search(r"EKF-SLAM: \d+ steps/s", out), out
