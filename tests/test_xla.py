"""The package's XLA compile options (`jaxslam.filter_compiler_options`): what a filter
compiled with them computes is what it computes without them, an XLA that does not know an
option gets none, and asking for them is left to the first compile (importing the package
does not start JAX's backend). The tests' own fast-compile settings (`conftest.py`) compute
what XLA's defaults do. And what XLA makes of the driver: a vmapped run reads the data in
place, and a differentiated one calls no LAPACK kernel."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam import _xla


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_options_do_not_change_what_a_filter_computes():
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    scn = js.Scenario.from_dict({**js.scenarios.loop().config, "landmarks": lm, "waypoints": wp})
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    data = jax.vmap(lambda k: js.simulate(k, scn, scn.noise()))(jr.split(jr.key(3), 4))

    def run(meas):
        tr = js.run_filter(filt, scn.noise(), meas, saveat=js.SaveAt(pose=True), throw=False)
        return tr.pose, tr.pose_cov, tr.final_state.cov, tr.info.loglik, tr.info.assoc

    options = js.filter_compiler_options()
    if jax.default_backend() == "cpu":  # this jaxlib knows the option
        assert options == _xla._CPU_FILTER_OPTIONS
    lowered = jax.jit(jax.vmap(run)).lower(data.measurements)
    compiled = lowered.compile(compiler_options=options)
    if options:  # no YNNPACK library calls left (where this jaxlib makes them at all)
        assert "__ynn_fusion" not in compiled.as_text()
    plain = lowered.compile()(data.measurements)
    tuned = compiled(data.measurements)
    np.testing.assert_array_equal(plain[-1], tuned[-1])  # the same associations
    for a, b in zip(plain[:-1], tuned[:-1]):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def _options(**opts):
    """`opts` as compile options, without those this jaxlib does not know."""
    return {k: v for k, v in opts.items() if _xla._accepted("cpu", ((k, v),))}


# A user's program: XLA's defaults (the tests' environment sets other ones, `conftest.py`).
XLA_DEFAULTS = _options(xla_backend_optimization_level=3, xla_cpu_use_fusion_emitters=True)
# XLA's default passes and fused-loop emitters (the slow tier's settings, LLVM at level 0).
LEVEL_0 = _options(xla_backend_optimization_level=0, xla_cpu_use_fusion_emitters=True)


# The gradient's program compiles for about 10 s at the default level: the slow tier.
@pytest.mark.parametrize("what", ["runs", pytest.param("gradient", marks=pytest.mark.slow)])
def test_the_tests_xla_settings_compute_what_xlas_defaults_do(what):
    """The tests compile with fast-compile settings (`conftest.py`); a user's program with
    XLA's defaults. Vmapped runs of a filter, and their gradient: the same numbers to rounding
    under the tests' settings and at LLVM level 0, and at level 0 the same optimised HLO as at
    XLA's default level 3."""
    if jax.default_backend() != "cpu":
        pytest.skip("XLA:CPU's settings")
    if os.environ.get("JAXSLAM_TEST_XLA_DEFAULTS") != "1":  # the settings compared are in force
        assert "--xla_backend_optimization_level=0" in os.environ.get("XLA_FLAGS", "")
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    scn = js.Scenario.from_dict({**js.scenarios.loop().config, "landmarks": lm, "waypoints": wp})
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    data = jax.vmap(lambda k: js.simulate(k, scn, scn.noise()))(jr.split(jr.key(3), 4))
    meas = jax.tree.map(lambda a: a[:, :120], data.measurements)

    def run(meas):
        tr = js.run_filter(filt, scn.noise(), meas, throw=False)
        return tr.pose, tr.pose_cov, tr.final_state.cov, tr.info.loglik, tr.info.assoc

    def loss(noise, meas):
        return jax.vmap(lambda m: js.innovation_nll(filt, noise, m))(meas).sum()

    fn, args = (jax.vmap(run), (meas,)) if what == "runs" else (jax.grad(loss), (scn.noise(), meas))
    lowered = jax.jit(fn).lower(*args)
    default = lowered.compile(compiler_options=XLA_DEFAULTS)
    level0 = lowered.compile(compiler_options=LEVEL_0)
    assert level0.as_text() == default.as_text()  # the optimised HLO
    want = jax.tree.leaves(default(*args))
    for compiled in (level0, lowered.compile()):  # the latter: the tests' settings
        for a, b in zip(jax.tree.leaves(compiled(*args)), want):
            if jnp.issubdtype(a.dtype, jnp.floating):
                np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
            else:
                np.testing.assert_array_equal(a, b)  # the associations


