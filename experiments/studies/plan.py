"""The old-setup studies as data: what each trains, at which budget and seeds, in which order.

A run is one :class:`hepn_jax.train.runner.Runner` folder (``results/runs/<run id>``): one task,
one method, one N, all its seeds (and, for the sensitivity sweep, all its partition coefficients,
coefficient-major) vmapped as members of one compiled program. A run that several studies need is
one folder: HEPN at N = 10 is in main, ablation, behaviour and transfer; the paper's GPN row is
the GraphSAGE run ("We use the results of GraphSAGE here"). Behaviour and transfer train nothing
of their own: they evaluate the main runs.

Choices made where the paper is silent (each study's ``protocol.md`` has the exact configs):
every method of a study gets the same budget, seeds, schedule and hyper-parameters (the MAPPO
reference schedule, nothing tuned; partition-loss coefficient fixed a priori at 0.05, no effect
on methods without a partition) and its network defaults of that time, except that HEPN and EPN
keep edge width 32 (``STUDY_NET``). Budgets are in ``BUDGETS``: Rendezvous 400k env steps (the
paper's 390k convergence checkpoint) on 5 seeds, Pursuit and Collection 600k on 3; the agent-count
study half of that; ``fullbudget`` the main runs of HEPN and the MLP at the paper's 2.1M. Runs at
N >= 30 train one seed per program (memory). The ``tiny`` scale shrinks everything for smoke tests.
"""
from __future__ import annotations

import dataclasses
import os

from hepn_jax.envs import ORIGINAL_RULES, TASKS
from hepn_jax.nets import LEGACY_DEFAULTS
from hepn_jax.train.config import REFERENCE_SCHEDULE, HParams, TrainConfig, legacy_task_defaults

MAIN_METHODS = ("hepn", "mlp", "esp", "graphsage", "gcs")
ABLATION_METHODS = ("hepn", "epn", "hpn", "gpn")
TRANSFER_METHODS = ("hepn", "graphsage")
FULLBUDGET_METHODS = ("hepn", "mlp")
FULLBUDGET_TASKS = ("pursuit", "collection")     # Rendezvous's main runs have the paper's budget
COEFS = (0.0, 0.01, 0.05, 0.1, 0.5, 1.0)
AGENT_COUNTS = (5, 15, 20, 30)
TRANSFER_COUNTS = (5, 10, 20, 30, 50)
PARTITION_COEF = 0.05
ALIASES = {"gpn": "graphsage"}
STUDY_NET = {"hepn": {"edge_width": 32}, "epn": {"edge_width": 32}}
# HEPN variants (beyond the paper): name -> HEPN net overrides, on the main budget, seeds 0-2
VARIANTS = {"edge16": (("edge_width", 16),),
            "paper_egn": (("aggregation", "sum"), ("coord_gate", "none"))}
SPLIT_SEEDS_FROM_N = 30    # 3 vmapped seeds of N = 30 EGN edge tensors need ~20 GB
SCALES = ("paper", "tiny")
PAPER_CHECKPOINTS = {"rendezvous": (150_000, 390_000), "pursuit": (300_000, 2_100_000),
                     "collection": (300_000, 2_100_000)}       # early / convergence, Sec. 5.3

_R5, _S3 = (0, 1, 2, 3, 4), (0, 1, 2)
BUDGETS = {   # budget name -> task -> (env steps per seed, seeds)
    "main": {"rendezvous": (400_000, _R5), "pursuit": (600_000, _S3), "collection": (600_000, _S3)},
    "three": {"rendezvous": (400_000, _S3), "pursuit": (600_000, _S3), "collection": (600_000, _S3)},
    "half": {"rendezvous": (200_000, _S3), "pursuit": (300_000, _S3), "collection": (300_000, _S3)},
    "paper": {"rendezvous": (400_000, _S3), "pursuit": (2_100_000, _S3),
              "collection": (2_100_000, _S3)},
}
# study -> what it trains: methods x N (x coefficients | variants) under one budget, on `on`
# tasks (default: every task); `tasks` = the tasks its command covers by default
STUDIES = {
    "main": dict(methods=MAIN_METHODS, counts=(10,), budget="main"),
    "ablation": dict(methods=ABLATION_METHODS, counts=(10,), budget="main"),
    "sensitivity": dict(methods=("hepn",), counts=(10,), budget="three", coefs=COEFS),
    "agents": dict(methods=MAIN_METHODS, counts=AGENT_COUNTS, budget="half"),
    "behaviour": dict(methods=MAIN_METHODS, counts=(10,), budget="main"),
    "transfer": dict(methods=TRANSFER_METHODS, counts=(10,), budget="main"),
    "variants": dict(methods=("hepn",), counts=(10,), budget="three", variants=tuple(VARIANTS),
                     tasks=("rendezvous",)),
    "fullbudget": dict(methods=FULLBUDGET_METHODS, counts=(10,), budget="paper",
                       on=FULLBUDGET_TASKS, tasks=FULLBUDGET_TASKS),
}
# the whole queue: (study, task, N or None for all of its N); N = 30 after every other study
ORDER = [("main", "rendezvous", None), ("ablation", "rendezvous", None),
         ("main", "pursuit", None), ("main", "collection", None),
         ("ablation", "pursuit", None), ("ablation", "collection", None),
         ("variants", "rendezvous", None), ("sensitivity", "rendezvous", None),
         *[("agents", t, n) for n in AGENT_COUNTS[:-1] for t in TASKS],
         ("sensitivity", "pursuit", None), ("sensitivity", "collection", None),
         *[("agents", t, AGENT_COUNTS[-1]) for t in TASKS],
         ("fullbudget", "pursuit", None), ("fullbudget", "collection", None)]

