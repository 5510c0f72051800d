"""The README's examples run: its fenced Python blocks, executed in order in one namespace."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def _block(marker: str) -> str:
    found = [b for b in _python_blocks() if marker in b]
    assert len(found) == 1, f"README: want one python block with {marker!r}, found {len(found)}"
    return found[0]


def test_the_first_example_and_the_evaluation_example_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(_block('jax.config.update("jax_enable_x64", True)'), ns)  # scn, data, trace, nees
    assert np.all(np.isfinite(np.asarray(ns["nees"])))
    exec(_block("evaluation.evaluate_run"), ns)
    report = ns["report"]
    assert report["ate"]["pairs"] == ns["scn"].num_epochs
    assert report["map"]["trajectory_alignment"]["matched"] > 0
    assert (tmp_path / "sim_out" / "evaluation.json").is_file()