def test_a_vmapped_run_makes_no_copy_of_the_data():
    """`run_filter` indexes each epoch's inputs in place: under vmap, a scan over the data
    would first move the runs axis behind the epochs axis, a copy of all of it (the compiled
    program's temporaries were 1.4x the data; they are the covariances and little else)."""
    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=12, semi_axes=(40.0, 28.0))
    scn = js.Scenario.from_dict({**js.scenarios.loop().config, "landmarks": lm, "waypoints": wp})
    filt = js.EKFSLAM.from_scenario(scn, association="nn")
    data = jax.vmap(lambda k: js.simulate(k, scn, scn.noise()))(jr.split(jr.key(3), 8))
    none = js.SaveAt(pose=False, info=False)

    def run(meas):
        return js.run_filter(filt, scn.noise(), meas, saveat=none, throw=False).final_state.mean

    lowered = jax.jit(jax.vmap(run)).lower(data.measurements)
    # compiled as a user's program is (the tests' fast-compile emitters fuse otherwise)
    memory = lowered.compile(compiler_options=LEVEL_0).memory_analysis()
    assert memory.argument_size_in_bytes > 600_000  # the data: 352 epochs x 8 runs
    assert memory.temp_size_in_bytes < 0.5 * memory.argument_size_in_bytes


def test_an_option_this_xla_lacks_gives_no_options(monkeypatch):
    monkeypatch.setattr(_xla, "_CPU_FILTER_OPTIONS", {"xla_cpu_no_such_option_in_any_xla": "1"})
    assert _xla.filter_compiler_options("cpu") == {}
    assert _xla.filter_compiler_options("gpu") == {}  # CPU options only

    calls = []

    @_xla.filter_jit
    def f(x):
        calls.append(1)
        return jnp.sin(x) * 2

    np.testing.assert_allclose(f(jnp.arange(3.0)), 2 * np.sin(np.arange(3.0)))
    f(jnp.arange(3.0) + 1)
    assert len(calls) == 1  # traced once: one jitted function, resolved at the first call


def test_importing_the_package_does_not_start_jax():
    code = (
        "import jax, jaxslam, jaxslam.tuning, jaxslam.montecarlo, jaxslam.jobs.replay\n"
        "jax.config.update('jax_num_cpu_devices', 3)\n"  # raises once the backend is up
        "print(len(jax.devices('cpu')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


@pytest.mark.slow  # a long check: the slow tier (pytest -m slow)
def test_a_differentiated_run_calls_no_lapack():
    """jaxlib 0.10's batched LAPACK kernels can deadlock XLA's thread pool when two run side by
    side, as in a vmapped gradient (`jaxslam._misc`). With 5 observation slots the innovation
    covariance is 10 x 10, past the unrolled Cholesky factor: the gradient of a vmapped run
    must still make no LAPACK call (nor its forward pass, nor NN association's)."""
    import jaxslam.tuning as jt

    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=20, semi_axes=(40.0, 28.0))
    scn = js.Scenario.from_dict({**js.scenarios.loop().config, "landmarks": lm, "waypoints": wp})
    assert scn.max_obs == 5
    data = jax.tree.map(lambda a: a[:, :30], jt.simulate_runs(jr.key(0), scn, 4))
    for association, form, ce in (("known", "cholesky", 8), ("nn", "joseph", None)):
        filt = js.EKFSLAM.from_scenario(scn, association=association, form=form)
        params = jt.ModelParams.from_filter(filt, scn.noise())
        loss = lambda p: jt.innovation_nll(filt, p, data, checkpoint_every=ce)  # noqa: E731
        assert "lapack" not in jax.jit(jax.grad(loss)).lower(params).as_text()


