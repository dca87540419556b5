"""nets.kernels: the rational tanh and the edge contraction equal the plain JAX functions."""
import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax.nets import egn, kernels


def test_rational_tanh_matches_tanh_everywhere():
    x = np.concatenate([np.linspace(-20, 20, 200_001), [0.0, 1e-30, -1e-30, 1e-8, 7.9, -7.9]])
    x = jnp.asarray(x, jnp.float32)
    got, ref = jax.jit(kernels.rational_tanh)(x), jnp.tanh(x)
    assert float(jnp.max(jnp.abs(got - ref))) < 5e-7
    np.testing.assert_array_equal(kernels.tanh(x), ref)                 # evaluated: jnp.tanh
    # differentiated: the rational form (both jitted: eager and fused rounding differ by an ulp)
    under_jvp, _ = jax.jit(lambda x: jax.jvp(kernels.tanh, (x,), (jnp.ones_like(x),)))(x)
    np.testing.assert_allclose(under_jvp, got, rtol=0, atol=1e-7)
    assert np.all(np.abs(np.asarray(got)) <= 1.0)
    np.testing.assert_array_equal(np.sign(got), np.sign(ref))          # odd, sign-exact
    special = kernels.rational_tanh(jnp.array([jnp.inf, -jnp.inf, jnp.nan]))
    np.testing.assert_allclose(special[:2], [1.0, -1.0], atol=1e-6)
    assert np.isnan(special[2])


def test_rational_tanh_derivative_is_one_minus_tanh_squared():
    x = jnp.linspace(-9.0, 9.0, 1001)
    grad = jax.vmap(jax.grad(kernels.tanh))(x)
    np.testing.assert_allclose(grad, 1.0 - jnp.tanh(x) ** 2, atol=2e-6)
    g_silu = jax.vmap(jax.grad(egn.silu))(x)
    np.testing.assert_allclose(g_silu, jax.vmap(jax.grad(jax.nn.silu))(x), atol=2e-6)


def test_edge_linear_value_and_gradients_equal_the_einsum():
    kd, kw, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    d = jax.random.normal(kd, (7, 6, 6, 3))            # 7 graphs, N = 6, M = 3
    w = jax.random.normal(kw, (3, 5))                  # shared weights (unbatched under vmap)
    g = jax.random.normal(kg, (7, 6, 6, 5))

    def loss(fn):
        return lambda d, w: jnp.sum(jax.vmap(fn, in_axes=(0, None))(d, w) * g)

    plain = lambda d, w: jnp.einsum("ijm,me->ije", d, w)  # noqa: E731
    np.testing.assert_allclose(jax.vmap(kernels.edge_linear, in_axes=(0, None))(d, w),
                               jax.vmap(plain, in_axes=(0, None))(d, w), rtol=1e-6)
    got = jax.jit(jax.grad(loss(kernels.edge_linear), argnums=(0, 1)))(d, w)
    ref = jax.grad(loss(plain), argnums=(0, 1))(d, w)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
