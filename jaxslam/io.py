"""Atomic output for studies and experiments: a reader never sees a half-written file, and an
interrupted writer leaves the previous version in place.

- `atomic_path(path)`: a context manager yielding a temporary path next to `path` that replaces
  it atomically on success (e.g. ``with atomic_path("fig.png") as tmp: fig.savefig(tmp,
  format="png")``);
- `write_json(path, obj)`, `write_npz(path, **arrays)`, `write_text(path, text)`;
- figures: `jaxslam.plot.save(fig, path)`.
"""

from ._io import (
    atomic_path as atomic_path,
    write_json as write_json,
    write_npz as write_npz,
    write_text as write_text,
)
