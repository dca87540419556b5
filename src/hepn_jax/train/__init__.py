"""On-device MAPPO for every method: configs, the jitted program, sweeps and the host runner.

* :mod:`.config`: ``TrainConfig`` (static) and ``HParams`` (traced), validated, JSON round-trip.
* :mod:`.ppo`: GAE, value normalisation, clipped policy and value losses.
* :mod:`.imitation`: the optional imitation of a scripted teacher (``TrainConfig.teacher``).
* :mod:`.trainer`: ``make_train(config) -> Trainer`` with ``init``, ``update_chunk``, ``train``,
  ``evaluate``.
* :mod:`.sweep`: vmapped (and sharded / multi-process) sweeps over seeds x coefficients.
* :mod:`.runner`: host loop with progress, metrics files, evaluation, checkpoints, resume.
* :mod:`.checkpoint`, :mod:`.plots`, :mod:`.export`: orbax checkpoints, learning curves, actors.
* :mod:`.compile_cache`: JAX's persistent compilation cache for the CLI and the studies.
"""
from hepn_jax.train.config import HParams, TrainConfig, load_json, save_json
from hepn_jax.train.trainer import RunnerState, Trainer, make_train

__all__ = ["HParams", "RunnerState", "TrainConfig", "Trainer", "load_json", "make_train",
           "save_json"]
