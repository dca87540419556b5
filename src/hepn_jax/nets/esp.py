"""ESP (Exploiting Symmetry Prior, Yu et al. ECAI 2023): the network-side pure functions.

ESP is the MAPPO MLP actor trained with (a) data augmentation, every transition also used
transformed by the elements of a symmetry group (vectors of observations, states and actions
transformed, rewards and scalars unchanged) and (b) a symmetry-consistency loss
||mu(g o) - g mu(o)||^2 on the actor mean and (V(g s) - V(s))^2 on the critic (weight 0.1). No
public code exists; the choices below follow the research notes (tasks-and-baselines.md, 5).

* :func:`group_elements` gives the group as stacked orthogonal matrices (G, n, n); element 0 is
  the identity for the finite groups, so a trainer that wants only the non-trivial copies takes
  ``[1:]``. ``'c4'`` (default): the 4 rotations by 90 degrees (exact for a centred square or disk
  world). ``'d4'``: the 8 symmetries of the square (C4 and 4 reflections). ``'random'``: ``size``
  uniformly random rotations (det +1; angles uniform in 2D, Haar-distributed SO(3) in 3D).
  In 3D, ``'c4'``/``'d4'`` act on the first two axes (rotations about, and for ``'d4'`` also
  reflections through planes containing, the third axis), which is left unchanged.
* :func:`apply_group` transforms one observation/action pair (any leading batch axes).
* :func:`consistency_loss` is differentiated through both sides (no stop-gradient): the loss is
  symmetric in the two evaluations, and the trainer weights it (hparam ``esp_coef``).
* The isotropic shared log-std is invariant, so the mean term is the whole actor consistency.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from hepn_jax.nets.init import haar_orthogonal

from hepn_jax.envs.base import Obs
from hepn_jax.nets.api import Policy
from hepn_jax.errors import fail

GROUP_KINDS = ("c4", "d4", "random")
OLD_LOG_PROBS = ("behaviour", "recomputed")   # ESPPolicy.old_log_prob choices


_fail = fail                      # modules and tests import it under this name


def _planar(mats2: jax.Array, dim: int) -> jax.Array:
    """Embed (G, 2, 2) planar matrices into (G, dim, dim), extra axes fixed."""
    out = jnp.tile(jnp.eye(dim, dtype=jnp.float32), (mats2.shape[0], 1, 1))
    return out.at[:, :2, :2].set(mats2)


def _rotations2(angles: jax.Array) -> jax.Array:
    c, s = jnp.cos(angles), jnp.sin(angles)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def _random_rotations(key: jax.Array, size: int, dim: int) -> jax.Array:
    if dim == 2:
        return _rotations2(jax.random.uniform(key, (size,), maxval=2.0 * math.pi))
    # Haar SO(3): a Haar O(3) draw (no LAPACK: see nets/init.py), det forced to +1.
    q = haar_orthogonal(key, (size, dim, dim))
    det = jnp.einsum("...i,...i->...", q[..., :, 0], jnp.cross(q[..., :, 1], q[..., :, 2]))
    return q.at[..., :, 0].multiply(jnp.where(det < 0, -1.0, 1.0)[..., None])


def group_elements(dim: int, kind: str = "c4", key: jax.Array | None = None,
                   size: int = 4) -> jax.Array:
    """Stacked orthogonal matrices (G, dim, dim) of the chosen symmetry group (see module doc)."""
    if dim not in (2, 3):
        _fail("dim", dim, "2 or 3")
    if kind not in GROUP_KINDS:
        _fail("kind", kind, " | ".join(GROUP_KINDS))
    if kind == "random":
        if key is None:
            _fail("key", key, "a jax.random key when kind='random'")
        if not isinstance(size, int) or size < 1:
            _fail("size", size, "an integer >= 1")
        return _random_rotations(key, size, dim).astype(jnp.float32)
    # Exact integer entries (no cos(pi/2) round-off), so C4 maps the square onto itself exactly.
    rot = jnp.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]],
                    jnp.float32)
    mats = rot if kind == "c4" else jnp.concatenate([rot, rot @ jnp.diag(jnp.array([1.0, -1.0]))])
    return _planar(mats, dim)


def apply_group(q: jax.Array, obs: Obs, action: jax.Array):
    """(obs.transform(q), action @ q.T): every vector rotated by ``q`` (n, n), scalars unchanged."""
    return obs.transform(q), action @ q.T


def _consistency_one(policy, params, obs, q, critic, critic_params):
    mean, _ = policy.mean(params, obs)
    mean_g, _ = policy.mean(params, obs.transform(q))
    actor = jnp.mean(jnp.sum(jnp.square(mean_g - mean @ q.T), axis=-1))
    if critic is None:
        return actor, jnp.zeros((), jnp.float32)
    v, v_g = critic.apply(critic_params, obs), critic.apply(critic_params, obs.transform(q))
    return actor, jnp.square(v_g - v)


def consistency_loss(policy: Policy, params, obs: Obs, q: jax.Array, critic=None,
                     critic_params=None):
    """ESP consistency terms for ONE env: (actor, critic) scalars.

    actor  = mean over agents of ||mu(q o) - q mu(o)||^2,
    critic = (V(q s) - V(s))^2 (0 when ``critic`` is None).
    ``q`` is one element (n, n) or a stack (G, n, n), averaged over the stack. Both terms are
    returned apart because actor and critic are clipped/optimised separately in MAPPO.
    """
    if critic is not None and critic_params is None:
        _fail("critic_params", critic_params, "the critic's params when a critic is given")
    if q.ndim == 2:
        return _consistency_one(policy, params, obs, q, critic, critic_params)
    actor, crit = jax.vmap(lambda g: _consistency_one(policy, params, obs, g, critic,
                                                      critic_params))(q)
    return jnp.mean(actor), jnp.mean(crit)


@dataclasses.dataclass(frozen=True)
class ESPPolicy(Policy):
    """The MLP actor's Policy plus ESP's defaults, read by the trainer.

    ``group``/``group_size``: the symmetry group (:func:`group_elements` kind and, for 'random',
    how many rotations are drawn per update); ``consistency_coef``: default weight of the
    consistency loss (the trainer's hparam ``esp_coef`` overrides it).

    ``old_log_prob``: the PPO ratio's denominator for a transformed copy (g o, g a).
    ``'behaviour'`` (default) uses the log-prob the sampled action had when it was taken,
    log pi_old(a | o): g is orthogonal, so the pushed-forward behaviour density of g a is exactly
    that, and the ratio pi(g a | g o) / pi_old(a | o) is the importance weight of the data actually
    collected. Because a is a typical draw of pi_old(. | o), the ratio is bounded above by about
    exp(|eps|^2 / 2) whatever the network does on g o. ``'recomputed'`` evaluates
    log pi_old(g a | g o) with the pre-update parameters: where the actor is not equivariant,
    g a lies many standard deviations from pi_old's mean on g o, tiny parameter changes move the
    ratio by factors of e^40, and the negative-advantage branch of the clipped surrogate (which
    PPO leaves unclipped) explodes: with it, the Rendezvous ESP run diverged (approx. KL 1e24,
    grad norm 1e18) at update 116 of 125 on one seed and reached KL 12 on another
    (experiments/results/discussion.md). Kept to reproduce that.
    """

    group: str = "c4"
    group_size: int = 4
    consistency_coef: float = 0.1
    old_log_prob: str = "behaviour"

    def __post_init__(self):
        if self.group not in GROUP_KINDS:
            _fail("group", self.group, " | ".join(GROUP_KINDS))
        if self.old_log_prob not in OLD_LOG_PROBS:
            _fail("old_log_prob", self.old_log_prob, " | ".join(OLD_LOG_PROBS))

    def group_elements(self, dim: int, key: jax.Array | None = None) -> jax.Array:
        return group_elements(dim, self.group, key=key, size=self.group_size)
