"""GCS (graph-based coordination strategy, Ruan et al. AAMAS 2022), adapted to continuous actions.

The joint policy is factorised into a graph generator, which outputs a directed acyclic graph
(DAG) of decision dependencies, and a graph-conditioned actor: agents act in topological order,
each conditioned on its DAG parents' actions. The public code (Amanda-1997/GCS_aamas337) is for
discrete actions only; this module's continuous adaptation and other choices:

Generator (parameters ``generator/*``)
  * Encoder: LayerNorm(obs.flat_i) -> Dense(gen_hidden) + ReLU, then a second Dense + ReLU on
    [z_i ; mean_j z_j] (a one-round message over the fully connected agent graph, standing in for
    the original's 2 GAT layers; no agent-id or last-action inputs, so the generator needs no
    per-agent identity beyond the observation).
  * Decoder: edge logit l_ij = w . ReLU(W_l z_i + W_r z_j) + b for every ordered pair (edge i -> j:
    i is a parent of j), the original's read-out; diagonal masked. Plus a per-agent order score s_i.
  * Acyclic BY CONSTRUCTION (instead of the original's sample-then-prune, whose log-probability
    is not tractable): an order pi is sampled from the Plackett-Luce distribution with scores s
    (Gumbel-top-k: argsort of s + Gumbel noise), and each edge i -> j with rank_i < rank_j is an
    independent Bernoulli(sigmoid(l_ij)); edges against the order are impossible, so every graph
    is a DAG and pi is a topological order. The score-function term uses the exact joint
    log-probability of the sampled latent, log PL(pi | s) + sum over allowed pairs of the
    Bernoulli log-likelihood of the sampled edge indicators (present AND absent edges: the full
    REINFORCE score, a choice where the original sums only over its edge probabilities).
  * Optional acyclicity penalty on the unmasked edge probabilities W = sigmoid(l) (diag 0):
    ``'notears'`` tr(exp(W o W)) - N (the original's; grows like exp(N/4) at p = 0.5, use for
    small N), or ``'poly'`` tr((I + W o W / N)^N) - N (DAG-GNN's polynomial form, bounded growth).
    With acyclicity by construction the penalty only asks the decoder to prefer one direction per
    pair, so it is off by default (``acyclicity='none'``).
Actor (parameters ``actor/*``)
  * A shared MLP (as the MAPPO actor) on [LayerNorm(obs.flat_i) ; c_i], c_i the N x n vector of
    the parents' CONTINUOUS (unsquashed) actions at their agent slots, zeros elsewhere (the
    original uses the parents' one-hot actions). Its size grows with N, so GCS parameters are tied
    to the agent count (GCS is not among the N-transferable graph networks).
  * ``pair_term="radial"`` (off by default; the trainer's default on Collection) adds the radial
    pair term of ``nets.mlp`` on the agent's neighbour block to its mean (it does not depend on
    the parents' actions).
  * ``sample``: agents act sequentially in the sampled topological order with ``lax.scan``; each
    step draws a_j = mu_j(parents' sampled actions) + std * eps. ``extras`` = {'order': int32 (N,)
    the sampled order, 'edges': bool (N, N) the sampled DAG, edges[i, j] = i is a parent of j}.
  * ``evaluate``: teacher forcing, all agents at once from the stored actions and DAG, so the
    PPO ratio is exact and needs no scan; it also returns the generator's log-probability of the
    stored (order, DAG) under the current parameters in ``aux['graph_log_prob']``.
  * ``mean`` (deterministic evaluation): the most likely order (sorted scores) and edges
    (l_ij > 0), agents acting sequentially on their parents' mean actions.
Loss (:meth:`GCSPolicy.extra_loss`), per env, added to the actor loss and trained by the same
optimiser (generator and actor live in one params pytree):
    gcs_coef * ( -graph_log_prob * stop_gradient(sum_i A_i) ) + gcs_acyclic_coef * penalty
with hparams ``gcs_coef`` / ``gcs_acyclic_coef`` (defaults :attr:`GCSPolicy.gcs_coef`,
:attr:`GCSPolicy.acyclic_coef` when the trainer does not supply them). The original trains the
generator with a separate Adam; with one Adam the scales only interact through gradient clipping.
No DAG-depth cap (the scan is N steps whatever the depth).
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from hepn_jax.envs.base import Obs
from hepn_jax.nets.init import orthogonal
from hepn_jax.nets.api import Policy, bound_mean, gaussian_entropy, gaussian_log_prob
from hepn_jax.nets.mlp import HIDDEN_GAIN, MLPCore, RadialPairs, dense
from hepn_jax.errors import ConfigError

ACYCLICITY = ("none", "notears", "poly")


class GraphGenerator(nn.Module):
    """flat (N, F) -> (edge logits (N, N), diagonal set to 0 and never used; order scores (N,))."""

    hidden: int = 64

    @nn.compact
    def __call__(self, flat: jax.Array):
        z = nn.relu(dense(self.hidden, HIDDEN_GAIN, "enc_0")(nn.LayerNorm(name="input_norm")(flat)))
        ctx = jnp.broadcast_to(jnp.mean(z, axis=-2, keepdims=True), z.shape)
        z = nn.relu(dense(self.hidden, HIDDEN_GAIN, "enc_1")(jnp.concatenate([z, ctx], -1)))
        scores = dense(1, 0.01, "score")(z)[..., 0]
        left = dense(self.hidden, 1.0, "edge_left")(z)
        right = nn.Dense(self.hidden, use_bias=False, name="edge_right",
                         kernel_init=orthogonal(1.0))(z)
        pair = nn.relu(left[:, None, :] + right[None, :, :])
        logits = dense(1, 0.01, "edge_out")(pair)[..., 0]
        return logits * (1.0 - jnp.eye(flat.shape[0], dtype=logits.dtype)), scores


class GCSActor(nn.Module):
    """(flat rows (R, F), parent-action vectors (R, N * n), the rows' neighbour blocks
    ``Obs.neighbours``: (R, k, n), (R, k)) -> action means (R, n)."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    pair_term: str = "none"          # nets.mlp.PAIR_TERMS: "radial" adds nets.mlp.RadialPairs

    @nn.compact
    def __call__(self, flat: jax.Array, parents: jax.Array, n: int, rel: jax.Array,
                 valid: jax.Array):
        norm = nn.LayerNorm(name="input_norm")
        z = jnp.concatenate([norm(flat), parents], axis=-1)
        mean = MLPCore(out=n, hidden=self.hidden, layers=self.layers, activation=self.activation,
                       input_norm=False, name="mlp")(z)
        if self.pair_term == "radial":
            mean = mean + RadialPairs(name="pairs")(rel, valid)
        return mean


