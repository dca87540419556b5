"""Does every method learn every task with the library's defaults? Tuning grid, comparison, targets.

    .venv/bin/python experiments/learning_study.py ladder    # one change at a time, seed 0
    .venv/bin/python experiments/learning_study.py tune      # the learning-rate grid, held-out seed
    .venv/bin/python experiments/learning_study.py compare   # methods x tasks x seeds
    .venv/bin/python experiments/learning_study.py report    # tables -> results/learning/README.md

Every run trains with ``TrainConfig`` / ``HParams`` defaults (N = 10) apart from the fields a
stage sets, through ``hepn-train``'s own code (:class:`hepn_jax.train.runner.Runner`), and is
evaluated with :func:`hepn_jax.train.outcome.write_outcome`: mean actions and training noise on
the same episodes as no action, the scripted controller and (Pursuit) the privileged encirclement.
Each run writes its folder under ``experiments/results/learning/<stage>/`` as it goes; a stage
skips the runs whose ``outcome.json`` exists and resumes an unfinished run from its latest
checkpoint (every 400 updates), so an interrupted stage goes on where it stopped.

* ``ladder``: one change at a time, MLP (HEPN, GCS where named) seed 0: ``LADDER`` against
  the previous defaults (``ladder/``), ``CURRENT_LADDER`` against the current ones on Pursuit
  (``current-ladder/``), and the evader-speed curricula ``CURRICULA`` (:func:`curriculum`).
* ``curricula``: the fine curriculum of today's defaults on seeds ``--first-seed``.. (``--seeds``
  of them), ``CURRICULUM_PROBES`` on the seeds where it failed and the sensing-radius curriculum
  ``SENSE_CURRICULA`` (into ``current-ladder/``).
* ``population``: the fine curriculum for ``POPULATIONS`` (:func:`population`: members trained
  side by side, all continuing after each stage from the one that returns most on the task),
  ``SELECTIONS_BY`` (ranked by captures instead) and ``CONTROLS`` (no exploit step) on seeds
  ``--first-seed``.. (``--seeds`` of them), into ``current-ladder/``.
* ``tune``: every method in ``--methods`` gets the same grid (``--lrs``, actor and critic alike)
  on the held-out seed ``TUNE_SEED`` (never reported in ``compare``), at ``--steps`` per run on
  Collection and Pursuit. The chosen rate is the one with the best mean rank of the
  deterministic evaluation return over the two tasks.
* ``compare``: seeds 0..S-1 at ``--steps`` per run (default: the task's
  ``config.TASK_STEPS``, the budget of ``make train``) with the defaults.
* ``budget``: the same at the paper's budget per task (``PAPER_STEPS``: Rendezvous 400k,
  Pursuit and Collection 2.1M env steps), or ``--steps``, into ``results/learning/budget/``.
  Those runs, and the ``compare`` ones, trained before the KL early stop was a default;
  ``budget-kl`` is the same with it, into ``results/learning/budget-kl/``.
* ``bound``: the paper's budgets with the policy mean bounded radially into the unit ball
  (``mean_bound="tanh"``, ``nets.api.bound_mean``; the default since 2026-12-23, and the other
  stages keep their runs' ``"none"`` through ``STAGE_OVERRIDES``), into
  ``results/learning/bound/``; ``teacher-bound`` is ``teacher`` with it, and ``teacher-pairs``
  that with the radial pair term (``pair_term="radial"``, ``nets.mlp.RadialPairs``; every
  method but HPN), ``teacher-obsring`` ``teacher-bound`` with Pursuit's ring move observed
  (``observe_ring=True``); ``pairs`` is PPO alone with the term and, on the same seeds, without
  (tag ``-plain``), at ``TEACHER_STEPS``.
* ``teacher``: PPO with the imitation of each task's observation-only reference
  (``TEACHERS``, ``train.imitation``) at ``TEACHER_STEPS``, into ``results/learning/teacher/``;
  ``teacher-budget`` the same at ``PAPER_STEPS``; ``teacher-select`` the coefficient grid
  ``TEACHER_GRID`` (MLP, seed 0), which chose ``TEACHER_COEF`` (the best mean rank of the
  deterministic return over Pursuit and Collection; a tie goes to the smaller coefficient),
  then, outside the selection, the seed-0 ``PROBES``; ``teacher-grid`` gives every method in
  ``--methods`` that grid on seed 0, with the settings of its reported runs.
* ``defaults``: today's defaults at ``TEACHER_STEPS`` (on Collection, since 2026-12-24, a
  collision penalty of 30 and the radial pair term, no collision margin; the Collection runs of
  every other stage keep 1 and no term, ``COLLECTION_FORMAT``); ``collision``: the seed-0
  ``COLLISION_PROBES`` of those Collection defaults, which chose the collision margin;
  ``margin``: the defaults with it (0.5, the default since), ``margin-budget`` the same at
  ``PAPER_STEPS``, ``margin-set`` ``margin`` with the critic over the set of agents
  (``SET_CRITIC``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "learning")
TUNE_SEED = 100
TASKS = ("rendezvous", "pursuit", "collection")
PAPER_STEPS = {"rendezvous": 400_000, "pursuit": 2_112_000, "collection": 2_112_000}


def _net(method):
    return {"num_clusters": 3} if method in ("hepn", "hpn") else {}


# the file format of the Collection defaults each stage trained under: 6 (since 2026-12-24: a
# collision penalty of 30, the radial pair term) and 7 (a collision margin of 0.5); every other
# stage keeps format 5's (train.config.LEGACY_TASK_DEFAULTS)
COLLECTION_FORMAT = {"collision": 6, "defaults": 6, "margin": 7, "margin-budget": 7,
                     "margin-set": 7}


def run_one(stage, task, method, seed, steps, hparams=None, tag="", **overrides):
    """Train one run (or read its finished outcome); returns its outcome dict. ``overrides``
    are TrainConfig fields (``env``, ``net`` and ``critic`` dicts merge into the defaults)."""
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.outcome import write_outcome
    from hepn_jax.train.runner import Runner
    name = f"{task}-{method}-s{seed}{tag}"
    folder = os.path.join(OUT, stage, name)
    done = os.path.join(folder, "outcome.json")
    if os.path.exists(done):
        with open(done) as f:
            return json.load(f)
    overrides = dict(overrides)
    if task == "collection":          # the Collection defaults the stage was trained under
        from hepn_jax.train.config import legacy_task_defaults
        old = legacy_task_defaults(task, method, COLLECTION_FORMAT.get(stage, 5))
        overrides.update({part: {**old[part], **overrides.get(part, {})} for part in old})
    fields = {"eval_every": 40, "checkpoint_every": 400, "eval_envs": 32, **overrides,
              "net": {**_net(method), **overrides.get("net", {})}}
    config = TrainConfig(task=task, method=method, num_agents=10, total_steps=steps, **fields)
    hp = HParams(**(hparams or {}))
    t0 = time.time()
    from hepn_jax.train.checkpoint import latest_step
    resume = latest_step(os.path.join(folder, "checkpoints")) is not None   # an interrupted run
    runner = Runner(config, [(seed, hp)], folder, resume=resume, progress=False)
    summary = runner.run()
    wall = time.time() - t0
    write_outcome(runner)
    with open(done) as f:
        out = json.load(f)
    out.update({"wall_s": wall, "steps_per_s": summary["steps_per_s"], "hparams": hp.to_dict(),
                "overrides": overrides})
    with open(done, "w") as f:
        json.dump(out, f, indent=2)
    shutil.rmtree(os.path.join(folder, "checkpoints"), ignore_errors=True)   # finished: no state
    print(f"{stage} {name}: eval {out['policy_eval_return']:.1f} (noisy "
          f"{out['policy_noisy_eval_return']:.1f}, no action {out['no_action_eval_return']:.1f}) "
          f"in {wall:.0f} s", flush=True)
    return out


# The ladder: one change at a time against the previous defaults (64 envs per update, observation
# vectors divided by the arena size), MLP seed 0 unless named. (tag, task, method, env steps,
# TrainConfig overrides, HParams overrides)
PREVIOUS = {"num_envs": 64, "net": {"obs_transform": "linear"}, "critic": {"obs_transform": "linear"}}
LOG = {"net": {"obs_transform": "log"}, "critic": {"obs_transform": "log"}}
LADDER = [
    ("-sense5", "pursuit", "mlp", 160_000, {**PREVIOUS, "env": {"evader_sense_radius": 5.0}}, {}),
    ("-sense10", "pursuit", "mlp", 160_000, {**PREVIOUS, "env": {"evader_sense_radius": 10.0}}, {}),
    ("-speed0.5", "pursuit", "mlp", 160_000, {**PREVIOUS, "env": {"evader_speed": 0.5}}, {}),
    ("-speed0.5-log", "pursuit", "mlp", 160_000, {**PREVIOUS, **LOG, "env": {"evader_speed": 0.5}}, {}),
    ("-speed0.5-envs16", "pursuit", "mlp", 160_000,
     {**PREVIOUS, "num_envs": 16, "env": {"evader_speed": 0.5}}, {}),
    ("-speed0.5-mb16", "pursuit", "mlp", 160_000,
     {**PREVIOUS, "num_minibatches": 16, "env": {"evader_speed": 0.5}}, {}),
    ("-speed0.5-lr2e-3", "pursuit", "mlp", 160_000, {**PREVIOUS, "env": {"evader_speed": 0.5}},
     {"lr": 2e-3, "critic_lr": 2e-3}),
    ("-log", "pursuit", "mlp", 160_000, {**PREVIOUS, **LOG}, {}),
    ("-log-envs16", "pursuit", "mlp", 160_000, {**PREVIOUS, **LOG, "num_envs": 16}, {}),
    ("-std1.5", "collection", "mlp", 160_000,
     {**PREVIOUS, "net": {"obs_transform": "linear", "init_log_std": -1.5, "log_std_max": -1.5}}, {}),
    ("-log", "collection", "mlp", 160_000, {**PREVIOUS, **LOG}, {}),
    ("-log-envs16", "collection", "mlp", 160_000, {**PREVIOUS, **LOG, "num_envs": 16}, {}),
    ("-log", "collection", "hepn", 160_000, {**PREVIOUS, **LOG}, {}),
    ("-log", "rendezvous", "mlp", 96_000, {**PREVIOUS, **LOG}, {}),
    ("-log-envs16", "rendezvous", "mlp", 96_000, {**PREVIOUS, **LOG, "num_envs": 16}, {}),
    ("-log", "rendezvous", "hepn", 96_000, {**PREVIOUS, **LOG}, {}),
]


# The second ladder: one change at a time against the current defaults, Pursuit (seed 0),
# into results/learning/current-ladder/ (the evader-speed curriculum: :func:`curriculum`).
RING_OBS = {"observe_ring": True}
PUSH3 = {"push_coef": 3.0}
CURRENT_LADDER = [
    ("-team", "pursuit", "mlp", 320_000, {"credit": "team"}, {}),
    ("-surround0.5", "pursuit", "mlp", 320_000, {"env": {"surround_coef": 0.5}}, {}),
    ("-cell1", "pursuit", "mlp", 320_000, {"env": {"cell_coef": 1.0}}, {}),
    ("-cell4", "pursuit", "mlp", 320_000, {"env": {"cell_coef": 4.0}}, {}),
    ("-cell1-960k", "pursuit", "mlp", 960_000, {"env": {"cell_coef": 1.0}}, {}),
    ("-cell1", "pursuit", "gcs", 320_000, {"env": {"cell_coef": 1.0}}, {}),
    ("-ring1", "pursuit", "mlp", 320_000, {"env": {"ring_coef": 1.0}}, {}),
    ("-ring3", "pursuit", "mlp", 320_000, {"env": {"ring_coef": 3.0}}, {}),
    ("-obsring", "pursuit", "mlp", 320_000, {"env": RING_OBS}, {}),
    ("-obsring-ring1", "pursuit", "mlp", 320_000, {"env": {**RING_OBS, "ring_coef": 1.0}}, {}),
    ("-obsring-stdmin1", "pursuit", "mlp", 320_000,
     {"env": RING_OBS, "net": {"log_std_min": -1.0}}, {}),
    ("-obsring-team", "pursuit", "mlp", 320_000, {"env": RING_OBS, "credit": "team"}, {}),
    ("-capture50", "pursuit", "mlp", 320_000, {"env": {"capture_reward": 50.0}}, {}),
    ("-obsring-capture50", "pursuit", "mlp", 320_000,
     {"env": {**RING_OBS, "capture_reward": 50.0}}, {}),
    ("-push1", "pursuit", "mlp", 320_000, {"env": {"push_coef": 1.0}}, {}),
    ("-push3", "pursuit", "mlp", 320_000, {"env": {"push_coef": 3.0}}, {}),
    ("-obsring-push3", "pursuit", "mlp", 320_000, {"env": {**RING_OBS, "push_coef": 3.0}}, {}),
    ("-push5", "pursuit", "mlp", 320_000, {"env": {"push_coef": 5.0}}, {}),
    ("-push3-2.1M", "pursuit", "mlp", 2_112_000, {"env": PUSH3}, {}),
    ("-push3-share0.25", "pursuit", "mlp", 320_000, {"env": PUSH3, "team_share": 0.25}, {}),
    ("-team-2.1M", "pursuit", "mlp", 2_112_000, {"credit": "team"}, {}),
    # 4x the envs per update (3,200 env steps): single updates from the cloned ring are mostly
    # gradient noise (experiments/pursuit_update_check.py)
    ("-team-envs64-2.1M", "pursuit", "mlp", 2_112_000, {"credit": "team", "num_envs": 64}, {}),
    ("-push3-envs64-2.1M", "pursuit", "mlp", 2_112_000, {"env": PUSH3, "num_envs": 64}, {}),
    # from scratch the log-std reaches -2.2 by 320k, where the pack that trails the evader is a
    # local optimum of the team objective (pursuit_update_check.py scratch): keep exploring
    ("-stdmin1-2.1M", "pursuit", "mlp", 2_112_000, {"net": {"log_std_min": -1.0}}, {}),
    ("-push3-stdmin1-2.1M", "pursuit", "mlp", 2_112_000,
     {"env": PUSH3, "net": {"log_std_min": -1.0}}, {}),
    ("-collide4", "collection", "mlp", 320_000, {"env": {"collision_penalty": 4.0}}, {}),
    ("-collide10", "collection", "mlp", 320_000, {"env": {"collision_penalty": 10.0}}, {}),
]
# staged runs: name -> (evader speed per stage, env steps per stage, the Pursuit fields of every
# stage, those of the task it is evaluated on, TrainConfig and HParams overrides); one stage at
# speed 2 is a plain run evaluated on another start distribution. The first six ran under the
# defaults of 2026-12-21, which OLD_DEFAULTS pins (no mean bound, no KL early stop).
OLD_DEFAULTS = ({"net": {"mean_bound": "none"}}, {"target_kl": 0.0})
FINE = (0.5, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0)
CURRICULA = {
    "curriculum": ((0.5, 1.0, 1.5, 2.0), 160_000, {}, {}, *OLD_DEFAULTS),
    "curriculum-fine": (FINE, 160_000, {}, {}, *OLD_DEFAULTS),
    "curriculum-obsring": ((0.5, 1.0, 1.5, 2.0), 160_000, RING_OBS, RING_OBS, *OLD_DEFAULTS),
    "ringstart": ((2.0,), 320_000, {"ring_start": 0.5}, {}, *OLD_DEFAULTS),
    "ringstart-obsring": ((2.0,), 320_000, {**RING_OBS, "ring_start": 0.5}, RING_OBS,
                          *OLD_DEFAULTS),
    "ringstart-push3": ((2.0,), 320_000, {"ring_start": 0.5, "push_coef": 3.0}, PUSH3,
                        *OLD_DEFAULTS),
    # today's defaults (the mean bound and the KL early stop)
    "curriculum-now": ((0.5, 1.0, 1.5, 2.0), 160_000, {}, {}, {}, {}),
    "curriculum-fine-now": (FINE, 160_000, {}, {}, {}, {}),
}

# probes of the fine curriculum on the seeds where it failed (notes.md, "what does not rescue
# the fine curriculum"): name -> (seeds, curriculum() keyword arguments); stopped by hand: the
# log-std floor after the stage at speed 1.6, push_coef after 1.4, ring_coef after 1, cell_coef
# after 1.6 (seed 1) and 1.1 (seed 2)
MIXED = {"evader_speed_min": 0.5}        # each episode's evader speed uniform in [0.5, v]


def _team_share_after(speed, share):
    return lambda v: {"team_share": share if v > speed else 0.0}


CURRICULUM_PROBES = {
    "curriculum-fine-std2": ((1,), {"fields": {"net": {"log_std_min": -2.0}}}),
    "curriculum-fine-share1": ((1,), {"stage_fields": _team_share_after(1.0, 1.0)}),
    "curriculum-fine-share0.5": ((1,), {"stage_fields": _team_share_after(1.0, 0.5)}),
    "curriculum-fine-mixed": ((1,), {"env": MIXED, "task_env": {}}),
    "curriculum-fine-mixed-share1": ((1,), {"env": MIXED, "task_env": {},
                                            "stage_fields": _team_share_after(1.0, 1.0)}),
    "curriculum-fine-push3": ((1, 2), {"env": PUSH3, "task_env": {}}),
    # shaping terms with the curriculum, scored on the task's reward
    "curriculum-fine-ring1": ((1,), {"env": {"ring_coef": 1.0}, "task_env": {}}),
    "curriculum-fine-cell1": ((1, 2), {"env": {"cell_coef": 1.0}, "task_env": {}}),
}
# the evader at the task's speed from the start, its sensing radius raised stage by stage from
# 2 (it wakes only when a pursuer is close) to the task's 20: closing in from several sides is
# needed at every stage, where a slow evader is caught by a plain chase
SENSE = (2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0, 20.0, 20.0)
SENSE_CURRICULA = {"curriculum-sense": (SENSE, 160_000)}     # stopped by hand after 4 stages
# the fine curriculum for a population (:func:`population`): name -> (members, env steps per
# member and stage); the population spends what one run of the fine curriculum does
SET_CRITIC = {"inputs": "agents"}      # nets.critic.CriticNet: Deep Sets over the agents
POPULATIONS = {"population4": (4, 40_000)}
# selection on the target itself: the members ranked by captures (ties by return) on 64 task
# starts, where 32 leave one score a standard error of ~8 points; the pick scored on 64 others
SELECTIONS_BY = {"population4-captures": (4, 40_000, {"fitness": "captures", "episodes": 64}),
                 # and only the worse half copy the better half (PBT's truncation selection):
                 # with every member a copy of one, seed 4's members all stayed at 5-16%
                 "population4-truncation": (4, 40_000, {"fitness": "captures", "episodes": 64,
                                                        "truncation": True}),
                 # twice the members on half the env steps each (the same 1.92M in all)
                 "population8-truncation": (8, 20_000, {"fitness": "captures", "episodes": 64,
                                                        "truncation": True}),
                 # the critic as Deep Sets over the agents' observations (the Pursuit rungs)
                 "population4-truncation-set": (4, 40_000, {"fitness": "captures", "episodes": 64,
                                                            "truncation": True,
                                                            "critic": SET_CRITIC})}
# the control: the same members without the exploit step (the final pick still the best member)
CONTROLS = {"population4-noselect": (4, 40_000)}


def population_runs():
    """name -> (members, env steps per member and stage, :func:`population` keywords)."""
    return {**{k: (*v, {}) for k, v in POPULATIONS.items()}, **SELECTIONS_BY,
            **{k: (*v, {"select": False}) for k, v in CONTROLS.items()}}


def curricula(seeds, first_seed):
    """``curriculum-fine-now`` on seeds first_seed.., the probes, and mixed speeds from scratch
    (1.92M env steps, no stages, scored at speed 2)."""
    speeds, steps = CURRICULA["curriculum-fine-now"][:2]
    for seed in range(first_seed, first_seed + seeds):
        curriculum("mlp", speeds, steps, seed=seed, name="curriculum-fine-now")
    for name, (probe_seeds, kw) in CURRICULUM_PROBES.items():
        for seed in probe_seeds:
            curriculum("mlp", speeds, steps, seed=seed, name=name, **kw)
    run_one("current-ladder", "pursuit", "mlp", 1, 1_920_000, tag="-speeds0.5-2-1.9M",
            env=MIXED, eval_env={"evader_speed_min": None})
    for name, (values, steps) in SENSE_CURRICULA.items():
        curriculum("mlp", values, steps, seed=1, name=name, field="evader_sense_radius")


def ladder():
    for tag, task, method, steps, overrides, hparams in LADDER:
        run_one("ladder", task, method, 0, steps, hparams, tag=tag, **overrides)
    for tag, task, method, steps, overrides, hparams in CURRENT_LADDER:
        run_one("current-ladder", task, method, 0, steps, hparams, tag=tag, **overrides)
    for name, (speeds, steps, env, task_env, fields, hparams) in CURRICULA.items():
        curriculum("mlp", speeds, steps, name=name, env=env, task_env=task_env, fields=fields,
                   hparams=hparams)


def curriculum(method, speeds, steps, seed=0, name="curriculum", env=None, task_env=None,
               fields=None, hparams=None, stage_fields=None, field="evader_speed"):
    """Pursuit with the evader's speed (or another Pursuit ``field``) raised stage by stage: each
    stage starts from the previous stage's networks, optimiser and value normaliser (fresh envs
    and schedule); every stage is evaluated at its own setting and on the task (speed 2, sense
    radius 20). ``env``: other Pursuit fields of every
    stage; ``task_env``: those of the task it is evaluated on (default ``env``); ``fields`` and
    ``hparams``: TrainConfig (``net`` merged into the method's) and HParams overrides;
    ``stage_fields(speed)``: more TrainConfig overrides of the stage at that evader speed.
    Rows -> current-ladder/<name>-....json."""
    import jax
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.outcome import write_outcome
    from hepn_jax.train.runner import Runner
    path = os.path.join(OUT, "current-ladder", f"{name}-{method}-s{seed}.json")
    if os.path.exists(path):
        return
    rows, learnt = [], None
    for i, speed in enumerate(speeds):
        folder = os.path.join(OUT, "current-ladder", f"{name}-{method}-s{seed}-stage{i}")
        extra = {**(fields or {}), **(stage_fields(speed) if stage_fields else {})}
        config = TrainConfig(task="pursuit", method=method, num_agents=10, total_steps=steps,
                             eval_envs=32, checkpoint_every=10_000,
                             net={**_net(method), **extra.pop("net", {})},
                             env={**(env or {}), field: speed}, **extra)
        runner = Runner(config, [(seed, HParams(**(hparams or {})))], folder, progress=False)
        if learnt is not None:
            runner.state = runner.state.replace(
                actor_params=learnt.actor_params, critic_params=learnt.critic_params,
                actor_opt=learnt.actor_opt, critic_opt=learnt.critic_opt,
                value_norm=learnt.value_norm)
        runner.run()
        learnt = runner.state
        write_outcome(runner)
        shutil.rmtree(os.path.join(folder, "checkpoints"), ignore_errors=True)   # finished
        with tempfile.TemporaryDirectory() as tmp:     # the same policy at the task's speed
            task = env if task_env is None else task_env
            at_task = Runner(dataclasses.replace(config, env=task or {}),
                             [(seed, HParams(**(hparams or {})))], tmp, progress=False)
            at_task.state = at_task.state.replace(actor_params=learnt.actor_params)
            ev = at_task.evaluate(write=False)[0]
        with open(os.path.join(folder, "outcome.json")) as f:
            out = json.load(f)
        rows.append({"stage": i, field: speed, "env_steps": steps * (i + 1),
                     "captures": out["members"][0]["eval_terminated"],
                     "return": out["policy_eval_return"],
                     "chase_captures": out["references"]["scripted"]["eval_terminated"],
                     "captures_at_task_speed": ev["eval_terminated"],
                     "return_at_task_speed": ev["eval_return"]})
        jax.clear_caches()
        with open(path + ".partial", "w") as f:       # the stages so far, to watch a long run
            json.dump(rows, f, indent=2)
    with open(path, "w") as f:
        json.dump(rows, f, indent=2)
    os.remove(path + ".partial")


def exploit(members, source):
    """The exploit step of population-based training: member j (the leading axis of each leaf
    of ``members``) becomes a copy of member ``source[j]``; an int ``source``: every member
    becomes a copy of that one."""
    import jax
    import numpy as np
    size = jax.tree.leaves(members)[0].shape[0]
    src = np.broadcast_to(np.asarray(source), (size,))
    return jax.tree.map(lambda x: x[src], members)


def ranking(evals, fitness="return"):
    """The members' indices from best to worst by their evaluation dicts: the highest
    ``eval_return``, or with ``fitness="captures"`` the most ``eval_terminated`` and among those
    the highest return."""
    import numpy as np
    returns = [ev["eval_return"] for ev in evals]
    caught = [ev["eval_terminated"] if fitness == "captures" else 0.0 for ev in evals]
    return [int(j) for j in np.lexsort((returns, caught))[::-1]]


def truncation_sources(order):
    """PBT's truncation selection from a ranking (best first): the k-th worst member copies the
    k-th best, for the worse half; the better half continue as they are."""
    src = list(range(len(order)))
    for k in range(len(order) // 2):
        src[order[-1 - k]] = order[k]
    return src


def population(method, speeds, steps, size, seed=0, name="population", select=True,
               fitness="return", episodes=32, truncation=False, critic=None):
    """The evader-speed curriculum for a population of ``size`` members trained side by side
    (one vmapped program per stage, ``steps`` env steps per member and stage, so the population
    spends what one run of ``size * steps`` per stage does). After every stage each member's
    mean actions are evaluated on the task (speed 2) on the same ``episodes`` starts, and every member
    continues from the networks, optimiser and value normaliser of the one with the highest
    return there (the exploit step of population-based training, with the task's return as the
    fitness). The final pick is scored again on as many other starts. ``select=False``: the same
    members without the exploit step (the control; the final pick is still the best member).
    ``fitness="captures"``: members ranked by captures, ties by return; ``episodes``: the task
    starts of each selection and of the final score; ``truncation``: only the worse half copy
    the better half (:func:`truncation_sources`), so two lines survive each selection;
    ``critic``: the critic's fields (``TrainConfig.critic``). Rows -> current-ladder/."""
    import jax
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.outcome import write_outcome
    from hepn_jax.train.runner import Runner
    path = os.path.join(OUT, "current-ladder", f"{name}-{method}-s{seed}.json")
    if os.path.exists(path):
        return
    seeds = [1000 * (seed + 1) + j for j in range(size)]
    rows, learnt, hp = [], None, HParams()
    carried = ("actor_params", "critic_params", "actor_opt", "critic_opt", "value_norm")
    for i, speed in enumerate(speeds):
        folder = os.path.join(OUT, "current-ladder", f"{name}-{method}-s{seed}-stage{i}")
        config = TrainConfig(task="pursuit", method=method, num_agents=10, total_steps=steps,
                             eval_envs=32, checkpoint_every=10_000, net=_net(method),
                             env={"evader_speed": speed}, critic=critic or {})
        runner = Runner(config, [(s, hp) for s in seeds], folder, progress=False)
        if learnt is not None:
            runner.state = runner.state.replace(**learnt)
        runner.run()
        write_outcome(runner)
        shutil.rmtree(os.path.join(folder, "checkpoints"), ignore_errors=True)   # finished
        with tempfile.TemporaryDirectory() as tmp:     # every member on the same task starts
            at_task = Runner(dataclasses.replace(config, env={}, eval_envs=episodes),
                             [(seed, hp)] * size, tmp, progress=False)
            at_task.state = at_task.state.replace(actor_params=runner.state.actor_params)
            task_evals = at_task.evaluate(write=False)
        order = ranking(task_evals, fitness)
        best = order[0]
        learnt = {k: getattr(runner.state, k) for k in carried}
        if select:                    # the exploit step; the control keeps every member its own
            learnt = exploit(learnt, truncation_sources(order) if truncation else best)
        with open(os.path.join(folder, "outcome.json")) as f:
            out = json.load(f)
        rows.append({"stage": i, "evader_speed": speed, "env_steps": steps * size * (i + 1),
                     "captures": [m["eval_terminated"] for m in out["members"]],
                     "captures_at_task_speed": [ev["eval_terminated"] for ev in task_evals],
                     "return_at_task_speed": [ev["eval_return"] for ev in task_evals],
                     "chase_captures": out["references"]["scripted"]["eval_terminated"],
                     "best": best, "ranking": order})
        jax.clear_caches()
        with open(path + ".partial", "w") as f:
            json.dump(rows, f, indent=2)
    with tempfile.TemporaryDirectory() as tmp:         # the pick on other starts
        final = Runner(dataclasses.replace(config, env={}, eval_envs=episodes),
                       [(seed + 100, hp)], tmp, progress=False)
        final.state = final.state.replace(actor_params=jax.tree.map(
            lambda x: x[best:best + 1], runner.state.actor_params))
        ev = final.evaluate(write=False)[0]
    rows.append({"final": True, "episodes": episodes,
                 "captures_at_task_speed": ev["eval_terminated"],
                 "return_at_task_speed": ev["eval_return"],
                 "end_step_median": ev.get("eval_end_step_median")})
    with open(path, "w") as f:
        json.dump(rows, f, indent=2)
    os.remove(path + ".partial")


def tune(methods, lrs, steps):
    for method in methods:
        for task in ("pursuit", "collection"):
            for lr in lrs:
                run_one("tune", task, method, TUNE_SEED, steps, {"lr": lr, "critic_lr": lr},
                        tag=f"-lr{lr:g}")


PAPER_STAGES = ("budget", "budget-kl", "bound")      # stages at the paper's budgets
# the stages that train methods x tasks x seeds through :func:`compare`
COMPARE_STAGES = ("compare", "teacher", "teacher-budget", "teacher-bound", "teacher-pairs",
                  "pairs", "teacher-obsring", "defaults", "margin", "margin-budget",
                  "margin-set") + PAPER_STAGES
# TrainConfig and HParams overrides that keep each stage's runs what they were when the defaults
# moved on: the mean bound became the default on 2026-12-23, the KL early stop on 2026-12-22
BOUND, UNBOUNDED = {"net": {"mean_bound": "tanh"}}, {"net": {"mean_bound": "none"}}
PAIRS = {"net": {"mean_bound": "tanh", "pair_term": "radial"}}   # the radial pair term
# ``margin``: Collection's collision penalty charged within 0.5 of contact (chosen on seed 0
# from COLLISION_PROBES: the clearance whose mean actions mined the most over the last 5
# evaluations among those colliding no more than the controller)
MARGIN = {"env": {"collision_margin": 0.5}}
STAGE_OVERRIDES = {"bound": BOUND, "teacher-bound": BOUND, "teacher-pairs": PAIRS, "pairs": PAIRS,
                   "teacher-obsring": {**BOUND, "env": RING_OBS},
                   "budget-kl": UNBOUNDED,
                   "teacher": UNBOUNDED, "teacher-budget": UNBOUNDED, "compare": UNBOUNDED,
                   "budget": UNBOUNDED, "margin-set": {"critic": SET_CRITIC}}
STAGE_HPARAMS = {"compare": {"target_kl": 0.0}, "budget": {"target_kl": 0.0}}
# ``teacher``: PPO with the imitation term (train.imitation) of each task's reference controller
# that reads only the agents' observations; teacher_coef 1 was chosen on seed 0 (against 10),
# so the stage reports seeds 1..3 (``--first-seed 1``)
TEACHERS = {"rendezvous": "scripted", "pursuit": "ring", "collection": "scripted"}
TEACHER_STEPS = 320_000
TEACHER_COEF = 1.0
TEACHER_GRID = (1.0, 10.0)     # ``teacher-select``: the MLP on seed 0, every task it serves
# and, outside the selection, probes on seed 0: against Collection's colliding pairs, and whether
# Pursuit's captures survive the imitation weight falling to 0 (task, tag, HParams overrides,
# TrainConfig overrides)
PROBES = [
    ("collection", "-coef30", {"teacher_coef": 30.0}, {}),
    ("collection", "-coef100", {"teacher_coef": 100.0}, {}),
    ("collection", "-coef1-penalty10", {"teacher_coef": 1.0}, {"env": {"collision_penalty": 10.0}}),
    ("collection", "-coef1-depth4", {"teacher_coef": 1.0}, {"env": {"collision_depth": 4.0}}),
    ("pursuit", "-coef1-linear", {"teacher_coef": 1.0}, {"teacher_schedule": "linear"}),
    ("collection", "-coef1-ramp", {"teacher_coef": 1.0}, {"teacher": "ramp"}),
    ("collection", "-coef1-pairs", {"teacher_coef": 1.0},
     {"net": {**UNBOUNDED["net"], "pair_term": "radial"}}),
    ("collection", "-noteacher", {}, {"teacher": "none", **BOUND}),          # PPO alone
    ("collection", "-noteacher-pairs", {}, {"teacher": "none", **PAIRS}),
    # PPO alone with the term and a dearer collision: does the reward then buy the controller's
    # spacing?
    ("collection", "-noteacher-pairs-penalty4", {},
     {"teacher": "none", **PAIRS, "env": {"collision_penalty": 4.0}}),
    ("collection", "-noteacher-pairs-depth4", {},
     {"teacher": "none", **PAIRS, "env": {"collision_depth": 4.0}}),
    # a collision dearer than what a crowded pool mines (at most 1 unit per agent per step)
    ("collection", "-noteacher-pairs-penalty10", {},
     {"teacher": "none", **PAIRS, "env": {"collision_penalty": 10.0}}),
    ("collection", "-noteacher-pairs-penalty30", {},
     {"teacher": "none", **PAIRS, "env": {"collision_penalty": 30.0}}),
    ("collection", "-noteacher-pairs-penalty100", {},
     {"teacher": "none", **PAIRS, "env": {"collision_penalty": 100.0}}),
    ("collection", "-noteacher-penalty30", {},
     {"teacher": "none", **BOUND, "env": {"collision_penalty": 30.0}}),
]


# ``collision``: the MLP on seed 0 with Collection's defaults for longer, and with two schedules
# that might settle the final policy's spacing (tag, env steps, TrainConfig overrides)
COLLISION_PROBES = [
    ("-penalty30-960k", 960_000, {**PAIRS, "env": {"collision_penalty": 30.0}}),
    ("-lrlinear", TEACHER_STEPS, {"lr_schedule": "linear"}),
    ("-stdend2", TEACHER_STEPS, {"log_std_end": -2.0}),
    # the penalty charged within a clearance m beyond contact (``collision_margin``)
    ("-margin0.5", TEACHER_STEPS, {"env": {"collision_margin": 0.5}}),
    ("-margin1", TEACHER_STEPS, {"env": {"collision_margin": 1.0}}),
]


def collision():
    for tag, steps, overrides in COLLISION_PROBES:
        run_one("collision", "collection", "mlp", 0, steps, tag=tag, **overrides)


def teacher_select(tasks):
    for task in tasks:
        for coef in TEACHER_GRID:
            run_one("teacher-select", task, "mlp", 0, TEACHER_STEPS, {"teacher_coef": coef},
                    tag=f"-coef{coef:g}", teacher=TEACHERS[task], **UNBOUNDED)
    for task, tag, hparams, overrides in PROBES:
        if task in tasks:
            run_one("teacher-select", task, "mlp", 0, TEACHER_STEPS, hparams, tag=tag,
                    **{"teacher": TEACHERS[task], **UNBOUNDED, **overrides})


# ``teacher-grid``: every method gets TEACHER_GRID on seed 0 with the settings its reported runs
# use (Pursuit: ``teacher-bound``; Collection: ``teacher-pairs``), cheapest method first
GRID_OVERRIDES = {"pursuit": BOUND, "collection": PAIRS, "rendezvous": BOUND}
GRID_METHODS = ("mlp", "graphsage", "gcs", "hepn", "esp")


# and, outside the selection, whether the graph networks imitate the ring better when its move is
# an observation (the MLP reads the two angular neighbours from its ordered neighbour list;
# GraphSAGE and HEPN average over all of them): (task, tag, HParams, TrainConfig overrides)
GRID_PROBES = [("pursuit", "-coef1-obsring", {"teacher_coef": 1.0}, {"env": RING_OBS})]


def teacher_grid(methods, tasks):
    for task in tasks:
        for method in sorted(methods, key=GRID_METHODS.index):
            for coef in TEACHER_GRID:
                run_one("teacher-grid", task, method, 0, TEACHER_STEPS, {"teacher_coef": coef},
                        tag=f"-coef{coef:g}", teacher=TEACHERS[task], **GRID_OVERRIDES[task])
    for task, tag, hparams, overrides in GRID_PROBES:
        for method in (m for m in methods if task in tasks and m != "mlp"):
            run_one("teacher-grid", task, method, 0, TEACHER_STEPS, hparams, tag=tag,
                    teacher=TEACHERS[task], **{**GRID_OVERRIDES[task], **overrides})


def compare(methods, tasks, seeds, steps, stage="compare", first_seed=0):
    from hepn_jax.train.config import TASK_STEPS
    default = PAPER_STEPS if stage in PAPER_STAGES else TASK_STEPS
    for seed in range(first_seed, first_seed + seeds):
        for task in tasks:
            for method in methods:
                if stage == "pairs":      # PPO alone with and without the term, same seeds
                    for tag, net in (("", PAIRS), ("-plain", BOUND)):
                        run_one(stage, task, method, seed, steps or TEACHER_STEPS, tag=tag, **net)
                    continue
                if stage == "defaults":   # today's defaults, the budget of the stages above
                    run_one(stage, task, method, seed, steps or TEACHER_STEPS)
                    continue
                if stage in ("margin", "margin-budget", "margin-set"):   # Collection's clearance
                    budget = PAPER_STEPS[task] if stage == "margin-budget" else TEACHER_STEPS
                    run_one(stage, task, method, seed, steps or budget,
                            **(MARGIN if task == "collection" else {}),
                            **STAGE_OVERRIDES.get(stage, {}))
                    continue
                if stage.startswith("teacher"):
                    budget = PAPER_STEPS[task] if stage == "teacher-budget" else TEACHER_STEPS
                    run_one(stage, task, method, seed, steps or budget,
                            {"teacher_coef": TEACHER_COEF}, teacher=TEACHERS[task],
                            **STAGE_OVERRIDES.get(stage, {}))
                    continue
                run_one(stage, task, method, seed, steps or default[task],
                        STAGE_HPARAMS.get(stage), **STAGE_OVERRIDES.get(stage, {}))


KEYS = {"pursuit": [("captures", "eval_terminated"), ("median steps", "eval_end_step_median"),
                    ("mean distance", "eval/d_mean_mean")],
        "collection": [("mined/step", "eval/mined_mean"),
                       ("pairs/step", "eval/agent_collisions_mean"),
                       ("agents on obstacles/step", "eval/obstacle_collisions_mean")],
        "rendezvous": [("pair-dist sum @200", "eval/pairwise_distance_sum@200")]}
# columns averaged over a run's last TAIL training evaluations (40 updates apart), where one final
# evaluation ranks runs poorly: Collection's colliding pairs swing 0.04-0.8 between evaluations
TAIL = 5
TAIL_KEYS = {"collection": [(f"pairs/step (last {TAIL} evals)", "eval/agent_collisions_mean")]}


def _load(stage):
    rows = []
    folder = os.path.join(OUT, stage)
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        path = os.path.join(folder, name, "outcome.json")
        if os.path.exists(path):
            with open(path) as f:
                rows.append({"name": name, **json.load(f)})
    return rows


def _fmt(v):
    return "-" if v is None or v != v else f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


STAGES = {   # folder -> heading; "previous-*" hold the runs of the previous defaults
    "defaults": "the defaults (Collection: a collision penalty of 30 and the radial pair term; "
                "seeds from 1, counted in the table), 320k env steps",
    "collision": "those Collection defaults on the MLP, seed 0: for longer, with the learning "
                 "rate falling to 0 (`-lrlinear`) or the log-std cap to -2 (`-stdend2`), and "
                 "with the penalty charged within a clearance m of contact (`-marginm`)",
    "margin": "the defaults (for Collection its collision penalty charged within 0.5 of "
              "contact, `collision_margin=0.5`; seeds from 1, counted in the table), 320k env "
              "steps",
    "margin-budget": "the same at the paper's budget (seeds from 1, counted in the table)",
    "margin-set": "the same as `margin` with the critic over the set of agents "
                  "(`critic={\"inputs\": \"agents\"}`; seeds from 1, counted in the table)",
    "bound": "the defaults (the mean bounded radially, `mean_bound=\"tanh\"`; Collection before "
             "its collision penalty of 30 and pair term), the paper's budgets",
    "teacher-bound": "the defaults with the imitation of the task's observation-only reference "
                     "(`teacher`, `teacher_coef=1`; seeds from 1, counted in the table)",
    "pairs": "PPO alone with the radial pair term (`pair_term=\"radial\"`) and without it "
             "(`-plain`), the same seeds",
    "teacher-pairs": "the imitation with the radial pair term (`pair_term=\"radial\"`; "
                     "every method but HPN)",
    "teacher-obsring": "the imitation with the ring move observed (`observe_ring=True`, the "
                       "mean bound)",
    "budget-kl": "the defaults before the mean bound (`mean_bound=\"none\"`), the paper's budgets",
    "teacher": "the same imitation before the mean bound (`mean_bound=\"none\"`; seeds 1-3)",
    "teacher-budget": "that imitation at the paper's budget (`mean_bound=\"none\"`)",
    "compare": "the defaults before the mean bound and the KL early stop (`mean_bound=\"none\"`, "
               "`target_kl=0`), `make train` budgets",
    "budget": "the defaults before the mean bound and the KL early stop, the paper's budgets",
    "previous-compare": "the previous defaults (64 envs per update, vectors / arena size), "
                        "`make train` budgets",
    "previous-budget": "the previous defaults, the paper's budgets",
}


def report():
    lines = ["# Learning with the defaults", "",
             "Written by `experiments/learning_study.py report` from the run folders beside it.",
             "Deterministic = mean actions; noisy = the training noise; the references run on",
             "the same episodes (seed 0's starts for the mean of a method).", ""]
    notes = os.path.join(OUT, "notes.md")       # the measured ladder and findings, by hand
    if os.path.exists(notes):
        with open(notes) as f:
            lines += [f.read().strip(), ""]
    lines += _ladder_table() + _population_table()
    tune_rows = _load("previous-tune")
    if tune_rows:
        lines += ["## Tuning grid of the previous defaults (held-out seed %d, 64k env steps)"
                  % TUNE_SEED, "",
                  "Run with the log-std at init -1.0, max -0.5, 64 envs per update, vectors / "
                  "arena size, and lr the grid value for actor and critic; every method the "
                  "same grid.", "",
                  "| task | method | lr | deterministic | noisy | no action | wall s |",
                  "|---|---|---|---|---|---|---|"]
        for r in tune_rows:
            lines.append(f"| {r['task']} | {r['method']} | {r['hparams']['lr']:g} | "
                         f"{_fmt(r['policy_eval_return'])} | {_fmt(r['policy_noisy_eval_return'])}"
                         f" | {_fmt(r['no_action_eval_return'])} | {r['wall_s']:.0f} |")
        lines.append("")
    for stage in STAGES:
        lines += _stage_tables(stage)
    lines += _selection_table() + _selection_table("teacher-grid") + _grid_choice()
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    _splice_results_md(lines)
    print("\n".join(lines))


def _splice_results_md(lines):
    """experiments/RESULTS.md's current-setup part (between its two top-level headings) <- these
    tables, one heading level down."""
    path = os.path.join(HERE, "RESULTS.md")
    start, end = "# The current setup\n", "# The old setup: the studies below"
    if not os.path.exists(path):
        return
    with open(path) as f:
        text = f.read()
    if start not in text or end not in text:
        return
    body = ["#" + ln if ln.startswith("#") else ln for ln in "\n".join(lines[1:]).split("\n")]
    head, rest = text.split(start, 1)
    with open(path, "w") as f:
        f.write(head + start + "\n".join(body).rstrip() + "\n\n" + end + rest.split(end, 1)[1])


def _ladder_table():
    lines = _ladder_rows(
        "ladder", LADDER, "## The ladder: one change at a time (MLP unless named, seed 0, N = 10)",
        "Every change against the previous defaults (64 envs x 50 steps per update, vectors"
        " / arena size).", "previous-compare")
    lines += _ladder_rows(
        "current-ladder", CURRENT_LADDER,
        "## The Pursuit ladder: one change at a time (seed 0, N = 10)",
        "Every change against the defaults of its day (the first row: the `compare` run at 160k)."
        " Runs from before 2026-12-23 have no mean bound; those from before 2026-12-22, and the"
        " ones pinned to `target_kl` 0, no KL early stop.", "compare")
    for name, (speeds, steps, env, task_env, overrides, _) in CURRICULA.items():
        path = os.path.join(OUT, "current-ladder", f"{name}-mlp-s0.json")
        if not os.path.exists(path):
            continue
        with open(path) as f:
            rows = json.load(f)
        fields = f"; every stage `{env}`, evaluated on `{task_env}`" if env else ""
        fields += ("; the defaults of 2026-12-21 (no mean bound, no KL early stop)" if overrides
                   else "; today's defaults")
        lines += [f"### Staged run {', '.join(f'{v:g}' for v in speeds)} "
                  f"(`learning_study.curriculum`, `{name}`)", "",
                  "Each stage starts from the previous stage's networks, optimiser and value "
                  f"normaliser; {steps // 1000}k env steps per stage{fields}; evaluated at the "
                  "stage's own settings and on the task (speed 2, uniform starts).", "",
                  "| stage | evader speed | env steps so far | captures | return | chase captures "
                  "| captures on the task | return on the task |", "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['stage']} | {r['evader_speed']:g} | {r['env_steps']:,} | "
                         f"{r['captures']:.0%} | {_fmt(r['return'])} | {r['chase_captures']:.0%} | "
                         f"{r['captures_at_task_speed']:.0%} | {_fmt(r['return_at_task_speed'])} |")
        lines.append("")
    return lines


def _population_table():
    lines = []
    for name, (size, steps, kw) in population_runs().items():
        runs = {}
        for seed in range(10):
            path = os.path.join(OUT, "current-ladder", f"{name}-mlp-s{seed}.json")
            if os.path.exists(path):
                with open(path) as f:
                    runs[seed] = json.load(f)
        if not runs:
            continue
        episodes = kw.get("episodes", 32)
        best = ("the most captures, ties broken by return" if kw.get("fitness") == "captures"
                else "the highest return")
        lines += [f"### Population curriculum: {size} members, {steps // 1000}k env steps per "
                  f"member and stage (`learning_study.population`, `{name}`)", "",
                  f"The fine evader-speed curriculum ({', '.join(f'{v:g}' for v in FINE)}) for "
                  f"{size} MLP members side by side"
                  + (f" (critic fields `{kw['critic']}`)" if kw.get("critic") else "")
                  + "; after each stage "
                  + ("every member continues on its own (the control: no exploit step)"
                     if not kw.get("select", True) else
                     "the k-th worst member continues from the k-th best, for the worse half"
                     if kw.get("truncation") else
                     "every member continues from the best")
                  + f". The members are ranked by their mean actions on the task (speed 2, the "
                  f"same {episodes} starts): {best}. Captures on the task of each member after "
                  f"each stage (in bold the best); the last row scores the final pick on "
                  f"{episodes} other starts.", "",
                  "| stage's evader speed | env steps so far (all members) | "
                  + " | ".join(f"seed {s}" for s in runs) + " |",
                  "|---|---|" + "---|" * len(runs)]
        stages = max(len(r) - 1 for r in runs.values())
        for i in range(stages):
            row = next(r[i] for r in runs.values() if len(r) > i)
            cells = []
            for r in runs.values():
                caps, best = r[i]["captures_at_task_speed"], r[i]["best"]
                cells.append(" / ".join(f"**{c:.0%}**" if j == best else f"{c:.0%}"
                                        for j, c in enumerate(caps)))
            lines.append(f"| {row['evader_speed']:g} | {row['env_steps']:,} | "
                         + " | ".join(cells) + " |")
        finals = [r[-1] for r in runs.values()]
        lines.append("| the pick, other starts | | " + " | ".join(
            f"**{f['captures_at_task_speed']:.0%}** ({_fmt(f['return_at_task_speed'])})"
            for f in finals) + " |")
        lines.append("")
    return lines


def _ladder_rows(stage, entries, heading, against, base_stage):
    rows = {r["name"]: r for r in _load(stage)}
    if not rows:
        return []
    lines = [heading, "", against + " Pursuit: captures = share of the 32 evaluation episodes.",
             "",
             "| task | method | change | env steps | deterministic | noisy | captures | "
             "colliding pairs/step | chase / scripted | no action |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    previous = {r["name"]: r for r in _load(base_stage)}
    label = "-none (previous defaults)" if base_stage.startswith("previous") else "-none (defaults)"
    base = [(label, t, m, None, None, None)
            for t, m in dict.fromkeys((t, m) for _, t, m, _, _, _ in entries)]
    for tag, task, method, steps, _, _ in base + entries:
        r = rows.get(f"{task}-{method}-s0{tag}") or (
            previous.get(f"{task}-{method}-s0") if steps is None else None)
        if r is None:
            lines.append(f"| {task} | {method} | {tag[1:]} | {steps or 0:,} | not run | | | | | |")
            continue
        m = r["members"][0]
        ref = r["references"].get("scripted", {})
        capt = m.get("eval_terminated") if task == "pursuit" else None
        pairs = m.get("eval/agent_collisions_mean") if task == "collection" else None
        ref_cell = _fmt(ref.get("eval_return")) + (
            f" ({ref.get('eval_terminated', 0):.0%})" if task == "pursuit" else "")
        lines.append(f"| {task} | {method} | {tag[1:]} | {r['env_steps']:,} | "
                     f"{_fmt(r['policy_eval_return'])} | {_fmt(r['policy_noisy_eval_return'])} | "
                     f"{'-' if capt is None else f'{capt:.0%}'} | {_fmt(pairs)} | {ref_cell} | "
                     f"{_fmt(r['no_action_eval_return'])} |")
    return lines + [""]


GRID = ", ".join(f"{c:g}" for c in TEACHER_GRID)
SELECTIONS = {   # stage -> (heading, note)
    "teacher-select": ("MLP", f"The grid {GRID} chose `teacher_coef`; the other rows (`PROBES`) "
                              "are outside the selection. Mean actions."),
    "teacher-grid": ("every method, the settings of its reported runs",
                     f"Every method gets the same grid ({GRID}) on the same seed, which no "
                     "reported table uses; the `GRID_PROBES` rows are outside it. Mean "
                     "actions."),
}


def _selection_table(stage="teacher-select"):
    """One row per run of a coefficient grid (``teacher-select``: and the seed-0 ``PROBES``)."""
    rows = _load(stage)
    if not rows:
        return []
    keys = {t: KEYS[t][:1] if t == "pursuit" else KEYS[t] for t in KEYS}
    who, note = SELECTIONS[stage]
    lines = [f"## The imitation weight (`{stage}`, {who}, seed 0, N = 10, "
             f"{TEACHER_STEPS:,} env steps)", "", note, "",
             "| run | deterministic return | measures |", "|---|---|---|"]
    for r in rows:
        m = r["members"][0]
        measures = ", ".join([f"{k} {_fmt(m.get(v))}" for k, v in keys[r["task"]]]
                             + [f"{k} {_fmt(_tail_mean(stage, r, v))}"
                                for k, v in TAIL_KEYS.get(r["task"], [])])
        lines.append(f"| `{r['name']}` | {_fmt(r['policy_eval_return'])} | {measures} |")
    return lines + [""]


def grid_choice(rows):
    """{method: (coefficient, {task: {coefficient: return}})}: per method the coefficient of
    TEACHER_GRID with the best mean rank of the deterministic return over the tasks it ran on,
    a tie to the smaller one (the rule that chose TEACHER_COEF); None until its grid is whole."""
    out = {}
    for method in GRID_METHODS:
        got = {}
        for r in rows:
            probe = any(r["name"].endswith(tag) for _, tag, _, _ in GRID_PROBES)
            if r["method"] == method and not probe:
                got.setdefault(r["task"], {})[r["hparams"]["teacher_coef"]] = \
                    r["policy_eval_return"]
        whole = {t: v for t, v in got.items() if len(v) == len(TEACHER_GRID)}
        if not whole or len(whole) < len(got):
            out[method] = (None, got)
            continue
        rank = {c: sum(sorted(v.values(), reverse=True).index(v[c]) for v in whole.values())
                for c in TEACHER_GRID}
        out[method] = (min(TEACHER_GRID, key=lambda c: (rank[c], c)), got)
    return out


def _grid_choice():
    rows = _load("teacher-grid")
    if not rows:
        return []
    tasks = [t for t in TASKS if any(r["task"] == t for r in rows)]
    lines = ["Per method, the coefficient with the best mean rank of the deterministic return over "
             "the tasks (a tie to the smaller one); the reported tables use "
             f"`teacher_coef={TEACHER_COEF:g}` for every method.", "",
             "| method | " + " | ".join(f"{t}: " + " / ".join(f"{c:g}" for c in TEACHER_GRID)
                                       for t in tasks) + " | chosen |",
             "|---|" + "---|" * len(tasks) + "---|"]
    for method, (chosen, got) in grid_choice(rows).items():
        if got:
            cells = [" / ".join(_fmt(got.get(t, {}).get(c)) for c in TEACHER_GRID) for t in tasks]
            lines.append(f"| {method} | " + " | ".join(cells) + " | "
                         + ("grid not whole" if chosen is None else f"{chosen:g}") + " |")
    return lines + [""]


def _stage_tables(stage):
    import numpy as np
    lines = []
    rows = _load(stage)
    for task in TASKS:
        sub = [r for r in rows if r["task"] == task]
        if not sub:
            continue
        keys, tail = KEYS[task], TAIL_KEYS.get(task, [])
        final = FINAL_TARGETS.get(task)
        extra = ([k for k, _ in tail] + [t[0] for t in TARGETS[task]]
                 + ([final[0]] if final else []))
        lines += [f"## {task}: {STAGES[stage]} (N = 10, {sub[0]['env_steps']:,} env steps per seed;"
                  f" `{stage}`)", "",
                  "| policy | seeds | deterministic return | noisy return | "
                  + " | ".join([k for k, _ in keys] + extra) + " | env-steps/s | wall s |",
                  "|---|---|---|---|" + "---|" * (len(keys) + len(extra)) + "---|---|"]
        lines[-2:-2] = [" ".join(
            f"{column.capitalize()}: the first evaluation during training (every 40 updates, mean "
            f"actions) {what}, as env steps and the wall time to it (the run's wall time pro "
            "rata), with the seeds that got there." for column, what, _ in TARGETS[task])
            + (f" {final[0].capitalize()}: the seeds whose final evaluation meets it."
               if final else ""), ""]
        for method in sorted({r["method"] for r in sub}):
            rs = [r for r in sub if r["method"] == method]
            det = [r["policy_eval_return"] for r in rs]
            noisy = [r["policy_noisy_eval_return"] for r in rs]
            cells = [f"{np.mean(det):.1f} ± {np.std(det):.1f}", f"{np.mean(noisy):.1f}"]
            for _, k in keys:
                vals = [r["members"][0].get(k, float("nan")) for r in rs]
                cells.append(_fmt(float(np.nanmean(vals)) if np.isfinite(vals).any() else None))
            cells += [_fmt(float(np.mean([_tail_mean(stage, r, k) for r in rs]))) for _, k in tail]
            rate = np.mean([r["steps_per_s"] for r in rs])
            cells += [_time_to_target(stage, rs, test) for _, _, test in TARGETS[task]]
            if final:
                met = sum(bool(final[1](r["members"][0], r["references"])) for r in rs)
                cells.append(f"{met}/{len(rs)}")
            lines.append(f"| {method} | {len(rs)} | " + " | ".join(cells)
                         + f" | {rate:.0f} | {np.mean([r['wall_s'] for r in rs]):.0f} |")
        refs = sub[0]["references"]
        for name, ev in refs.items():
            cells = [f"{ev['eval_return']:.1f}", "-"] + [_fmt(ev.get(k)) for _, k in keys] + \
                ["-"] * len(extra)
            lines.append(f"| {name} (reference) | - | " + " | ".join(cells) + " | - | - |")
        lines.append("")
    return lines


def _eval_rows(stage, run):
    """The rows of a run's ``eval.csv``: one per training evaluation."""
    import csv
    with open(os.path.join(OUT, stage, run["name"], "eval.csv")) as f:
        return list(csv.DictReader(f))


def _tail_mean(stage, run, key):
    """The mean of ``key`` over the run's last TAIL training evaluations."""
    values = [float(row.get(key) or "nan") for row in _eval_rows(stage, run)][-TAIL:]
    return sum(values) / len(values) if values else float("nan")


def _mines_as_scripted(row, refs):
    return float(row["eval/mined_mean"]) >= refs["scripted"]["eval/mined_mean"]


def _collection_target(row, refs):
    """The Collection target: as much mining as the controller with no more colliding pairs."""
    return _mines_as_scripted(row, refs) and (float(row["eval/agent_collisions_mean"])
                                              <= refs["scripted"]["eval/agent_collisions_mean"])


TARGETS = {   # task -> [(column, what the first evaluation reaches, test(eval row, references))]
    "rendezvous": [("first above scripted", "whose return beats the scripted reference's",
                    lambda row, refs: float(row["eval_return"]) > refs["scripted"]["eval_return"])],
    "pursuit": [("first 50% captures", "that captures in at least half of its episodes",
                 lambda row, refs: float(row["eval_terminated"]) >= 0.5)],
    "collection": [("first mining as scripted", "that mines at least as much per step as the "
                    "scripted controller (collisions aside)", _mines_as_scripted),
                   ("first target", "that mines at least as much per step as the scripted "
                    "controller with no more colliding pairs per step", _collection_target)],
}
# the seeds whose final evaluation meets the target (column, test(outcome member, references))
FINAL_TARGETS = {"collection": ("target at the end", _collection_target)}


def _time_to_target(stage, runs, reached):
    """'<env steps> (<seeds>/<runs>), ~<s> s': the mean over the seeds that got there of the
    first training evaluation for which ``reached(eval row, references)`` holds."""
    hits = []
    for r in runs:
        steps = [int(float(row["env_steps"])) for row in _eval_rows(stage, r)
                 if reached(row, r["references"])]
        if steps:
            hits.append((steps[0], r["wall_s"] * steps[0] / r["env_steps"]))
    if not hits:
        return f"never (0/{len(runs)})"
    return (f"{sum(h[0] for h in hits) / len(hits) / 1e3:.0f}k ({len(hits)}/{len(runs)}), "
            f"~{sum(h[1] for h in hits) / len(hits):.0f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("stage", choices=["ladder", "tune", *COMPARE_STAGES, "teacher-select",
                                      "teacher-grid", "collision", "curricula", "population",
                                      "report"])
    ap.add_argument("--methods", nargs="+", default=["mlp", "hepn"])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--lrs", type=float, nargs="+", default=[5e-4, 1e-3])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0, help="teacher: 1 (seed 0 chose its "
                    "coefficient)")
    ap.add_argument("--steps", type=int, default=None,
                    help="env steps per run (tune: 64k; compare: the task's TASK_STEPS; "
                         "budget: PAPER_STEPS)")
    a = ap.parse_args()
    if a.stage == "ladder":
        ladder()
    elif a.stage == "tune":
        tune(a.methods, a.lrs, a.steps or 64_000)
    elif a.stage == "teacher-select":
        teacher_select(a.tasks)
    elif a.stage == "teacher-grid":
        teacher_grid(a.methods, a.tasks)
    elif a.stage == "collision":
        collision()
    elif a.stage == "curricula":
        curricula(a.seeds, a.first_seed)
    elif a.stage == "population":
        for name, (size, steps, kw) in population_runs().items():
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                population("mlp", FINE, steps, size, seed=seed, name=name, **kw)
    elif a.stage in COMPARE_STAGES:
        compare(a.methods, a.tasks, a.seeds, a.steps, a.stage, a.first_seed)
    report()


if __name__ == "__main__":
    main()
