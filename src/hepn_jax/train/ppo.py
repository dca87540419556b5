"""MAPPO's numerical pieces as pure functions: GAE, value normalisation, the clipped losses.

Choices where the on-policy MAPPO reference is silent or impractical on device:

* GAE bootstraps from ``V(final_obs)`` at a time-limit truncation and from nothing at a
  termination; ``final_obs`` equals the next observation where the episode did not end, so one
  critic value of ``final_obs`` per step serves every case.
* ``ValueNorm`` is the reference's running mean / mean-square normaliser with a debiasing term
  (beta 0.99999, variance floor 1e-2), not PopArt. The reference updates it once per minibatch
  with the minibatch's returns; here it is updated once per update with the whole batch's returns
  (the same data, so only the effective beta differs slightly).
* Advantages are normalised over the whole batch (all steps and envs) before the epochs.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

VALUE_NORM_BETA = 0.99999
VALUE_NORM_EPS = 1e-5
VALUE_NORM_MIN_VAR = 1e-2


@struct.dataclass
class ValueNormState:
    mean: jax.Array
    mean_sq: jax.Array
    debias: jax.Array


def value_norm_init() -> ValueNormState:
    z = jnp.zeros((), jnp.float32)
    return ValueNormState(mean=z, mean_sq=z, debias=z)


def value_norm_update(s: ValueNormState, x: jax.Array, beta: float = VALUE_NORM_BETA) -> ValueNormState:
    w = jnp.float32(beta)
    return ValueNormState(mean=s.mean * w + jnp.mean(x) * (1 - w),
                          mean_sq=s.mean_sq * w + jnp.mean(jnp.square(x)) * (1 - w),
                          debias=s.debias * w + (1 - w))


def value_norm_stats(s: ValueNormState):
    d = jnp.maximum(s.debias, VALUE_NORM_EPS)
    mean = s.mean / d
    var = jnp.maximum(s.mean_sq / d - jnp.square(mean), VALUE_NORM_MIN_VAR)
    return mean, jnp.sqrt(var)


def value_norm_normalize(s: ValueNormState, x: jax.Array) -> jax.Array:
    mean, std = value_norm_stats(s)
    return (x - mean) / std


def value_norm_denormalize(s: ValueNormState, x: jax.Array) -> jax.Array:
    mean, std = value_norm_stats(s)
    return x * std + mean


def gae(rewards, values, next_values, dones, truncations, gamma, lam):
    """Generalised advantage estimation over a time-major rollout (T, ...).

    ``values[t]`` = V(s_t); ``next_values[t]`` = V(final_obs_t) (the next state of the same
    episode); ``dones[t]`` = 1 where the episode ended at step t, ``truncations[t]`` = 1 where it
    ended by the time limit. A truncated step bootstraps from ``next_values``, a terminated one
    does not, and no advantage flows across an episode boundary. Returns (advantages, returns).
    """
    terminated = dones * (1.0 - truncations)
    deltas = rewards + gamma * (1.0 - terminated) * next_values - values
    decay = gamma * lam * (1.0 - dones)

    def body(carry, x):
        delta, k = x
        carry = delta + k * carry
        return carry, carry

    _, adv = jax.lax.scan(body, jnp.zeros_like(deltas[0]), (deltas, decay), reverse=True, unroll=8)
    return adv, adv + values


def counterfactual_advantages(adv, gain_noise, dones, gamma, lam):
    """Per-agent advantages with the other agents' action noise taken out of a team advantage.

    ``adv`` (T, ...) is the team's GAE advantage, ``gain_noise`` (T, ..., N) holds
    c_{j,t} = g_j(s_t) . z_{j,t}, agent j's standardised action noise z times the critic's
    prediction g of the advantage's first-order response to it (A_t ~ sum_j c_{j,t}). With
    C_t = sum_k (gamma lam)^k sum_j c_{j,t+k} (within the episode, as GAE discounts), agent i
    gets::

        A_{i,t} = A_t - C_t + c_{i,t}

    Everything subtracted is a function of the state and of noise drawn independently of
    a_{i,t} (the other agents' noise now, everyone's later), so its mean given (s_t, a_{i,t}) is
    0 whatever g is: the policy gradient stays unbiased and loses the variance g explains.
    Returns (T, ..., N).
    """
    decay = gamma * lam * (1.0 - dones)

    def body(carry, x):
        c, k = x
        carry = c + k * carry
        return carry, carry

    _, total = jax.lax.scan(body, jnp.zeros_like(adv[0]), (jnp.sum(gain_noise, axis=-1), decay),
                            reverse=True, unroll=8)
    return (adv - total)[..., None] + gain_noise


def normalize_advantages(adv: jax.Array) -> jax.Array:
    return (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)


def huber(x: jax.Array, delta) -> jax.Array:
    a = jnp.abs(x)
    return jnp.where(a <= delta, 0.5 * jnp.square(x), delta * (a - 0.5 * delta))


def policy_loss(log_prob, old_log_prob, adv, clip_eps):
    """PPO clipped surrogate (to minimise) and the clip fraction; ``adv`` broadcasts to log_prob."""
    ratio = jnp.exp(log_prob - old_log_prob)
    surr = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
    clipped = jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
    return -jnp.mean(surr), clipped


# the KL-adaptive learning rate (TrainConfig.lr_schedule="adaptive"): its factor per update and
# the bounds of the multiplier it keeps
ADAPT_FACTOR = 1.5
ADAPT_BOUNDS = (0.01, 10.0)


def adapt_lr_scale(scale, kl, target_kl):
    """The learning-rate multiplier after an update whose policy reached approximate KL ``kl``
    from its rollout policy: divided by 1.5 when ``kl > 2 target_kl``, multiplied by 1.5 when
    ``kl < target_kl / 2``, and kept within ``ADAPT_BOUNDS`` (the adaptive schedule of
    continuous-control PPO, as in rsl_rl, applied once per update so the KL early stop's
    skipped minibatches do not count again)."""
    factor = jnp.where(kl > 2.0 * target_kl, 1.0 / ADAPT_FACTOR,
                       jnp.where(kl < 0.5 * target_kl, ADAPT_FACTOR, 1.0))
    return jnp.clip(scale * factor, *ADAPT_BOUNDS)


def approx_kl(log_prob, old_log_prob):
    """The k3 estimate of KL(old || new), mean of (r - 1) - log r with r the probability ratio."""
    log_ratio = log_prob - old_log_prob
    return jnp.mean((jnp.exp(log_ratio) - 1.0) - log_ratio)


def value_loss(value, old_value, target, clip_eps, delta):
    """Reference MAPPO value loss: max of clipped and unclipped Huber errors (normalised scale)."""
    clipped = old_value + jnp.clip(value - old_value, -clip_eps, clip_eps)
    return jnp.mean(jnp.maximum(huber(target - clipped, delta), huber(target - value, delta)))
