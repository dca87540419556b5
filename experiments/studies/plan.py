"""What every study trains: budgets, seeds, the shared schedule, and one :class:`RunSpec` per run.

A run is one :class:`hepn_jax.train.runner.Runner` folder: one task, one method, one N, all its
seeds (and, for the sensitivity sweep, all its partition coefficients) vmapped as members of one
compiled program. Runs live in a store shared by the studies (``results/runs/<run id>``), so a run
that two studies need (HEPN at N = 10 is in the main comparison, the ablation, the behaviour and the
transfer studies) is trained once; GPN is GraphSAGE, as in the paper ("We use the results of
GraphSAGE here"), so the ablation reuses the GraphSAGE run of the main comparison.

Choices made where the paper is silent (recorded in every study's ``protocol.md``):

* Every method gets the trainer's defaults (``TrainConfig``/``HParams``: the on-policy MAPPO
  reference, 16 envs x 200 steps per update, 10 epochs, 1 minibatch, lr 7e-4) and every network
  its defaults: nothing is tuned for any method. One exception, for consistency only: HEPN and EPN
  keep edge width 32 (``STUDY_NET``), the library default when the studies started (it became 16
  after the ``variants`` study). The HParams are identical for all methods; the
  partition-loss coefficient is fixed a priori at 0.05 (the paper reports that early reward
  drops above 0.05; it has no effect on methods without a partition).
* Budgets: Rendezvous 400k env steps (the paper's 390k convergence checkpoint), 5 seeds;
  Pursuit and Collection 600k env steps (twice the paper's 300k early checkpoint), 3 seeds.
  Sensitivity: 3 seeds per coefficient, early checkpoint at the paper's 150k / 300k. Agent count
  ("at budgets that fit"): 3 seeds, half the main budgets (Rendezvous 200k, Pursuit and
  Collection 300k, the paper's early checkpoint), because at the main budgets the study alone
  would need ~51 h on the 2 cores (N = 30 HEPN trains at ~110 member-env-steps/s); its "converged"
  return is the return at that budget. ``fullbudget`` (beyond these budgets, queued last): HEPN and
  the MLP on Pursuit and Collection at the paper's 2.1M, seeds 0-2. The ``tiny`` scale shrinks
  everything for smoke tests.
"""
from __future__ import annotations

import dataclasses
import os

from hepn_jax.envs import ORIGINAL_RULES, TASKS
from hepn_jax.nets import LEGACY_DEFAULTS
from hepn_jax.train.config import REFERENCE_SCHEDULE, HParams, TrainConfig

MAIN_METHODS = ("hepn", "mlp", "esp", "graphsage", "gcs")
ABLATION_METHODS = ("hepn", "epn", "hpn", "gpn")
COEFS = (0.0, 0.01, 0.05, 0.1, 0.5, 1.0)
AGENT_COUNTS = (5, 15, 20, 30)
LAST_AGENT_COUNTS = (30,)      # queued after every other paper-study run (pipeline.items)
TRANSFER_METHODS = ("hepn", "graphsage")
TRANSFER_COUNTS = (5, 10, 20, 30, 50)
PARTITION_COEF = 0.05
# Network settings every study pins: the library's HEPN/EPN edge width became 16
# after the variants study; the studies keep the 32 that all their finished runs trained with.
STUDY_NET = {"hepn": {"edge_width": 32}, "epn": {"edge_width": 32}}
SCALES = ("paper", "tiny")
# Beyond the paper: HEPN variants, each on seeds 0-2 with the main study's budget and schedule,
# compared with the same seeds of the main HEPN run. name: HEPN net overrides
VARIANTS = {
    "edge16": (("edge_width", 16),),                          # narrower edge MLP: faster
    "paper_egn": (("aggregation", "sum"), ("coord_gate", "none")),   # the paper's EGN form
}
VARIANT_SEEDS = (0, 1, 2)
# Beyond the CPU budgets above: HEPN and the MLP at the paper's full budget on the two tasks
# where the main study stops at 600k (Rendezvous's main runs already have it). Queued last; the
# device script (experiments/device_runs.py) trains the same runs, under the same run ids.
FULLBUDGET_METHODS = ("hepn", "mlp")
FULLBUDGET_TASKS = ("pursuit", "collection")
ALIASES = {"gpn": "graphsage"}          # the paper's GPN row is its GraphSAGE run

