"""jaxslam: JAX-accelerated, differentiable probabilistic landmark SLAM.

The library never changes JAX's configuration: enable float64 yourself
(``jax.config.update("jax_enable_x64", True)``), as the CLI, tests and experiments do.

The names below load on first use: ``import jaxslam`` imports neither JAX nor matplotlib nor
the application layer (the jobs behind the CLI, the benchmarks, the plots), so the command
line answers ``--help`` and argument errors at once. ``jaxslam.EKFSLAM`` (or ``from jaxslam
import EKFSLAM``) imports what it needs.
"""

from __future__ import annotations

import importlib as _importlib
import sys as _sys
import types as _types
from typing import TYPE_CHECKING

from ._version import __version__ as __version__

if TYPE_CHECKING:  # the public names: read by type checkers, and by `_public_names` at run time
    from . import (
        bench as bench,
        cli as cli,
        data as data,
        evaluation as evaluation,
        filters as filters,
        io as io,
        jobs as jobs,
        metrics as metrics,
        models as models,
        plot as plot,
        scenarios as scenarios,
        sim as sim,
        tuning as tuning,
    )
    from ._misc import wrap_angle as wrap_angle
    from ._solution import RESULTS as RESULTS
    from ._xla import filter_compiler_options as filter_compiler_options
    from .filters import (
        DISCARDED as DISCARDED,
        DROPPED as DROPPED,
        EKFSLAM as EKFSLAM,
        INVALID as INVALID,
        NEW as NEW,
        RUN_AXIS as RUN_AXIS,
        AbstractFilter as AbstractFilter,
        EKFInfo as EKFInfo,
        EKFState as EKFState,
        FastSLAM as FastSLAM,
        FastSLAMInfo as FastSLAMInfo,
        FastSLAMState as FastSLAMState,
        IdealTruth as IdealTruth,
        SaveAt as SaveAt,
        Trace as Trace,
        make_filter as make_filter,
        run_filter as run_filter,
    )
    from .models import (
        AbstractMotionModel as AbstractMotionModel,
        AbstractObservationModel as AbstractObservationModel,
        AcfrUte as AcfrUte,
        Bicycle as Bicycle,
        NoiseParams as NoiseParams,
        RangeBearing as RangeBearing,
        RangeBias as RangeBias,
        SpeedCalibration as SpeedCalibration,
        SteeringBias as SteeringBias,
        Unicycle as Unicycle,
    )
    from .montecarlo import MonteCarloResult as MonteCarloResult, montecarlo as montecarlo
    from .sim import (
        Measurements as Measurements,
        Scenario as Scenario,
        SimData as SimData,
        Truth as Truth,
        simulate as simulate,
    )
    from .tuning import (
        FitResult as FitResult,
        ModelParams as ModelParams,
        fit as fit,
        innovation_nll as innovation_nll,
    )


def _public_names() -> dict[str, tuple[str, str | None]]:
    """Each public name -> (the module that defines it, the attribute there; None for a
    submodule), read from the ``if TYPE_CHECKING:`` imports above (one list of names)."""
    import ast

    with open(__file__, encoding="utf-8") as f:
        tree = ast.parse(f.read())
    block = next(
        n
        for n in tree.body
        if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING"
    )
    names = {}
    for imp in block.body:
        for alias in imp.names:
            if imp.module is None:  # from . import data
                names[alias.asname or alias.name] = (alias.name, None)
            else:
                names[alias.asname or alias.name] = (imp.module, alias.name)
    return names


_PUBLIC = _public_names()


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, attr = _PUBLIC[name]
    value = _importlib.import_module(f"{__name__}.{module}")
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_PUBLIC})


class _Face(_types.ModuleType):
    """The package module: where a public name is a function of a submodule of the same name
    (``jaxslam.montecarlo``), importing that submodule binds the function, not the module."""

    def __setattr__(self, name: str, value) -> None:
        module, attr = _PUBLIC.get(name, (None, None))
        if attr is not None and getattr(value, "__name__", None) == f"{__name__}.{module}":
            value = getattr(value, attr)
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Face


__all__ = sorted(_PUBLIC)
