"""Compile time of the main job in a new process, with an empty and with a warm persistent
compilation cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence


def fresh_process_compile(runs: int, cli_args: Sequence[str] = ()) -> dict[str, float]:
    """First-call compile time of the main job (`jaxslam.montecarlo` of `runs` runs, the
    default EKF-SLAM, as ``jaxslam montecarlo --runs runs`` runs it) in a new process, once
    with an empty persistent compilation cache and once more with the cache that run filled:
    what a user waits for on a machine's first run, and on every later run of the same study
    (the warm figure is the tracing and lowering that the cache cannot skip).

    Each is a subprocess (``python -m jaxslam.bench._probe``) with its own throwaway cache that
    prints the job's ``compile_seconds``. `cli_args`: the study's scenario options as on the
    command line (``--landmarks``, ``--waypoints``, ``--config``, ``--loops``) and
    ``--float32``, ``--cpu-devices N``.

    **Returns:** ``{"runs", "empty_cache_compile_seconds", "warm_cache_compile_seconds"}``."""
    out = {"runs": runs}
    with tempfile.TemporaryDirectory(prefix="jaxslam-bench-") as tmp:
        for name in ("empty_cache", "warm_cache"):
            cmd = [sys.executable, "-m", "jaxslam.bench._probe", "--runs", str(runs)]
            cmd += ["--cache", os.path.join(tmp, "cache"), *cli_args]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(
                    f"bench: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
                )
            line = proc.stdout.strip().splitlines()[-1]
            out[f"{name}_compile_seconds"] = json.loads(line)["compile_seconds"]
    return out
