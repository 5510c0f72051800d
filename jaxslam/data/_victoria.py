"""ACFR Victoria Park (Guivant & Nebot) as a generic log.

Reads the original ACFR files ``aa3_dr.mat`` (40 Hz dead reckoning) and ``aa3_gpsx.mat`` (GPS)
and the tree detections ``tree_detections_rfs_slam/measurements.dat`` (K. Leung's RFS-SLAM
extraction), all on the common clock, and converts them to the generic log format
(`jaxslam.data.read_log`). MAT v5 reading uses scipy (a core dependency),
imported only here.

Conventions of the written log:

- time: seconds since the first GPS sample (20967 ms on the ACFR clock), the time base of
  ``measurements.dat``;
- motion: ``acfr_ute`` (L 2.83, H 0.76, a 0.95, b 0.50 m), control ``v`` = the rear-left wheel
  encoder speed, ``steer`` = the front steering angle; the tracked point is the laser;
- observations: range to the trunk centre and the **conventional** bearing (laser bearing minus
  pi/2: 0 straight ahead, positive to the left), so ``bearing_offset`` is 0; the trunk
  ``diameter`` is kept as an extra column;
- ground truth: the GPS fixes (the antenna is at the laser) without the jumps (see
  `gps_valid`);
- initial pose: the rigid transform that best aligns the dead-reckoned laser path of the first
  100 s with the valid GPS fixes, so the map comes out in the GPS frame (the EKF is invariant to
  this choice up to round-off).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from ._log import Log
from ._log_config import LogConfig

# The ACFR clock offset of the derived files' time base (first GPS sample), ms.
T0_MS = 20967
L, H, A, B = 2.83, 0.76, 0.95, 0.50

# Hand-chosen noise and filter settings for EKF-SLAM with nearest neighbour on this log (see
# `victoria_park_log`): generous white control noise (the real errors are wheel slip and steering
# bias, not white), observation noise that covers the trunk-centre error of the detector, trees
# beyond 40 m left out (the far detections are the least reliable), and a new landmark only for
# an observation with NIS > 100 against every mapped tree, so that clutter near known trees is
# discarded rather than mapped.
NOISE = {
    "nominal_dt": 0.025,
    "control": {"v": 0.5, "steer": math.radians(5.0)},
    "observation": {"range": 0.5, "bearing": math.radians(1.5)},
}
FILTER = {"capacity": 500, "gate_accept": 4.0, "gate_new": 100.0, "max_range": 40.0}


def _loadmat(path: str) -> dict[str, np.ndarray]:
    try:
        import scipy.io
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading the Victoria Park .mat files needs scipy: pip install scipy"
        ) from None
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return scipy.io.loadmat(path)
    except Exception as e:  # noqa: BLE001 - report any unreadable file plainly
        raise ValueError(f"{path}: not a readable MAT file ({e})") from None


def _column(mat: dict, name: str, path: str) -> np.ndarray:
    if name not in mat:
        raise ValueError(f"{path}: missing variable `{name}`")
    a = np.asarray(mat[name]).ravel()
    if not np.all(np.isfinite(a)):
        i = int(np.argmax(~np.isfinite(a)))
        raise ValueError(f"{path}: `{name}` has a non-finite value at sample {i + 1}")
    return a


def load_victoria_park_raw(data_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """The raw streams (times in seconds on the derived files' base; bearing in the laser
    convention ``[0, pi]``, pi/2 straight ahead): ``dr_t, speed, steering``, ``gps_t, gps_x,
    gps_y``, ``tree_t, tree_range, tree_bearing, tree_diameter``."""
    d = os.fspath(data_dir)
    p = os.path.join(d, "aa3_dr.mat")
    dr = _loadmat(p)
    dr_t = (_column(dr, "time", p).astype(float) - T0_MS) / 1000.0
    speed = _column(dr, "speed", p).astype(float)
    steering = _column(dr, "steering", p).astype(float)
    if not (len(dr_t) == len(speed) == len(steering)):
        raise ValueError(f"{p}: `time`, `speed`, `steering` differ in length")
    if np.any(np.diff(dr_t) <= 0):
        i = int(np.argmax(np.diff(dr_t) <= 0)) + 1
        raise ValueError(f"{p}: `time` not strictly increasing at sample {i + 1}")
    p = os.path.join(d, "aa3_gpsx.mat")
    gps = _loadmat(p)
    gps_t = (_column(gps, "timeGps", p).astype(float) - T0_MS) / 1000.0
    gx = _column(gps, "Lo_m", p).astype(float)
    gy = _column(gps, "La_m", p).astype(float)
    if not (len(gps_t) == len(gx) == len(gy)):
        raise ValueError(f"{p}: `timeGps`, `Lo_m`, `La_m` differ in length")
    if np.any(np.diff(gps_t) <= 0):
        i = int(np.argmax(np.diff(gps_t) <= 0)) + 1
        raise ValueError(f"{p}: `timeGps` not strictly increasing at sample {i + 1}")
    p = os.path.join(d, "tree_detections_rfs_slam", "measurements.dat")
    trees = _read_detections(p)
    return {
        "dr_t": dr_t,
        "speed": speed,
        "steering": steering,
        "gps_t": gps_t,
        "gps_x": gx,
        "gps_y": gy,
        "tree_t": trees[:, 0],
        "tree_range": trees[:, 1],
        "tree_bearing": trees[:, 2],
        "tree_diameter": trees[:, 3],
    }


def _read_detections(path: str) -> np.ndarray:
    """``measurements.dat``: whitespace-separated ``t range bearing diameter``, no header."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such file")
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, start=1):
            s = line.split()
            if not s or s[0].startswith("#"):
                continue
            if len(s) != 4:
                raise ValueError(
                    f"{path}:{line_no}: expected 4 fields (t range bearing diameter), got {len(s)}"
                )
            try:
                vals = [float(x) for x in s]
            except ValueError:
                raise ValueError(f"{path}:{line_no}: not a number in {line.strip()!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{line_no}: non-finite value in {line.strip()!r}")
            if vals[1] < 0:
                raise ValueError(f"{path}:{line_no}: negative range {vals[1]}")
            if rows and vals[0] < rows[-1][0]:
                raise ValueError(f"{path}:{line_no}: time {vals[0]} before {rows[-1][0]}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no detections")
    return np.asarray(rows)