def test_a_differentiated_run_stores_no_covariance_sized_mask():
    """Above 4 observation slots the EKF downdate is applied block by block, each block only
    where it holds an update (`lax.cond`). Decided per run, under vmap that is a select of the
    whole covariance, and reverse mode stores its covariance-sized mask for every block of
    every epoch (a 100-landmark map with 11 slots: 271 MiB for the gradient of 10 runs, 98
    MiB without them). Decided for the batch of runs (`RUN_AXIS`) it is a real branch: no
    batched mask of the covariance's shape in the program, in the forward pass or the
    gradient."""
    import re

    import jaxslam.tuning as jt

    wp, lm = js.scenarios.loop_geometry(num_waypoints=9, num_landmarks=20, semi_axes=(40.0, 28.0))
    scn = js.Scenario.from_dict({**js.scenarios.loop().config, "landmarks": lm, "waypoints": wp})
    assert scn.max_obs == 5  # two blocks of slots
    data = jax.tree.map(lambda a: a[:, :30], jt.simulate_runs(jr.key(0), scn, 4))
    filt = js.EKFSLAM.from_scenario(scn, association="known")
    params = jt.ModelParams.from_filter(filt, scn.noise())
    n = 3 + 2 * filt.capacity
    batched_mask = re.compile(rf"tensor<(\d+x)+{n}x{n}xi1>")
    for ce in (8, None):
        loss = lambda p: jt.innovation_nll(filt, p, data, checkpoint_every=ce)  # noqa: E731
        for program in (jax.jit(loss), jax.jit(jax.grad(loss))):
            assert not batched_mask.search(program.lower(params).as_text())


def test_importing_the_package_loads_no_job_plot_or_cli():
    """The package face loads on first use: ``import jaxslam`` imports neither JAX nor the
    jobs, the benchmarks, the CLI or matplotlib; a name (``jaxslam.EKFSLAM``) imports the
    library, still without the application layer (``jaxslam.jobs.replay`` and
    ``jaxslam.plot`` as attributes)."""
    code = (
        "import sys, jaxslam\n"
        "late = ['jaxslam.jobs', 'jaxslam.bench', 'jaxslam.cli', 'jaxslam.plot', 'matplotlib']\n"
        "print(sorted(m for m in ['jax', 'numpy', *late] if m in sys.modules))\n"
        "from jaxslam import EKFSLAM\n"
        "assert jaxslam.EKFSLAM is EKFSLAM is jaxslam.filters.EKFSLAM and 'jax' in sys.modules\n"
        "print(sorted(m for m in late if m in sys.modules))\n"
        "print(jaxslam.jobs.replay.__name__, jaxslam.plot.__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == ["[]", "[]", "jaxslam.jobs.replay jaxslam.plot"]


def test_every_public_name_resolves():
    """Each name of ``jaxslam.__all__`` is the object of the module the face names for it."""
    import importlib

    for name in js.__all__:
        module, attr = js._PUBLIC[name]
        want = importlib.import_module(f"jaxslam.{module}")
        assert getattr(js, name) is (want if attr is None else getattr(want, attr)), name
    assert set(js.__all__) <= set(dir(js))
    with pytest.raises(AttributeError, match="no attribute 'EKFSlam'"):
        js.EKFSlam  # noqa: B018


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["replay", "--help"],
        ["montecarlo", "--filter", "bogus"],
        ["tune", "--seed", "x"],
    ],
)
def test_help_and_argument_errors_import_no_jax(argv):
    """``jaxslam --help`` and an argument error answer before JAX (or numpy) loads."""
    code = (
        "import sys\n"
        "from jaxslam.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit as e:\n"
        "    print('exit', e.code, file=sys.stderr)\n"
        "print(sorted(m for m in ('jax', 'numpy', 'equinox', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip().split("\n")[-1] == "[]", out.stdout
    assert f"exit {0 if '--help' in argv else 2}" in out.stderr
