"""Environment throughput: env-steps/s and agent-steps/s of the batched training step.

For each task at N = 10 with 1, 64, 1024 and 4096 parallel envs, at N = 30 and 100 with 1024
envs, and at N = 10 with 1024 and 4096 envs with ``max_neighbours=0`` (no neighbour rows in the
flat obs, which graph methods never read): a jitted ``lax.scan`` of 128 ``TrainingWrapper.step``
calls (observation included: the whole State, obs and final_obs too, is the scan carry;
episode_length 100, so every env auto-resets once inside the timed scan). Random actions are
drawn once before timing (a pool of 8 batches cycled through) so the RNG is not what is
measured. Compile time is reported apart; run time is the best of 3; agent-steps per CPU-second
(process CPU time) is printed too, being less sensitive than wall time to other processes
sharing the cores. A plain NumPy implementation of
the Rendezvous step (dynamics, reward, metrics and the same observation with its
k-nearest-neighbour table), vectorised over envs and agents, runs on the same sizes in the same
process, each right after its JAX row; the table prints JAX / NumPy, a rough yardstick of the
code's speed across the machine's slow and fast windows (NumPy runs on one core, the JAX step on
both, so a window can slow them unequally). A second table times the two neighbour searches
(``neighbour_search="rank"`` and ``"top_k"``, identical tables) in interleaved rounds at N = 10
(4096 envs) and N = 30 (1024 envs), for every task.

Usage: python experiments/bench_envs.py [--quick]
(adds its table at the top of experiments/results/bench_envs.md, earlier runs kept below it)
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax import envs
from hepn_jax.envs import geometry as geo
from machine import cpu_model

T, POOL, EPISODE = 128, 8, 100


def compiled_scan(task: str, n_agents: int, n_envs: int, steps: int = T, **env_kwargs):
    """(compile seconds, the first step's rewards, run()) for a jitted scan of ``steps``
    TrainingWrapper steps."""
    env = envs.make(task, num_agents=n_agents, **env_kwargs)
    wrapped = envs.TrainingWrapper(env, episode_length=EPISODE)
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    actions = jax.random.normal(jax.random.PRNGKey(1), (POOL, n_envs, n_agents, env.config.dim))
    state = jax.jit(wrapped.reset)(keys)

    def run(state, actions):
        def body(s, i):
            s = wrapped.step(s, actions[i % POOL])
            return s, s.reward
        return jax.lax.scan(body, state, jnp.arange(steps))

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(state, actions).compile()
    compile_s = time.perf_counter() - t0
    _, rewards = jax.block_until_ready(compiled(state, actions))
    return compile_s, np.asarray(rewards[0]), lambda: jax.block_until_ready(
        compiled(state, actions))


def bench_jax(task: str, n_agents: int, n_envs: int, reps: int = 3, **env_kwargs):
    compile_s, _, run = compiled_scan(task, n_agents, n_envs, **env_kwargs)
    best, best_cpu = float("inf"), float("inf")
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        run()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return compile_s, T * n_envs / best, T * n_envs / best_cpu


def ab_search(task: str, n_agents: int, n_envs: int, rounds: int = 5):
    """Interleaved rounds of the same scan with neighbour_search "rank" and "top_k": the
    per-round speed-up of rank (time of top_k / time of rank), robust to the machine's drift."""
    runs = {s: compiled_scan(task, n_agents, n_envs, neighbour_search=s)[2]
            for s in ("rank", "top_k")}
    ratios = []
    for _ in range(rounds):
        took = {}
        for s, run in runs.items():
            t0 = time.perf_counter()
            run()
            took[s] = time.perf_counter() - t0
        ratios.append(took["top_k"] / took["rank"])
    return ratios


# --- plain NumPy Rendezvous (batched over envs and agents) ------------------------------------
def _norm(v):
    return np.sqrt(np.sum(v * v, axis=-1, keepdims=True))


def numpy_rendezvous_step(pos, vel, u, c):
    """One env step for (B, N, n) arrays: dynamics, reward, metrics and the observation."""
    u = u * np.minimum(1.0, 1.0 / np.maximum(_norm(u), 1e-12))
    for _ in range(c.substeps):
        vel = (1 - c.damping) * vel + c.accel * u * c.dt
        vel = vel * np.minimum(1.0, c.max_speed / np.maximum(_norm(vel), 1e-12))
        pos = pos + vel * c.dt
        r = _norm(pos)
        out = r > c.arena_size
        normal = pos / np.maximum(r, 1e-12)
        pos = np.where(out, normal * c.arena_size, pos)
        v_out = np.sum(vel * normal, axis=-1, keepdims=True)
        vel = np.where(out & (v_out > 0), vel - v_out * normal, vel)
    b, n, _ = pos.shape
    diff = pos[:, None, :, :] - pos[:, :, None, :]
    dist = np.sqrt(np.sum(diff * diff, axis=-1))
    pairs = n * (n - 1) / 2
    reward = -0.5 * np.sum(np.minimum(dist, c.comm_radius) / c.comm_radius, (1, 2)) / pairs \
        - c.action_penalty * np.mean(u * u, axis=(1, 2))
    eye = np.eye(n, dtype=bool)
    adj = ((dist < c.comm_radius) & ~eye).astype(np.float32)
    metrics = (0.5 * dist.sum((1, 2)), dist.max((1, 2)), adj.mean((1, 2)))
    k = min(n - 1, c.max_neighbours)
    key = np.where(eye | (adj == 0), np.inf, dist)
    idx = np.argsort(key, axis=-1, kind="stable")[..., :k] if k else np.zeros((b, n, 0), int)
    valid = np.take_along_axis(adj, idx, axis=-1)
    rel_pos = np.take_along_axis(diff, idx[..., None], axis=2) * valid[..., None]
    rel_vel = (vel[np.arange(b)[:, None, None], idx] - vel[:, :, None]) * valid[..., None]
    speed = _norm(vel)[..., 0]
    h = np.stack([speed, adj.sum(-1) / (n - 1)], -1)
    flat_vec = np.concatenate([pos[:, :, None], vel[:, :, None], rel_pos, rel_vel], axis=2)
    flat_scalar = np.concatenate([h, valid], axis=-1)
    obs = (np.stack([pos, vel], -1), h, adj, flat_vec, flat_scalar)
    return pos, vel, reward, metrics, obs


def bench_numpy(n_agents: int, n_envs: int, steps: int, **env_kwargs):
    c = envs.make("rendezvous", num_agents=n_agents, **env_kwargs).config
    rng = np.random.default_rng(0)
    pos = rng.uniform(-30, 30, (n_envs, n_agents, 2)).astype(np.float32)
    vel = np.zeros_like(pos)
    actions = rng.normal(size=(POOL, n_envs, n_agents, 2)).astype(np.float32)
    t0 = time.perf_counter()
    for i in range(steps):
        pos, vel, *_ = numpy_rendezvous_step(pos, vel, actions[i % POOL], c)
    return steps * n_envs / (time.perf_counter() - t0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only N=10 at 1 and 64 envs")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_envs.md"))
    args = parser.parse_args()
    # (N, envs, max_neighbours): the default flat obs keeps 10 nearest neighbours; 0 keeps none
    # (graph methods never read them), which skips the step's neighbour search
    sizes = [(10, 1, 10), (10, 64, 10), (10, 1024, 10), (10, 4096, 10), (30, 1024, 10),
             (100, 1024, 10), (10, 1024, 0), (10, 4096, 0)]
    if args.quick:
        sizes = sizes[:2]
    rows = []
    for task in envs.TASKS:
        for n_agents, n_envs, m in sizes:
            compile_s, eps, eps_cpu = bench_jax(task, n_agents, n_envs, max_neighbours=m)
            ratio = ""
            np_eps = ""
            if task == "rendezvous":   # timed right after its JAX row: the ratio sees one window
                base = bench_numpy(n_agents, n_envs, max(2, min(T, 20000 // n_envs)),
                                   max_neighbours=m)
                np_eps, ratio = f"{base:,.0f}", f"{eps / base:.1f}x"
            rows.append(f"| {task} | {n_agents} | {n_envs} | {m} | {compile_s:.1f} | {eps:,.0f} | "
                        f"{eps * n_agents:,.0f} | {eps_cpu * n_agents:,.0f} | {np_eps} | "
                        f"{ratio} |")
            print(rows[-1], flush=True)
    header = [
        f"Environment throughput ({cpu_model()}, "
        f"{os.cpu_count()} CPU cores, jax {jax.__version__} on {jax.default_backend()}; "
        f"scan of {T} TrainingWrapper steps incl. observation and auto-reset, best of 3; "
        f"load average {os.getloadavg()[0]:.1f} at the end of the run; agent-steps/CPU-s divides "
        "by the process's CPU time instead of wall time).",
        "",
        "| task | N | envs | max_neighbours | compile s | env-steps/s | agent-steps/s | "
        "agent-steps/CPU-s | NumPy env-steps/s | JAX / NumPy |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    table = "\n".join(header + rows) + "\n"
    if not args.quick:
        ab = ["", f"Neighbour search, rank against top_k (the default \"auto\" ranks up to "
              f"N = {geo.RANK_SEARCH_MAX_AGENTS}): identical tables; speed-up of the whole scan, "
              "median and range of 5 interleaved rounds.", "",
              "| task | N | envs | rank / top_k speed | range |", "|---|---|---|---|---|"]
        for task in envs.TASKS:
            for n_agents, n_envs in [(10, 4096), (30, 1024)]:
                r = sorted(ab_search(task, n_agents, n_envs))
                ab.append(f"| {task} | {n_agents} | {n_envs} | {r[len(r) // 2]:.2f}x | "
                          f"{r[0]:.2f}-{r[-1]:.2f}x |")
                print(ab[-1], flush=True)
        table += "\n".join(ab) + "\n"
    print("\n" + table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    earlier = out.read_text() if out.exists() else ""     # newest run first, history kept below
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out.write_text(f"# Run of {stamp}\n\n{table}" + (f"\n{earlier}" if earlier else ""))


if __name__ == "__main__":
    main()
