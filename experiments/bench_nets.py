"""Per-graph cost of every policy network: forward and forward+backward, in-scan, vs the MLP actor.

For each method of ``hepn_jax.nets.make`` at N = 10 (4096 graphs per minibatch) and N = 30 (1024):

* fwd: a jitted ``lax.scan`` over S minibatches summing the vmapped action means;
* fwd+bwd: a jitted ``lax.scan`` over S minibatches, each a real PPO-style actor step: vmapped
  ``policy.evaluate`` (log-probs of stored actions) and ``policy.extra_loss`` (partition loss for
  HEPN/HPN), grad, global-norm clip, Adam update of the carried params and optimiser state;
* FLOPs from XLA's ``cost_analysis()`` of ONE standalone minibatch (fwd, and value_and_grad);
* % of peak: in-scan FLOP rate over this machine's fp32 matmul rate (2048^3 matmul, same process).

Compile time is reported apart from run time; run time is the median of ``--repeats`` calls.
``--variants`` adds HEPN configurations (the optimisation log); ``--interleave R`` times the chosen
networks' fwd+bwd in R interleaved rounds instead (ratios robust to the machine's drift: the
2026-12-14 21:00 UTC numbers, ``--methods mlp hepn --variants --interleave 8``). Writes a
markdown table to ``experiments/results/bench_nets.md`` (``--out``) and prints it.

    .venv/bin/python experiments/bench_nets.py [--quick] [--variants] [--methods hepn mlp]
"""
from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hepn_jax import nets
from hepn_jax.envs.base import Obs

HPARAMS = {"partition_coef": 0.1}
VARIANTS = {   # name -> HEPN config overrides (the optimisation log's switches)
    "hepn, edge stage stored (no remat)": {"remat_edges": False},
    "hepn, edge width 64": {"edge_width": 64},
    "hepn, phi_m with hidden 32": {"coord_hidden": 32},
    "hepn, edge width 32 (the studies' setting)": {"edge_width": 32},
    "hepn, relu": {"activation": "relu"},
    "hepn, width 32": {"width": 32, "edge_width": 16, "message_width": 32, "head_hidden": 32},
}


def random_obs(key, num_agents: int, dim: int = 2) -> Obs:
    """One env in the Rendezvous layout: x = [pos, vel], h = [speed, degree frac], flat + state."""
    kp, kv = jax.random.split(key)
    pos = jax.random.uniform(kp, (num_agents, dim), minval=-1.0, maxval=1.0)
    vel = 0.1 * jax.random.normal(kv, (num_agents, dim))
    diff = pos[:, None] - pos[None, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, -1) + 1e-12)
    adj = ((dist < 0.8) & ~jnp.eye(num_agents, dtype=bool)).astype(jnp.float32)
    k = min(num_agents - 1, 10)
    h = jnp.stack([jnp.linalg.norm(vel, axis=-1), adj.sum(-1) / (num_agents - 1)], -1)
    rel = diff[:, 1:k + 1]                      # stand-in neighbour table (shapes are what count)
    flat_vec = jnp.concatenate([pos[:, None], vel[:, None], rel, rel * 0.1], axis=1)
    flat_scalar = jnp.concatenate([h, jnp.ones((num_agents, k))], axis=-1)
    return Obs(x=jnp.stack([pos, vel], -1), h=h, adj=adj, flat_vec=flat_vec,
               flat_scalar=flat_scalar, state_vec=jnp.concatenate([pos, vel]),
               state_scalar=h.reshape(-1))


def make_data(policy, params, key, steps: int, batch: int, num_agents: int):
    keys = jax.random.split(key, steps * batch).reshape(steps, batch, 2)
    obs = jax.jit(jax.vmap(jax.vmap(lambda k: random_obs(k, num_agents))))(keys)
    sample = jax.jit(jax.vmap(jax.vmap(policy.sample, in_axes=(None, 0, 0)), in_axes=(None, 0, 0)))
    action, _, extras = sample(params, obs, keys)
    adv = jax.random.normal(key, action.shape[:-1])
    return obs, action, extras, adv


def build_fns(policy):
    opt = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(3e-4))

    def forward(params, obs):
        mean, _ = jax.vmap(policy.mean, in_axes=(None, 0))(params, obs)
        return jnp.sum(mean)

    def loss(params, obs, action, extras, adv):
        logp, ent, aux = jax.vmap(policy.evaluate, in_axes=(None, 0, 0, 0))(params, obs, action, extras)
        extra, _ = jax.vmap(policy.extra_loss, in_axes=(0, 0, None))(aux, adv, HPARAMS)
        return -jnp.mean(logp * adv) - 0.01 * jnp.mean(ent) + jnp.mean(extra)

    def fwd_scan(params, data):
        def body(acc, mb):
            return acc + forward(params, mb[0]), None
        return jax.lax.scan(body, jnp.zeros(()), data)[0]

    def train_scan(params, opt_state, data):
        def body(carry, mb):
            p, s = carry
            g = jax.grad(loss)(p, *mb)
            updates, s = opt.update(g, s, p)
            return (optax.apply_updates(p, updates), s), None
        return jax.lax.scan(body, (params, opt_state), data)[0]

    return opt, forward, loss, fwd_scan, train_scan


def flops_of(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan")))


def timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))              # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), compile_s


def matmul_peak(size: int = 2048, repeats: int = 5) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size))
    sec, _ = timed(lambda u, v: u @ v, a, a, repeats=repeats)
    return 2.0 * size ** 3 / sec


