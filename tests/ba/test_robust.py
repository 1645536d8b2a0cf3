"""Huber and Cauchy IRLS weights on reprojection residuals: values, and finite gradients at r = 0."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bamf_jax.ba import ReprojFactors
from bamf_jax.ba.reprojection import _weights


def _edges(target, weight):
    e = target.shape[0]
    z = jnp.zeros(e, jnp.int32)
    return ReprojFactors.create(z, z, z, z, target, weight)


def test_huber_irls_weights():
    r = jnp.asarray(np.outer([0.0, 0.5, 1.0, 4.0], [0.6, 0.8]).reshape(1, 4, 1, 2), jnp.float32)  # |r| = 0, .5, 1, 4
    f = _edges(jnp.zeros_like(r), jnp.full(r.shape, 2.0))
    ok = jnp.ones(r.shape[:-1], bool)
    _, w, _ = _weights(f, r, ok, 1.0, 1.0)
    np.testing.assert_allclose(np.asarray(w[0, :, 0, 0]), [2.0, 2.0, 2.0, 0.5], rtol=1e-6)
    _, w_ls, _ = _weights(f, r, ok, 0.5, None)
    np.testing.assert_allclose(np.asarray(w_ls), 1.0)


def test_cauchy_irls_weights_redescend():
    """ψ(s)/s = 1/(1 + (s/δ)²) (Cauchy ρ = δ²/2 log(1 + (s/δ)²)): outliers fade, unlike Huber."""
    r = jnp.asarray(np.outer([0.0, 0.5, 1.0, 4.0], [0.6, 0.8]).reshape(1, 4, 1, 2), jnp.float32)
    f = _edges(jnp.zeros_like(r), jnp.full(r.shape, 2.0))
    ok = jnp.ones(r.shape[:-1], bool)
    _, w, _ = _weights(f, r, ok, 1.0, 1.0, "cauchy")
    np.testing.assert_allclose(np.asarray(w[0, :, 0, 0]), [2.0, 1.6, 1.0, 2.0 / 17.0], rtol=1e-6)
    # IRLS weight = ρ'(s)/s of the Cauchy loss, by autodiff
    rho = lambda s: 0.5 * jnp.log1p(s * s)  # noqa: E731 (δ = 1)
    for s_ in (0.5, 1.0, 4.0):
        np.testing.assert_allclose(float(jax.grad(rho)(s_) / s_), 1.0 / (1.0 + s_ * s_), rtol=1e-6)


def test_huber_gradient_finite_at_zero_residual():
    f = _edges(jnp.zeros((1, 1, 1, 2)), jnp.ones((1, 1, 1, 2)))
    ok = jnp.ones((1, 1, 1), bool)

    def cost(r):
        rr, w, _ = _weights(f, r, ok, 1.0, 1.0)
        return 0.5 * jnp.sum(w * rr * rr)

    g = jax.grad(cost)(jnp.zeros((1, 1, 1, 2)))
    assert np.all(np.isfinite(np.asarray(g)))


def test_config_validation():
    import pytest

    from bamf_jax.ba import BAConfig

    with pytest.raises(ValueError, match="iters"):
        BAConfig(iters=0)
    with pytest.raises(ValueError, match="pair_capacity"):
        BAConfig(pair_capacity=0)
    with pytest.raises(ValueError, match="robust='tukey'"):
        BAConfig(robust="tukey")
