"""The documentation's examples run: every ```python block of README.md and docs/**/*.md,
the blocks of each file executed in order in one namespace (one test per file).

A block that reads the shared reference data (``../shared/data`` next to the repository) builds
its path from ``SHARED_DATA``, which the namespace holds; its file is skipped where the data is
absent.
Shell examples are ```bash blocks and are not executed.
"""

import pathlib
import re

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FILES = [REPO / "README.md"] + sorted((REPO / "docs").rglob("*.md"))
_BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", flags=re.S | re.M)


def python_blocks(path: pathlib.Path) -> list[str]:
    return _BLOCK.findall(path.read_text(encoding="utf-8"))


def _needs_shared_data(blocks: list[str]) -> bool:
    return any("SHARED_DATA" in b or "../shared/" in b for b in blocks)


DOCS = [p for p in FILES if python_blocks(p)]


def _check_readme(ns: dict, tmp_path: pathlib.Path) -> None:
    assert np.all(np.isfinite(np.asarray(ns["nees"])))
    report = ns["report"]
    assert report["ate"]["pairs"] == ns["scn"].num_epochs
    assert report["map"]["trajectory_alignment"]["matched"] > 0
    assert (tmp_path / "sim_out" / "evaluation.json").is_file()


CHECKS = {"README.md": _check_readme}


def test_the_docs_have_examples():
    assert REPO / "README.md" in DOCS
    assert len(python_blocks(REPO / "README.md")) >= 8


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_examples_run(path, tmp_path, monkeypatch):
    blocks = python_blocks(path)
    if _needs_shared_data(blocks) and not SHARED_DATA.is_dir():
        pytest.skip(f"{path.name}: its examples read the shared data, absent at {SHARED_DATA}")
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__docs__", "REPO": REPO, "SHARED_DATA": SHARED_DATA}
    for i, block in enumerate(blocks):
        code = compile(block, f"{path.relative_to(REPO)} (python block {i + 1})", "exec")
        exec(code, ns)
    check = CHECKS.get(str(path.relative_to(REPO)))
    if check is not None:
        check(ns, tmp_path)
