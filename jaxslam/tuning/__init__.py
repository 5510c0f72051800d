"""Gradient-based tuning of EKF-SLAM noise and model parameters.

The EKF is differentiable end to end, so the parameters of a filter can be fitted to data by
gradient (Abbeel et al. 2005): maximise the innovation likelihood (no ground truth needed, so it
works on real logs), or minimise a supervised loss against ground truth (pose error, NEES
calibration, a log's aligned trajectory error). The pieces:

- `ModelParams`: everything tunable in one pytree: the `NoiseParams` (log standard
  deviations, unconstrained), the bicycle's wheelbase, a constant steering bias, a range
  bias and the odometry's speed scale and offset. `ModelParams.apply` turns a base filter plus
  parameters into the filter to run, by *wrapping* its models in `SpeedCalibration`,
  `SteeringBias` and `RangeBias` (the base models are not changed).
- Losses, plain differentiable functions of ``(filter, params, data)`` averaged over a batch of
  runs: `innovation_nll` (the likelihood of all observations, under any association:
  `likelihood_filter`), `pose_loss`, `nees_loss`, `ate_loss` and `position_nees_loss` (against a
  log's ground-truth fixes, `GroundTruthFixes`, after `align_se2`), and `innovation_residuals` (residuals for
  least-squares solvers); they share one trace call, `batch_traces` (the filter vmapped over
  the runs of `as_batch(data)`), which a loss of one's own can use too.
- `fit`: minimise a loss with an optimistix solver (BFGS by default, Levenberg-Marquardt on
  whitened innovations as an option) over a user-chosen subset of the parameters (an equinox
  filter spec), returning a `FitResult` with the loss history and the `optimistix.Solution`.
- `simulate_runs` (runs with biases) and `consistency` (NEES and RMSE over runs).

The model wrappers `SpeedCalibration`, `SteeringBias` and `RangeBias` are models
(`jaxslam.models`); the jobs that fit and write ``tune.json`` are `jaxslam.jobs.tune`.

**Gradients.** The losses run the filter with `run_filter(..., checkpoint_every=c)` (default
``c ~ sqrt(K)``, `jaxslam.filters.default_checkpoint`), so reverse mode stores the filter state only at segment
boundaries plus one segment's residuals, not every epoch's covariance, and the EKF's
covariance kernels take their hand-written reverse rules (`EKFSLAM`, "Reverse mode"). Such a
run has no forward mode: `jax.jvp` / `jax.jacfwd` of a loss want ``checkpoint_every=None``
(the default of `innovation_residuals`, whose least-squares solvers differentiate forwards;
`fit` picks it for a forward-mode solver). With nearest-neighbour association
the association is decided on the forward pass and held fixed for the gradient (the gradient is
that of the filter with the associations it chose; it is exact wherever a small change of the
parameters does not flip a decision); the likelihood itself keeps every observation.
"""

from ._fit import FitResult as FitResult, FitStep as FitStep, fit as fit
from ._losses import (
    LOSSES as LOSSES,
    GroundTruthFixes as GroundTruthFixes,
    align_se2 as align_se2,
    as_batch as as_batch,
    ate_loss as ate_loss,
    batch_traces as batch_traces,
    innovation_nll as innovation_nll,
    innovation_residuals as innovation_residuals,
    likelihood_filter as likelihood_filter,
    loss_terms as loss_terms,
    nees_loss as nees_loss,
    particle_nll as particle_nll,
    pose_loss as pose_loss,
    position_nees_loss as position_nees_loss,
)
from ._params import ModelParams as ModelParams, tune_spec as tune_spec
from ._runs import consistency as consistency, simulate_runs as simulate_runs
