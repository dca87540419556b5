"""The on-device MAPPO program: ``make_train(config) -> Trainer`` with ``init``/``update_chunk``/``train``.

One update = a rollout of ``rollout_length`` steps over ``num_envs`` vmapped envs (all agents of
all envs form one batch for the shared actor; the centralised critic runs once per env because
the reward is a team reward), GAE, and ``num_epochs`` x ``num_minibatches`` PPO steps, all nested
in ``lax.scan``; ``update_chunk`` scans ``chunk`` updates, ``train`` scans every chunk, so one
jitted call runs many updates with no host round-trip. Every method goes through the same code:
a method is its network (``nets.make``) plus the policy's ``extra_loss`` (partition loss, GCS
score function) plus how the losses see a sample (:mod:`hepn_jax.train.views`: as collected, or
for ESP through every element of its symmetry group, with the consistency losses). With
``TrainConfig.teacher`` the rollout also records a scripted teacher's actions and the actor loss
gains their imitation (:mod:`hepn_jax.train.imitation`).

Choices made where the reference is silent: a minibatch is a set of env steps (each with all N
agents, so graph networks see whole graphs); with one minibatch the batch is not shuffled; the
extra losses see the normalised advantages broadcast to the agents of their env.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from hepn_jax.errors import ConfigError
from hepn_jax.train import imitation, ppo
from hepn_jax.train.config import HParams, TrainConfig
from hepn_jax.train.evaluation import evaluate_policy
from hepn_jax.train.views import _vmap_b, make_views


@struct.dataclass
class RunnerState:
    """Everything a run carries between updates (checkpointed whole)."""

    actor_params: Any
    critic_params: Any
    actor_opt: Any
    critic_opt: Any
    value_norm: ppo.ValueNormState
    env_state: Any
    key: jax.Array
    update: jax.Array          # int32 updates done
    ep_return: jax.Array       # (B,) return of the running episode
    last_return: jax.Array     # (B,) return of the last finished episode
    has_return: jax.Array      # (B,) 1 once an episode finished
    lr_scale: jax.Array        # the learning rates' multiplier of lr_schedule="adaptive" (else 1)


@struct.dataclass
class Transition:
    obs: Any
    action: jax.Array
    log_prob: jax.Array
    extras: Any
    value: jax.Array           # V(s_t), normalised scale
    next_value: jax.Array      # V(final_obs_t), normalised scale
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    teacher: Any = None        # the teacher's (squashed) action, with TrainConfig.teacher


def build_env(config: TrainConfig, evaluation: bool = False):
    """The training env, or with ``evaluation`` the one runs are scored on (``eval_env``)."""
    from hepn_jax import envs
    if not evaluation:
        return envs.make(config.task, num_agents=config.num_agents, **config.env)
    try:
        return envs.make(config.task, num_agents=config.num_agents,
                         **{**config.env, **config.eval_env})
    except ConfigError as e:
        raise ConfigError(f"eval_env: {e}") from None


def build_policy(config: TrainConfig):
    from hepn_jax import nets
    return nets.make(config.method, **config.net)


def build_critic(config: TrainConfig):
    from hepn_jax import nets
    return nets.make_critic(**{"per_agent": config.credit == "agent",
                               "noise_gain": config.credit == "counterfactual", **config.critic})


@dataclasses.dataclass(frozen=True)
class Trainer:
    """Compiled-once training functions of one static config (build with :func:`make_train`).

    ``init(key, hparams) -> RunnerState``; ``update_chunk(state, hparams) -> (state, metrics)``
    with metrics stacked over ``config.chunk`` updates; ``train(key, hparams) -> (state,
    metrics)`` over ``config.num_updates``; ``evaluate(actor_params, key) -> dict`` runs
    deterministic (mean-action) episodes. ``hparams`` is a dict of float32 scalars
    (:meth:`HParams.as_arrays`). All pure, none jitted here (callers jit or vmap them).
    """

    config: TrainConfig
    env: Any
    wrapper: Any
    policy: Any
    critic: Any
    views: Any          # train.views: how the losses see a sample (ESP: group copies)
    teacher: Any = None  # train.imitation.make_teacher, with TrainConfig.teacher
    eval_env: Any = None  # the env evaluation scores on (TrainConfig.eval_env; None: env)

    @property
    def task_env(self):
        """The env runs are scored on: ``eval_env``, else the training env."""
        return self.env if self.eval_env is None else self.eval_env

    # --- setup ---------------------------------------------------------------------------------
    def init(self, key, hparams) -> RunnerState:
        del hparams
        c = self.config
        k_actor, k_critic, k_env, k_run = jax.random.split(key, 4)
        obs0 = self.env.reset(k_env).obs
        actor_params = self.policy.init(k_actor, obs0)
        critic_params = self.critic.init(k_critic, obs0)
        opt = self._optimiser(1.0, 1.0)                 # the state does not depend on the values
        env_state = self.wrapper.reset(jax.random.split(k_env, c.num_envs))
        z = jnp.zeros((c.num_envs,), jnp.float32)
        return RunnerState(actor_params=actor_params, critic_params=critic_params,
                           actor_opt=opt.init(actor_params), critic_opt=opt.init(critic_params),
                           value_norm=ppo.value_norm_init(), env_state=env_state, key=k_run,
                           update=jnp.zeros((), jnp.int32), ep_return=z, last_return=z, has_return=z,
                           lr_scale=jnp.ones((), jnp.float32))

    # --- rollout -------------------------------------------------------------------------------
    def _critic_b(self, params, obs):
        return _vmap_b(self.critic.apply, (None, 0))(params, obs)

    def _rollout(self, state: RunnerState):
        c = self.config

        def step(carry, _):
            env_state, key, ep_ret, last_ret, has_ret = carry
            key, k_act = jax.random.split(key)
            obs = env_state.obs
            action, log_prob, extras = _vmap_b(self.policy.sample, (None, 0, 0))(
                state.actor_params, obs, jax.random.split(k_act, c.num_envs))
            value = self._critic_b(state.critic_params, obs)
            env_state = self.wrapper.step(env_state, action)
            next_value = self._critic_b(state.critic_params, env_state.info["final_obs"])
            done, trunc = env_state.done, env_state.info["truncation"]
            ep_ret = ep_ret + env_state.reward
            last_ret = jnp.where(done > 0, ep_ret, last_ret)
            has_ret = jnp.maximum(has_ret, done)
            ep_ret = jnp.where(done > 0, 0.0, ep_ret)
            reward = env_state.info["agent_reward"] if c.credit == "agent" else env_state.reward
            if c.team_share:
                n = reward.shape[-1]
                reward = ((1.0 - c.team_share) * reward
                          + c.team_share * env_state.reward[..., None] / n)
            teach = None if self.teacher is None else self.teacher(obs)
            tr = Transition(obs=obs, action=action, log_prob=log_prob, extras=extras, value=value,
                            next_value=next_value, reward=reward, done=done, truncation=trunc,
                            teacher=teach)
            env_means = {k: jnp.mean(v) for k, v in env_state.metrics.items()}
            return (env_state, key, ep_ret, last_ret, has_ret), (tr, env_means)

        carry = (state.env_state, state.key, state.ep_return, state.last_return, state.has_return)
        carry, (traj, env_means) = jax.lax.scan(step, carry, None, length=c.rollout_length)
        env_state, key, ep_ret, last_ret, has_ret = carry
        state = state.replace(env_state=env_state, key=key, ep_return=ep_ret,
                              last_return=last_ret, has_return=has_ret)
        return state, traj, jax.tree.map(jnp.mean, env_means)

    # --- losses --------------------------------------------------------------------------------
    def _loss(self, params, mb, group, hp):
        """PPO's clipped surrogate, entropy bonus and clipped value loss, plus the method's terms
        (:mod:`views`): one scalar for the actor and critic parameters together."""
        actor_params, critic_params = params
        lp, ent, aux = self.views.actor(actor_params, mb, group)         # (G, b, N)
        n_agents = mb.action.shape[-2]
        adv_agents = jnp.broadcast_to(mb.adv.reshape(mb.adv.shape[:1] + (-1,)),
                                      mb.adv.shape[:1] + (n_agents,))   # (b, N) either credit
        pg, clip_frac = ppo.policy_loss(lp, mb.old_log_prob, adv_agents[None], hp["clip_eps"])
        # the policy's change since the rollout: the as-collected copy's KL (element 0 is the
        # identity; ESP's other copies share the behaviour log-prob, so theirs would also measure
        # how far the network is from equivariant, and stop every update once that passes 0.03)
        kl = ppo.approx_kl(lp[0], mb.old_log_prob[0])
        values = self.views.values(critic_params, mb.obs, group)        # (G, b, ...)
        vloss = ppo.value_loss(values, mb.old_value, mb.target[None], hp["value_clip_eps"],
                               self.config.huber_delta)
        actor_extra, critic_extra, extra_m = self.views.losses(actor_params, mb, group, aux,
                                                               adv_agents, values, hp)
        actor_loss = pg - hp["ent_coef"] * ent + actor_extra
        critic_loss = hp["vf_coef"] * vloss + critic_extra
        metrics = {"policy_loss": pg, "entropy": ent, "clip_frac": clip_frac, "approx_kl": kl,
                   "value_loss": vloss, **extra_m}
        if mb.noise is not None:          # counterfactual credit: fit A ~ sum_j g_j . z_j
            gain = _vmap_b(self.critic.gain, (None, 0))(critic_params, mb.obs)
            pred = jnp.sum(gain * mb.noise, axis=(-2, -1))
            gain_loss = jnp.mean(jnp.square(mb.gain_target - pred))
            critic_loss = critic_loss + gain_loss
            metrics["gain_loss"] = gain_loss
        if self.teacher is not None:      # train.imitation: pull the mean towards the teacher
            mean = _vmap_b(self.policy.mean, (None, 0))(actor_params, mb.obs)[0]
            imitation_loss = imitation.imitation_loss(mean, mb.teacher)
            actor_loss = actor_loss + hp["teacher_coef"] * imitation_loss
            metrics["imitation_loss"] = imitation_loss
        return actor_loss + critic_loss, metrics

    # --- one update ----------------------------------------------------------------------------
    def _lr_fraction(self, state: RunnerState):
        """The learning-rate multiplier of ``lr_schedule`` in ``state`` (after its updates)."""
        if self.config.lr_schedule == "constant":
            return jnp.float32(1.0)
        if self.config.lr_schedule == "adaptive":
            return state.lr_scale
        return 1.0 - state.update.astype(jnp.float32) / self.config.num_updates

    def _log_std_cap(self, update):
        """The log-std's upper bound during update ``update`` (0-based): the net's
        ``log_std_max``, falling linearly to ``log_std_end`` in the last update when set."""
        top, end = self.policy.log_std_max, self.config.log_std_end
        if end is None:
            return None
        done = jnp.minimum(update.astype(jnp.float32) + 1.0, self.config.num_updates)
        return top + (end - top) * done / self.config.num_updates

    def _optimiser(self, lr, max_grad_norm) -> optax.GradientTransformation:
        """Clip the gradient's global norm, Adam, step of size ``lr`` (all may be traced)."""
        return optax.chain(optax.clip_by_global_norm(max_grad_norm),
                           optax.scale_by_adam(eps=self.config.adam_eps),
                           optax.scale(-lr))

    def _sgd_step(self, state: RunnerState, stopped, mb, group, hp):
        """One optimiser step on minibatch ``mb``, or none once the KL early stop has fired
        (``stopped``, or this minibatch's KL above 1.5 x ``target_kl``): (state, stopped, metrics)."""
        if self.teacher is not None:
            hp = {**hp, "teacher_coef": hp["teacher_coef"] * imitation.coef_fraction(
                self.config.teacher_schedule, state.update, self.config.num_updates)}
        grads, metrics = jax.grad(self._loss, has_aux=True)(
            (state.actor_params, state.critic_params), mb, group, hp)
        stopped = stopped | ((hp["target_kl"] > 0) & (metrics["approx_kl"] > 1.5 * hp["target_kl"]))
        frac = self._lr_fraction(state)
        actor_opt = self._optimiser(frac * hp["lr"], hp["max_grad_norm"])
        critic_opt = self._optimiser(frac * hp["critic_lr"], hp["max_grad_norm"])
        u_actor, actor_state = actor_opt.update(grads[0], state.actor_opt)
        u_critic, critic_state = critic_opt.update(grads[1], state.critic_opt)
        actor_params = optax.apply_updates(state.actor_params, u_actor)
        actor_params = self.policy.project(actor_params, self._log_std_cap(state.update))
        critic_params = optax.apply_updates(state.critic_params, u_critic)
        metrics = {**metrics, "grad_norm_actor": optax.global_norm(grads[0]),
                   "grad_norm_critic": optax.global_norm(grads[1]),
                   "kl_stopped": stopped.astype(jnp.float32)}
        old = (state.actor_params, state.critic_params, state.actor_opt, state.critic_opt)
        new = (actor_params, critic_params, actor_state, critic_state)
        kept = jax.tree.map(lambda o, n: jnp.where(stopped, o, n), old, new)
        return state.replace(actor_params=kept[0], critic_params=kept[1], actor_opt=kept[2],
                             critic_opt=kept[3]), stopped, metrics

    def update(self, state: RunnerState, hp):
        """One MAPPO update (rollout + GAE + epochs); returns (state, scalar metrics)."""
        c = self.config
        # --- collect: rollout_length steps of num_envs envs
        state, traj, env_means = self._rollout(state)
        # --- advantages: GAE per agent (or per env), value-norm statistics, targets
        vn = state.value_norm
        denorm = (lambda v: ppo.value_norm_denormalize(vn, v)) if c.value_norm else (lambda v: v)
        per_agent = (lambda x: x[..., None]) if c.credit == "agent" else (lambda x: x)
        adv, ret = ppo.gae(traj.reward, denorm(traj.value), denorm(traj.next_value),
                           per_agent(traj.done), per_agent(traj.truncation), hp["gamma"],
                           hp["gae_lambda"])
        if c.value_norm:
            vn = ppo.value_norm_update(vn, ret)
            target = ppo.value_norm_normalize(vn, ret)
        else:
            target = ret
        adv_n = ppo.normalize_advantages(adv) if c.adv_norm else adv
        gain_target = noise = None
        if c.credit == "counterfactual":     # the other agents' noise out of each advantage
            noise = jax.vmap(_vmap_b(self.policy.noise, (None, 0, 0, 0)), (None, 0, 0, 0))(
                state.actor_params, traj.obs, traj.action, traj.extras)           # (T, B, N, n)
            gain = jax.vmap(_vmap_b(self.critic.gain, (None, 0)), (None, 0))(
                state.critic_params, traj.obs)
            gain_target = adv_n
            adv_n = ppo.counterfactual_advantages(adv_n, jnp.sum(gain * noise, axis=-1),
                                                  traj.done, hp["gamma"], hp["gae_lambda"])
            adv_n = ppo.normalize_advantages(adv_n) if c.adv_norm else adv_n
        key, k_perm, k_group = jax.random.split(state.key, 3)
        state = state.replace(key=key, value_norm=vn)
        group = self.views.group(k_group)
        # --- losses' fixed inputs: the batch flattened over steps, old log-probs and values

        flat = lambda x: x.reshape((c.batch_steps,) + x.shape[2:])
        batch = {"obs": traj.obs, "action": traj.action, "extras": traj.extras,
                 "adv": adv_n, "target": target, "teacher": traj.teacher,
                 "gain_target": gain_target, "noise": noise}
        batch = jax.tree.map(flat, batch)
        if group is None:
            old_lp, old_v = flat(traj.log_prob)[None], flat(traj.value)[None]
        else:          # the old log-probs and values of every view (views.GroupCopies)
            old_lp = self.views.old_log_probs(state.actor_params, _MB(**batch),
                                              flat(traj.log_prob), group)
            old_v = self.views.values(state.critic_params, batch["obs"], group)
        batch["old_log_prob"] = jnp.moveaxis(old_lp, 0, 1)    # sample axis first for shuffling
        batch["old_value"] = jnp.moveaxis(old_v, 0, 1)

        # --- update: num_epochs passes over shuffled minibatches, one optimiser step each
        def epoch(carry, k):
            if c.num_minibatches == 1:
                mbs = jax.tree.map(lambda x: x[None], batch)
            else:
                perm = jax.random.permutation(k, c.batch_steps)
                mbs = jax.tree.map(lambda x: x[perm].reshape((c.num_minibatches, c.minibatch_size)
                                                             + x.shape[1:]), batch)

            def minibatch(carry, mb):
                mb = _MB(**{**mb, "old_log_prob": jnp.moveaxis(mb["old_log_prob"], 1, 0),
                            "old_value": jnp.moveaxis(mb["old_value"], 1, 0)})
                st, stopped, metrics = self._sgd_step(*carry, mb, group, hp)
                return (st, stopped), metrics

            return jax.lax.scan(minibatch, carry, mbs)

        (state, _), sgd_metrics = jax.lax.scan(epoch, (state, jnp.zeros((), bool)),
                                               jax.random.split(k_perm, c.num_epochs))
        state = state.replace(update=state.update + 1)
        if c.lr_schedule == "adaptive":      # by the largest KL a minibatch saw before its step
            state = state.replace(lr_scale=ppo.adapt_lr_scale(
                state.lr_scale, jnp.max(sgd_metrics["approx_kl"]), hp["target_kl"]))
        # --- diagnostics
        finished = jnp.sum(state.has_return)
        mean_std = ppo.value_norm_stats(vn)
        metrics = {
            "update": state.update,
            "env_steps": state.update.astype(jnp.float32) * c.batch_steps,
            "episode_return": jnp.where(finished > 0, jnp.sum(state.last_return * state.has_return)
                                        / jnp.maximum(finished, 1.0), jnp.nan),
            "reward_mean": jnp.mean(jnp.sum(traj.reward, axis=-1) if c.credit == "agent"
                                    else traj.reward),
            "episodes_done": jnp.sum(traj.done),
            "adv_mean_raw": jnp.mean(adv),
            "return_mean": jnp.mean(ret),
            "value_norm_mean": mean_std[0], "value_norm_std": mean_std[1],
            "log_std": jnp.asarray(state.actor_params["log_std"], jnp.float32),
            "lr_scale": state.lr_scale,
            "param_norm": jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in
                                       jax.tree.leaves((state.actor_params, state.critic_params)))),
            **jax.tree.map(jnp.mean, sgd_metrics),
            **{f"env/{k}": v for k, v in env_means.items()},
        }
        return state, metrics

    def update_chunk(self, state: RunnerState, hparams):
        return jax.lax.scan(lambda s, _: self.update(s, hparams), state, None,
                            length=self.config.chunk)

    def train(self, key, hparams):
        c = self.config
        state = self.init(key, hparams)
        state, metrics = jax.lax.scan(lambda s, _: self.update_chunk(s, hparams), state, None,
                                      length=c.num_updates // c.chunk)
        return state, jax.tree.map(lambda x: x.reshape((c.num_updates,) + x.shape[2:]), metrics)

    # --- compiled forms, cached per trainer (so every Runner of one config shares them) -------
    @functools.cached_property
    def members_init(self):
        """``jit(vmap(init))`` over a leading member axis of keys and hparams."""
        return jax.jit(jax.vmap(self.init))

    @functools.cached_property
    def members_chunk(self):
        """``jit(vmap(update_chunk))`` (no buffer donation: see the report on CPU hangs)."""
        return jax.jit(jax.vmap(self.update_chunk))

    @functools.cached_property
    def members_evaluate(self):
        return jax.jit(jax.vmap(self.evaluate))

    @functools.cached_property
    def members_train(self):
        """``jit(vmap(train))``: the whole sweep as one program."""
        return jax.jit(jax.vmap(self.train))

    # --- evaluation ----------------------------------------------------------------------------
    def evaluate(self, actor_params, key):
        """Deterministic episodes of ``eval_length`` steps on ``eval_envs`` fresh envs.

        Returns ``eval_return`` (team reward summed over the first ``episode_length`` steps, up
        to a termination), the task metrics at ``eval_metric_steps`` and their episode means.
        """
        c = self.config

        def act(obs):
            return _vmap_b(self.policy.mean, (None, 0))(actor_params, obs)[0]

        def sample(obs, k):
            return _vmap_b(self.policy.sample, (None, 0, 0))(
                actor_params, obs, jax.random.split(k, c.eval_envs))[0]

        kw = dict(num_envs=c.eval_envs, length=c.eval_length, horizon=c.episode_length,
                  metric_steps=c.eval_metric_steps)
        k_mean, k_noise = jax.random.split(key)
        out = evaluate_policy(self.task_env, act, k_mean, **kw)
        if c.eval_noise:      # the same episodes' starts, with the training noise
            noisy = evaluate_policy(self.task_env, sample, k_mean, sample_key=k_noise, **kw)
            out.update({f"noisy/{k}": v for k, v in noisy.items()})
        return out


@struct.dataclass
class _MB:
    obs: Any
    action: jax.Array
    extras: Any
    adv: jax.Array
    target: jax.Array
    old_log_prob: Any = None
    old_value: Any = None
    teacher: Any = None
    gain_target: Any = None    # counterfactual credit: the team advantage (b,)
    noise: Any = None          # and the standardised action noise (b, N, n)


def resolve(config: TrainConfig) -> TrainConfig:
    """Fill defaults that depend on the task: every actor and the critic get their
    ``obs_transform`` (default ``nets.OBS_TRANSFORM``) and ``obs_scale`` written out, the scale
    1 / arena_size for ``"linear"`` and 1 (one world unit) for ``"log"`` unless the config sets
    it, so world-unit vectors enter every network at O(1) (the same map for every vector keeps
    the symmetry; nets.api.scale_obs); the actor gets the task's network defaults that the config
    leaves out (``config.TASK_NET_DEFAULTS``: Collection's radial pair term)."""
    from hepn_jax.nets import OBS_TRANSFORM
    from hepn_jax.train.config import task_net_defaults
    config = config.validate()
    config = dataclasses.replace(
        config, net={**task_net_defaults(config.task, config.method), **config.net})
    size = float(build_env(config).config.arena_size)
    for part in ("net", "critic"):
        cfg = getattr(config, part)
        transform = cfg.get("obs_transform", OBS_TRANSFORM)
        scale = cfg.get("obs_scale", 1.0 if transform == "log" else 1.0 / size)
        config = dataclasses.replace(
            config, **{part: {**cfg, "obs_transform": transform, "obs_scale": scale}})
    return config


@functools.lru_cache(maxsize=32)
def make_train(config: TrainConfig) -> Trainer:
    """Validate and :func:`resolve` ``config`` (before any tracing); build its :class:`Trainer`.

    ``Trainer.config`` is the resolved config: save that one with a run.
    """
    config = resolve(config)
    from hepn_jax.envs.wrappers import TrainingWrapper
    env = build_env(config)
    policy = build_policy(config)
    critic = build_critic(config)
    wrapper = TrainingWrapper(env, episode_length=config.episode_length)
    views = make_views(config.method, policy, critic, env.config.dim)
    teacher = (None if config.teacher == "none" else
               imitation.make_teacher(config.task, config.teacher, env.config.k_neighbours))
    eval_env = build_env(config, evaluation=True) if config.eval_env else None
    if eval_env is not None:
        shapes = [jax.tree.map(lambda a: a.shape, jax.eval_shape(e.reset, jax.random.PRNGKey(0)))
                  .obs for e in (env, eval_env)]
        if shapes[0] != shapes[1]:
            raise ConfigError(f"invalid eval_env={config.eval_env!r}; allowed: fields that keep "
                              "the training env's observation shapes")
    return Trainer(config=config, env=env, wrapper=wrapper, policy=policy, critic=critic,
                   views=views, teacher=teacher, eval_env=eval_env)


def check_hparams(hparams) -> dict:
    """HParams (or a dict) -> validated dict of float32 arrays for the compiled functions."""
    if isinstance(hparams, HParams):
        return hparams.validate().as_arrays()
    return HParams.from_dict({k: float(np.asarray(v)) for k, v in hparams.items()}).as_arrays()