def dead_reckoning(
    t: np.ndarray, speed: np.ndarray, steering: np.ndarray, pose0=(0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """The ``acfr_ute`` laser path from the controls alone (each control held until the next
    sample, as in the log), vectorised: poses ``(T, 3)`` at the control times and the distance
    travelled by the laser ``(T,)``."""
    dt = np.diff(t)
    v, a = speed[:-1], steering[:-1]
    tan = np.tan(a)
    vc = v / (1.0 - (H / L) * tan)
    w = vc * tan / L
    ap = A + L
    phi = pose0[2] + np.concatenate([[0.0], np.cumsum(w * dt)])
    s, c = np.sin(phi[:-1]), np.cos(phi[:-1])
    xd = vc * c - w * (ap * s + B * c)
    yd = vc * s + w * (ap * c - B * s)
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(xd * dt)])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(yd * dt)])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(xd, yd) * dt)])
    return np.stack([x, y, phi], axis=1), arc


def gps_valid(
    gps_t, gps_xy, dr_t, dr_xy, dr_arc, *, tol: float = 1.0, rel_tol: float = 0.1
) -> np.ndarray:
    """Flag GPS jumps. A fix is valid unless its displacement from the previous fix (after a gap
    of more than 1 s: from the last valid fix) disagrees with the dead-reckoned displacement over
    the same interval by more than ``tol + rel_tol * distance travelled``. Chord lengths are
    compared, so the check does not depend on the frames; dead reckoning is only trusted over
    short intervals. Both ends of a jump are rejected; a shifted stretch between them is kept."""
    px = np.interp(gps_t, dr_t, dr_xy[:, 0])
    py = np.interp(gps_t, dr_t, dr_xy[:, 1])
    parc = np.interp(gps_t, dr_t, dr_arc)
    valid = np.zeros(len(gps_t), dtype=bool)
    valid[0] = True
    last = 0
    for i in range(1, len(gps_t)):
        ref = i - 1 if gps_t[i] - gps_t[i - 1] <= 1.0 else last
        g = math.hypot(gps_xy[i, 0] - gps_xy[ref, 0], gps_xy[i, 1] - gps_xy[ref, 1])
        d = math.hypot(px[i] - px[ref], py[i] - py[ref])
        if abs(g - d) <= tol + rel_tol * (parc[i] - parc[ref]):
            valid[i] = True
            last = i
    return valid


