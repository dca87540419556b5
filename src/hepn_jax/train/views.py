"""How the PPO losses see a sample: the one hook through which a method changes the update.

Every method but ESP sees each sample once, as it was collected (:class:`AsCollected`). ESP
(:class:`GroupCopies`) sees every sample through every element of its symmetry group (vectors of
observations, states and actions transformed; element 0 the identity) and adds the symmetry-
consistency losses ||mu(g o) - g mu(o)||^2 and (V(g s) - V(s))^2, weighted by ``esp_coef``.
The trainer calls the same four methods for both; arrays carry a leading view axis G (1 for
:class:`AsCollected`).

For ESP the transformed copies' old log-probs are the behaviour log-probs of the sampled actions
(``nets.esp.ESPPolicy.old_log_prob="behaviour"``, the default, since the isotropic policy gives
the rotated action the same density under the rotated observation) or recomputed with the
pre-update actor (``"recomputed"``), and their old values are recomputed with the pre-update
critic.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from hepn_jax.nets.api import gaussian_entropy, gaussian_log_prob


def _vmap_b(f, in_axes):
    """vmap over the env-step batch axis."""
    return jax.vmap(f, in_axes=in_axes)


@dataclasses.dataclass(frozen=True)
class AsCollected:
    """Each sample once, as collected; the policy's ``extra_loss`` (HEPN's partition loss, GCS's
    score function) is the only method-specific term."""

    policy: Any
    critic: Any

    def group(self, key):
        return None

    def actor(self, actor_params, mb, group):
        """(log-probs (G, b, N), mean entropy, aux dict per sample) of a minibatch."""
        lp, ent, aux = _vmap_b(self.policy.evaluate, (None, 0, 0, 0))(
            actor_params, mb.obs, mb.action, mb.extras)
        return lp[None], jnp.mean(ent), aux

    def values(self, critic_params, obs, group):
        """Critic values (G, b, ...) of a batch of observations."""
        return _vmap_b(self.critic.apply, (None, 0))(critic_params, obs)[None]

    def old_log_probs(self, actor_params, batch, behaviour_log_prob, group):
        """The PPO denominators (G, b, N)."""
        return behaviour_log_prob[None]

    def losses(self, actor_params, mb, group, aux, adv_agents, values, hp):
        """(actor term, critic term, metrics) added to the PPO losses."""
        extra, extra_m = _vmap_b(self.policy.extra_loss, (0, 0, None))(aux, adv_agents, hp)
        metrics = {k: jnp.mean(v) for k, v in extra_m.items()}
        metrics["extra_loss"] = jnp.mean(extra)
        return jnp.mean(extra), 0.0, metrics


@dataclasses.dataclass(frozen=True)
class GroupCopies(AsCollected):
    """ESP: every sample through every group element, plus the consistency losses."""

    dim: int = 2

    def group(self, key):
        """The group (G, n, n) with the identity first."""
        g = self.policy.group_elements(self.dim, key=key)
        if self.policy.group == "random":
            g = jnp.concatenate([jnp.eye(self.dim, dtype=g.dtype)[None], g], axis=0)
        return g

    def _means(self, actor_params, mb, group):
        def one(q):
            obs_q, act_q = mb.obs.transform(q), mb.action @ q.T
            mean, _ = _vmap_b(self.policy.mean, (None, 0))(actor_params, obs_q)
            return gaussian_log_prob(act_q, mean, actor_params["log_std"]), mean
        return jax.vmap(one)(group)                               # (G, b, N), (G, b, N, n)

    def actor(self, actor_params, mb, group):
        lp, means = self._means(actor_params, mb, group)
        ent = gaussian_entropy(actor_params["log_std"], mb.action.shape[-1])
        return lp, ent, {"group_means": means}

    def values(self, critic_params, obs, group):
        return jax.vmap(lambda q: _vmap_b(self.critic.apply, (None, 0))(
            critic_params, obs.transform(q)))(group)

    def old_log_probs(self, actor_params, batch, behaviour_log_prob, group):
        if self.policy.old_log_prob == "behaviour":
            return jnp.broadcast_to(behaviour_log_prob[None],
                                    (group.shape[0],) + behaviour_log_prob.shape)
        return self._means(actor_params, batch, group)[0]

    def losses(self, actor_params, mb, group, aux, adv_agents, values, hp):
        means = aux["group_means"]
        rotated = jnp.einsum("bnj,gij->gbni", means[0], group)     # g mu(o)
        cons = jnp.mean(jnp.sum(jnp.square(means - rotated), axis=-1))
        vcons = jnp.mean(jnp.square(values - values[:1]))
        return (hp["esp_coef"] * cons, hp["esp_coef"] * vcons,
                {"esp_actor_consistency": cons, "esp_critic_consistency": vcons})


def make_views(method: str, policy, critic, dim: int):
    """The views of ``method``: :class:`GroupCopies` for ESP, :class:`AsCollected` otherwise."""
    if method == "esp" and hasattr(policy, "group_elements"):
        return GroupCopies(policy=policy, critic=critic, dim=dim)
    return AsCollected(policy=policy, critic=critic)
