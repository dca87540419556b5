"""Typed training configuration: the static :class:`TrainConfig` and the traced :class:`HParams`.

``TrainConfig`` fixes everything that decides a shape or a code path (task, method, number of
agents, batch sizes, schedule); changing it recompiles. ``HParams`` holds the scalars the compiled
program takes as inputs (learning rate, loss coefficients, ...), so one program serves a vmapped
sweep over them. Both validate before anything is traced and round-trip through JSON.

The defaults are continuous-control PPO for these tasks, one set for every method (chosen as
docs/hepn.md, "Training defaults", describes): per-agent credit, 16 envs x 50-step rollouts per
update (800 env steps), 5 epochs x 4 minibatches, Adam (eps 1e-5) at lr 5e-4 for actor and
critic, no entropy bonus (the log-std is bounded instead, see ``nets.api``), clip 0.2, a KL early
stop at 1.5 x 0.02, Huber value loss (delta 10) with value clipping, value and advantage
normalisation, grad-norm clip 10, gamma 0.99, lambda 0.95, 200-step episodes, every observation
vector mapped to unit(v) log(1 + |v|) (``nets.OBS_TRANSFORM``).
The original MAPPO-reference schedule (Yu et al. 2022: 16 envs x 200 steps, 10 epochs,
1 minibatch, lr 7e-4, entropy 0.01, team credit) is :data:`REFERENCE_SCHEDULE`.
"""
from __future__ import annotations

import dataclasses
import json
import math

# The task and method names are defined once, by their registries (re-exported here).
from hepn_jax.envs import TASKS
from hepn_jax.errors import fail
from hepn_jax.nets import METHODS

LR_SCHEDULES = ("constant", "linear", "adaptive")
CREDITS = ("agent", "team", "counterfactual")
HIERARCHICAL = ("hepn", "hpn")          # methods with K clusters (K < N)
CLUSTER_KEYS = ("num_clusters",)        # the net-config name(s) of K