def _align(est: np.ndarray, ref: np.ndarray) -> tuple[float, np.ndarray]:
    ce, cr = est.mean(axis=0), ref.mean(axis=0)
    a, b = est - ce, ref - cr
    th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return th, cr - R @ ce


def victoria_park_log(
    data_dir: str | os.PathLike,
    *,
    noise: dict[str, Any] | None = None,
    align_seconds: float = 100.0,
) -> Log:
    """Victoria Park as a generic `Log` (write it with `jaxslam.data.write_log`).

    **Arguments:**

    - `data_dir`: the folder with ``aa3_dr.mat``, ``aa3_gpsx.mat`` and
      ``tree_detections_rfs_slam/measurements.dat`` (e.g. ``../shared/data/victoria_park``).
    - `noise`: the ``log.json`` noise section (default `NOISE`: sigma_v 0.5 m/s and
      sigma_steer 5 deg for a 25 ms control period, scaled as white noise; sigma_range 0.5 m,
      sigma_bearing 1.5 deg). The ``filter`` section gets `FILTER` (capacity 500, gates 4 and
      100, observations up to 40 m).
    - `align_seconds`: how much of the start is used to place the initial pose in the GPS frame.

    **Returns:** the `Log`; its ``config.meta`` records the source files and the counts.
    """
    raw = load_victoria_park_raw(data_dir)
    dr_t = raw["dr_t"]
    dr_pose, dr_arc = dead_reckoning(dr_t, raw["speed"], raw["steering"])
    gps_xy = np.stack([raw["gps_x"], raw["gps_y"]], axis=1)
    valid = gps_valid(raw["gps_t"], gps_xy, dr_t, dr_pose[:, :2], dr_arc)
    gps_t = raw["gps_t"]
    # Initial pose: align the dead-reckoned start with the valid fixes (interpolated DR).
    sel = valid & (gps_t >= dr_t[0]) & (gps_t <= dr_t[0] + align_seconds)
    est = np.stack(
        [np.interp(gps_t[sel], dr_t, dr_pose[:, 0]), np.interp(gps_t[sel], dr_t, dr_pose[:, 1])],
        axis=1,
    )
    th, tr = _align(est, gps_xy[sel])
    # Dead reckoning starts at the first control; before it the vehicle is at rest, so the
    # pose at the log's start (the first scan) is the same.
    t_start = float(min(dr_t[0], raw["tree_t"][0]))
    bearing = raw["tree_bearing"] - math.pi / 2  # laser convention -> conventional
    cfg = LogConfig(
        motion="acfr_ute",
        motion_params={"L": L, "H": H, "a": A, "b": B},
        nominal_dt=float((noise or NOISE)["nominal_dt"]),
        control_std=tuple(float((noise or NOISE)["control"][c]) for c in ("v", "steer")),
        obs_std=(
            float((noise or NOISE)["observation"]["range"]),
            float((noise or NOISE)["observation"]["bearing"]),
        ),
        max_range=80.0,
        min_range=0.0,
        half_fov=math.pi / 2,
        bearing_offset=0.0,
        initial_pose=(float(tr[0]), float(tr[1]), float(math.remainder(th, 2 * math.pi))),
        initial_std=(0.0, 0.0, 0.0),
        initial_time=t_start,
        filter=dict(FILTER),
        meta={
            "name": "victoria_park",
            "source": "ACFR Victoria Park (Guivant & Nebot 2001): aa3_dr.mat, aa3_gpsx.mat; "
            "tree detections by K. Leung (RFS-SLAM measurements.dat)",
            "time_base": f"seconds since {T0_MS} ms on the ACFR clock (the first GPS sample)",
            "bearing": "conventional (laser bearing - pi/2), positive to the left",
            "groundtruth": "GPS fixes of the antenna (at the laser), jumps removed",
            "gps_fixes": int(len(gps_t)),
            "gps_fixes_valid": int(valid.sum()),
            "initial_pose": f"dead reckoning of the first {align_seconds:g} s aligned to GPS",
        },
    )
    return Log(
        config=cfg,
        control_t=dr_t,
        controls=np.stack([raw["speed"], raw["steering"]], axis=1),
        obs_t=raw["tree_t"],
        obs=np.stack([raw["tree_range"], bearing], axis=1),
        obs_ids=None,
        groundtruth_t=gps_t[valid],
        groundtruth=gps_xy[valid],
        obs_extra={"diameter": raw["tree_diameter"]},
    )
