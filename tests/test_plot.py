"""The figures (`jaxslam.plot`): drawn without pyplot and without touching the user's backend,
the ellipses of all landmarks at once equal to one at a time, the files valid PNGs."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jaxslam import plot


def test_stacked_ellipses_are_the_single_ones():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(5, 2))
    A = rng.normal(size=(5, 2, 2))
    covs = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2)
    stacked = plot.ellipse_points(means, covs, nsigma=2.0, n=30)
    assert stacked.shape == (5, 30, 2)
    for i in range(5):
        one = plot.ellipse_points(means[i], covs[i], nsigma=2.0, n=30)
        np.testing.assert_allclose(stacked[i], one, rtol=0, atol=1e-12)
        # every point is on the 2-sigma contour: (p - m)^T C^-1 (p - m) = 4
        d = one - means[i]
        q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(covs[i]), d)
        np.testing.assert_allclose(q, 4.0, rtol=1e-10)


def test_figures_leave_the_backend_and_pyplot_alone(tmp_path):
    """A notebook's backend stays as it was: `jaxslam.plot` selects none and does not import
    pyplot, and the files are PNGs all the same."""
    code = (
        "import sys, numpy as np, matplotlib\n"
        "from jaxslam import plot\n"
        f"out = {str(tmp_path)!r}\n"
        "m = np.array([[0.0, 0.0], [5.0, 1.0]]); c = np.stack([np.eye(2)] * 2)\n"
        "plot.slam_map(out + '/map.png', est_means=m, est_covs=c, est_path=m, title='t')\n"
        "plot.nees(np.arange(3.0), np.ones(3) * 3, (2.5, 3.5), out + '/nees.png')\n"
        "t = np.arange(4.0); nis = np.ones((4, 2)); upd = np.ones((4, 2), bool)\n"
        "plot.update_nis(out + '/nis.png', t, nis, upd, gate=4.0, expected=1.5)\n"
        "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)\n"
    )
    env = {**os.environ, "MPLBACKEND": "pdf"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["pdf", "False"]
    for name in ("map.png", "nees.png", "nis.png"):
        with open(tmp_path / name, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", name


def test_a_pyplot_figure_is_saved_and_closed(tmp_path):
    """`plot.save` of a figure made with pyplot (the experiments' figures) closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    num = fig.number
    plot.save(fig, str(tmp_path / "f.png"))
    assert not plt.fignum_exists(num)
    assert (tmp_path / "f.png").stat().st_size > 0


@pytest.mark.parametrize("n", [0, 1])
def test_a_map_with_no_or_one_landmark(tmp_path, n):
    m = np.zeros((n, 2))
    plot.slam_map(str(tmp_path / "m.png"), est_means=m, est_covs=np.zeros((n, 2, 2)))
    assert (tmp_path / "m.png").stat().st_size > 0