class GCSNet(nn.Module):
    """Holds both parameter sets; ``__call__(obs)`` (used by init) gives the parentless means."""

    hidden: int = 64
    layers: int = 2
    activation: str = "relu"
    gen_hidden: int = 64
    pair_term: str = "none"

    @nn.compact
    def __call__(self, obs: Obs):
        num, n = obs.flat_vec.shape[0], obs.flat_vec.shape[-1]
        logits, scores = GraphGenerator(self.gen_hidden, name="generator")(obs.flat)
        actor = GCSActor(self.hidden, self.layers, self.activation, self.pair_term,
                         name="actor")
        mean = actor(obs.flat, jnp.zeros((num, num * n), obs.flat.dtype), n, *obs.neighbours())
        return mean, {"edge_logits": logits, "order_scores": scores}


def standalone_parts(net: GCSNet):
    """Unbound copies of ``net``'s generator and actor, applied to their own parameter subtrees."""
    return (GraphGenerator(net.gen_hidden, parent=None),
            GCSActor(net.hidden, net.layers, net.activation, net.pair_term, parent=None))


def plackett_luce_log_prob(scores: jax.Array, order: jax.Array) -> jax.Array:
    """log P(order | scores) = sum_k s_{pi_k} - logsumexp_{m >= k} s_{pi_m}."""
    s = scores[order]
    return jnp.sum(s - jax.lax.cumlogsumexp(s, reverse=True))


def order_mask(order: jax.Array) -> jax.Array:
    """(N, N) 1.0 where rank_i < rank_j: the only edges i -> j the order allows."""
    rank = jnp.zeros_like(order).at[order].set(jnp.arange(order.shape[0], dtype=order.dtype))
    return (rank[:, None] < rank[None, :]).astype(jnp.float32)


def acyclicity_penalty(logits: jax.Array, kind: str) -> jax.Array:
    """NOTEARS / DAG-GNN penalty on W = sigmoid(logits) with zero diagonal (0 iff W is a DAG)."""
    num = logits.shape[-1]
    w = jax.nn.sigmoid(logits) * (1.0 - jnp.eye(num))
    ww = w * w
    if kind == "notears":
        return jnp.trace(jax.scipy.linalg.expm(ww)) - num
    return jnp.trace(jnp.linalg.matrix_power(jnp.eye(num) + ww / num, num)) - num


