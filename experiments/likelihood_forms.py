"""Which likelihood tunes a nearest-neighbour EKF: the measurement behind the default of
`jaxslam.tuning.innovation_nll` (docs/library.md, "The likelihood of all observations").

    python experiments/likelihood_forms.py [--runs 4] [--epochs 500] [--max-steps 80]

Data: `--runs` simulated runs of the reference loop, their first `--epochs` epochs, the true
sigmas the reference's x (1.6, 0.6, 0.6, 1.6). Filter: EKF-SLAM, nearest neighbour at the
reference gates (accept 4, new 25). BFGS from the reference sigmas, from x1/3 and x3 of the
truth, and from a mixed x3 / x1/3 start, on each of these losses:

- ``accepted``: the joint innovation density of the observations the filter updated with
  (``-sum info.loglik``; what the likelihood was before every observation entered);
- ``hard``: that plus the new-landmark density ``1/footprint`` for every other observation;
- ``all`` (the default): the joint density of the updates plus, for every other observation,
  the mixture of every mapped landmark's density and the new-landmark density
  (``info.scan_loglik``);
- ``known``: known association, for reference;

each evaluated with the filter's own gate (4) and with the accept gate widened to the
chi-square 99.9 % quantile (13.8, ``likelihood_gate="auto"``). Prints, per loss and gate, the
fitted / true ratio of each sigma from each start, and the steps.
"""

from __future__ import annotations

import argparse
import math

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxslam as js  # noqa: E402
from jaxslam import tuning as jt  # noqa: E402

TRUE_FACTORS = np.array([1.6, 0.6, 0.6, 1.6])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--epochs", type=int, default=500)
    p.add_argument("--max-steps", type=int, default=80)
    a = p.parse_args(argv)
    scn = js.scenarios.loop()
    d = scn.noise()
    ref = np.r_[np.asarray(d.control_std), np.asarray(d.obs_std)]
    truth = ref * TRUE_FACTORS
    data = jt.simulate_runs(
        jr.key(0), scn, a.runs, noise=js.NoiseParams.from_std(truth[:2], truth[2:])
    )
    data = jax.tree.map(lambda x: x[:, : a.epochs], data)
    pose0 = jnp.asarray(scn.params["start_pose"])
    starts = {
        "reference": ref,
        "x1/3": truth / 3,
        "x3": truth * 3,
        "mixed": truth * np.array([3, 1 / 3, 1 / 3, 3]),
    }
    # `fit` divides its "nll" by the mean number of valid observations per run (its solver's
    # tolerances and first step then mean the same on any amount of data); the same here.
    scale = float(np.sum(np.asarray(data.measurements.valid))) / a.runs
    nn = js.EKFSLAM.from_scenario(scn, association="nn")
    log_kappa = -math.log(nn.sensor.footprint())

    def loss_of(form, gate):
        def loss(f, prm, dat):
            f = jt.likelihood_filter(f, gate)
            tr, _ = jt.batch_traces(
                f, prm, dat, pose=False, init_pose=pose0, checkpoint_every="auto"
            )
            info = tr.info
            if form == "all":
                ll = info.scan_loglik
            else:
                ll = info.loglik
                if form == "hard":
                    m, _ = jt.as_batch(dat)
                    ll = ll + log_kappa * jnp.sum(m.valid & (info.assoc < 0), axis=-1)
            return -jnp.mean(jnp.sum(ll, axis=-1)) / scale  # per observation, as fit's "nll"

        return loss

    cases = [(f, g) for f in ("accepted", "hard", "all") for g in (None, "auto")] + [
        ("known", None)
    ]
    for form, gate in cases:
        filt = js.EKFSLAM.from_scenario(scn, association="known") if form == "known" else nn
        label = (
            f"{form:8s} gate {'13.8' if gate == 'auto' else '4   ' if form != 'known' else '-   '}"
        )
        loss = "nll" if form == "known" else loss_of(form, gate)
        for name, s in starts.items():
            r = jt.fit(
                filt,
                js.NoiseParams.from_std(s[:2], s[2:]),
                data,
                loss=loss,
                init_pose=pose0,
                max_steps=a.max_steps,
            )
            q = r.params.noise
            ratio = np.r_[np.asarray(q.control_std), np.asarray(q.obs_std)] / truth
            print(
                f"{label} {name:9s} steps {r.num_steps:3d} {'converged' if r.success else 'not converged':13s} "
                f"fitted/true {np.round(ratio, 3)}",
                flush=True,
            )


if __name__ == "__main__":
    main()
