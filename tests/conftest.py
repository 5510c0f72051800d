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


os.environ.setdefault("MPLBACKEND", "Agg")
# No persistent compilation cache from the CLI (in-process or in subprocesses): tests compile
# afresh and write nothing under ~/.cache; a test that wants one passes --compile-cache.
os.environ["JAXSLAM_COMPILE_CACHE"] = "off"
