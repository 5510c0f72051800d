import os
import pathlib
import subprocess
import sys

import jax
import jax.random as jr
import pytest

jax.config.update("jax_enable_x64", True)

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"
WEBMAP = SHARED / "data" / "bailey_webmap"


@pytest.fixture
def getkey():
    state = {"key": jr.key(1234)}

    def _getkey():
        state["key"], k = jr.split(state["key"])
        return k

    return _getkey


@pytest.fixture(scope="session")
def webmap_dir():
    if not (WEBMAP / "landmarks.csv").exists():
        pytest.skip(f"reference map not found at {WEBMAP} (shared data absent)")
    return WEBMAP


@pytest.fixture(scope="session")
def webmap(webmap_dir):
    import jaxslam as js

    return js.data.load_webmap(webmap_dir, loops=1)


# XLA:CPU's fast-compile settings for the tests (`pytest_configure`).
FAST_COMPILE = "--xla_backend_optimization_level=0"
LEGACY_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _xla_accepts(flags: str) -> bool:
    """Whether this jaxlib starts with `flags` in XLA_FLAGS (an unknown flag is fatal there)."""
    code = "import jax; jax.jit(lambda x: x + 1)(1.0)"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    return (
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True).returncode == 0
    )


def pytest_configure(config):
    """The tests compile with XLA:CPU's fast-compile settings.

    Their programs are small and compile-bound: at XLA's defaults about three quarters of the
    suite's time was XLA's compile, most of it LLVM optimising code that then runs for
    milliseconds. Both tiers compile at LLVM's optimisation level 0
    (``--xla_backend_optimization_level=0``): XLA's passes and the optimised HLO are those of the
    default level. The default tier also generates its fused loops with XLA's legacy emitters
    (``--xla_cpu_use_fusion_emitters=false``), which compile in half the time; its HLO is
    fused differently, and the results agree to rounding. `test_xla.py` checks that both settings give XLA's
    default numbers (to 1e-10) for vmapped filter runs and, in the slow tier, their gradient,
    and its memory checks compile with the fusion emitters, as a user's program does.
    ``JAXSLAM_TEST_XLA_DEFAULTS=1`` runs the tests at XLA's defaults. The flags are set in the
    environment before JAX starts its backend (once, in the process that starts the others),
    so the xdist workers and the CLI tests' subprocesses inherit them; a program compiled with
    explicit options (the simulator's) keeps them."""
    if os.environ.get("JAXSLAM_TEST_XLA_DEFAULTS") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" in flags:  # set already (an xdist worker) or by the user
        return
    slow_tier = "slow" in (config.getoption("markexpr") or "").replace("not slow", "")
    new = f"{flags} {FAST_COMPILE}".strip()
    if not slow_tier and _xla_accepts(f"{new} {LEGACY_EMITTERS}"):
        new = f"{new} {LEGACY_EMITTERS}"
    os.environ["XLA_FLAGS"] = new


os.environ.setdefault("MPLBACKEND", "Agg")
# No persistent compilation cache from the CLI (in-process or in subprocesses): tests compile
# afresh and write nothing under ~/.cache; a test that wants one passes --compile-cache.
os.environ["JAXSLAM_COMPILE_CACHE"] = "off"
