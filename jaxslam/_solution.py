"""Failure codes carried by filter traces (optimistix style: enum values carry messages)."""

from __future__ import annotations

import equinox as eqx


class RESULTS(eqx.Enumeration):
    """Outcome of a filter run. ``trace.result == RESULTS.successful`` for a good run."""

    successful = "successful: every epoch was filtered"
    nonfinite = (
        "The filter produced a non-finite value (NaN or inf): check the controls and observations "
        "for NaN/inf and the noise parameters for positive-definiteness."
    )
    invalid_data = (
        "The measurements contain NaN/inf controls or observations, a negative range or a "
        "negative time step."
    )
    capacity_exceeded = (
        "Landmark capacity exceeded: a new landmark was needed but every slot was in use; the "
        "observation was dropped. Increase `capacity`."
    )


def result_name(code: int) -> str:
    """The name of a `RESULTS` code read back from an array (e.g. ``"capacity_exceeded"``)."""
    for name, item in RESULTS._name_to_item.items():
        if int(item._value) == int(code):
            return name
    raise ValueError(f"unknown RESULTS code {code}")


def result_message(code: int) -> str:
    """The message of a `RESULTS` code read back from an array."""
    return RESULTS[getattr(RESULTS, result_name(code))]
