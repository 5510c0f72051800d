"""Seeded fuzz test of the input checks: corrupted log folders (`jaxslam.data.read_log`),
corrupted measurement files (`jaxslam.data.load_measurements_npz`) and bad command lines
(`jaxslam.cli.main`, called in-process).

Every bad input must be refused with `ValueError` or `FileNotFoundError` (a command line: a
usage error, ``SystemExit(2)``, or ``main`` returning 2 after printing ``jaxslam: error: ...``)
whose message names the offending file and, for a bad row or cell, ``file:LINE`` and the
column. Any other exception, or accepting the input, fails (`assert_refused`). A UTF-8
byte-order mark before a CSV header is valid and must read as without it.

The cases are drawn from a fixed seed, so the list of test ids is the same in every run. None
compiles anything: the valid inputs they corrupt are simulated once per module.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import jax
import jax.random as jr
import numpy as np
import pytest

import jaxslam as js
from jaxslam.cli import main
from jaxslam.data import read_log, simulation_log, write_log
from jaxslam.data._npz import load_measurements_npz

jax.config.update("jax_enable_x64", True)

SEED = 20240917
ROWS = 30  # cells and rows are corrupted among the first ROWS data rows of a file
NPZ_EPOCHS = 20  # the measurements file is cut to its first epochs


# -- the valid inputs ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Sources:
    log: Path  # a short valid log folder
    npz: Path  # a short valid measurements .npz
    arrays: dict[str, np.ndarray]  # its arrays


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Sources:
    """One simulated run of the embedded loop, written once: the `jaxslam simulate` .npz (cut
    to `NPZ_EPOCHS` epochs) and its first 20 s as a log folder."""
    root = tmp_path_factory.mktemp("fuzz_sources")
    full = root / "full.npz"
    assert main(["simulate", "--out", str(full)]) == 0
    with np.load(full) as f:
        arrays = {k: f[k] for k in f}
    epochs = len(arrays["t"])
    arrays = {k: v[:NPZ_EPOCHS] if len(v) == epochs else v for k, v in arrays.items()}
    npz = root / "sim.npz"
    np.savez(npz, **arrays)
    scn = js.scenarios.loop()
    log = simulation_log(scn, js.simulate(jr.key(0), scn)).head(20.0)  # compiled above
    assert not np.isnan(log.obs).any(), "every observation row is a detection"
    assert min(len(log.control_t), len(log.obs_t), len(log.landmarks)) > ROWS
    write_log(root / "log", log)
    return Sources(log=root / "log", npz=npz, arrays=arrays)


# -- the one check of every bad case --------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Expect:
    """What the message refusing a bad input must name. Each of `field` and the entries of
    `text` may be a tuple of alternatives (any one of them will do)."""

    file: str | None = None  # the file's basename (a path ending in it will do)
    line: int | str | None = None  # ``file:LINE`` ("any": some line number)
    field: str | tuple[str, ...] | None = None  # a column / array, quoted or as ``name=``
    text: tuple[str | tuple[str, ...], ...] = ()  # further substrings (a key path, an option)


def _names_field(message: str, name: str) -> bool:
    """Whether `message` names the column `name`: quoted (`t`, 't', "t"), as ``name=``, or, for a
    name longer than one letter, as a word of its own (``negative range``)."""
    n = re.escape(name)
    if re.search(rf"[`'\"]{n}[`'\"]|(?<![\w.]){n}=", message):
        return True
    return len(name) > 1 and re.search(rf"(?<![\w.]){n}(?!\w)", message) is not None


def _names(message: str, expect: Expect) -> list[str]:
    """What `message` fails to name of `expect`."""
    missing = []
    if expect.file is not None and expect.file not in message:
        missing.append(f"the file {expect.file!r}")
    if expect.line is not None:
        num = r"\d+" if expect.line == "any" else rf"{expect.line}(?!\d)"
        if not re.search(rf"{re.escape(expect.file)}:{num}", message):
            missing.append(f"the line ({expect.file}:{expect.line})")
    fields = (expect.field,) if isinstance(expect.field, str) else expect.field or ()
    if fields and not any(_names_field(message, f) for f in fields):
        missing.append(f"the field {' or '.join(map(repr, fields))}")
    for t in expect.text:
        alternatives = (t,) if isinstance(t, str) else t
        if not any(a in message for a in alternatives):
            missing.append(" or ".join(map(repr, alternatives)))
    return missing


def assert_refused(call: Callable[[], object], expect: Expect, capsys=None) -> None:
    """`call()` must refuse its bad input: raise `ValueError` or `FileNotFoundError` (with
    `capsys`, a command line: also ``SystemExit(2)`` or return 2 after printing a message that
    starts with ``jaxslam: error:``), with a message naming what `expect` lists. Any other
    exception or outcome fails."""
    try:
        result = call()
    except (ValueError, FileNotFoundError) as e:
        message = f"{type(e).__name__}: {e}"
    except SystemExit as e:
        if capsys is None or e.code != 2:
            raise AssertionError(
                f"SystemExit({e.code!r}) instead of "
                + ("an exit status of 2" if capsys is not None else "ValueError/FileNotFoundError")
            ) from e
        message = capsys.readouterr().err
    except Exception as e:
        raise AssertionError(f"{type(e).__name__}: {e}") from e
    else:
        if capsys is None:
            raise AssertionError(f"the bad input was accepted (returned {type(result).__name__})")
        err = capsys.readouterr().err
        if result != 2:
            raise AssertionError(f"main returned {result!r}, not 2; stderr ends {err[-2000:]!r}")
        starts = [m.start() for m in re.finditer(r"(?m)^jaxslam: error:", err)]
        assert starts, f"main returned 2 without a `jaxslam: error:` line; stderr: {err!r}"
        message = err[starts[0] :]
    missing = _names(message, expect)
    assert not missing, f"the message does not name {', '.join(missing)}: {message!r}"


# -- log folders -----------------------------------------------------------------------------

COLUMNS = {  # as write_log writes them
    "controls.csv": ("t", "v", "steer"),
    "observations.csv": ("t", "range", "bearing", "id"),
    "groundtruth.csv": ("t", "x", "y", "heading"),
    "landmarks.csv": ("id", "x", "y"),
}
REQUIRED = {
    "controls.csv": ("t", "v", "steer"),
    "observations.csv": ("t", "range", "bearing"),
    "groundtruth.csv": ("t", "x", "y"),
    "landmarks.csv": ("x", "y"),
}
BAD_NUMBERS = {
    "non-numeric": "abc",
    "two-points": "1.2.3",
    "empty": "",
    "nan": "nan",
    "inf": "inf",
    "minus-infinity": "-Infinity",
    "underscore": "1_0",  # float() takes it, a CSV reader must not
    "hex": "0x10",
    "overflow": " 1e999",
    "fullwidth-digits": "\uff11\uff12",  # float() reads it as 12
    "nul-byte": "1\x000",
}
BAD_IDS = {  # read by mistake, none would be an id the log already has
    "non-numeric": "abc",
    "fraction": "1.5",
    "underscore": "9_99",
    "hex": "0x10",
    "overflow": " 1e999",
    "fullwidth-digits": "\uff19\uff19\uff19",
    "huge-1e30": str(10**30),
    "int64-overflow": str(2**63),
    "negative": "-2",
    "nan": "nan",
}
BAD_LANDMARK_IDS = {"empty": "", "minus-one": "-1"}  # unknown ids: fine for observations only
INVALID_UTF8 = {  # surrogate escapes: written as these raw bytes
    "ff": "\udcff",
    "bad-continuation": "\udcc3(",
    "encoded-surrogate": "\udced\udca0\udc80",
    "truncated": "\udce2\udc82",
}


def _rows(path: Path) -> list[list[str]]:
    """A CSV as written by `write_log` (no quoting): header and data rows."""
    return [line.split(",") for line in path.read_text(encoding="utf-8").splitlines()]


def _write_rows(path: Path, rows: list[list[str]]) -> None:
    text = "".join(",".join(r) + "\n" for r in rows)
    path.write_bytes(text.encode("utf-8", errors="surrogateescape"))


def _line(row: int) -> int:
    return row + 2  # the header is line 1


def _replace_by(folder: Path, name: str, kind: str) -> None:
    """Replace a file of the folder by something that is not a readable file."""
    path = folder / name
    path.unlink()
    if kind == "directory":
        path.mkdir()
    elif kind == "symlink-loop":
        os.symlink(name, path)  # points at itself
    elif kind == "dangling-symlink":
        os.symlink("no-such-target", path)


def set_cell(name: str, column: str, row: int, value: str):
    def corrupt(folder: Path) -> Expect:
        rows = _rows(folder / name)
        rows[1 + row][rows[0].index(column)] = value
        _write_rows(folder / name, rows)
        return Expect(name, _line(row), column)

    return corrupt


def edit_row(name: str, row: int, how: str, variant: str = ""):
    def corrupt(folder: Path) -> Expect:
        rows = _rows(folder / name)
        r = rows[1 + row]
        if how == "extra-field":
            r.append("0")
        elif how == "missing-field":
            r.pop()
        elif how == "invalid-utf8":
            r[-1] += INVALID_UTF8[variant]
        elif how == "unterminated-quote":
            r[0] = '"' + r[0]
        elif how == "field-too-long":
            r[-1] = "1" * 200_000
        _write_rows(folder / name, rows)
        return Expect(name, _line(row))

    return corrupt


def break_time_order(name: str, row: int, how: str):
    def corrupt(folder: Path) -> Expect:
        rows = _rows(folder / name)
        before = float(rows[row][0])  # the t of the previous data row
        rows[1 + row][0] = repr(before if how == "duplicate" else before - 0.01)
        _write_rows(folder / name, rows)
        return Expect(name, _line(row), "t")

    return corrupt


def edit_file(name: str, how: str, column: str = ""):
    def corrupt(folder: Path) -> Expect:
        path = folder / name
        if how in ("directory", "symlink-loop", "dangling-symlink"):
            _replace_by(folder, name, how)
            return Expect(name)
        if how == "missing":
            path.unlink()
            return Expect(name)
        if how == "empty":
            path.write_bytes(b"")
            return Expect(name)
        if how == "comments-only":
            path.write_text("# no data\n\n   \n", encoding="utf-8")
            return Expect(name)
        rows = _rows(path)
        if how == "header-only":
            _write_rows(path, rows[:1])
            return Expect(name)
        if how == "header-invalid-utf8":
            rows[0][-1] += "\udcff"
            _write_rows(path, rows)
            return Expect(name, 1)
        i = rows[0].index(column)
        if how == "missing-column":
            rows = [r[:i] + r[i + 1 :] for r in rows]
        elif how == "duplicate-column":
            rows = [r + [r[i]] for r in rows]
        _write_rows(path, rows)
        return Expect(name, 1, column)

    return corrupt


def folder_is(kind: str):
    def corrupt(folder: Path) -> Expect:
        shutil.rmtree(folder)
        if kind == "regular-file":
            folder.write_text("not a folder\n")
        return Expect(folder.name)

    return corrupt


def semantic(how: str, row: int = 0):
    def corrupt(folder: Path) -> Expect:
        if how == "groundtruth-outside-log":
            rows = _rows(folder / "groundtruth.csv")
            for r in rows[1:]:
                r[0] = repr(float(r[0]) + 1000.0)
            _write_rows(folder / "groundtruth.csv", rows)
            return Expect("groundtruth.csv")
        if how == "scan-before-initial-pose":
            cfg = json.loads((folder / "log.json").read_text())
            cfg["initial_pose"]["t"] = 100.0
            (folder / "log.json").write_text(json.dumps(cfg))
            return Expect("log.json", text=("initial_pose.t",))
        name = "landmarks.csv" if how == "duplicate-landmark-id" else "observations.csv"
        rows = _rows(folder / name)
        r = rows[1 + row]
        if how == "duplicate-landmark-id":
            r[0] = rows[row][0]
            field = "id"
        elif how == "negative-range":
            r[1] = "-1.5"
            field = "range"
        elif how == "empty-scan-with-id":
            r[1] = r[2] = ""
            field = "id"
        _write_rows(folder / name, rows)
        return Expect(name, _line(row), field)

    return corrupt


DELETE = object()


def edit_json(*edits: tuple[str, object], expect: tuple[str | tuple[str, ...], ...]):
    """Set (or with `DELETE` remove) the dotted keys of log.json."""

    def corrupt(folder: Path) -> Expect:
        cfg = json.loads((folder / "log.json").read_text())
        for key, value in edits:
            *parents, last = key.split(".")
            d = cfg
            for p in parents:
                d = d[p]
            if value is DELETE:
                del d[last]
            else:
                d[last] = value
        (folder / "log.json").write_text(json.dumps(cfg, indent=2))
        return Expect("log.json", text=expect)

    return corrupt


def raw_json(text: str, line: int | str | None = None):
    def corrupt(folder: Path) -> Expect:
        (folder / "log.json").write_bytes(text.encode("utf-8", errors="surrogateescape"))
        return Expect("log.json", line)

    return corrupt


SIGMAS = ("noise.control.v", "noise.control.steer", "noise.observation.range")
SIGMAS += ("noise.observation.bearing",)
BAD_SIGMAS = {
    "zero": 0.0,
    "negative": -0.1,
    "variance-underflows-1e-200": 1e-200,  # its square is 0.0
    "variance-underflows-1e-170": 1e-170,
    "nan": math.nan,
    "inf": math.inf,
    "string": "0.1",
    "bool": True,
    "null": None,
    "list": [0.1],
    "int-overflows-float": 10**400,
}
BAD_MOTION_MODELS = {
    "capitalised": "Bicycle",
    "unknown": "car",
    "empty": "",
    "trailing-space": "bicycle ",
    "hyphen": "acfr-ute",
    "null": None,
    "number": 0,
    "list": ["bicycle"],
    "object": {"name": "bicycle"},
}
JSON_EDITS = {  # id -> (edits, what the message must name: any one of these)
    "format-other": ([("format", "other-log")], ("format",)),
    "version-2": ([("version", 2)], ("version",)),
    "version-string": ([("version", "1")], ("version",)),
    "version-bool": ([("version", True)], ("version",)),
    "unknown-top-key": ([("colour", "red")], ("colour",)),
    "meta-list": ([("meta", [1, 2])], ("meta",)),
    "motion-missing": ([("motion", DELETE)], ("motion",)),
    "motion-string": ([("motion", "bicycle")], ("motion",)),
    "motion-unknown-param": ([("motion.wheelbse", 4.0)], ("motion.wheelbse",)),
    "motion-unicycle-with-wheelbase": ([("motion.model", "unicycle")], ("motion.wheelbase",)),
    "wheelbase-missing": ([("motion.wheelbase", DELETE)], ("motion.wheelbase",)),
    "wheelbase-zero": ([("motion.wheelbase", 0)], ("motion.wheelbase",)),
    "wheelbase-negative": ([("motion.wheelbase", -4.0)], ("motion.wheelbase",)),
    "wheelbase-string": ([("motion.wheelbase", "4")], ("motion.wheelbase",)),
    "wheelbase-int-overflows-float": ([("motion.wheelbase", 10**400)], ("motion.wheelbase",)),
    "acfr-ute-L-zero": (
        [("motion.model", "acfr_ute"), ("motion.wheelbase", DELETE), ("motion.L", 0.0)],
        ("motion.L",),
    ),
    "acfr-ute-H-nan": (
        [("motion.model", "acfr_ute"), ("motion.wheelbase", DELETE), ("motion.H", math.nan)],
        ("motion.H",),
    ),
    "sensor-list": ([("sensor", [30.0])], ("sensor",)),
    "sensor-unknown-key": ([("sensor.fov", 1.0)], ("sensor.fov",)),
    "sensor-model-unknown": ([("sensor.model", "lidar")], ("sensor.model",)),
    "sensor-model-list": ([("sensor.model", ["range_bearing"])], ("sensor.model",)),
    "max-range-negative": ([("sensor.max_range", -1.0)], ("sensor.max_range",)),
    "max-range-zero": ([("sensor.max_range", 0)], ("sensor.max_range",)),
    "max-range-string": ([("sensor.max_range", "30")], ("sensor.max_range",)),
    "max-range-nan": ([("sensor.max_range", math.nan)], ("sensor.max_range",)),
    "min-range-negative": ([("sensor.min_range", -1.0)], ("sensor.min_range",)),
    "min-range-above-max-range": ([("sensor.min_range", 40.0)], ("sensor.min_range",)),
    "half-fov-zero": ([("sensor.half_fov", 0.0)], ("sensor.half_fov",)),
    "half-fov-above-pi": ([("sensor.half_fov", 4.0)], ("sensor.half_fov",)),
    "half-fov-and-field-of-view": ([("sensor.field_of_view", 3.0)], ("sensor.half_fov",)),
    "field-of-view-above-2pi": (
        [("sensor.half_fov", DELETE), ("sensor.field_of_view", 7.0)],
        ("sensor.field_of_view", "sensor.half_fov"),
    ),
    "bearing-offset-nan": ([("sensor.bearing_offset", math.nan)], ("sensor.bearing_offset",)),
    "bearing-offset-string": ([("sensor.bearing_offset", "0")], ("sensor.bearing_offset",)),
    "noise-missing": ([("noise", DELETE)], ("noise",)),
    "noise-list": ([("noise", [0.1])], ("noise",)),
    "noise-unknown-key": ([("noise.extra", 1.0)], ("noise.extra",)),
    "nominal-dt-missing": ([("noise.nominal_dt", DELETE)], ("noise.nominal_dt",)),
    "nominal-dt-zero": ([("noise.nominal_dt", 0.0)], ("noise.nominal_dt",)),
    "nominal-dt-negative": ([("noise.nominal_dt", -0.025)], ("noise.nominal_dt",)),
    "nominal-dt-nan": ([("noise.nominal_dt", math.nan)], ("noise.nominal_dt",)),
    "nominal-dt-string": ([("noise.nominal_dt", "0.025")], ("noise.nominal_dt",)),
    "nominal-dt-int-overflows-float": ([("noise.nominal_dt", 10**400)], ("noise.nominal_dt",)),
    "control-sigmas-missing": ([("noise.control", DELETE)], ("noise.control",)),
    "control-sigmas-list": ([("noise.control", [0.3, 0.05])], ("noise.control",)),
    "control-sigma-unknown-column": ([("noise.control.omega", 0.1)], ("noise.control",)),
    "control-sigma-missing-column": ([("noise.control.steer", DELETE)], ("noise.control",)),
    "observation-sigmas-missing": ([("noise.observation", DELETE)], ("noise.observation",)),
    "observation-sigmas-nested-list": (
        [("noise.observation", [["range"]])],
        ("noise.observation",),
    ),
    "observation-sigma-unknown-key": ([("noise.observation.id", 1.0)], ("noise.observation",)),
    "initial-pose-list": ([("initial_pose", [0, 0, 0])], ("initial_pose",)),
    "initial-pose-unknown-key": ([("initial_pose.x", 0.0)], ("initial_pose.x",)),
    "pose-two-numbers": ([("initial_pose.pose", [0.0, 0.0])], ("initial_pose.pose",)),
    "pose-string": ([("initial_pose.pose", "0,0,0")], ("initial_pose.pose",)),
    "pose-nan": ([("initial_pose.pose", [0.0, 0.0, math.nan])], ("initial_pose.pose",)),
    "pose-string-entry": ([("initial_pose.pose", [0.0, "a", 0.0])], ("initial_pose.pose",)),
    "std-negative": ([("initial_pose.std", [-1.0, 0.0, 0.0])], ("initial_pose.std",)),
    "std-inf": ([("initial_pose.std", [0.0, math.inf, 0.0])], ("initial_pose.std",)),
    "initial-time-string": ([("initial_pose.t", "0")], ("initial_pose.t",)),
    "initial-time-nan": ([("initial_pose.t", math.nan)], ("initial_pose.t",)),
    "filter-string": ([("filter", "ekf")], ("filter",)),
    "filter-unknown-key": ([("filter.capacityy", 70)], ("filter.capacityy",)),
    "capacity-1e9": ([("filter.capacity", 10**9)], ("filter.capacity",)),
    "capacity-1e30": ([("filter.capacity", 10**30)], ("filter.capacity",)),
    "capacity-zero": ([("filter.capacity", 0)], ("filter.capacity",)),
    "capacity-negative": ([("filter.capacity", -70)], ("filter.capacity",)),
    "capacity-fraction": ([("filter.capacity", 70.5)], ("filter.capacity",)),
    "capacity-string": ([("filter.capacity", "70")], ("filter.capacity",)),
    "capacity-bool": ([("filter.capacity", True)], ("filter.capacity",)),
    "capacity-null": ([("filter.capacity", None)], ("filter.capacity",)),
    "max-steps-zero": ([("filter.max_steps", 0)], ("filter.max_steps",)),
    "max-steps-1e9": ([("filter.max_steps", 10**9)], ("filter.max_steps",)),
    "gate-accept-negative": ([("filter.gate_accept", -1.0)], ("filter.gate_accept",)),
    "gate-accept-nan": ([("filter.gate_accept", math.nan)], ("filter.gate_accept",)),
    "gate-accept-string": ([("filter.gate_accept", "4")], ("filter.gate_accept",)),
    "gate-new-below-gate-accept": ([("filter.gate_new", 1.0)], ("filter.gate_new",)),
    "filter-min-range-above-max-range": (
        [("filter.min_range", 50.0), ("filter.max_range", 10.0)],
        ("filter.min_range", "filter.max_range"),
    ),
    "filter-max-range-negative": ([("filter.max_range", -1.0)], ("filter.max_range",)),
}
RAW_JSON = {  # id -> (text, line expected in the message)
    "empty": ("", "any"),
    "unclosed-brace": ("{", "any"),
    "single-quotes": ("{'format': 'jaxslam-log'}", "any"),
    "trailing-comma": ('{\n  "format": "jaxslam-log",\n}\n', 3),
    "comment": ('// a comment\n{"format": "jaxslam-log"}\n', 1),
    "two-objects": ('{"format": "jaxslam-log"}\n{}\n', 2),
    "top-level-array": ("[]", None),
    "top-level-string": ('"log"', None),
    "top-level-null": ("null", None),
    "deeply-nested": ("[" * 100_000, None),
    "invalid-utf8": ('{"meta": {"name": "\udcff\udcfe"}}', None),
}


def _log_cases() -> list:
    rng = np.random.default_rng(SEED)
    cases = []

    def add(case_id: str, corrupt) -> None:
        cases.append(pytest.param(corrupt, id=case_id))

    for name, columns in COLUMNS.items():
        for column in columns:
            is_id = column == "id"
            values = BAD_IDS if is_id else BAD_NUMBERS
            if name == "landmarks.csv" and is_id:
                values = {**BAD_IDS, **BAD_LANDMARK_IDS}
            for label, value in values.items():
                row = int(rng.integers(1, ROWS))
                add(f"{name}-{column}-row{row}-{label}", set_cell(name, column, row, value))
        for how in ("extra-field", "missing-field", "unterminated-quote", "field-too-long"):
            row = int(rng.integers(1, ROWS))
            add(f"{name}-row{row}-{how}", edit_row(name, row, how))
        for variant in INVALID_UTF8:
            row = int(rng.integers(1, ROWS))
            add(
                f"{name}-row{row}-invalid-utf8-{variant}",
                edit_row(name, row, "invalid-utf8", variant),
            )
        for column in REQUIRED[name]:
            add(f"{name}-missing-column-{column}", edit_file(name, "missing-column", column))
        column = str(rng.choice(COLUMNS[name]))
        add(f"{name}-duplicate-column-{column}", edit_file(name, "duplicate-column", column))
        for how in ("empty", "comments-only", "header-only", "header-invalid-utf8"):
            add(f"{name}-{how}", edit_file(name, how))
        for how in ("directory", "symlink-loop", "dangling-symlink"):
            add(f"{name}-is-{how}", edit_file(name, how))
    for name, how in [
        ("controls.csv", "unsorted"),
        ("controls.csv", "duplicate"),
        ("observations.csv", "unsorted"),
        ("groundtruth.csv", "unsorted"),
        ("groundtruth.csv", "duplicate"),
    ]:
        row = int(rng.integers(1, ROWS))
        add(f"{name}-row{row}-{how}-time", break_time_order(name, row, how))
    for name in ("controls.csv", "observations.csv"):
        add(f"{name}-missing", edit_file(name, "missing"))
    add("log.json-missing", edit_file("log.json", "missing"))
    for how in ("directory", "symlink-loop", "dangling-symlink"):
        add(f"log.json-is-{how}", edit_file("log.json", how))
    add("folder-missing", folder_is("missing"))
    add("folder-is-regular-file", folder_is("regular-file"))
    for how in ("negative-range", "empty-scan-with-id", "duplicate-landmark-id"):
        row = int(rng.integers(1, ROWS))
        add(f"{how}-row{row}", semantic(how, row))
    add("groundtruth-outside-log", semantic("groundtruth-outside-log"))
    add("scan-before-initial-pose", semantic("scan-before-initial-pose"))
    for key in SIGMAS:
        for label, value in BAD_SIGMAS.items():
            add(f"log.json-{key}-{label}", edit_json((key, value), expect=(key,)))
    for label, value in BAD_MOTION_MODELS.items():
        add(
            f"log.json-motion-model-{label}",
            edit_json(("motion.model", value), expect=("motion.model",)),
        )
    for label, (edits, expect) in JSON_EDITS.items():
        add(f"log.json-{label}", edit_json(*edits, expect=(expect,)))
    for label, (text, line) in RAW_JSON.items():
        add(f"log.json-raw-{label}", raw_json(text, line))
    return cases


LOG_CASES = _log_cases()


@pytest.mark.parametrize("corrupt", LOG_CASES)
def test_bad_log_folder_is_refused(corrupt, sources, tmp_path):
    folder = tmp_path / "fuzzlog"
    shutil.copytree(sources.log, folder)
    expect = corrupt(folder)
    assert_refused(lambda: read_log(folder), expect)


def _assert_same_log(a, b) -> None:
    assert a.config == b.config
    for f in dataclasses.fields(a):
        if f.name not in ("config", "folder", "obs_extra"):
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert (x is None) == (y is None), f.name
            if x is not None:
                np.testing.assert_array_equal(x, y, err_msg=f.name)


@pytest.mark.parametrize("name", list(COLUMNS))
def test_byte_order_mark_is_accepted(name, sources, tmp_path):
    """A UTF-8 byte-order mark before the header (as spreadsheet programs write it) is valid:
    the log reads the same as without it."""
    folder = tmp_path / "fuzzlog"
    shutil.copytree(sources.log, folder)
    path = folder / name
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    _assert_same_log(read_log(folder), read_log(sources.log))


# -- measurements .npz -----------------------------------------------------------------------


def _pick(rng, mask: np.ndarray) -> tuple[int, ...]:
    """A random index where `mask` holds."""
    where = np.argwhere(mask)
    return tuple(int(i) for i in where[rng.integers(len(where))])


def npz_value(array: str, value: float, *, valid_slot: bool = False):
    """Put `value` in one entry of `array` (of z: of a valid observation's range)."""

    def corrupt(arrays, rng) -> Expect:
        a = arrays[array].copy()
        if valid_slot:
            k, m = _pick(rng, arrays["valid"])
            a[k, m, 0] = value
        else:
            idx = _pick(rng, np.ones(a.shape, bool))
            a[idx] = value
            k = idx[0]
        arrays[array] = a
        return Expect("meas.npz", field=array, text=(f"epoch {k}",))

    return corrupt


def npz_replace(array: str, make: Callable[[np.ndarray], object], field=None):
    """Replace `array` by ``make(array)`` (`DELETE`: remove it)."""

    def corrupt(arrays, rng) -> Expect:
        new = make(arrays[array])
        if new is DELETE:
            del arrays[array]
        else:
            arrays[array] = new
        return Expect("meas.npz", field=field or array)

    return corrupt


def npz_file(how: str):
    """Write something other than a valid .npz at the path."""

    def corrupt(path: Path, valid: Path) -> Expect:
        data = valid.read_bytes()
        if how == "truncated":
            path.write_bytes(data[: len(data) // 2])
        elif how == "zero-length":
            path.write_bytes(b"")
        elif how == "text":
            path.write_text("controls,dt,z\n1,2,3\n")
        elif how == "directory":
            path.mkdir()
        elif how == "npy-not-npz":
            with open(path, "wb") as fh:
                np.save(fh, np.zeros((3, 2)))
        elif how == "pickled-object-array":
            with open(path, "wb") as fh:
                np.save(fh, np.array([{"controls": 1}], dtype=object), allow_pickle=True)
        elif how == "corrupted-member":  # np.savez stores uncompressed: a CRC error on reading
            i = data.index(b"controls.npy") + 400
            path.write_bytes(data[:i] + bytes(b ^ 0xFF for b in data[i : i + 64]) + data[i + 64 :])
        elif how == "symlink-loop":
            os.symlink(path.name, path)
        return Expect("meas.npz")

    return corrupt


def _object_array(a: np.ndarray) -> np.ndarray:
    out = np.empty(a.shape, dtype=object)
    out[...] = 1.0
    return out


NPZ_REPLACE = {  # id -> (array, make, field(s) the message may name instead of the array)
    "controls-missing": ("controls", lambda a: DELETE, None),
    "dt-missing": ("dt", lambda a: DELETE, None),
    "z-missing": ("z", lambda a: DELETE, None),
    "valid-missing": ("valid", lambda a: DELETE, None),
    "controls-2d": ("controls", lambda a: a.reshape(len(a), -1), None),
    "controls-one-column": ("controls", lambda a: a[..., :1], None),
    "controls-three-columns": ("controls", lambda a: np.concatenate([a, a[..., :1]], -1), None),
    "controls-scalar": ("controls", lambda a: np.float64(1.0), None),
    "controls-fewer-epochs": ("controls", lambda a: a[:-1], ("controls", "z")),
    "dt-one-more-step": ("dt", lambda a: np.concatenate([a, a[:, :1]], 1), None),
    "dt-1d": ("dt", lambda a: a[:, 0], None),
    "dt-fewer-epochs": ("dt", lambda a: a[:-1], None),
    "z-three-columns": ("z", lambda a: np.concatenate([a, a[..., :1]], -1), None),
    "z-2d": ("z", lambda a: a[..., 0], None),
    "z-more-epochs": ("z", lambda a: np.concatenate([a, a[:1]]), ("z", "controls")),
    "valid-one-more-slot": ("valid", lambda a: np.concatenate([a, a[:, :1]], 1), None),
    "valid-1d": ("valid", lambda a: a[:, 0], None),
    "ids-one-more-slot": ("ids", lambda a: np.concatenate([a, a[:, :1]], 1), None),
    "ids-1d": ("ids", lambda a: a[:, 0], None),
    "heading-one-more-epoch": ("heading", lambda a: np.concatenate([a, a[:1]]), None),
    "heading-2d": ("heading", lambda a: np.stack([a, a], 1), None),
    "controls-strings": ("controls", lambda a: np.full(a.shape, "abc"), None),
    "controls-complex": ("controls", lambda a: a + 1j, None),
    "controls-object": ("controls", _object_array, None),
    "dt-strings": ("dt", lambda a: np.full(a.shape, "0.1"), None),
    "z-strings": ("z", lambda a: np.full(a.shape, "x"), None),
    "valid-fractions": ("valid", lambda a: np.full(a.shape, 0.5), None),
    "valid-strings": ("valid", lambda a: np.full(a.shape, "yes"), None),
    "ids-fractions": ("ids", lambda a: a + 0.5, None),
    "ids-strings": ("ids", lambda a: np.full(a.shape, "3"), None),
    "ids-overflow-int32": ("ids", lambda a: a.astype(np.int64) + 2**40, None),
    "ids-below-minus-one": ("ids", lambda a: np.full(a.shape, -5), None),
    "heading-strings": ("heading", lambda a: np.full(a.shape, "north"), None),
    "t-fewer-epochs": ("t", lambda a: a[:-1], None),
    "t-nan": ("t", lambda a: np.where(np.arange(len(a)) == 3, np.nan, a), None),
    "start-pose-two-numbers": ("start_pose", lambda a: a[:2], None),
    "start-pose-inf": ("start_pose", lambda a: np.array([0.0, np.inf, 0.0]), None),
}
NPZ_VALUES = {  # id -> (array, value, in a valid observation's range)
    "controls-nan": ("controls", math.nan, False),
    "controls-inf": ("controls", math.inf, False),
    "dt-nan": ("dt", math.nan, False),
    "dt-minus-inf": ("dt", -math.inf, False),
    "dt-negative": ("dt", -0.025, False),
    "z-nan": ("z", math.nan, True),
    "z-inf": ("z", math.inf, True),
    "z-negative-range": ("z", -3.0, True),
    "heading-nan": ("heading", math.nan, False),
    "heading-inf": ("heading", math.inf, False),
}
NPZ_FILES = (
    "truncated",
    "zero-length",
    "text",
    "directory",
    "npy-not-npz",
    "pickled-object-array",
    "corrupted-member",
    "symlink-loop",
)


def _npz_cases() -> list:
    rng = np.random.default_rng(SEED + 1)
    cases = []
    for label, (array, make, field) in NPZ_REPLACE.items():
        cases.append(pytest.param(npz_replace(array, make, field), None, id=label))
    for label, (array, value, valid_slot) in NPZ_VALUES.items():
        seed = int(rng.integers(2**31))
        cases.append(pytest.param(npz_value(array, value, valid_slot=valid_slot), seed, id=label))
    for how in NPZ_FILES:
        cases.append(pytest.param(npz_file(how), "file", id=f"file-{how}"))
    cases.append(pytest.param(None, "missing", id="file-missing"))
    return cases


NPZ_CASES = _npz_cases()


@pytest.mark.parametrize("corrupt, seed", NPZ_CASES)
def test_bad_measurements_npz_is_refused(corrupt, seed, sources, tmp_path):
    path = tmp_path / "meas.npz"
    if seed == "missing":
        expect = Expect("meas.npz")
    elif seed == "file":
        expect = corrupt(path, sources.npz)
    else:
        arrays = dict(sources.arrays)
        expect = corrupt(arrays, np.random.default_rng(seed))
        np.savez(path, **arrays)
    assert_refused(lambda: load_measurements_npz(str(path)), expect)


def test_valid_inputs_are_read(sources):
    """The inputs the cases corrupt are themselves valid."""
    log = read_log(sources.log)
    assert len(log.control_t) > ROWS and log.landmarks is not None
    meas, _ = load_measurements_npz(str(sources.npz))
    assert meas.num_epochs == NPZ_EPOCHS


# -- command lines ---------------------------------------------------------------------------

BIG = str(2**70)
# Each command line is kept small (one run, ...) so that one accepted by mistake ends soon.
MC = ["montecarlo", "--out", "{tmp}/mc", "--quiet", "--runs", "1"]
SIM = ["simulate", "--out", "{tmp}/sim.npz"]
FI = ["filter", "--data", "{npz}", "--out", "{tmp}/est.npz"]
RP = ["replay", "{log}", "--out", "{tmp}/replay", "--no-plots"]
TU = ["tune", "--out", "{tmp}/tune", "--runs", "1", "--max-iterations", "1"]
TL = ["tune", "{log}", "--out", "{tmp}/tune"]
BE = ["bench", "--out", "{tmp}/bench", "--no-fresh-process", "--runs", "1", "--blocks", "0"]
BE += ["--capacity", "35", "--capacity-runs", "1", "--epochs", "2", "--gradient-runs", "0"]
CO = ["convert", "victoria-park", "--out", "{tmp}/vp"]
NOFILE = "missing.csv"  # placeholders: {nofile} does not exist, {file} is a regular file with
# text that is neither CSV nor JSON, {dir} an empty directory, {link} a dangling symlink
CLI_CASES = {  # id -> (argv, expected in the message: a file basename or option names)
    "no-command": ([], Expect(text=("command",))),
    "unknown-command": (["nope"], Expect(text=("nope",))),
    "montecarlo-unknown-option": ([*MC, "--runz", "3"], Expect(text=("--runz",))),
    "montecarlo-runs-not-a-number": ([*MC, "--runs", "abc"], Expect(text=("--runs",))),
    "montecarlo-runs-fraction": ([*MC, "--runs", "1.5"], Expect(text=("--runs",))),
    "montecarlo-runs-zero": ([*MC, "--runs", "0"], Expect(text=("--runs",))),
    "montecarlo-runs-negative": ([*MC, "--runs", "-5"], Expect(text=("--runs",))),
    "montecarlo-seed-2pow70": ([*MC, "--seed", BIG], Expect(text=("--seed",))),
    "montecarlo-seed-not-a-number": ([*MC, "--seed", "abc"], Expect(text=("--seed",))),
    "montecarlo-chunk-size-zero": (
        [*MC, "--runs", "2", "--chunk-size", "0"],
        Expect(text=(("--chunk-size", "chunk_size"),)),
    ),
    "montecarlo-chunk-size-negative": (
        [*MC, "--runs", "2", "--chunk-size", "-3"],
        Expect(text=(("--chunk-size", "chunk_size"),)),
    ),
    "montecarlo-filter-unknown": ([*MC, "--filter", "kalman"], Expect(text=("--filter",))),
    "montecarlo-particles-zero": (
        [*MC, "--filter", "fastslam1", "--particles", "0"],
        Expect(text=(("--particles", "num_particles"),)),
    ),
    "montecarlo-particles-negative": (
        [*MC, "--filter", "fastslam2", "--particles", "-1"],
        Expect(text=(("--particles", "num_particles"),)),
    ),
    "montecarlo-resample-threshold-above-one": (
        [*MC, "--filter", "fastslam1", "--resample-threshold", "2"],
        Expect(text=(("--resample-threshold", "resample_threshold"),)),
    ),
    "montecarlo-resample-threshold-nan": (
        [*MC, "--filter", "fastslam1", "--resample-threshold", "nan"],
        Expect(text=(("--resample-threshold", "resample_threshold"),)),
    ),
    "montecarlo-resample-unknown": ([*MC, "--resample", "best"], Expect(text=("--resample",))),
    "montecarlo-association-unknown": (
        [*MC, "--association", "hungarian"],
        Expect(text=("--association",)),
    ),
    "montecarlo-jcbb-fastslam": (
        [*MC, "--filter", "fastslam1", "--association", "jcbb"],
        Expect(text=("association",)),
    ),
    "montecarlo-capacity-zero": (
        [*MC, "--capacity", "0"],
        Expect(text=(("--capacity", "capacity"),)),
    ),
    "montecarlo-capacity-negative": (
        [*MC, "--capacity", "-1"],
        Expect(text=(("--capacity", "capacity"),)),
    ),
    "montecarlo-iterations-zero": (
        [*MC, "--filter", "iekf", "--iterations", "0"],
        Expect(text=(("--iterations", "iterations"),)),
    ),
    "montecarlo-iterations-without-iekf": (
        [*MC, "--iterations", "3"],
        Expect(text=("--iterations",)),
    ),
    "montecarlo-blocks-not-a-number": ([*MC, "--blocks", "abc"], Expect(text=("--blocks",))),
    "montecarlo-blocks-negative": (
        [*MC, "--blocks", "-1"],
        Expect(text=(("--blocks", "blocks"),)),
    ),
    "montecarlo-landmarks-missing-file": (
        [*MC, "--landmarks", "{nofile}", "--waypoints", "{nofile}"],
        Expect(NOFILE),
    ),
    "montecarlo-landmarks-without-waypoints": (
        [*MC, "--landmarks", "{nofile}"],
        Expect(text=("--landmarks", "--waypoints")),
    ),
    "montecarlo-config-missing-file": ([*MC, "--config", "{nofile}"], Expect(NOFILE)),
    "montecarlo-config-directory": ([*MC, "--config", "{dir}"], Expect("existing_dir")),
    "montecarlo-config-not-json": ([*MC, "--config", "{file}"], Expect("existing.txt", "any")),
    "montecarlo-loops-zero": (
        [*MC, "--loops", "0"],
        Expect(text=(("--loops", "loops"),)),
    ),
    "montecarlo-loops-not-a-number": ([*MC, "--loops", "x"], Expect(text=("--loops",))),
    "montecarlo-checkpoint-regular-file": (
        [*MC, "--checkpoint", "{file}"],
        Expect("existing.txt", text=("--checkpoint",)),
    ),
    "montecarlo-cpu-devices-zero": ([*MC, "--cpu-devices", "0"], Expect(text=("--cpu-devices",))),
    "montecarlo-cpu-devices-negative": (
        [*MC, "--cpu-devices", "-2"],
        Expect(text=("--cpu-devices",)),
    ),
    "montecarlo-num-processes-not-a-number": (
        [*MC, "--num-processes", "two"],
        Expect(text=("--num-processes",)),
    ),
    "simulate-seed-2pow70": ([*SIM, "--seed", BIG], Expect(text=("--seed",))),
    "simulate-seed-not-a-number": ([*SIM, "--seed", "x"], Expect(text=("--seed",))),
    "simulate-loops-not-a-number": ([*SIM, "--loops", "x"], Expect(text=("--loops",))),
    "simulate-config-missing-file": ([*SIM, "--config", "{nofile}"], Expect(NOFILE)),
    "simulate-landmarks-missing-file": (
        [*SIM, "--landmarks", "{nofile}", "--waypoints", "{nofile}"],
        Expect(NOFILE),
    ),
    "filter-data-required": (["filter"], Expect(text=("--data",))),
    "filter-data-missing-file": (
        ["filter", "--data", "{tmp}/missing.npz", "--out", "{tmp}/est.npz"],
        Expect("missing.npz"),
    ),
    "filter-data-directory": (
        ["filter", "--data", "{dir}", "--out", "{tmp}/est.npz"],
        Expect("existing_dir"),
    ),
    "filter-data-not-npz": (
        ["filter", "--data", "{file}", "--out", "{tmp}/est.npz"],
        Expect("existing.txt"),
    ),
    "filter-seed-2pow70": ([*FI, "--filter", "fastslam2", "--seed", BIG], Expect(text=("--seed",))),
    "filter-particles-zero": (
        [*FI, "--filter", "fastslam2", "--particles", "0"],
        Expect(text=(("--particles", "num_particles"),)),
    ),
    "filter-resample-threshold-negative": (
        [*FI, "--filter", "fastslam2", "--resample-threshold", "-1"],
        Expect(text=(("--resample-threshold", "resample_threshold"),)),
    ),
    "filter-ekf-ideal-on-data": ([*FI, "--filter", "ekf-ideal"], Expect(text=("ekf-ideal",))),
    "filter-capacity-zero": ([*FI, "--capacity", "0"], Expect(text=(("--capacity", "capacity"),))),
    "filter-iterations-without-iekf": ([*FI, "--iterations", "2"], Expect(text=("--iterations",))),
    "replay-log-required": (["replay"], Expect(text=("log",))),
    "replay-log-missing": (
        ["replay", "{tmp}/no_such_log", "--out", "{tmp}/replay"],
        Expect("no_such_log"),
    ),
    "replay-log-regular-file": (["replay", "{file}", "--out", "{tmp}/r"], Expect("existing.txt")),
    "replay-min-range-above-max-range": (
        [*RP, "--min-range", "50", "--max-range", "10"],
        Expect(text=(("--min-range", "min_range"),)),
    ),
    "replay-max-range-negative": (
        [*RP, "--max-range", "-1"],
        Expect(text=(("--max-range", "max_range"),)),
    ),
    "replay-min-range-negative": (
        [*RP, "--min-range", "-1"],
        Expect(text=(("--min-range", "min_range"),)),
    ),
    "replay-capacity-zero": ([*RP, "--capacity", "0"], Expect(text=(("--capacity", "capacity"),))),
    "replay-max-steps-zero": (
        [*RP, "--max-steps", "0"],
        Expect(text=(("--max-steps", "max_steps"),)),
    ),
    "replay-seconds-zero": ([*RP, "--seconds", "0"], Expect(text=(("--seconds", "seconds"),))),
    "replay-seconds-negative": (
        [*RP, "--seconds", "-1"],
        Expect(text=(("--seconds", "seconds"),)),
    ),
    "replay-seconds-nan": ([*RP, "--seconds", "nan"], Expect(text=(("--seconds", "seconds"),))),
    "replay-gate-accept-negative": (
        [*RP, "--gate-accept", "-1"],
        Expect(text=(("--gate-accept", "gate_accept"),)),
    ),
    "replay-gate-new-nan": (
        [*RP, "--gate-new", "nan"],
        Expect(text=(("--gate-new", "gate_new"),)),
    ),
    "replay-gate-new-below-gate-accept": (
        [*RP, "--gate-accept", "10", "--gate-new", "1"],
        Expect(text=(("--gate-new", "gate_new"),)),
    ),
    "replay-seed-2pow70": ([*RP, "--filter", "fastslam2", "--seed", BIG], Expect(text=("--seed",))),
    "replay-particles-zero": (
        [*RP, "--filter", "fastslam2", "--particles", "0"],
        Expect(text=(("--particles", "num_particles"),)),
    ),
    "replay-config-missing-file": ([*RP, "--config", "{nofile}"], Expect(NOFILE)),
    "replay-config-not-json": ([*RP, "--config", "{file}"], Expect("existing.txt", "any")),
    "replay-blocks-not-a-number": ([*RP, "--blocks", "x"], Expect(text=("--blocks",))),
    "replay-filter-unknown": ([*RP, "--filter", "ukf"], Expect(text=("--filter",))),
    "replay-filter-needs-the-truth": ([*RP, "--filter", "ekf-ideal"], Expect(text=("--filter",))),
    "replay-gate-accept-not-a-number": (
        [*RP, "--gate-accept", "wide"],
        Expect(text=("--gate-accept",)),
    ),
    "evaluate-log-required": (["evaluate", "{dir}"], Expect(text=("--log",))),
    "evaluate-run-missing": (
        ["evaluate", "{tmp}/no_such_run", "--log", "{log}"],
        Expect("no_such_run"),
    ),
    "evaluate-run-without-estimates": (
        ["evaluate", "{dir}", "--log", "{log}"],
        Expect("estimates.npz"),
    ),
    "evaluate-align-unknown": (
        ["evaluate", "{dir}", "--log", "{log}", "--align", "best"],
        Expect(text=("--align",)),
    ),
    "evaluate-gate-not-a-number": (
        ["evaluate", "{dir}", "--log", "{log}", "--gate", "x"],
        Expect(text=("--gate",)),
    ),
    "tune-log-missing": (["tune", "{tmp}/no_such_log", "--out", "{tmp}/t"], Expect("no_such_log")),
    "tune-log-regular-file": (["tune", "{file}", "--out", "{tmp}/t"], Expect("existing.txt")),
    "tune-log-seconds-zero": ([*TL, "--seconds", "0"], Expect(text=(("--seconds", "seconds"),))),
    "tune-log-seconds-negative": (
        [*TL, "--seconds", "-1"],
        Expect(text=(("--seconds", "seconds"),)),
    ),
    "tune-log-solver-unknown": ([*TL, "--solver", "adam"], Expect(text=("--solver",))),
    "tune-log-association-unknown": (
        [*TL, "--association", "ekf"],
        Expect(text=("--association",)),
    ),
    "tune-log-loss-pose": ([*TL, "--loss", "pose"], Expect(text=("--loss",))),
    "tune-log-with-scenario-option": (
        [*TL, "--loops", "2"],
        Expect(text=(("--loops", "scenario options"),)),
    ),
    "tune-log-config-missing-file": ([*TL, "--log-config", "{nofile}"], Expect(NOFILE)),
    "tune-log-config-not-json": ([*TL, "--log-config", "{file}"], Expect("existing.txt", "any")),
    "tune-log-fit-noise-unknown": ([*TL, "--fit-noise", "some"], Expect(text=("--fit-noise",))),
    "tune-log-capacity-zero": (
        [*TL, "--capacity", "0"],
        Expect(text=(("--capacity", "capacity"),)),
    ),
    "tune-fit-noise-without-log": ([*TU, "--fit-noise", "control"], Expect(text=("--fit-noise",))),
    "tune-seconds-without-log": ([*TU, "--seconds", "5"], Expect(text=("--seconds",))),
    "tune-runs-zero": ([*TU, "--runs", "0"], Expect(text=(("--runs", "runs"),))),
    "tune-runs-negative": ([*TU, "--runs", "-1"], Expect(text=(("--runs", "runs"),))),
    "tune-start-factor-zero": (
        [*TU, "--start-factor", "0"],
        Expect(text=(("--start-factor", "start_factor"),)),
    ),
    "tune-start-factor-negative": (
        [*TU, "--start-factor", "-2"],
        Expect(text=(("--start-factor", "start_factor"),)),
    ),
    "tune-runs-not-a-number": ([*TU, "--runs", "many"], Expect(text=("--runs",))),
    "bench-gradient-modes-unknown": (
        [*BE, "--gradient-modes", "forward"],
        Expect(text=("--gradient-modes",)),
    ),
    "bench-gradient-runs-negative": (
        [*BE, "--gradient-runs", "-1"],
        Expect(text=("--gradient-runs",)),
    ),
    "bench-runs-not-a-number": ([*BE, "--runs", "abc"], Expect(text=("--runs",))),
    "bench-cpu-devices-zero": ([*BE, "--cpu-devices", "0"], Expect(text=("--cpu-devices",))),
    "bench-blocks-not-a-number": ([*BE, "--blocks", "x"], Expect(text=("--blocks",))),
    "montecarlo-out-regular-file": (
        [*MC, "--out", "{file}"],
        Expect("existing.txt", text=("--out",)),
    ),
    "simulate-out-directory": ([*SIM, "--out", "{dir}"], Expect("existing_dir", text=("--out",))),
    "simulate-out-inside-regular-file": (
        [*SIM, "--out", "{file}/sim.npz"],
        Expect("existing.txt", text=("--out",)),
    ),
    "simulate-out-dangling-symlink": (
        [*SIM, "--out", "{link}"],
        Expect("dangling", text=("--out",)),
    ),
    "simulate-log-regular-file": (
        [*SIM, "--log", "{file}"],
        Expect("existing.txt", text=("--log",)),
    ),
    "filter-out-directory": ([*FI, "--out", "{dir}"], Expect("existing_dir", text=("--out",))),
    "replay-out-regular-file": ([*RP, "--out", "{file}"], Expect("existing.txt", text=("--out",))),
    "evaluate-out-regular-file": (
        ["evaluate", "{dir}", "--log", "{log}", "--out", "{file}"],
        Expect("existing.txt", text=("--out",)),
    ),
    "tune-out-regular-file": ([*TL, "--out", "{file}"], Expect("existing.txt", text=("--out",))),
    "tune-seed-2pow70": ([*TU, "--seed", BIG], Expect(text=("--seed",))),
    "bench-out-regular-file": ([*BE, "--out", "{file}"], Expect("existing.txt", text=("--out",))),
    "bench-runs-zero": ([*BE, "--runs", "0"], Expect(text=("--runs",))),
    "bench-capacity-zero": ([*BE, "--capacity", "0"], Expect(text=("--capacity",))),
    "bench-epochs-zero": ([*BE, "--epochs", "0"], Expect(text=("--epochs",))),
    "convert-out-regular-file": (
        [*CO, "--data", "{dir}", "--out", "{file}"],
        Expect("existing.txt", text=("--out",)),
    ),
    "convert-dataset-unknown": (
        ["convert", "kitti", "--data", "{dir}", "--out", "{tmp}/x"],
        Expect(text=("kitti",)),
    ),
    "convert-data-required": (
        ["convert", "victoria-park", "--out", "{tmp}/vp"],
        Expect(text=("--data",)),
    ),
    "convert-out-required": (
        ["convert", "victoria-park", "--data", "{dir}"],
        Expect(text=("--out",)),
    ),
    "convert-data-missing": ([*CO, "--data", "{tmp}/no_such_data"], Expect("no_such_data")),
    "convert-data-empty-directory": ([*CO, "--data", "{dir}"], Expect("existing_dir")),
    "convert-data-regular-file": ([*CO, "--data", "{file}"], Expect("existing.txt")),
}


@pytest.mark.parametrize("argv, expect", list(CLI_CASES.values()), ids=list(CLI_CASES))
def test_bad_command_line_is_refused(argv, expect, sources, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing lands in the working directory
    (tmp_path / "existing.txt").write_text("neither {json} nor, csv\n")
    (tmp_path / "existing_dir").mkdir()
    os.symlink("no-such-target", tmp_path / "dangling")
    names = dict(
        tmp=tmp_path,
        npz=sources.npz,
        log=sources.log,
        nofile=tmp_path / NOFILE,
        file=tmp_path / "existing.txt",
        dir=tmp_path / "existing_dir",
        link=tmp_path / "dangling",
    )
    argv = [a.format(**names) for a in argv]
    capsys.readouterr()
    assert_refused(lambda: main(argv), expect, capsys)
