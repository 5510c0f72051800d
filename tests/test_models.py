"""Analytic Jacobians against autodiff; NaN-safety at degenerate points."""

import jax
import jax.numpy as jnp
import numpy as np
import numpy_reference as ref
import pytest

import jaxslam as js

rng = np.random.default_rng(0)
POSES = [np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3)]) for _ in range(5)]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("model", [js.Bicycle(4.0), js.Bicycle(2.83), js.Unicycle()])
def test_motion_jacobians_match_autodiff(model, pose):
    u = jnp.array([2.7, 0.31])
    dt = jnp.asarray(0.025)
    Fx, Fu = model.jacobians(jnp.asarray(pose), u, dt)
    Ax, Au = jax.jacfwd(model.__call__, argnums=(0, 1))(jnp.asarray(pose), u, dt)
    np.testing.assert_allclose(Fx, Ax, atol=1e-12)
    np.testing.assert_allclose(Fu, Au, atol=1e-12)


@pytest.mark.parametrize("name", list(js.models.motion_model_registry()))
def test_every_registered_motion_model(name):
    """Each motion model a log can name: built from its log parameters (2.5 for a required
    one), it takes one control per control column and its Jacobians match autodiff."""
    entry = js.models.motion_model_registry()[name]
    model = entry.from_params({k: 2.5 if v is None else v for k, v in entry.params.items()})
    assert isinstance(model, entry.model) and model.control_dim == len(entry.controls)
    pose, u, dt = jnp.asarray(POSES[0]), jnp.array([2.7, 0.31]), jnp.asarray(0.025)
    Fx, Fu = model.jacobians(pose, u, dt)
    Ax, Au = jax.jacfwd(model.__call__, argnums=(0, 1))(pose, u, dt)
    np.testing.assert_allclose(Fx, Ax, atol=1e-12)
    np.testing.assert_allclose(Fu, Au, atol=1e-12)


@pytest.mark.parametrize("pose", POSES)
def test_motion_models_match_numpy_reference(pose):
    u = np.array([3.0, -0.2])
    np.testing.assert_allclose(
        js.Bicycle(4.0)(pose, u, 0.025), ref.bicycle(pose, u, 0.025, 4.0), atol=1e-14
    )
    np.testing.assert_allclose(js.Unicycle()(pose, u, 0.1), ref.unicycle(pose, u, 0.1), atol=1e-14)


@pytest.mark.parametrize("pose", POSES)
def test_observation_jacobians_match_autodiff(pose):
    s = js.RangeBearing()
    lm = jnp.array([3.0, -7.0])
    Hv, Hf = s.jacobians(jnp.asarray(pose), lm)
    Av, Af = jax.jacfwd(s.__call__, argnums=(0, 1))(jnp.asarray(pose), lm)
    np.testing.assert_allclose(Hv, Av, atol=1e-12)
    np.testing.assert_allclose(Hf, Af, atol=1e-12)
    z = s(jnp.asarray(pose), lm)
    np.testing.assert_allclose(z, ref.range_bearing(pose, np.asarray(lm)), atol=1e-13)
    Gv, Gz = s.inverse_jacobians(jnp.asarray(pose), z)
    Bv, Bz = jax.jacfwd(s.inverse, argnums=(0, 1))(jnp.asarray(pose), z)
    np.testing.assert_allclose(Gv, Bv, atol=1e-12)
    np.testing.assert_allclose(Gz, Bz, atol=1e-12)
    np.testing.assert_allclose(s.inverse(jnp.asarray(pose), z), lm, atol=1e-12)


def test_observation_is_nan_safe_at_the_vehicle_position():
    """An unused landmark slot at the vehicle's position must give finite values and gradients."""
    s = js.RangeBearing()
    pose = jnp.array([1.0, 2.0, 0.3])

    def f(p):
        z = s(p, p[:2])
        Hv, Hf = s.jacobians(p, p[:2])
        return jnp.sum(z) + jnp.sum(Hv) + jnp.sum(Hf)

    assert np.isfinite(f(pose))
    assert np.all(np.isfinite(jax.grad(f)(pose)))


def test_visibility_is_range_and_forward_half_plane():
    s = js.RangeBearing(30.0)
    pose = jnp.array([0.0, 0.0, 0.0])
    lms = jnp.array([[10.0, 0.0], [-10.0, 0.0], [29.0, 10.0], [0.1, 29.0], [31.0, 0.0]])
    np.testing.assert_array_equal(s.visible(pose, lms), [True, False, False, True, False])


def test_noise_params_reject_non_positive_sigmas():
    with pytest.raises(ValueError, match="positive definite"):
        js.NoiseParams.from_std(control=[0.3, -0.1], obs=[0.1, 0.01])
    with pytest.raises(ValueError, match="finite"):
        js.NoiseParams.from_std(control=[0.3, 0.1], obs=[np.nan, 0.01])
    p = js.NoiseParams.from_std(control=[0.3, 0.05], obs=[0.1, 0.02])
    np.testing.assert_allclose(np.diag(p.Q), [0.09, 0.0025])
    np.testing.assert_allclose(np.diag(p.scale(2.0, 8.0).R), [0.08, 8 * 0.0004])
