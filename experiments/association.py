"""Data association under clutter: nearest neighbour against JCBB, measured against the truth.

    python experiments/association.py [--runs 40] [--rates 0 0.1 0.3] [--regime dense|grid]
        [--seed 0] [--out docs/results/association]

The EKF (standard linearisation, the reference gates: pair below NIS 4, start a landmark above
25) filters the same simulated runs with each association at each false-alarm rate (a Poisson
number of false alarms per scan, uniform in range and bearing over the field of view; detection
probability 0.9). Regimes, both `jaxslam.scenarios.figure_eight` (the reference bicycle and its
noise otherwise):

- ``grid``: the built-in, a 10 m grid of landmarks near two 40 m lobes, 30 m range, 1 deg;
- ``dense``: 20 m lobes, a 3 m grid within 2-6 m of the path, 15 m range, sigma 0.5 m and
  5 deg: several landmarks inside one innovation's gate, where pairings are ambiguous.

Outcomes (`jaxslam.montecarlo.association_outcomes`): of the detections of real landmarks, the
fractions *correct* (update their own landmark, or start it when first seen), *wrong* (update
another one) and *missed* (neither: discarded between the gates, or a duplicate); of the false
alarms, the fraction *spurious* (update or start a landmark). Writes outcomes.png, results.md
and results.json into the output folder.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)
# One CPU device per core this process may use (as the CLI does): studies shard runs over them.
CORES = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count())
jax.config.update("jax_num_cpu_devices", len(CORES))

import jax.random as jr  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402

REGIMES = {
    "grid": {},
    "dense": dict(
        lobe_radius=20.0,
        spacing=3.0,
        band=(2.0, 6.0),
        max_range=15.0,
        sigma_range=0.5,
        sigma_bearing_deg=5.0,
    ),
}
ASSOCIATIONS = ("nn", "jcbb")
OUTCOMES = ("correct", "wrong", "missed", "spurious")


def study(regime: str, rate: float, association: str, runs: int, seed: int) -> dict:
    scn = js.scenarios.figure_eight(**REGIMES[regime], detection_prob=0.9, clutter_rate=rate)
    filt = js.EKFSLAM.from_scenario(scn, association=association)
    t0 = time.perf_counter()
    res = js.montecarlo(filt, scn.noise(), scn, runs=runs, key=jr.key(seed))
    s = res.summary()
    return {
        "regime": regime,
        "clutter_rate": rate,
        "association": association,
        "landmarks": scn.num_landmarks,
        "epochs": scn.num_epochs,
        "capacity": filt.capacity,
        **{k: s["association"][k] for k in OUTCOMES + ("real_detections", "false_alarms")},
        "anees_pose": s["anees_pose"],
        "fraction_inside_band": s["fraction_inside_band"],
        "ate": s["ate"],
        "landmarks_mapped_mean": s["landmarks_mapped_mean"],
        "failed_runs": s["failed_runs"],
        "wall_seconds": time.perf_counter() - t0,
    }


def figure(rows: list[dict], path: str) -> None:
    rates = sorted({r["clutter_rate"] for r in rows})
    fig, axes = plt.subplots(1, len(OUTCOMES) + 1, figsize=(15, 3.2), constrained_layout=True)
    for ax, what in zip(axes, OUTCOMES + ("ate",)):
        for a, style in zip(ASSOCIATIONS, ("o-", "s--")):
            y = [
                next(r[what] for r in rows if r["association"] == a and r["clutter_rate"] == c)
                for c in rates
            ]
            ax.plot(rates, [np.nan if v is None else v for v in y], style, label=a.upper())
        ax.set_xlabel("false alarms per scan")
        ax.set_title(what if what != "ate" else "ATE (m)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=40)
    p.add_argument("--rates", type=float, nargs="+", default=[0.0, 0.1, 0.3])
    p.add_argument("--regime", choices=sorted(REGIMES), default="dense")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/association")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for rate in args.rates:
        for a in ASSOCIATIONS:
            rows.append(study(args.regime, rate, a, args.runs, args.seed))
            r = rows[-1]
            print(
                f"rate {rate:g} {a}: " + ", ".join(f"{k} {r[k]}" for k in OUTCOMES + ("ate",)),
                flush=True,
            )
    total = time.perf_counter() - t0
    figure(rows, os.path.join(args.out, "outcomes.png"))

    def cell(v, fmt):
        return "-" if v is None or v != v else format(v, fmt)

    lines = [
        "| false alarms / scan | association | correct | wrong | missed | spurious | ANEES "
        "| ATE (m) | landmarks mapped | failed |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['clutter_rate']:g} | {r['association'].upper()} | "
            + " | ".join(cell(r[k], ".3f") for k in OUTCOMES)
            + f" | {cell(r['anees_pose'], '.2f')} | {cell(r['ate'], '.3f')} | "
            f"{r['landmarks_mapped_mean']:.1f} | {r['failed_runs']} |"
        )
    first = rows[0]
    text = (
        f"# Association under clutter: NN against JCBB ({args.runs} runs per row, regime "
        f"`{args.regime}`)\n\n"
        f"`jaxslam.scenarios.figure_eight` ({first['landmarks']} landmarks, {first['epochs']} "
        "epochs), detection probability 0.9, the EKF with the reference gates (pair below NIS "
        "4, start a landmark above 25) and each association on the same runs (seed "
        f"{args.seed}). Correct, wrong and missed are fractions of the detections of real "
        "landmarks; spurious is the fraction of the false alarms that update or start a "
        "landmark (`jaxslam.montecarlo.association_outcomes`). ANEES: the mean over epochs of "
        "the pose NEES averaged over the runs (3 dof); ATE: after a rigid alignment of each "
        f"run (mean over runs). Total wall time {total:.0f} s.\n\n" + "\n".join(lines) + "\n\n"
        "![outcomes](outcomes.png)\n"
    )
    js.io.write_text(os.path.join(args.out, "results.md"), text)
    with js.io.atomic_path(os.path.join(args.out, "results.json")) as tmp:
        with open(tmp, "w") as f:
            json.dump({"runs": args.runs, "regime": args.regime, "rows": rows}, f, indent=2)
    print(text)


if __name__ == "__main__":
    main()
