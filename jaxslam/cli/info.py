"""``jaxslam info``: the installation as jaxslam sees it: versions, devices and what is
registered (filters, resamplers, motion models), as text or JSON."""

from __future__ import annotations

import json

ORDER = 9
HELP = "versions, devices and the registered filters, resamplers and motion models"
OUTPUTS: list = []


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")


def info() -> dict:
    """What `jaxslam info` reports, as a dict."""
    import jax

    from .. import filters, models
    from .._version import __version__

    return {
        "jaxslam": __version__,
        "jax": jax.__version__,
        "devices": [f"{d.platform}:{d.id} ({d.device_kind})" for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "filters": list(filters.filter_names()),
        "resamplers": list(filters.resampler_names()),
        "motion_models": list(models.motion_model_registry()),
    }


def run(args) -> int:
    d = info()
    if args.json:
        print(json.dumps(d))
    else:
        for k, v in d.items():
            print(f"{k:>13}: {', '.join(map(str, v)) if isinstance(v, list) else v}")
    return 0