# the paper's early / convergence checkpoints (Sec. 5.3), env steps
PAPER_CHECKPOINTS = {"rendezvous": (150_000, 390_000), "pursuit": (300_000, 2_100_000),
                     "collection": (300_000, 2_100_000)}


@dataclasses.dataclass(frozen=True)
class Budget:
    total_steps: int
    seeds: tuple
    early_steps: int          # the sensitivity study's early checkpoint


def budget(study: str, task: str, scale: str = "paper") -> Budget:
    """The env-step budget and seeds of ``study`` on ``task`` at ``scale``."""
    if scale not in SCALES:
        raise ValueError(f"invalid config: scale={scale!r}; allowed: {' | '.join(SCALES)}")
    if task not in TASKS:
        raise ValueError(f"invalid config: task={task!r}; allowed: {' | '.join(TASKS)}")
    if scale == "tiny":
        return Budget(total_steps=160, seeds=(0, 1), early_steps=80)
    rendezvous = task == "rendezvous"
    steps = 400_000 if rendezvous else 600_000
    early = PAPER_CHECKPOINTS[task][0]
    if study in ("main", "ablation", "behaviour", "transfer"):
        return Budget(steps, (0, 1, 2, 3, 4) if rendezvous else (0, 1, 2), early)
    if study == "sensitivity":
        return Budget(steps, (0, 1, 2), early)
    if study == "agents":         # half the main budget: 15 methods x N cells must fit
        return Budget(steps // 2, (0, 1, 2), early)
    if study == "variants":
        return Budget(steps, VARIANT_SEEDS, early)
    if study == "fullbudget":      # the paper's convergence checkpoint (Rendezvous: main's 400k)
        return Budget(steps if rendezvous else PAPER_CHECKPOINTS[task][1], (0, 1, 2), early)
    raise ValueError(f"invalid config: study={study!r}; allowed: a training study")


# These studies ran before the library's learning defaults changed; they keep that setup (the
# MAPPO reference schedule, the original task rules, the unbounded log-std, unscaled inputs but
# HEPN/EPN/HPN's x_scale = 1 / arena_size), so their runs resume and re-evaluate as trained.
OLD_NET = dict(LEGACY_DEFAULTS[2]["*"])
OLD_X_SCALE = {"hepn": 0.02, "epn": 0.02, "hpn": 0.02}


def base_config(task: str, method: str, num_agents: int, total_steps: int,
                scale: str = "paper") -> TrainConfig:
    """The schedule every method shares (the old setup plus evaluation/checkpoint cadence)."""
    common = dict(task=task, method=method, num_agents=num_agents, total_steps=total_steps,
                  eval_every=10, eval_envs=16, eval_length=300, eval_metric_steps=(50, 100, 200),
                  checkpoint_every=5, keep_checkpoints=1, **REFERENCE_SCHEDULE["config"],
                  env=dict(ORIGINAL_RULES[task]), critic={"obs_scale": 1.0}, eval_noise=False)
    if scale == "tiny":
        common.update(num_envs=4, rollout_length=20, episode_length=20, num_epochs=2,
                      eval_every=2, eval_envs=2, eval_length=30, eval_metric_steps=(5, 10, 20),
                      checkpoint_every=2, chunk_updates=2)
    net = {**OLD_NET, **({"x_scale": OLD_X_SCALE[method]} if method in OLD_X_SCALE else {}),
           **STUDY_NET.get(method, {})}
    return TrainConfig(net=net, **common).validate()


def base_hparams(**overrides) -> HParams:
    return HParams(partition_coef=PARTITION_COEF, **{**REFERENCE_SCHEDULE["hparams"], **overrides}
                   ).validate()


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One Runner folder: task, method, N, seeds (x coefficients for a sweep), budget."""

    task: str
    method: str
    num_agents: int
    seeds: tuple
    total_steps: int
    scale: str = "paper"
    coefs: tuple = ()             # non-empty: a partition-coefficient sweep (coefficient-major)
    variant: str = ""             # non-empty: a named variant (study 'variants')
    net: tuple = ()               # ((field, value), ...) network overrides of the variant

    @property
    def run_id(self) -> str:
        steps = f"{self.total_steps // 1000}k" if self.total_steps >= 1000 else f"{self.total_steps}"
        rid = f"{self.task}-{self.method}-N{self.num_agents}-{steps}-s{len(self.seeds)}"
        if len(self.seeds) == 1:
            rid += f"-seed{self.seeds[0]}"
        if self.coefs:
            rid += "-sweep" + "_".join(f"{c:g}" for c in self.coefs)
        if self.variant:
            rid += f"-{self.variant}"
        return rid + ("-tiny" if self.scale == "tiny" else "")

    def config(self) -> TrainConfig:
        cfg = base_config(self.task, self.method, self.num_agents, self.total_steps, self.scale)
        if self.net:
            cfg = dataclasses.replace(cfg, net={**cfg.net, **dict(self.net)}).validate()
        return cfg

    def members(self):
        """[(seed, HParams)]: seeds, or coefficient-major seeds x coefficients for a sweep."""
        if not self.coefs:
            hp = base_hparams()
            return [(s, hp) for s in self.seeds]
        return [(s, dataclasses.replace(base_hparams(), partition_coef=float(c)).validate())
                for c in self.coefs for s in self.seeds]

    def directory(self, root: str) -> str:
        return os.path.join(root, "runs", self.run_id)


def _spec(study, task, method, n, scale, coefs=(), seeds=None, variant=""):
    b = budget(study, task, scale)
    return RunSpec(task=task, method=ALIASES.get(method, method), num_agents=n,
                   seeds=tuple(seeds) if seeds is not None else b.seeds,
                   total_steps=b.total_steps, scale=scale, coefs=tuple(coefs), variant=variant,
                   net=VARIANTS[variant] if variant else ())


# At N = 30 the EGN edge tensors (N x N per graph) of 3 vmapped seeds need ~20 GB in one
# program (measured 3.8 GB for 5 seeds at N = 10); such runs train one seed per program.
SPLIT_SEEDS_FROM_N = 30


def _n(n: int, scale: str) -> int:
    """Tiny scale keeps N small (compile and run time) but distinct per count."""
    return n if scale == "paper" else {5: 4, 10: 5, 15: 6, 20: 7, 30: 8, 50: 9}.get(n, n)


def runs_for(study: str, tasks=TASKS, scale: str = "paper") -> list[tuple[str, RunSpec]]:
    """[(row label, RunSpec)] the training part of ``study`` needs, in run order."""
    out = []
    for task in tasks:
        if study == "main":
            out += [(m, _spec("main", task, m, _n(10, scale), scale)) for m in MAIN_METHODS]
        elif study == "ablation":
            out += [(m, _spec("ablation", task, m, _n(10, scale), scale)) for m in ABLATION_METHODS]
        elif study == "sensitivity":
            out.append(("hepn", _spec("sensitivity", task, "hepn", _n(10, scale), scale, COEFS)))
        elif study == "agents":
            pass
        elif study == "variants":
            out += [(v, _spec("variants", task, "hepn", _n(10, scale), scale, variant=v))
                    for v in VARIANTS]
        elif study == "fullbudget":
            if task in FULLBUDGET_TASKS:
                out += [(m, _spec("fullbudget", task, m, _n(10, scale), scale))
                        for m in FULLBUDGET_METHODS]
        elif study in ("behaviour",):
            out += [(m, _spec("main", task, m, _n(10, scale), scale)) for m in MAIN_METHODS]
        elif study == "transfer":
            out += [(m, _spec("main", task, m, _n(10, scale), scale)) for m in TRANSFER_METHODS]
        else:
            raise ValueError(f"invalid config: study={study!r}; allowed: main | ablation | "
                             "sensitivity | agents | behaviour | transfer | variants | fullbudget")
    if study == "agents":        # every task at one N before the next N: N = 30 runs come last
        for n in AGENT_COUNTS:
            for task in tasks:
                for m in MAIN_METHODS:
                    if n >= SPLIT_SEEDS_FROM_N:
                        out += [(m, _spec("agents", task, m, _n(n, scale), scale, seeds=(s,)))
                                for s in budget("agents", task, scale).seeds]
                    else:
                        out.append((m, _spec("agents", task, m, _n(n, scale), scale)))
    return out


def transfer_counts(scale: str) -> tuple:
    return tuple(_n(n, scale) for n in TRANSFER_COUNTS)