_fail = fail                      # modules and tests import it under this name


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration (hashable; every field is a shape or a code path)."""

    task: str = "rendezvous"
    method: str = "hepn"
    num_agents: int = 10
    env: dict = dataclasses.field(default_factory=dict)      # extra kwargs of envs.make
    # env fields that replace env's in evaluation, the references and the exported task, so a
    # run can train on another distribution than the task it is scored on ({}: the same env)
    eval_env: dict = dataclasses.field(default_factory=dict)
    net: dict = dataclasses.field(default_factory=dict)      # extra kwargs of nets.make
    critic: dict = dataclasses.field(default_factory=dict)   # extra kwargs of nets.make_critic
    num_envs: int = 16
    rollout_length: int = 50
    episode_length: int = 200
    num_epochs: int = 5
    num_minibatches: int = 4
    total_steps: int = 64_000         # env steps (one env step = N agent steps); quick default
    # "constant" | "linear" (decay to 0 at num_updates) | "adaptive": both rates scaled after each
    # update by the KL it reached (train.ppo.adapt_lr_scale; needs target_kl > 0)
    lr_schedule: str = "constant"
    # The policy's log-std cap falls linearly from the net's log_std_max to this at the last
    # update (None: the cap stays), so the final policy acts with little noise and its mean
    # action, which evaluation applies, is what it trained (docs/hepn.md, "Policy distribution")
    log_std_end: float | None = None
    # "agent": every agent's advantage comes from its own share of the team reward and its own
    # critic value (docs/hepn.md, "Credit assignment"); "team": the team reward for all agents;
    # "counterfactual": the team reward, each agent's advantage without the other agents' action
    # noise as far as the critic predicts it (train.ppo.counterfactual_advantages)
    credit: str = "agent"
    # "agent" credit only: each agent's reward is (1 - team_share) * its own share
    # + team_share * team reward / N (0: its own share; 1: the team reward split equally)
    team_share: float = 0.0
    # a reference controller of the task to imitate on the learner's states ("none": pure RL;
    # train.imitation): the actor loss gains HParams.teacher_coef * |mu - a_teacher|^2
    teacher: str = "none"
    teacher_schedule: str = "constant"    # "constant" | "linear" (falls to 0 at num_updates)
    chunk_updates: int = 5            # updates per jitted call of the host loop
    value_norm: bool = True
    adv_norm: bool = True
    huber_delta: float = 10.0
    adam_eps: float = 1e-5
    eval_every: int = 40              # updates between evaluations (rounded to whole chunks)
    eval_envs: int = 8
    eval_length: int = 300            # behaviour evaluation runs 300 steps
    eval_noise: bool = True           # also evaluate with the training noise ("noisy/..." keys)
    eval_metric_steps: tuple = (50, 100, 200)
    checkpoint_every: int = 40        # updates between checkpoints (rounded to whole chunks)
    keep_checkpoints: int = 2

    # --- derived sizes --------------------------------------------------------------------------
    @property
    def batch_steps(self) -> int:
        """Env steps per update."""
        return self.num_envs * self.rollout_length

    @property
    def minibatch_size(self) -> int:
        """Env steps (each with its N agents) per minibatch."""
        return self.batch_steps // self.num_minibatches

    @property
    def num_updates(self) -> int:
        """Updates: total_steps / batch_steps, rounded up to whole chunks."""
        u = max(1, math.ceil(self.total_steps / self.batch_steps))
        c = self.chunk
        return c * math.ceil(u / c)

    @property
    def chunk(self) -> int:
        u = max(1, math.ceil(self.total_steps / self.batch_steps))
        return min(self.chunk_updates, u)

    @property
    def num_clusters(self):
        """K of a hierarchical method: the net config's value, else the network default."""
        for k in CLUSTER_KEYS:
            if k in self.net:
                return self.net[k]
        if self.method not in HIERARCHICAL:
            return None
        from hepn_jax import nets
        return nets.defaults(self.method).get(CLUSTER_KEYS[0])

    def validate(self) -> "TrainConfig":
        if self.task not in TASKS:
            _fail("task", self.task, " | ".join(TASKS))
        if self.method not in METHODS:
            _fail("method", self.method, " | ".join(METHODS))
        if not _is_int(self.num_agents) or self.num_agents < 2:
            _fail("num_agents", self.num_agents, "an integer >= 2")
        for name in ("num_envs", "rollout_length", "episode_length", "num_epochs",
                     "num_minibatches", "total_steps", "chunk_updates", "eval_every", "eval_envs",
                     "eval_length", "checkpoint_every", "keep_checkpoints"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                _fail(name, getattr(self, name), "an integer >= 1")
        for name in ("env", "eval_env", "net", "critic"):
            if not isinstance(getattr(self, name), dict):
                _fail(name, getattr(self, name), "a dict of keyword arguments")
        if self.batch_steps % self.num_minibatches:
            _fail("num_minibatches", self.num_minibatches,
                  f"a divisor of num_envs * rollout_length = {self.batch_steps}")
        k = self.num_clusters
        if self.method in HIERARCHICAL and k is not None and (not _is_int(k) or not 1 <= k < self.num_agents):
            _fail("net.num_clusters", k, f"an integer with 1 <= K < num_agents = {self.num_agents}")
        if self.credit not in CREDITS:
            _fail("credit", self.credit, " | ".join(CREDITS))
        if not (isinstance(self.team_share, (int, float)) and 0.0 <= self.team_share <= 1.0):
            _fail("team_share", self.team_share, "a number in [0, 1]")
        if "noise_gain" in self.critic:
            _fail("critic.noise_gain", self.critic["noise_gain"],
                  'left out (credit="counterfactual" sets it)')
        if self.team_share and self.credit != "agent":
            _fail("team_share", self.team_share, '0 unless credit="agent"')
        from hepn_jax.train import imitation
        if self.teacher != "none" and self.teacher not in imitation.teachers(self.task):
            _fail("teacher", self.teacher,
                  " | ".join(("none",) + imitation.teachers(self.task)) + f" (task {self.task!r})")
        if self.teacher_schedule not in imitation.SCHEDULES:
            _fail("teacher_schedule", self.teacher_schedule, " | ".join(imitation.SCHEDULES))
        if self.lr_schedule not in LR_SCHEDULES:
            _fail("lr_schedule", self.lr_schedule, " | ".join(LR_SCHEDULES))
        if self.log_std_end is not None and not (isinstance(self.log_std_end, (int, float))
                                                 and math.isfinite(self.log_std_end)):
            _fail("log_std_end", self.log_std_end, "null or a finite number")
        if not isinstance(self.eval_noise, bool):
            _fail("eval_noise", self.eval_noise, "true | false")
        if not self.huber_delta > 0:
            _fail("huber_delta", self.huber_delta, "a number > 0")
        if not self.adam_eps > 0:
            _fail("adam_eps", self.adam_eps, "a number > 0")
        steps = tuple(self.eval_metric_steps)
        if any((not _is_int(s)) or s < 1 or s > self.eval_length for s in steps):
            _fail("eval_metric_steps", steps, f"integers in [1, eval_length={self.eval_length}]")
        return self

    # --- JSON ---------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["eval_metric_steps"] = list(self.eval_metric_steps)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            _fail("TrainConfig keys", unknown, ", ".join(sorted(names)))
        d = dict(d)
        if "eval_metric_steps" in d:
            d["eval_metric_steps"] = tuple(d["eval_metric_steps"])
        return cls(**d).validate()

    def __hash__(self):  # dict fields: hash the JSON form so a config can key a compile cache
        return hash(json.dumps(self.to_dict(), sort_keys=True, default=str))


@dataclasses.dataclass(frozen=True)
class HParams:
    """Traced training scalars: inputs of the compiled program (vmappable in a sweep)."""

    lr: float = 5e-4
    critic_lr: float = 5e-4
    ent_coef: float = 0.0
    vf_coef: float = 1.0
    clip_eps: float = 0.2
    value_clip_eps: float = 0.2
    max_grad_norm: float = 10.0
    gamma: float = 0.99
    gae_lambda: float = 0.95
    partition_coef: float = 0.0      # HEPN/EPN/HPN partition loss beta (paper Fig. 5 sweeps it)
    esp_coef: float = 0.1            # ESP symmetry-consistency weight
    gcs_coef: float = 1.0            # GCS generator score-function weight
    gcs_acyclic_coef: float = 1.0    # GCS acyclicity penalty weight (when the generator uses one)
    # KL early stop (as Stable-Baselines3): once a minibatch's approximate KL from the rollout
    # policy exceeds 1.5 x target_kl, that minibatch and the rest of the update take no step
    # (0: never stop; docs/hepn.md, "Training defaults")
    target_kl: float = 0.02
    teacher_coef: float = 1.0        # weight of the imitation loss (only with TrainConfig.teacher)

    def validate(self) -> "HParams":
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                _fail(f.name, v, "a finite number")
            if v < 0:
                _fail(f.name, v, "a number >= 0")
        for name in ("lr", "critic_lr", "clip_eps", "value_clip_eps", "max_grad_norm"):
            if not getattr(self, name) > 0:
                _fail(name, getattr(self, name), "a number > 0")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                _fail(name, getattr(self, name), "a number in [0, 1]")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "HParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            _fail("HParams keys", unknown, ", ".join(sorted(names)))
        return cls(**d).validate()

    def as_arrays(self):
        """A dict of float32 scalars: the traced input of ``train`` / ``update_chunk``."""
        import jax.numpy as jnp
        return {k: jnp.asarray(v, jnp.float32) for k, v in self.to_dict().items()}


# The env-step budget ``hepn-train`` uses when ``--total-steps`` is not given: a run of a few
# minutes on a 2-core laptop CPU with HEPN, long enough to beat doing nothing clearly.
TASK_STEPS = {"rendezvous": 96_000, "pursuit": 160_000, "collection": 160_000}

# The schedule of the on-policy MAPPO reference and of this library's earlier defaults (with the
# original task rules, envs.ORIGINAL_RULES, and nets' format-2 log-std): TrainConfig fields and
# HParams fields.
REFERENCE_SCHEDULE = {
    "config": {"num_envs": 16, "rollout_length": 200, "num_epochs": 10, "num_minibatches": 1,
               "credit": "team"},
    "hparams": {"lr": 7e-4, "critic_lr": 7e-4, "ent_coef": 0.01, "target_kl": 0.0},
}


def save_json(path, config: TrainConfig, hparams: HParams | list, extra: dict | None = None) -> None:
    hp = [h.to_dict() for h in hparams] if isinstance(hparams, (list, tuple)) else hparams.to_dict()
    from hepn_jax import nets
    payload = {"config": config.to_dict(), "hparams": hp, "format": nets.NET_FORMAT, **(extra or {})}
    with open(path, "w") as f:
        json.dump(payload, f, indent=2, sort_keys=True)


# Network defaults that depend on the task, filled in by ``trainer.resolve`` where the config
# leaves them out, for the methods that have the field: on Collection the radial pair term, without
# which no network pushed off one close neighbour (docs/tasks.md, "Collisions").
TASK_NET_DEFAULTS = {"collection": {"pair_term": "radial"}}
# Task defaults that changed with a file format: format -> task -> the env and net values that
# files of that format and older were saved under (5 -> 6: Collection's collision penalty 1 -> 30
# and its pair term; 6 -> 7: its collision margin 0 -> 0.5).
LEGACY_TASK_DEFAULTS = {5: {"collection": {"env": {"collision_penalty": 1.0},
                                           "net": {"pair_term": "none"}}},
                        6: {"collection": {"env": {"collision_margin": 0.0}}}}


def _own_fields(method: str, net: dict) -> dict:
    from hepn_jax import nets
    fields = nets.defaults(method)
    return {k: v for k, v in net.items() if k in fields}


def task_net_defaults(task: str, method: str) -> dict:
    """The network defaults of ``task`` that ``method`` has (:data:`TASK_NET_DEFAULTS`)."""
    return _own_fields(method, TASK_NET_DEFAULTS.get(task, {}))


def legacy_task_defaults(task: str, method: str, file_format: int) -> dict:
    """{"env": ..., "net": ...}: the task defaults a file of ``file_format`` was saved under, where
    they have changed since (:data:`LEGACY_TASK_DEFAULTS`; empty for a current file)."""
    from hepn_jax import nets
    out = {"env": {}, "net": {}}
    for fmt in range(int(file_format), nets.NET_FORMAT):
        changed = LEGACY_TASK_DEFAULTS.get(fmt, {}).get(task, {})
        out["env"].update(changed.get("env", {}))
        out["net"].update(_own_fields(method, changed.get("net", {})))
    return out


# TrainConfig fields newer than some saved files, with the value that reproduces those files.
ADDED_FIELDS = {"log_std_end": None, "teacher": "none", "teacher_schedule": "constant"}
# HParams fields newer than some saved files, likewise
ADDED_HPARAMS = {"target_kl": 0.0, "teacher_coef": 1.0}   # no teacher: any coefficient


def upgrade_config(saved: dict, file_format: int) -> dict:
    """A saved config dict of an older ``format`` with the settings it was trained under filled
    in: the network defaults of that format (:func:`hepn_jax.nets.legacy_defaults`) and, before
    format 3, team credit, no noisy evaluation, unscaled critic inputs, a constant learning rate
    and the original task rules (``envs.ORIGINAL_RULES``), before format 4 linear critic inputs,
    the task defaults of its format (:func:`legacy_task_defaults`); fields added to
    ``TrainConfig`` since
    (``ADDED_FIELDS``) take the value that behaves as before they existed."""
    saved = dict(saved)
    if file_format < 3:
        from hepn_jax.envs import ORIGINAL_RULES
        for key, value in (("eval_noise", False), ("credit", "team"), ("lr_schedule", "constant")):
            saved.setdefault(key, value)
        saved["critic"] = {"obs_scale": 1.0, **saved.get("critic", {})}
        saved["env"] = {**ORIGINAL_RULES.get(saved.get("task", "rendezvous"), {}),
                        **saved.get("env", {})}
    if file_format < 4:                   # the critic's vectors were scaled linearly
        saved["critic"] = {"obs_transform": "linear", **saved.get("critic", {})}
    if "method" in saved:
        from hepn_jax import nets
        saved["net"] = nets.with_legacy_defaults(saved["method"], saved.get("net", {}),
                                                 file_format)
        legacy = legacy_task_defaults(saved.get("task", "rendezvous"), saved["method"], file_format)
        for part in (p for p in ("env", "net") if legacy[p]):
            saved[part] = {**legacy[part], **saved.get(part, {})}
        for key, value in ADDED_FIELDS.items():
            saved.setdefault(key, value)
    return saved


def load_json(path):
    """(TrainConfig, HParams or list of HParams, the whole dict) from a saved ``config.json``;
    a file of an older ``format`` gets the network defaults it was saved under
    (:func:`hepn_jax.nets.legacy_defaults`)."""
    with open(path) as f:
        payload = json.load(f)
    fmt = payload.get("format", 1)
    config = TrainConfig.from_dict(upgrade_config(payload["config"], fmt))
    hp = payload["hparams"]
    upgrade = lambda h: HParams.from_dict({**ADDED_HPARAMS, **h})
    hparams = [upgrade(h) for h in hp] if isinstance(hp, list) else upgrade(hp)
    return config, hparams, payload
