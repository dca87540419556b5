"""Deterministic evaluation of exported actors and of the reference policies, cached per actor.

The actors of a finished run (``actors/seed<s>/``) are stacked on a member axis and evaluated
with the trainer's own ``members_evaluate``, built for a config that differs from the training one
only in what is evaluated: the number of agents (transfer) and 300-step episodes on 32 envs. The
networks' parameters do not depend on N, so a policy trained at N = 10 runs unchanged at any N.
Metrics (paper Sec. 5.5): Rendezvous ``pairwise_distance_sum`` at steps 50/100/200; Pursuit the
time averages of the nearest / farthest / mean pursuer-to-evader distance and ``CAPTURE_KEY``, the
share of episodes that end in a capture; Collection ``pool_dist`` at steps 50/100/200.

:func:`cached` keeps each evaluation as JSON with a fingerprint of the actors it evaluated: it is
redone when the run was retrained, and used as it is when the actors are not in the checkout.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time

EVAL_SEED = 20_240_101
EPISODES, LENGTH, HORIZON, STEPS = 32, 300, 200, (50, 100, 200)
BEHAVIOUR_COLUMNS = {
    "rendezvous": [("50-step", "eval/pairwise_distance_sum@50"),
                   ("100-step", "eval/pairwise_distance_sum@100"),
                   ("200-step", "eval/pairwise_distance_sum@200")],
    "pursuit": [("Nearest", "eval/d_min_mean"), ("Farthest", "eval/d_max_mean"),
                ("Mean", "eval/d_mean_mean")],
    "collection": [("50-step", "eval/pool_dist@50"), ("100-step", "eval/pool_dist@100"),
                   ("200-step", "eval/pool_dist@200")],
}
CAPTURE_KEY = "eval_terminated"


def protocol(scale: str) -> tuple[int, tuple, int]:
    """(episode length, metric steps, episodes) of the evaluations at ``scale``."""
    return (LENGTH, STEPS, EPISODES) if scale == "paper" else (30, (5, 10, 20), 4)


def actors_fingerprint(run_dir: str) -> str | None:
    """sha256 over the run's exported actor files; None when they are not here."""
    root = os.path.join(run_dir, "actors")
    if not os.path.isdir(root):
        return None
    digest = hashlib.sha256()
    for dirpath, _, files in sorted(os.walk(root)):
        for name in sorted(files):
            digest.update(os.path.relpath(os.path.join(dirpath, name), root).encode())
            with open(os.path.join(dirpath, name), "rb") as f:
                digest.update(f.read())
    return digest.hexdigest()


def cached(path: str, compute, fingerprint: str | None):
    """(rows, seconds the evaluation took, whether it ran now)."""
    if os.path.exists(path):
        with open(path) as f:
            payload = json.load(f)
        if fingerprint is None or payload.get("fingerprint") == fingerprint:
            return payload["rows"], payload["wall_s"], False
    t0 = time.time()
    rows = compute()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump({"rows": rows, "wall_s": time.time() - t0, "fingerprint": fingerprint}, f,
                  indent=1)
    os.replace(path + ".tmp", path)
    return rows, time.time() - t0, True


def actor_folders(run_dir: str) -> list[str]:
    with open(os.path.join(run_dir, "summary.json")) as f:
        return [os.path.join(run_dir, "actors", n) for n in json.load(f)["actors"]]


def evaluate_run(run_dir: str, num_agents: int | None = None, episodes: int = EPISODES,
                 length: int = LENGTH, metric_steps=STEPS) -> list[dict]:
    """One row per member: eval_return and every task metric, at ``num_agents`` (default: as
    trained), on ``episodes`` fresh envs of ``length`` steps (the same envs for every member)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from hepn_jax.train import export
    from hepn_jax.train.config import load_json
    from hepn_jax.train.trainer import make_train
    config, _, payload = load_json(os.path.join(run_dir, "config.json"))
    actors = [export.load_actor(a) for a in actor_folders(run_dir)]
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[a.params for a in actors])
    seeds = list(payload["seeds"])
    cfg = dataclasses.replace(config, num_agents=num_agents or config.num_agents,
                              eval_envs=episodes, eval_length=length,
                              eval_metric_steps=tuple(s for s in metric_steps if s <= length))
    keys = jnp.stack([jax.random.PRNGKey(EVAL_SEED)] * len(seeds))
    out = jax.device_get(make_train(cfg).members_evaluate(params, keys))
    return [{"seed": s, "num_agents": cfg.num_agents, "episodes": episodes, "length": length,
             **{k: float(np.asarray(v)[j]) for k, v in out.items()}} for j, s in enumerate(seeds)]


def render_episode(run_dir: str, path: str, steps: int = LENGTH, stride: int = 3) -> str:
    """GIF (and last-frame PNG) of the first member's deterministic episode."""
    from hepn_jax.train import export
    actor = export.load_actor(actor_folders(run_dir)[0])
    return export.render_gif(actor, path, steps=steps, seed=EVAL_SEED, stride=stride)


def reference(task: str, policy: str, num_agents: int = 10) -> dict:
    """No action ('zero') or the scripted controller under the same protocol as the actors."""
    import jax
    from hepn_jax import envs
    from hepn_jax.envs import scripted
    from hepn_jax.train.evaluation import evaluate_policy
    env = envs.make(task, num_agents=num_agents)
    act_one, k = scripted.make(task, policy), env.config.k_neighbours
    act = jax.vmap(lambda obs: act_one(obs, k))
    run = jax.jit(lambda key: evaluate_policy(env, act, key, num_envs=EPISODES, length=LENGTH,
                                              horizon=HORIZON, metric_steps=STEPS))
    out = jax.device_get(run(jax.random.PRNGKey(EVAL_SEED)))
    return {"task": task, "policy": policy, "num_agents": num_agents, "episodes": EPISODES,
            "length": LENGTH, **{key: float(v) for key, v in out.items()}}
