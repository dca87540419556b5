"""Two building blocks of the EGN edge stage with hand-written derivatives, for speed on XLA:CPU.

Both compute the same function as the plain JAX expression they replace (to float32 rounding,
<= 3e-7); only how XLA evaluates them changes. Measured in one process on HEPN's forward and
forward+backward (N = 10, 4,096 graphs, width 64, edge width 32; ``experiments/bench_nets.py``),
2026-12:

* :func:`tanh` (used by the EGN's SiLU): in the backward pass XLA:CPU's ``tanh`` fusion over
  the N x N x E edge tensor (the rematerialised forward) took 2.7x as long as a plain element-wise
  pass over the same tensor (48 ms of a 700 ms step, per EGN layer, in a profile), while
  :func:`rational_tanh` (the form Eigen uses for float32: clamp to +-7.905, odd 13/6 polynomial
  ratio, absolute error <= 3e-7 against ``jnp.tanh``) runs as fast as a memory-bound pass there.
  In a forward-only pass (rollouts) the opposite held: XLA fuses its own tanh into the consumers
  and the rational form's division made HEPN's forward 1.1-1.25x slower. So :func:`tanh`
  evaluates ``jnp.tanh`` and, when differentiated (``custom_jvp``), computes its value by
  :func:`rational_tanh` and its derivative as 1 - tanh^2, which the backward pass reuses instead of
  differentiating the polynomial. Together with :func:`edge_linear`'s gradient: HEPN fwd+bwd
  1.15-1.24x (in-process A/B, 2026-12). A rollout (evaluated) and the PPO loss (differentiated)
  therefore see tanh values that differ by <= 3e-7, far below the rounding differences between
  batch shapes that the PPO ratio already absorbs.
* :func:`edge_linear` (the rank-M distance term d_ij @ W of phi_e's first layer): autodiff makes
  the weight gradient a dot over every edge of every graph, for which XLA:CPU first copied the
  (edges x E) cotangent into the transposed layout its matmul wants (30 ms per layer and step in
  the profile); here it is an element-wise product reduced over the edges, which XLA fuses
  without the copy (1.03-1.13x on the whole fwd+bwd). With the backward pass its own, the
  forward is written as M broadcast FMAs, which XLA fuses into the consumer of the edge
  pre-activation instead of writing the (edges x E) product out from a separate dot: HEPN's
  forward 1.35-1.45x faster (5 interleaved rounds), fwd+bwd unchanged (0.90-1.05x). (Before the
  custom backward, the FMA form had been 1.11x slower than the einsum on fwd+bwd: its autodiff
  gradient materialised the broadcast weights at full edge size.)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_TANH_CLAMP = 7.90531110763549805            # beyond it float32 tanh is +-1 to within 1 ulp
_TANH_P = (-2.76076847742355e-16, 2.00018790482477e-13, -8.60467152213735e-11,
           5.12229709037114e-08, 1.48572235717979e-05, 6.37261928875436e-04,
           4.89352455891786e-03)
_TANH_Q = (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03,
           4.89352518554385e-03)


def rational_tanh(x: jax.Array) -> jax.Array:
    """float32 tanh as a rational function of x (Eigen's ``generic_fast_tanh_float``)."""
    x = jnp.clip(x, -_TANH_CLAMP, _TANH_CLAMP)
    x2 = x * x
    p = jnp.full_like(x2, _TANH_P[0])
    for coef in _TANH_P[1:]:
        p = p * x2 + coef
    q = jnp.full_like(x2, _TANH_Q[0])
    for coef in _TANH_Q[1:]:
        q = q * x2 + coef
    return x * p / q


@jax.custom_jvp
def tanh(x: jax.Array) -> jax.Array:
    """tanh: ``jnp.tanh`` when evaluated, :func:`rational_tanh` (and 1 - t^2) when differentiated."""
    return jnp.tanh(x)


@tanh.defjvp
def _tanh_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    t = rational_tanh(x)
    return t, (1.0 - t * t) * dx


@jax.custom_vjp
def edge_linear(d: jax.Array, w: jax.Array) -> jax.Array:
    """(N, N, M) @ (M, E) -> (N, N, E): ``einsum('ijm,me->ije', d, w)``, as M broadcast FMAs."""
    out = d[..., 0:1] * w[0]
    for m in range(1, d.shape[-1]):
        out = out + d[..., m:m + 1] * w[m]
    return out


def _edge_linear_fwd(d, w):
    return edge_linear(d, w), (d, w)


def _edge_linear_bwd(res, g):
    d, w = res
    grad_d = jnp.einsum("ije,me->ijm", g, w)
    grad_w = jnp.sum(d[..., :, None] * g[..., None, :], axis=(0, 1))      # no dot, no transpose
    return grad_d, grad_w


edge_linear.defvjp(_edge_linear_fwd, _edge_linear_bwd)
