"""Atomic output files: complete or absent, never half written, with the usual permissions."""

import json
import os

import pytest

from jaxslam._io import atomic_path, write_json


def test_atomic_write_replaces_whole_and_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "a.json"
    write_json(p, {"x": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            with open(tmp, "w") as f:
                f.write('{"x": 2, "trunc')  # a writer that dies half way
            raise RuntimeError("interrupted")
    assert json.loads(p.read_text()) == {"x": 1}
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json"]  # no temporaries left


def test_written_files_get_the_umask_permissions_not_mkstemps_0600(tmp_path):
    old = os.umask(0o022)
    try:
        write_json(tmp_path / "b.json", [1])
    finally:
        os.umask(old)
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o644
