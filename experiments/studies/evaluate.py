"""Deterministic evaluation of exported actors: behaviour metrics (Table 3) and transfer across N.

The actors of a finished run (``actors/seed<s>/``, one per seed) are stacked on a member axis and
evaluated with the trainer's own ``Trainer.evaluate`` (vmapped over the members), built for a
config that differs from the training one only in what is evaluated: the number of agents
(transfer), and 300-step episodes on more envs. The networks' parameters do not depend on N
(HEPN, GraphSAGE), so a policy trained at N = 10 runs unchanged at any N; methods whose inputs
grow with N (MLP-type flat observations) are refused by the shapes, which is reported as such.

Metric definitions (spec envs.md, paper Sec. 5.5): Rendezvous ``pairwise_distance_sum`` at steps
50/100/200; Pursuit the time averages over the episode of the nearest (``d_min``), farthest
(``d_max``) and mean (``d_mean``) pursuer-to-evader distance (steps after a capture are not
counted); Collection ``pool_dist`` (mean agent-to-nearest-pool distance) at steps 50/100/200.
Pursuit also reports ``CAPTURE_KEY``: the share of the evaluation episodes that end in a capture
within the evaluation length (a capture is Pursuit's only termination); the paper gives none.
"""
from __future__ import annotations

import dataclasses
import json
import os

EVAL_SEED = 20_240_101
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


def actor_folders(run_dir: str) -> list[str]:
    with open(os.path.join(run_dir, "summary.json")) as f:
        names = json.load(f)["actors"]
    return [os.path.join(run_dir, "actors", n) for n in names]


def load_stacked(run_dir: str):
    """(stacked actor params over members, member seeds, the run's TrainConfig)."""
    import jax
    import jax.numpy as jnp
    from hepn_jax.train import export
    from hepn_jax.train.config import load_json
    config, hparams, payload = load_json(os.path.join(run_dir, "config.json"))
    actors = [export.load_actor(a) for a in actor_folders(run_dir)]
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[a.params for a in actors])
    return params, list(payload["seeds"]), config


def evaluate_run(run_dir: str, num_agents: int | None = None, episodes: int = 32,
                 length: int = 300, metric_steps=(50, 100, 200)) -> list[dict]:
    """One row per member: eval_return and every task metric, at ``num_agents`` (default: as
    trained), on ``episodes`` fresh envs of ``length`` steps (the same envs for every member)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from hepn_jax.train.trainer import make_train
    params, seeds, config = load_stacked(run_dir)
    steps = tuple(s for s in metric_steps if s <= length)
    cfg = dataclasses.replace(config, num_agents=num_agents or config.num_agents,
                              eval_envs=episodes, eval_length=length, eval_metric_steps=steps)
    trainer = make_train(cfg)
    keys = jnp.stack([jax.random.PRNGKey(EVAL_SEED)] * len(seeds))
    out = jax.device_get(trainer.members_evaluate(params, keys))
    return [{"seed": s, "num_agents": cfg.num_agents, "episodes": episodes, "length": length,
             **{k: float(np.asarray(v)[j]) for k, v in out.items()}}
            for j, s in enumerate(seeds)]


def render_episode(run_dir: str, path: str, steps: int = 300, member: int = 0,
                   stride: int = 3) -> str:
    """GIF (and last-frame PNG) of member ``member``'s deterministic episode of ``steps`` steps,
    every ``stride``-th frame, through the trainer's ``export.render_gif``."""
    from hepn_jax.train import export
    actor = export.load_actor(actor_folders(run_dir)[member])
    return export.render_gif(actor, path, steps=steps, seed=EVAL_SEED, stride=stride)
