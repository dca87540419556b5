"""``hepn-train``: train, sweep, resume, evaluate, export and plot from the command line.

    hepn-train [train] --task pursuit --method hepn --num-agents 10      # one run (or --seeds S)
    hepn-train sweep --task rendezvous --coefs 0 0.01 0.1 --seeds 3      # vmapped grid
    hepn-train sweep --sweep lr=3e-4,1e-3 ent_coef=0,0.01 --seeds 2      # any traced field
    hepn-train resume RUN_DIR [--total-steps 200000]                    # continue exactly
    hepn-train eval RUN_DIR          hepn-train export RUN_DIR          hepn-train plot RUN_DIR...

Every field of ``TrainConfig`` and ``HParams`` is an option (``--help`` of a subcommand lists
them with their defaults); ``--env/--eval-env/--net/--critic`` take JSON dicts of extra task,
evaluation-task, network and critic settings. A run folder holds config.json,
metrics.{jsonl,csv}, eval.{jsonl,csv}, checkpoints/, learning_curve.png, eval_curve.png,
actor/ (exported policy) and episode.gif.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

COMMANDS = ("train", "sweep", "resume", "eval", "export", "plot")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _optional_float(text: str):
    return None if text.strip().lower() in ("none", "null") else float(text)


def _add_dataclass(parser, cls, skip=()):
    group = parser.add_argument_group(cls.__name__)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        doc = f"{cls.__name__}.{f.name}"
        if isinstance(default, dict):
            group.add_argument(_flag(f.name), type=json.loads, default=default,
                               help=f"{doc}: JSON dict of extra settings")
        elif isinstance(default, bool):
            group.add_argument(_flag(f.name), type=lambda s: s.lower() in ("1", "true", "yes"),
                               default=default, metavar="BOOL", help=doc)
        elif f.name == "total_steps":
            group.add_argument(_flag(f.name), type=int, default=None,
                               help=f"{doc} (default: the task's budget, config.TASK_STEPS)")
        elif isinstance(default, tuple):
            group.add_argument(_flag(f.name), type=int, nargs="+", default=list(default), help=doc)
        elif default is None:                      # an optional number: "none" leaves it unset
            group.add_argument(_flag(f.name), type=_optional_float, default=None,
                               metavar="NUMBER|none", help=doc)
        else:
            group.add_argument(_flag(f.name), type=type(default), default=default, help=doc)


def _common(parser):
    from hepn_jax.train.config import HParams, TrainConfig
    parser.add_argument("--seeds", type=int, default=1, help="number of seeds (0..S-1 + --seed)")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--run-dir", default=None, help="run folder (default runs/<name>-<time>)")
    parser.add_argument("--runs-root", default="runs", help="where default run folders go")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-gif", action="store_true", help="skip the episode GIF at the end")
    parser.add_argument("--gif-steps", type=int, default=200, help="steps in the episode GIF")
    parser.add_argument("--devices", type=int, default=1,
                        help="CPU devices to expose (XLA host platform); >1 shards members")
    _add_dataclass(parser, TrainConfig)
    _add_dataclass(parser, HParams)


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    ap = argparse.ArgumentParser(prog="hepn-train", description=__doc__.split("\n")[0],
                                 formatter_class=fmt,
                                 epilog="Without a subcommand, 'train' is assumed.")
    sub = ap.add_subparsers(dest="command")
    _common(sub.add_parser("train", help="train one run (all seeds vmapped)", formatter_class=fmt))
    sw = sub.add_parser("sweep", help="seeds x traced hyper-parameters, one program",
                        formatter_class=fmt)
    _common(sw)
    sw.add_argument("--sweep", nargs="+", default=None, metavar="NAME=V1,V2",
                    help="traced hyper-parameters to sweep, e.g. lr=3e-4,1e-3 ent_coef=0,0.01 "
                         "(any HParams field); replaces --coefs")
    sw.add_argument("--sweep-mode", default="grid", choices=["grid", "list"],
                    help="grid: every combination; list: the i-th value of every field together")
    sw.add_argument("--coefs", type=float, nargs="+", default=[0, 0.01, 0.05, 0.1, 0.5, 1],
                    help="partition-loss coefficients (the same as --sweep partition_coef=...)")
    sw.add_argument("--mode", default="auto", choices=["auto", "single", "shard", "processes"],
                    help="auto = the mode measured fastest for the method: one process for "
                         "hepn/epn/hpn, one pinned process per core for the others (>= 2 members "
                         "and cores), else single")
    sw.add_argument("--processes", type=int, default=2, help="worker processes in mode processes")
    rs = sub.add_parser("resume", help="continue a run from its last checkpoint", formatter_class=fmt)
    rs.add_argument("run_dir")
    rs.add_argument("--total-steps", type=int, default=None, help="new total (default: as saved)")
    rs.add_argument("--no-progress", action="store_true", help="as for train")
    rs.add_argument("--no-gif", action="store_true", help="as for train")
    rs.add_argument("--gif-steps", type=int, default=200, help="steps in the episode GIF")
    ev = sub.add_parser("eval", help="deterministic evaluation of the last checkpoint",
                        formatter_class=fmt)
    ev.add_argument("run_dir")
    ex = sub.add_parser("export", help="export member 0's actor (+ GIF)", formatter_class=fmt)
    ex.add_argument("run_dir")
    ex.add_argument("--member", type=int, default=0)
    ex.add_argument("--out", default=None, help="default RUN_DIR/actor")
    ex.add_argument("--no-gif", action="store_true", help="skip the GIF")
    ex.add_argument("--gif-steps", type=int, default=200, help="steps in the episode GIF")
    pl = sub.add_parser("plot", help="learning curves of runs on one figure", formatter_class=fmt)
    pl.add_argument("run_dirs", nargs="+")
    pl.add_argument("--out", default="learning_curves.png")
    pl.add_argument("--y", default="episode_return", help="metric (eval_return uses eval.jsonl)")
    pl.add_argument("--spread", default="std", choices=["std", "minmax"])
    return ap


def _configs(a):
    from hepn_jax.train.config import HParams, TrainConfig
    from hepn_jax.train.config import TASK_STEPS
    cfg = {f.name: getattr(a, f.name) for f in dataclasses.fields(TrainConfig)}
    cfg["eval_metric_steps"] = tuple(cfg["eval_metric_steps"])
    if cfg["total_steps"] is None:
        cfg["total_steps"] = TASK_STEPS.get(cfg["task"], TrainConfig.total_steps)
    hp = {f.name: getattr(a, f.name) for f in dataclasses.fields(HParams)}
    return TrainConfig(**cfg).validate(), HParams(**hp).validate()


def _run_dir(a, config) -> str:
    if a.run_dir:
        return a.run_dir
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join(a.runs_root, f"{config.task}-{config.method}-N{config.num_agents}-{stamp}")


def finish(runner, gif: bool = True, gif_steps: int = 200, member: int = 0) -> dict:
    """Plots, exported actor, outcome against the references and episode GIF of a finished run;
    returns their paths."""
    import jax
    from hepn_jax.train import export, plots
    from hepn_jax.train.outcome import write_outcome
    out = {"plots": plots.plot_run(runner.run_dir)}
    out["outcome"] = write_outcome(runner)
    params = jax.tree.map(lambda x: x[member], runner.state.actor_params)
    out["actor"] = export.export_actor(os.path.join(runner.run_dir, "actor"), runner.config, params)
    if gif:
        actor = export.load_actor(out["actor"])
        out["gif"] = export.render_gif(actor, os.path.join(runner.run_dir, "episode.gif"),
                                       steps=gif_steps, seed=runner.members[member][0])
    return out


def _report(run_dir, summary, extra):
    rate = summary["steps_per_s"]
    rate = (f"{rate:,.0f} env-steps/s" if rate == rate      # NaN: only compiling chunks ran
            else "rate not measured (every chunk included compilation)")
    print(f"\ntrained {summary['env_steps']:,} env steps x {summary['members']} member(s); "
          f"{rate}; last episode return {summary['episode_return']:.3f}")
    for k, v in extra.items():
        print(f"  {k}: {v}")
    print(f"run folder: {os.path.abspath(run_dir)}")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["train"] + argv
    a = build_parser().parse_args(argv)
    devices = getattr(a, "devices", 1)
    if devices > 1:   # must be set before jax initialises its backend
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={devices}")
    from hepn_jax.train import compile_cache
    from hepn_jax.train.checkpoint import CheckpointError
    from hepn_jax.train.runner import TrainingDiverged
    try:
        compile_cache.enable()       # HEPN_XLA_CACHE: a later process loads what this compiles
        return _dispatch(a)
    except (ValueError, CheckpointError, TrainingDiverged) as e:
        print(f"hepn-train: error: {e}", file=sys.stderr)
        return 2


def _dispatch(a) -> int:
    from hepn_jax.train import plots
    from hepn_jax.train.runner import Runner, open_run
    from hepn_jax.train.sweep import members_of, parse_sweep, run_sweep
    if a.command in ("train", "sweep"):
        config, hparams = _configs(a)
        seeds = list(range(a.seed, a.seed + a.seeds))
        run_dir = _run_dir(a, config)
        if a.command == "train":
            runner = Runner(config, [(s, hparams) for s in seeds], run_dir,
                            progress=not a.no_progress)
            summary = runner.run()
            _report(run_dir, summary, finish(runner, not a.no_gif, a.gif_steps))
        else:
            axes = (parse_sweep(a.sweep) if a.sweep else
                    {"partition_coef": [float(c) for c in a.coefs]})
            members = members_of(seeds, axes, hparams, a.sweep_mode)
            mode = "shard" if a.mode == "auto" and a.devices > 1 else a.mode
            summary = run_sweep(config, members, run_dir, mode=mode, processes=a.processes,
                                progress=not a.no_progress)
            _report(run_dir, summary, {"mode": summary["mode"],
                                       "plots": plots.plot_run(run_dir)})
        return 0
    if a.command == "resume":
        runner = open_run(a.run_dir, a.total_steps, progress=not a.no_progress)
        summary = runner.run()
        _report(a.run_dir, summary, finish(runner, not a.no_gif, a.gif_steps))
        return 0
    if a.command in ("eval", "export"):
        runner = open_run(a.run_dir, progress=False)
        if a.command == "eval":
            for row in runner.evaluate(write=False):
                print(json.dumps(row))
        else:
            import jax
            from hepn_jax.train import export
            params = jax.tree.map(lambda x: x[a.member], runner.state.actor_params)
            out = export.export_actor(a.out or os.path.join(a.run_dir, "actor"), runner.config, params)
            print(f"actor: {out}")
            if not a.no_gif:
                gif = export.render_gif(export.load_actor(out), os.path.join(out, "episode.gif"),
                                        steps=a.gif_steps)
                print(f"gif: {gif}")
        return 0
    if a.command == "plot":
        file = "eval.jsonl" if a.y.startswith("eval") else "metrics.jsonl"
        print(plots.plot_runs(a.run_dirs, a.out, y=a.y, file=file, spread=a.spread))
        return 0
    raise AssertionError(a.command)


if __name__ == "__main__":
    sys.exit(main())
