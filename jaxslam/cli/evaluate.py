"""``jaxslam evaluate``: a replay's estimates against a log's ground truth and landmarks."""

from __future__ import annotations

from . import _options as o

ORDER = 8
HELP = "evaluate a replay's estimates against a log's ground truth and landmarks"
DESCRIPTION = (
    "Reads RUN/estimates.npz and RUN/map.csv (as `jaxslam replay` writes them) and the log's "
    "groundtruth.csv and landmarks.csv; writes evaluation.json (ATE, RPE, map error with "
    "matched/missed/spurious counts, NEES against the ground truth, each with its definition), "
    "errors.png, groundtruth.tum and trajectory_at_groundtruth.tum."
)
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    p.add_argument("run", help="a replay's output folder")
    p.add_argument("--log", required=True, help="the log folder replayed")
    p.add_argument("--config", metavar="JSON", help="the log.json replayed, if not the log's")
    p.add_argument(
        "--align",
        default="se2",
        choices=["se2", "first", "none"],
        help="alignment for the ATE and the map (default se2: Umeyama, no scale, as evo --align)",
    )
    p.add_argument(
        "--nees-align",
        default="none",
        choices=["se2", "first", "none"],
        help="alignment for the NEES and errors.png (default none: the log's frame is the "
        "ground truth's)",
    )
    p.add_argument(
        "--gate", type=o.positive_float, default=2.0, help="map matching gate in metres (default 2)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip errors.png")
    p.add_argument("--out", help="output folder (default: RUN)")


def run(args) -> int:
    from ..evaluation import evaluate_run

    r = evaluate_run(
        args.run,
        args.log,
        out_dir=args.out,
        config=args.config,
        plots=not args.no_plots,
        alignment=args.align,
        nees_alignment=args.nees_align,
        gate=args.gate,
    )
    parts = []
    if "ate" in r:
        a = r["ate"]
        parts.append(f"ATE {a['rmse']:.3f} m ({a['pairs']} fixes, {r['alignment']['method']})")
        n = r["nees"]
        if n["mean"] is not None:
            parts.append(
                f"NEES {n['mean']:.2f} ({n['dof']} dof, {100 * n['fraction_inside']:.0f}% in band)"
            )
    if "map" in r:
        m = r["map"]["trajectory_alignment"]
        rm = "n/a" if m["rmse"] is None else f"{m['rmse']:.3f} m"
        parts.append(
            f"map {rm}: {m['matched']} matched, {m['missed']} missed, {m['spurious']} spurious"
        )
    print(", ".join(parts), f"-> {args.out or args.run}/evaluation.json")
    return 0
