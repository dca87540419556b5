"""Where does a trained policy put the swarm? Stochastic rollouts of exported actors.

    python experiments/probe_placement.py RUN/actors/seed0 [...] [--episodes 16] [--out FILE.md]

For each actor folder (``hepn_jax.train.export`` layout), and once per (method, task, N) for a
freshly initialised network of the same kind, rolls out ``--episodes`` episodes of ``--steps`` steps with the
training noise (mean + exp(log_std) * normal, the actor's learnt log-std) and reports, over the
second half of the episodes: agent-agent collisions and obstacle hits per step, units mined per
step (Collection), the mean distance from the arena centre (in arena radii), the share of agents
within 5% of the wall, mean speed, velocity polarisation |mean v| / mean |v| (1 = all agents move
the same way) and the shaping distance to the nearest pool. Every figure is a norm or a
distance, so the probe is rotation invariant like the tasks. It answers questions such as the
one in ``results/probes/README.md`` (Collection at N = 20); it is not part of any study.
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax import envs
from hepn_jax.train.export import load_actor

COLUMNS = ("return", "collisions", "obstacle_hits", "mined", "radius", "at_wall", "speed",
           "polarisation", "pool_dist", "log_std")


_ROLLOUTS = {}   # one compiled rollout per (actor spec, episodes, steps); params are its input


def _rollout(actor, env, episodes: int, steps: int):
    """``fn(params, key)``: ``episodes`` vmapped noisy rollouts, compiled once per actor kind
    (the seeds of one run share it)."""
    name = (json.dumps(actor.spec, sort_keys=True), episodes, steps)
    if name not in _ROLLOUTS:
        def one(params, k):
            def policy(obs, k_act):
                mean = actor.policy.mean(params, obs)[0]
                return mean + jnp.exp(params["log_std"]) * jax.random.normal(k_act, mean.shape)
            return envs.rollout(env, policy, k, steps)
        _ROLLOUTS[name] = jax.jit(lambda params, key: jax.vmap(one, in_axes=(None, 0))(
            params, jax.random.split(key, episodes)))
    return _ROLLOUTS[name]


def placement(actor, key, episodes: int, steps: int, fresh: bool = False) -> dict:
    env = actor.make_env()
    params = actor.params
    if fresh:
        k_obs, k_net = jax.random.split(jax.random.fold_in(key, 1))
        params = actor.policy.init(k_net, jax.jit(env.reset)(k_obs).obs)
    traj = jax.device_get(_rollout(actor, env, episodes, steps)(params, key))
    late = slice(steps // 2, steps)
    pos, vel = traj.worlds.pos[:, 1:][:, late], traj.worlds.vel[:, 1:][:, late]   # (E, T, N, n)
    radius = np.linalg.norm(pos, axis=-1) / env.config.arena_size
    speed = np.linalg.norm(vel, axis=-1)
    polar = np.linalg.norm(vel.mean(2), axis=-1) / np.maximum(speed.mean(2), 1e-9)
    m = {k: np.asarray(v)[:, late] for k, v in traj.metrics.items()}
    get = lambda name: float(m[name].mean()) if name in m else float("nan")
    return {"return": float(np.asarray(traj.reward).sum(1).mean()),
            "collisions": get("agent_collisions"), "obstacle_hits": get("obstacle_collisions"),
            "mined": get("mined"), "radius": float(radius.mean()),
            "at_wall": float((radius > 0.95).mean()), "speed": float(speed.mean()),
            "polarisation": float(polar.mean()), "pool_dist": get("pool_dist"),
            "log_std": float(params["log_std"])}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("actors", nargs="+", help="exported actor folders")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default=None, help="append the markdown table to this file")
    args = ap.parse_args(argv)
    lines = ["| actor | policy | N | " + " | ".join(COLUMNS) + " |",
             "|---|---|---|" + "---|" * len(COLUMNS)]
    seen = set()
    for folder in args.actors:
        if not os.path.exists(os.path.join(folder, "actor.json")):
            raise SystemExit(f"actors: {folder} has no actor.json (expected an exported actor)")
        actor = load_actor(folder)
        name = os.path.relpath(folder, os.path.dirname(os.path.dirname(os.path.dirname(folder))))
        kind = (actor.spec["method"], actor.spec["task"], actor.spec["num_agents"])
        for fresh in ((True, False) if kind not in seen else (False,)):
            seen.add(kind)
            row = placement(actor, jax.random.PRNGKey(args.seed), args.episodes, args.steps, fresh)
            lines.append(f"| {name} | {'fresh init' if fresh else 'trained'} | "
                         f"{actor.spec['num_agents']} | "
                         + " | ".join(f"{row[c]:.3f}" for c in COLUMNS) + " |")
            print(lines[-1], flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write("\n".join(lines) + "\n\n")


if __name__ == "__main__":
    main()