# The old setup's network inputs, kept so their runs resume and re-evaluate as trained
OLD_NET = dict(LEGACY_DEFAULTS[2]["*"])
OLD_X_SCALE = {"hepn": 0.02, "epn": 0.02, "hpn": 0.02}


@dataclasses.dataclass(frozen=True)
class Budget:
    total_steps: int
    seeds: tuple
    early_steps: int          # the sensitivity study's early checkpoint


def _check(study: str, task: str, scale: str) -> None:
    for name, value, allowed in (("study", study, STUDIES), ("task", task, TASKS),
                                 ("scale", scale, SCALES)):
        if value not in allowed:
            raise ValueError(f"invalid config: {name}={value!r}; allowed: {' | '.join(allowed)}")


def budget(study: str, task: str, scale: str = "paper") -> Budget:
    """The env-step budget and seeds of ``study`` on ``task`` at ``scale``."""
    _check(study, task, scale)
    if scale == "tiny":
        return Budget(160, (0, 1), 80)
    steps, seeds = BUDGETS[STUDIES[study]["budget"]][task]
    if study == "variants":
        seeds = _S3
    return Budget(steps, seeds, PAPER_CHECKPOINTS[task][0])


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
    net = {**OLD_NET, **legacy_task_defaults(task, method, 1)["net"],
           **({"x_scale": OLD_X_SCALE[method]} if method in OLD_X_SCALE else {}),
           **STUDY_NET.get(method, {})}
    return TrainConfig(net=net, **common).validate()


def base_hparams(**overrides) -> HParams:
    return HParams(**{"partition_coef": PARTITION_COEF, **REFERENCE_SCHEDULE["hparams"],
                      **overrides}).validate()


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
    variant: str = ""             # non-empty: a named HEPN variant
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
            return [(s, base_hparams()) for s in self.seeds]
        return [(s, base_hparams(partition_coef=float(c))) for c in self.coefs for s in self.seeds]

    def directory(self, root: str) -> str:
        return os.path.join(root, "runs", self.run_id)


def n_at(n: int, scale: str) -> int:
    """Tiny scale keeps N small (compile and run time) but distinct per count."""
    return n if scale == "paper" else {5: 4, 10: 5, 15: 6, 20: 7, 30: 8, 50: 9}.get(n, n)


def runs_for(study: str, tasks=TASKS, scale: str = "paper", counts=None) -> list[tuple[str, RunSpec]]:
    """[(row label, RunSpec)] of ``study`` on ``tasks``, every task at one N before the next."""
    if study not in STUDIES:
        _check(study, TASKS[0], scale)
    s = STUDIES[study]
    out = []
    for n in counts or s["counts"]:
        for task in (t for t in tasks if t in s.get("on", TASKS)):
            b = budget(study, task, scale)
            for m in s["methods"]:
                for variant in s.get("variants", ("",)):
                    seeds = [(x,) for x in b.seeds] if n >= SPLIT_SEEDS_FROM_N else [b.seeds]
                    out += [(variant or m, RunSpec(
                        task, ALIASES.get(m, m), n_at(n, scale), sd, b.total_steps, scale,
                        s.get("coefs", ()), variant, VARIANTS.get(variant, ()))) for sd in seeds]
    return out


def default_tasks(study: str) -> list[str]:
    return list(STUDIES.get(study, {}).get("tasks", TASKS))


def queue(study: str = "all", tasks=TASKS, scale: str = "paper") -> list[tuple[str, RunSpec]]:
    """[(study, RunSpec)]: the distinct runs of ``study`` ('all': every study, ``ORDER``) on
    ``tasks``, each once, where it is first needed."""
    stages = ([(s, t, n) for s, t, n in ORDER if t in tasks] if study == "all"
              else [(study, None, None)])
    out, seen = [], set()
    for s, task, n in stages:
        for _, spec in runs_for(s, [task] if task else tasks, scale, (n,) if n else None):
            if spec.run_id not in seen:
                seen.add(spec.run_id)
                out.append((s, spec))
    return out


def transfer_counts(scale: str) -> tuple:
    return tuple(n_at(n, scale) for n in TRANSFER_COUNTS)