def bench_policy(name, policy, num_agents, batch, steps, repeats, peak):
    key = jax.random.PRNGKey(0)
    one = random_obs(key, num_agents)
    params = jax.jit(policy.init)(key, one)
    n_params = sum(int(np.prod(v.shape)) for v in jax.tree.leaves(params))
    data = make_data(policy, params, key, steps, batch, num_agents)
    opt, forward, loss, fwd_scan, train_scan = build_fns(policy)
    mb = jax.tree.map(lambda v: v[0], data)
    f_fwd = flops_of(forward, params, mb[0]) / batch
    f_bwd = flops_of(jax.value_and_grad(loss), params, *mb) / batch
    t_fwd, c_fwd = timed(fwd_scan, params, data[:1], repeats=repeats)
    t_bwd, c_bwd = timed(train_scan, params, opt.init(params), data, repeats=repeats)
    graphs = steps * batch
    return {"name": name, "N": num_agents, "B": batch, "params": n_params,
            "mflop_fwd": f_fwd / 1e6, "mflop_bwd": f_bwd / 1e6,
            "us_fwd": t_fwd / graphs * 1e6, "us_bwd": t_bwd / graphs * 1e6,
            "peak_fwd": f_fwd * graphs / t_fwd / peak, "peak_bwd": f_bwd * graphs / t_bwd / peak,
            "compile_s": c_fwd + c_bwd}


def interleaved(todo, num_agents, batch, steps, rounds) -> str:
    """fwd+bwd of every (name, policy) timed in ``rounds`` interleaved rounds (one call each per
    round): the ratio to the MLP per round is robust to the machine's drifting speed."""
    calls = {}
    for name, policy in todo:
        key = jax.random.PRNGKey(0)
        params = jax.jit(policy.init)(key, random_obs(key, num_agents))
        data = make_data(policy, params, key, steps, batch, num_agents)
        opt, _, _, _, train_scan = build_fns(policy)
        args = (params, opt.init(params), data)
        compiled = jax.jit(train_scan).lower(*args).compile()
        jax.block_until_ready(compiled(*args))
        calls[name] = (compiled, args)
    us = {name: [] for name in calls}
    for _ in range(rounds):
        for name, (compiled, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            us[name].append((time.perf_counter() - t0) / (steps * batch) * 1e6)
    lines = [f"Interleaved fwd+bwd, N = {num_agents}, {batch} graphs, {rounds} rounds:", "",
             "| network | us/graph, median (min) | x MLP, median of rounds (range) |",
             "|---|---|---|"]
    for name, t in us.items():
        ratio = [a / b for a, b in zip(t, us["mlp"])]
        lines.append(f"| {name} | {statistics.median(t):.1f} ({min(t):.1f}) | "
                     f"{statistics.median(ratio):.2f} ({min(ratio):.2f}-{max(ratio):.2f}) |")
    return "\n".join(lines)


def table(rows, peak) -> str:
    lines = [f"fp32 matmul peak measured in-process: {peak / 1e9:.0f} GFLOP/s (2048^3). "
             "Times are in-scan per graph (all N agents); fwd+bwd includes clip + Adam.", "",
             "| N, B | network | params | MFLOP/graph fwd | MFLOP/graph fwd+bwd | fwd us/graph | "
             "fwd+bwd us/graph | fwd x MLP | fwd+bwd x MLP | % peak fwd | % peak fwd+bwd | compile s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        base = next((b for b in rows if b["N"] == r["N"] and b["name"] == "mlp"), None)
        rf = f"{r['us_fwd'] / base['us_fwd']:.1f}x" if base else "-"
        rb = f"{r['us_bwd'] / base['us_bwd']:.1f}x" if base else "-"
        lines.append(f"| {r['N']}, {r['B']} | {r['name']} | {r['params']:,} | {r['mflop_fwd']:.2f} | "
                     f"{r['mflop_bwd']:.2f} | {r['us_fwd']:.1f} | {r['us_bwd']:.1f} | {rf} | {rb} | "
                     f"{100 * r['peak_fwd']:.0f}% | {100 * r['peak_bwd']:.0f}% | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", nargs="*", default=list(nets.METHODS))
    ap.add_argument("--sizes", nargs="*", default=["10:4096", "30:1024"], help="N:B pairs")
    ap.add_argument("--steps", type=int, default=4, help="minibatches per scan")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--variants", action="store_true", help="also time the HEPN variants")
    ap.add_argument("--quick", action="store_true", help="B / 8, 2 repeats (smoke run)")
    ap.add_argument("--interleave", type=int, default=0, metavar="R",
                    help="instead of the table: fwd+bwd of the networks in R interleaved rounds")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "bench_nets.md"))
    args = ap.parse_args()
    methods = ["mlp"] + [m for m in args.methods if m != "mlp"]
    peak = matmul_peak()
    rows = []
    for size in args.sizes:
        num_agents, batch = map(int, size.split(":"))
        if args.quick:
            batch, args.repeats = max(batch // 8, 1), 2
        todo = [(m, nets.make(m)) for m in methods]
        if args.variants:
            todo += [(v, nets.make("hepn", **cfg)) for v, cfg in VARIANTS.items()]
        if args.interleave:
            text = interleaved(todo, num_agents, batch, args.steps, args.interleave)
            print(text, flush=True)
            rows.append(text)
            continue
        for name, policy in todo:
            rows.append(bench_policy(name, policy, num_agents, batch, args.steps, args.repeats, peak))
            r = rows[-1]
            print(f"N={num_agents} {name}: fwd {r['us_fwd']:.1f} us, fwd+bwd {r['us_bwd']:.1f} us/graph",
                  flush=True)
    text = "\n\n".join(rows) if args.interleave else table(rows, peak)
    print(text)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("# bench_nets: per-graph network cost (CPU)\n\n" + text + "\n")


if __name__ == "__main__":
    main()