@dataclasses.dataclass(frozen=True)
class GCSPolicy(Policy):
    """GCS's Policy: sequential DAG-ordered sampling, teacher-forced evaluation, generator loss."""

    gcs_coef: float = 1.0
    acyclic_coef: float = 1.0
    acyclicity: str = "none"

    def __post_init__(self):
        if self.acyclicity not in ACYCLICITY:
            raise ConfigError(f"invalid config: acyclicity={self.acyclicity!r}; allowed: "
                             + " | ".join(ACYCLICITY))

    def _apply(self, params, obs: Obs):
        gen, actor = standalone_parts(self.module)
        p = params["net"]["params"]
        gen_fn = lambda flat: gen.apply({"params": p["generator"]}, flat)
        act_fn = lambda flat, parents, rel, valid: bound_mean(actor.apply(  # noqa: E731
            {"params": p["actor"]}, flat, parents, obs.flat_vec.shape[-1], rel, valid),
            self.mean_bound)
        return gen_fn, act_fn

    def _sequential(self, params, obs: Obs, order, edges, noise):
        """Act in ``order``; each agent sees its parents' actions. -> (actions, means) (N, n)."""
        _, act_fn = self._apply(params, obs)
        flat, std = obs.flat, jnp.exp(params["log_std"])
        rel, valid = obs.neighbours()
        num, n = noise.shape
        edges = edges.astype(flat.dtype)

        def step(actions, j):
            parents = (actions * edges[:, j, None]).reshape(1, num * n)
            mu = act_fn(flat[j][None], parents, rel[j][None], valid[j][None])[0]
            return actions.at[j].set(mu + std * noise[j]), mu

        actions, mus = jax.lax.scan(step, jnp.zeros((num, n), flat.dtype), order)
        return actions, jnp.zeros_like(mus).at[order].set(mus)

    def generate(self, params, obs: Obs, key: jax.Array | None = None):
        """(order (N,) int32, edges (N, N) bool): sampled if ``key`` is given, else most likely."""
        gen_fn, _ = self._apply(params, obs)
        logits, scores = gen_fn(obs.flat)
        if key is None:
            order = jnp.argsort(-scores).astype(jnp.int32)
            return order, (logits > 0) & (order_mask(order) > 0)
        k_order, k_edge = jax.random.split(key)
        order = jnp.argsort(-(scores + jax.random.gumbel(k_order, scores.shape))).astype(jnp.int32)
        draw = jax.random.bernoulli(k_edge, jax.nn.sigmoid(logits))
        return order, draw & (order_mask(order) > 0)

    def mean(self, params, obs: Obs):
        obs = self.scaled(obs)
        order, edges = self.generate(params, obs)
        shape = obs.flat_vec.shape[:1] + obs.flat_vec.shape[-1:]
        _, means = self._sequential(params, obs, order, edges, jnp.zeros(shape, obs.flat.dtype))
        return means, {}

    def sample(self, params, obs: Obs, key: jax.Array):
        obs = self.scaled(obs)
        k_graph, k_act = jax.random.split(key)
        order, edges = self.generate(params, obs, k_graph)
        shape = obs.flat_vec.shape[:1] + obs.flat_vec.shape[-1:]
        noise = jax.random.normal(k_act, shape, obs.flat.dtype)
        actions, means = self._sequential(params, obs, order, edges, noise)
        log_prob = gaussian_log_prob(actions, means, params["log_std"])
        return actions, log_prob, {"order": order, "edges": edges}

    def conditional_mean(self, params, obs: Obs, action: jax.Array, edges: jax.Array):
        """Teacher-forced means (N, n): agent i's mean given the actions of its parents in edges."""
        _, act_fn = self._apply(params, obs)
        num, n = action.shape
        parents = edges.T.astype(action.dtype)[:, :, None] * action[None, :, :]
        return act_fn(obs.flat, parents.reshape(num, num * n), *obs.neighbours())

    def graph_log_prob(self, params, obs: Obs, order: jax.Array, edges: jax.Array):
        """Joint log-probability of (order, DAG) under the generator, and its logits."""
        gen_fn, _ = self._apply(params, obs)
        logits, scores = gen_fn(obs.flat)
        e = edges.astype(logits.dtype)
        bern = e * jax.nn.log_sigmoid(logits) + (1.0 - e) * jax.nn.log_sigmoid(-logits)
        edge_lp = jnp.sum(order_mask(order) * bern)
        return plackett_luce_log_prob(scores, order) + edge_lp, logits

    def noise(self, params, obs: Obs, action: jax.Array, extras):
        """Each agent's own noise: its action less its mean given its parents' actions."""
        mean = self.conditional_mean(params, self.scaled(obs), action, extras["edges"])
        return (action - mean) * jnp.exp(-params["log_std"])

    def evaluate(self, params, obs: Obs, action: jax.Array, extras):
        obs = self.scaled(obs)
        mean = self.conditional_mean(params, obs, action, extras["edges"])
        log_prob = gaussian_log_prob(action, mean, params["log_std"])
        entropy = jnp.broadcast_to(gaussian_entropy(params["log_std"], action.shape[-1]),
                                   log_prob.shape)
        glp, logits = self.graph_log_prob(params, obs, extras["order"], extras["edges"])
        num = action.shape[0]
        aux = {"graph_log_prob": glp,
               "edge_density": jnp.sum(extras["edges"]) / (num * (num - 1) / 2)}
        if self.acyclicity != "none":
            aux["acyclicity"] = acyclicity_penalty(logits, self.acyclicity)
        return log_prob, entropy, aux

    def extra_loss(self, aux: dict, advantages: jax.Array, hparams: dict):
        coef = hparams.get("gcs_coef", self.gcs_coef)
        score = -aux["graph_log_prob"] * jax.lax.stop_gradient(jnp.sum(advantages))
        loss = coef * score
        metrics = {"gcs_score_loss": score, "gcs_graph_log_prob": aux["graph_log_prob"],
                   "gcs_edge_density": aux["edge_density"]}
        if "acyclicity" in aux:
            loss = loss + hparams.get("gcs_acyclic_coef", self.acyclic_coef) * aux["acyclicity"]
            metrics["gcs_acyclicity"] = aux["acyclicity"]
        return loss, metrics
