import os
import pathlib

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


def pytest_configure(config):
    """The tests compile at XLA's backend optimisation level 0.

    Their programs are small and compile-bound: about three quarters of the suite's time was
    XLA's compile, most of it LLVM optimising code that then runs for milliseconds. Level 0
    halves both tiers' time. The level is LLVM's, after XLA's own passes: the program, its
    fusion and its arithmetic are the same, and `test_xla.py` checks that a filter, its
    vmapped runs and its gradient compiled at XLA's default level give what they give at
    level 0. ``JAXSLAM_TEST_XLA_DEFAULTS=1`` runs the tests at XLA's defaults. The flag is set
    in the environment before JAX starts its backend, so the subprocesses of the CLI tests
    inherit it; a program compiled with explicit options (the simulator's) keeps them."""
    if os.environ.get("JAXSLAM_TEST_XLA_DEFAULTS") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()


os.environ.setdefault("MPLBACKEND", "Agg")
# No persistent compilation cache from the CLI (in-process or in subprocesses): tests compile
# afresh and write nothing under ~/.cache; a test that wants one passes --compile-cache.
os.environ["JAXSLAM_COMPILE_CACHE"] = "off"
