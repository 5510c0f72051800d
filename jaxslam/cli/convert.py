"""``jaxslam convert``: a dataset to the generic log format."""

from __future__ import annotations

ORDER = 6
HELP = "convert a dataset to the generic log format"
OUTPUTS = [("out", "dir", "--out")]


def add_arguments(p) -> None:
    p.add_argument("dataset", choices=["victoria-park"])
    p.add_argument("--data", required=True, help="folder with aa3_dr.mat, aa3_gpsx.mat, ...")
    p.add_argument("--out", required=True, help="log folder to write")


def run(args) -> int:
    from ..jobs.replay import convert_victoria_park

    info = convert_victoria_park(args.data, args.out)
    print(f"wrote {args.out}: {info}")
    return 0
