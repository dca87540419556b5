"""Helpers of the learning tests: small rungs of each task, a frozen-feature learner and the
constant-action references a learner must beat."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.evaluation import evaluate_policy
from hepn_jax.train.trainer import Trainer, make_train

from fastjit import optimized_jit

# The smallest rung of each task: few agents, a small arena, short episodes. Every rung trains
# with the library's PPO defaults apart from its size.
_SIZE = dict(num_envs=32, rollout_length=50, num_epochs=5, num_minibatches=4, eval_envs=32,
             chunk_updates=10)
RUNGS = {
    "rendezvous": dict(task="rendezvous", num_agents=3, env={"arena_size": 20.0},
                       episode_length=50, eval_length=50, eval_metric_steps=(50,)),
    "collection": dict(task="collection", num_agents=2,
                       env={"arena_size": 25.0, "num_pools": 1, "num_obstacles": 0},
                       episode_length=100, eval_length=100, eval_metric_steps=(100,)),
    "pursuit": dict(task="pursuit", num_agents=3, env={"arena_size": 25.0},
                    episode_length=100, eval_length=100, eval_metric_steps=(100,)),
}
# the trainable leaves of a frozen-feature learner: the output layer (and the log-std)
HEADS = {"mlp": "out", "hepn": "head_out"}


def rung(task: str, method: str, updates: int, net=None) -> TrainConfig:
    cfg = {**RUNGS[task], **_SIZE}
    return TrainConfig(method=method, net=net or {}, total_steps=updates * 32 * 50, **cfg)


@dataclasses.dataclass(frozen=True)
class FrozenFeatures(Trainer):
    """The same trainer with every actor parameter but the output layer put back after each
    step: a learner that can only re-weight the features its network starts with."""

    head: str = "out"

    def _sgd_step(self, state, stopped, mb, group, hp):
        new, stopped, metrics = super()._sgd_step(state, stopped, mb, group, hp)
        keep = lambda path, old, upd: upd if any(
            getattr(k, "key", None) in (self.head, "log_std") for k in path) else old
        params = jax.tree_util.tree_map_with_path(keep, state.actor_params, new.actor_params)
        return new.replace(actor_params=params), stopped, metrics


def frozen(trainer: Trainer, method: str) -> FrozenFeatures:
    fields = {f.name: getattr(trainer, f.name) for f in dataclasses.fields(Trainer)}
    return FrozenFeatures(**fields, head=HEADS[method])


def train_eval(trainer: Trainer, seed: int = 0, hp: HParams | None = None) -> dict:
    """Train with ``hp`` (default HParams) and return the deterministic evaluation (host floats)."""
    hp = (hp or HParams()).as_arrays()
    state, metrics = optimized_jit(trainer.train)(jax.random.PRNGKey(seed), hp)
    ev = optimized_jit(trainer.evaluate)(state.actor_params, jax.random.PRNGKey(1000 + seed))
    return {k: float(v) for k, v in jax.device_get(ev).items()}


def constant_action_returns(trainer: Trainer, directions: int = 8) -> dict:
    """Evaluation return of doing nothing and of every agent pushing along one of ``directions``
    fixed unit vectors (the best constant action is the bar a policy that ignores its input
    reaches)."""
    c, env = trainer.config, trainer.env
    angles = np.linspace(0, 2 * np.pi, directions, endpoint=False)
    actions = [np.zeros(2)] + [np.array([np.cos(a), np.sin(a)]) for a in angles]

    def score(u):
        act = lambda obs: jnp.broadcast_to(u, obs.x.shape[:-2] + (2,)).astype(jnp.float32)
        out = evaluate_policy(env, act, jax.random.PRNGKey(1000), num_envs=c.eval_envs,
                              length=c.eval_length, horizon=c.episode_length)
        return out["eval_return"]

    returns = jax.device_get(jax.jit(jax.vmap(score))(jnp.asarray(np.stack(actions), jnp.float32)))
    return {"zero": float(returns[0]), "best_constant": float(np.max(returns))}


def learner(task: str, method: str, updates: int, net=None):
    return make_train(rung(task, method, updates, net))
