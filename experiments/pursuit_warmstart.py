"""Is the decentralised ring a stable point of PPO on Pursuit, under each credit?

From scratch no PPO run finds the encirclement (``experiments/results/learning/``). This study
asks the other half of the question: started FROM it, does PPO keep it? The MLP actor is first
fitted to the ``ring`` reference (``envs.scripted.pursuit_ring``) by behaviour cloning with
DAgger (rollouts of the current fit, labelled with the reference's actions, squashed by norm as
the environment applies them), then PPO trains from that actor (the critic starts fresh) with
the default per-agent credit, the team credit and the push credit. If PPO walks away from a
policy that captures, the objective, not the exploration, is what stands between PPO and the
task. The PPO phase runs without the KL early stop (``target_kl=0``), as the runs it is
compared with did.

    .venv/bin/python experiments/pursuit_warmstart.py          # -> results/learning/warmstart/

Each run writes its folder (metrics, evaluations every 40 updates, outcome) and one summary row
to ``warmstart/summary.json``; finished runs are skipped, so the script resumes.
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import optax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from hepn_jax.envs import geometry as geo  # noqa: E402
from hepn_jax.envs import scripted  # noqa: E402
from hepn_jax.train.config import HParams, TrainConfig  # noqa: E402
from hepn_jax.train.evaluation import evaluate_policy  # noqa: E402
from hepn_jax.train.outcome import write_outcome  # noqa: E402
from hepn_jax.train.runner import Runner  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "results", "learning", "warmstart")
STEPS = 320_000
BC = dict(envs=64, length=300, rounds=4, sgd_steps=1500, batch=512, lr=1e-3)
RUNS = {  # name -> (TrainConfig overrides of the PPO phase, critic warm-up[, HParams overrides])
    "own": ({}, 0),
    "team": ({"credit": "team"}, 0),
    "push3": ({"env": {"push_coef": 3.0}}, 0),
    # the first 40 updates (32k env steps) train the critic alone: the actor is put back to the
    # cloned one (and its optimiser state to new) after them
    "team-critic40": ({"credit": "team"}, 40),
    "own-critic40": ({}, 40),
    # 4x the envs per update, the same number of updates: a less noisy team-reward gradient
    "team-critic40-envs64": ({"credit": "team", "num_envs": 64, "total_steps": 4 * STEPS}, 40),
    # Monte-Carlo advantages (GAE lambda 1): the critic only as a baseline, so its errors
    # cannot bias the policy gradient
    "team-critic40-lambda1": ({"credit": "team"}, 40, {"gae_lambda": 1.0}),
    # a 5x smaller step for the actor (the critic's as before)
    "team-critic40-lr1e-4": ({"credit": "team"}, 40, {"lr": 1e-4}),
    # the log-std held at its start (-1.0): the noise PPO trains with does not shrink
    "team-critic40-stdfloor": ({"credit": "team", "net": {"log_std_min": -1.0}}, 40),
    # a longer horizon: with gamma 0.99 a capture 100 steps ahead (the end of the distance
    # penalty) is worth 0.37 of its undiscounted value, so closing in now can outweigh it
    "team-critic40-gamma0.999": ({"credit": "team"}, 40, {"gamma": 0.999}),
    "own-critic40-gamma0.999": ({}, 40, {"gamma": 0.999}),
    # single updates are mostly noise (pursuit_update_check.py): one Adam step per epoch on the
    # whole 3,200-step batch
    "team-critic40-envs64-mb1": ({"credit": "team", "num_envs": 64, "num_minibatches": 1,
                                  "total_steps": 4 * STEPS}, 40),
}
# The same question from a start PPO can reach: 160k env steps with the own share (the pursuers
# learn to close in), then the team reward split equally (``team_share=1``, which keeps the
# per-agent critic, so actor, critic, optimisers and value normaliser all carry over).
STAGED = {"own160k-then-share1": ({}, 160_000, {"team_share": 1.0})}


def _config(overrides: dict) -> TrainConfig:
    fields = {"total_steps": STEPS, "eval_every": 40, "eval_envs": 32, "checkpoint_every": 400,
              **overrides}
    return TrainConfig(task="pursuit", method="mlp", num_agents=10, **fields)


def behaviour_clone(runner: Runner, seed: int = 0):
    """The actor parameters (one member) fitted to the ring reference by DAgger, and the
    capture rate of their mean actions after each round."""
    tr = runner.trainer
    env, policy = tr.env, tr.policy
    k = env.config.k_neighbours
    ring = jax.vmap(lambda o: geo.squash_action(scripted.pursuit_ring(o, k)))
    params = jax.tree.map(lambda x: x[0], runner.state.actor_params)
    mean = jax.vmap(lambda p, o: policy.mean(p, o)[0], (None, 0))
    opt = optax.adam(BC["lr"])

    @functools.partial(jax.jit, static_argnums=2)
    def rollout(p, key, expert: bool):
        state = jax.vmap(env.reset)(jax.random.split(key, BC["envs"]))

        def step(s, _):
            act = ring(s.obs) if expert else mean(p, s.obs)
            return jax.vmap(env.step)(s, act), s.obs
        _, obs = jax.lax.scan(step, state, None, length=BC["length"])
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), obs)

    @jax.jit
    def fit(p, opt_state, obs, key):
        target = ring(obs)

        def sgd(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (BC["batch"],), 0, target.shape[0])
            mb = jax.tree.map(lambda x: x[idx], obs)
            loss, g = jax.value_and_grad(
                lambda q: jnp.mean(jnp.sum((mean(q, mb) - target[idx]) ** 2, -1)))(p)
            u, s = opt.update(g, s)
            return (optax.apply_updates(p, u), s), loss
        (p, opt_state), losses = jax.lax.scan(sgd, (p, opt_state),
                                              jax.random.split(key, BC["sgd_steps"]))
        return p, opt_state, losses[-100:].mean()

    def captures(p, key):
        out = evaluate_policy(env, lambda o: mean(p, o), key, num_envs=32, length=300,
                              horizon=200)
        return float(out["eval_terminated"])

    key = jax.random.PRNGKey(seed)
    opt_state, data, history = opt.init(params), None, []
    for r in range(BC["rounds"]):
        key, k_roll, k_fit, k_eval = jax.random.split(key, 4)
        obs = rollout(params, k_roll, r == 0)
        data = obs if data is None else jax.tree.map(lambda a, b: jnp.concatenate([a, b]),
                                                      data, obs)
        params, opt_state, loss = fit(params, opt_state, data, k_fit)
        history.append({"round": r, "samples": int(data.x.shape[0]), "mse": float(loss),
                        "captures": captures(params, k_eval)})
        print("bc", history[-1], flush=True)
    return params, history


def run(name: str, seed: int = 0) -> dict:
    folder = os.path.join(OUT, f"pursuit-mlp-s{seed}-{name}")
    done = os.path.join(folder, "outcome.json")
    if os.path.exists(done):
        with open(done) as f:
            return json.load(f)
    if os.path.isdir(folder):
        shutil.rmtree(folder)             # an unfinished run starts again (no checkpoints)
    t0 = time.time()
    overrides, warmup, *hparams = RUNS[name]
    config = _config(overrides)
    config = dataclasses.replace(config, total_steps=config.total_steps
                                 + warmup * config.batch_steps)
    hp = HParams(**{"target_kl": 0.0, **(hparams[0] if hparams else {})})
    runner = Runner(config, [(seed, hp)], folder, progress=False)
    params, history = behaviour_clone(runner, seed)
    cloned = jax.tree.map(lambda x: x[None], params)
    fresh_opt = runner.state.actor_opt
    runner.state = runner.state.replace(actor_params=cloned)
    if warmup:
        runner.run(max_chunks=warmup // config.chunk)
        runner.state = runner.state.replace(actor_params=cloned, actor_opt=fresh_opt)
    runner.run()
    return _finish(runner, [folder], {"bc": history, "wall_s": time.time() - t0})


def _finish(runner: Runner, folders, extra: dict) -> dict:
    """Write the run's outcome (plus ``extra``) and drop the finished runs' checkpoints."""
    write_outcome(runner)
    for f in folders:
        shutil.rmtree(os.path.join(f, "checkpoints"), ignore_errors=True)
    done = os.path.join(folders[0], "outcome.json")
    with open(done) as f:
        out = {**json.load(f), **extra}
    with open(done, "w") as f:
        json.dump(out, f, indent=2)
    return out


def staged(name: str, seed: int = 0) -> dict:
    first, steps, second = STAGED[name]
    folder = os.path.join(OUT, f"pursuit-mlp-s{seed}-{name}")
    done = os.path.join(folder, "outcome.json")
    if os.path.exists(done):
        with open(done) as f:
            return json.load(f)
    t0 = time.time()
    one = Runner(dataclasses.replace(_config(first), total_steps=steps),
                 [(seed, HParams(target_kl=0.0))], os.path.join(folder, "stage1"), progress=False)
    one.run()
    runner = Runner(_config(second), [(seed, HParams(target_kl=0.0))], folder, progress=False)
    runner.state = runner.state.replace(
        actor_params=one.state.actor_params, critic_params=one.state.critic_params,
        actor_opt=one.state.actor_opt, critic_opt=one.state.critic_opt,
        value_norm=one.state.value_norm)
    runner.run()
    return _finish(runner, [folder, os.path.join(folder, "stage1")], {"wall_s": time.time() - t0})


def main(names) -> None:
    os.makedirs(OUT, exist_ok=True)
    path = os.path.join(OUT, "summary.json")
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            rows = [r for r in json.load(f) if r["run"] not in names]
    for name in names:
        out = staged(name) if name in STAGED else run(name)
        with open(os.path.join(OUT, f"pursuit-mlp-s0-{name}", "eval.csv")) as f:
            evals = list(csv.DictReader(f))
        rows.append({"run": name, "bc_captures": out["bc"][-1]["captures"] if "bc" in out else None,
                     "captures_by_env_steps": {int(float(e["env_steps"])):
                                               float(e["eval_terminated"])
                                               for e in evals},
                     "final_captures": out["members"][0]["eval_terminated"],
                     "final_return": out["policy_eval_return"]})
        print(rows[-1], flush=True)
    order = list(RUNS) + list(STAGED)
    rows.sort(key=lambda r: order.index(r["run"]) if r["run"] in order else len(order))
    with open(path, "w") as f:
        json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main(sys.argv[1:] or list(RUNS) + list(STAGED))
