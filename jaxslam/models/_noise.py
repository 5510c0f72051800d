from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


class NoiseParams(eqx.Module):
    """Gaussian noise of a SLAM problem, held as unconstrained log standard deviations.

    ``control`` are the per-step control noise sigmas (for the bicycle ``(sigma_V, sigma_G)``,
    for the unicycle ``(sigma_v, sigma_omega)``); ``obs`` the observation sigmas
    (``(sigma_range, sigma_bearing)``). Holding logs makes gradient-based tuning unconstrained and
    every covariance positive definite by construction.
    """

    log_control_std: Float[Array, " c"]
    log_obs_std: Float[Array, " o"]

    @classmethod
    def from_std(cls, control: ArrayLike, obs: ArrayLike) -> NoiseParams:
        """Build from standard deviations (radians for angles). Each must be finite and > 0."""
        for name, v in (("control", control), ("obs", obs)):
            try:
                a = np.asarray(v, dtype=float)
            except Exception:  # traced values: cannot be checked eagerly
                continue
            if a.ndim != 1:
                raise ValueError(
                    f"NoiseParams.from_std: `{name}` must be a 1-D sequence, got {a!r}"
                )
            if not np.all(np.isfinite(a)) or not np.all(a > 0):
                raise ValueError(
                    f"NoiseParams.from_std: every `{name}` standard deviation must be finite and "
                    f"> 0 (a covariance must be positive definite), got {a.tolist()}"
                )
            var = a * a
            tiny, huge = np.finfo(float).tiny, np.finfo(float).max
            if not np.all((var >= tiny) & (var < huge)):
                raise ValueError(
                    f"NoiseParams.from_std: every `{name}` standard deviation's variance must be "
                    f"a positive normal number (std in [{np.sqrt(tiny):.3g}, {np.sqrt(huge):.3g}]),"
                    f" got {a.tolist()} (variances {var.tolist()})"
                )
        return cls(
            jnp.log(jnp.asarray(control, dtype=float)), jnp.log(jnp.asarray(obs, dtype=float))
        )

    @property
    def control_std(self) -> Array:
        return jnp.exp(self.log_control_std)

    @property
    def obs_std(self) -> Array:
        return jnp.exp(self.log_obs_std)

    @property
    def Q(self) -> Array:
        """Control noise covariance (diagonal)."""
        return jnp.diag(jnp.exp(2 * self.log_control_std))

    @property
    def R(self) -> Array:
        """Observation noise covariance (diagonal)."""
        return jnp.diag(jnp.exp(2 * self.log_obs_std))

    def scale(self, control: ArrayLike = 1.0, obs: ArrayLike = 1.0) -> NoiseParams:
        """Multiply the *covariances* by the given factors (e.g. the reference's inflated filter
        noise: ``scale(control=2, obs=8)``)."""
        return NoiseParams(
            self.log_control_std + 0.5 * jnp.log(jnp.asarray(control, dtype=float)),
            self.log_obs_std + 0.5 * jnp.log(jnp.asarray(obs, dtype=float)),
        )
