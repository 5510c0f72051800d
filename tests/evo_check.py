"""evo's own metrics of two TUM files: the cross-check of `jaxslam.evaluation`."""


def evo_metric(ref_file, est_file, *, align=True, rpe=None, relation="translation_part"):
    """evo's APE (or RPE, `rpe` = delta in metres) of two TUM files, its own API."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(ref_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    ref, est = sync.associate_trajectories(ref, est)
    if align:
        est.align(ref, correct_scale=False)
    pr = getattr(metrics.PoseRelation, relation)
    if rpe is None:
        m = metrics.APE(pr)
    else:
        m = metrics.RPE(pr, delta=rpe, delta_unit=metrics.Unit.meters, pairs_from_reference=True)
    m.process_data((ref, est))
    return m.get_all_statistics()
