"""Every policy network of the paper, built by name: ``make(method, **config) -> Policy``.

=========  ==================================================  ===========================
method     network (module)                                    notes
=========  ==================================================  ===========================
hepn       HEPN (nets.hepn.HEPN)                               partition loss in aux
epn        HEPN without hierarchy (``hierarchical=False``)     ablation, Table 1
hpn        hierarchy without equivariance (nets.hpn.HPN)       ablation, Table 1
gpn        GraphSAGE (nets.graphsage.GraphSAGE)                ablation = GraphSAGE (paper)
graphsage  GraphSAGE, two mean-aggregator layers               baseline
mlp        MAPPO MLP actor on obs.flat (nets.mlp.MLPActor)     baseline
esp        the MLP actor as ``ESPPolicy`` (group, coef)        trainer adds augmentation
gcs        DAG generator + sequential actor (``GCSPolicy``)    generator loss in extra_loss
=========  ==================================================  ===========================

Every method takes ``init_log_std`` (default -1.0, the shared Gaussian log-std's initial value),
its bounds ``log_std_min`` (-3.0) and ``log_std_max`` (-0.5), ``obs_transform`` ("log"; or
"linear"), ``obs_scale`` (1.0; the trainer sets 1 / arena_size for "linear") and ``mean_bound``
("tanh" maps the mean radially into the unit ball, ``api.bound_mean``; "none") besides its own
fields (:func:`defaults` lists them; ``pair_term``, "none" or "radial", adds
``nets.mlp.RadialPairs`` to the mean of every method but hpn; the trainer's default on Collection,
``train.config.TASK_NET_DEFAULTS``). Unknown methods, unknown fields
and invalid values raise ``ValueError`` naming the field and the allowed values, before
anything is traced.
``make_critic(**config)`` builds the centralised MAPPO critic shared by every method.
HEPN/EPN/HPN are imported lazily so this module imports even while they are being edited.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

from hepn_jax.nets.api import MEAN_BOUNDS, OBS_TRANSFORMS, Policy
from hepn_jax.nets.mlp import PAIR_TERMS
from hepn_jax.nets import esp as esp_choices   # its choice tuples validate the config
from hepn_jax.errors import fail

METHODS = ("hepn", "epn", "hpn", "gpn", "mlp", "esp", "graphsage", "gcs")
_ACTIVATIONS = ("relu", "tanh", "silu")


_fail = fail                      # modules and tests import it under this name


def _int(lo: int) -> Callable:
    def check(field, v):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            _fail(field, v, f"an integer >= {lo}")
    return check


def _choice(*options) -> Callable:
    def check(field, v):
        if not isinstance(v, type(options[0])) or v not in options:
            _fail(field, v, " | ".join(map(str, options)))
    return check


def _number(lo: float = -math.inf) -> Callable:
    def check(field, v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
            _fail(field, v, "a finite number" + (f" >= {lo}" if lo > -math.inf else ""))
    return check


OBS_TRANSFORM = "log"      # every actor's and the critic's default (docs/hepn.md, "Observation scale")
# field -> (default, validator), per method family (defaults must match the classes').
_COMMON = {"init_log_std": (-1.0, _number()), "log_std_min": (-3.0, _number()),
           "log_std_max": (-0.5, _number()), "obs_scale": (1.0, _number(1e-12)),
           "obs_transform": (OBS_TRANSFORM, _choice(*OBS_TRANSFORMS)),
           "mean_bound": ("tanh", _choice(*MEAN_BOUNDS))}
_MLP = {"hidden": (64, _int(1)), "layers": (2, _int(1)), "activation": ("relu", _choice(*_ACTIVATIONS))}
_PAIR_TERM = {"pair_term": ("none", _choice(*PAIR_TERMS))}     # nets.mlp.RadialPairs
_MLP_ACTOR = {**_MLP, **_PAIR_TERM}
_SAGE = {"hidden": (64, _int(1)), "layers": (2, _int(1)),
         "activation": ("relu", _choice(*_ACTIVATIONS)), "features": ("node", _choice("node", "flat")),
         "normalise": (True, _choice(True, False)), **_PAIR_TERM}
_ESP = {**_MLP_ACTOR, "group": ("c4", _choice(*esp_choices.GROUP_KINDS)), "group_size": (4, _int(1)),
        "consistency_coef": (0.1, _number(0.0)),
        "old_log_prob": ("behaviour", _choice(*esp_choices.OLD_LOG_PROBS))}
_GCS = {**_MLP_ACTOR, "gen_hidden": (64, _int(1)), "gcs_coef": (1.0, _number(0.0)),
        "acyclic_coef": (1.0, _number(0.0)),
        "acyclicity": ("none", _choice("none", "notears", "poly"))}


def _core_fields(method: str) -> dict:
    """Fields of nets-core's config dataclasses (validated by their ``validate``)."""
    if method == "hpn":
        from hepn_jax.nets.hpn import HPNConfig as cfg
    else:
        from hepn_jax.nets.hepn import HEPNConfig as cfg
    fields = {f.name: (f.default, None) for f in dataclasses.fields(cfg)}
    if method == "epn":
        fields.pop("hierarchical", None)
    return fields


def _fields(method: str) -> dict:
    own = {"mlp": _MLP_ACTOR, "esp": _ESP, "graphsage": _SAGE, "gpn": _SAGE, "gcs": _GCS}
    return {**_COMMON, **(own[method] if method in own else _core_fields(method))}


def defaults(method: str) -> dict:
    """The config fields ``make(method, ...)`` accepts, with their defaults."""
    _check_method(method)
    return {k: d for k, (d, _) in _fields(method).items()}


# Saved run configs (``config.json``) and exported actors (``actor.json``) record only the network
# fields that were set, so a default that changes would silently change an old file's network. The
# files carry a ``format``; loading one of an older format first fills the defaults it was saved
# under. Format 1 -> 2: HEPN's and EPN's ``edge_width`` default went from 32 to 16. Format 2 -> 3:
# every method's log-std got bounds and a smaller initial value ("*": every method). Format 3 -> 4:
# the log-radial observation map. Format 4 -> 5: the policy mean bounded radially. Format 5 -> 6:
# Collection's defaults (a dearer collision, the radial pair term;
# ``train.config.LEGACY_TASK_DEFAULTS``). Format 6 -> 7: Collection's collision margin 0 -> 0.5.
NET_FORMAT = 7
LEGACY_DEFAULTS = {1: {"hepn": {"edge_width": 32}, "epn": {"edge_width": 32}},
                   2: {"*": {"init_log_std": -0.5, "log_std_min": -20.0, "log_std_max": 2.0,
                         "obs_scale": 1.0}},
                   3: {"*": {"obs_transform": "linear"}},
                   4: {"*": {"mean_bound": "none"}}}


def legacy_defaults(method: str, file_format: int) -> dict:
    """The network defaults of ``method`` that changed since a file of ``file_format`` was saved,
    with the values it was saved under (empty for a current file)."""
    _check_method(method)
    out = {}
    for fmt in range(int(file_format), NET_FORMAT):
        changed = LEGACY_DEFAULTS.get(fmt, {})
        out.update({**changed.get("*", {}), **changed.get(method, {})})
    return out


def with_legacy_defaults(method: str, net: dict, file_format: int) -> dict:
    """``net`` as saved in a file of ``file_format``, with the defaults it was saved under."""
    return {**legacy_defaults(method, file_format), **net}


def _check_method(method):
    if method not in METHODS:
        _fail("method", method, " | ".join(METHODS))


def _validated(method: str, config: dict) -> dict:
    fields = _fields(method)
    for key, value in config.items():
        if key not in fields:
            _fail(key, value, f"a config field of '{method}': " + ", ".join(sorted(fields)))
        check = fields[key][1]
        if check is not None:
            check(key, value)
    return {**{k: d for k, (d, _) in fields.items()}, **config}


def make(method: str, **config) -> Policy:
    """The Policy of ``method`` (see the module table) with ``config`` overriding defaults."""
    _check_method(method)
    cfg = _validated(method, config)
    if cfg["log_std_min"] > cfg["log_std_max"]:
        _fail("log_std_min", cfg["log_std_min"], f"a number <= log_std_max={cfg['log_std_max']}")
    dist = {k: float(cfg.pop(k)) for k in ("log_std_min", "log_std_max", "obs_scale")}
    dist["obs_transform"] = cfg.pop("obs_transform")
    dist["mean_bound"] = cfg.pop("mean_bound")
    log_std = float(cfg.pop("init_log_std"))
    if method in ("hepn", "epn", "hpn"):
        from hepn_jax.nets import hepn
        return Policy(method, hepn.build(method, **cfg), log_std, **dist)
    if method in ("mlp", "esp"):
        from hepn_jax.nets.mlp import MLPActor
        module = MLPActor(cfg.pop("hidden"), cfg.pop("layers"), cfg.pop("activation"),
                          cfg.pop("pair_term"))
        if method == "mlp":
            return Policy(method, module, log_std, **dist)
        from hepn_jax.nets.esp import ESPPolicy
        return ESPPolicy(method, module, log_std, **dist, **cfg)
    if method in ("graphsage", "gpn"):
        from hepn_jax.nets.graphsage import GraphSAGE
        return Policy(method, GraphSAGE(**cfg), log_std, **dist)
    from hepn_jax.nets.gcs import GCSNet, GCSPolicy
    module = GCSNet(cfg.pop("hidden"), cfg.pop("layers"), cfg.pop("activation"), cfg.pop("gen_hidden"),
                    cfg.pop("pair_term"))
    return GCSPolicy(method, module, log_std, **dist, **cfg)


_CRITIC = {"hidden": (64, _int(1)), "layers": (2, _int(1)),
           "activation": ("relu", _choice(*_ACTIVATIONS)),
           "obs_scale": (1.0, _number(1e-12)), "obs_transform": (OBS_TRANSFORM, _choice(*OBS_TRANSFORMS)),
           "per_agent": (False, _choice(True, False)),
           "noise_gain": (False, _choice(True, False)),
           "inputs": ("state", _choice("state", "agents"))}


def make_critic(**config):
    """The centralised MAPPO critic (nets.critic.Critic): fields hidden=64, layers=2, activation,
    obs_scale=1.0 (multiplies the state's vectors), obs_transform="log" | "linear" (then maps
    them, nets.api.scale_obs), per_agent=False (one
    value per agent from the state and its own observation), inputs="state" | "agents" (an MLP
    over the global state, or Deep Sets over the agents' own observations,
    nets.critic.CriticNet), noise_gain=False (also the per-agent noise gains of counterfactual
    credit, nets.critic.NoiseGainNet)."""
    from hepn_jax.nets.critic import Critic, CriticNet, NoiseGainNet
    for key, value in config.items():
        if key not in _CRITIC:
            _fail(key, value, "a critic config field: " + ", ".join(sorted(_CRITIC)))
        _CRITIC[key][1](key, value)
    config = dict(config)
    scale = float(config.pop("obs_scale", 1.0))
    transform = config.pop("obs_transform", _CRITIC["obs_transform"][0])
    gain = (NoiseGainNet(hidden=config.get("hidden", 64), layers=config.get("layers", 2),
                         activation=config.get("activation", "relu"))
            if config.pop("noise_gain", False) else None)
    return Critic(CriticNet(**config), obs_scale=scale, obs_transform=transform, gain_module=gain)


__all__ = ["METHODS", "NET_FORMAT", "Policy", "defaults", "legacy_defaults", "make", "with_legacy_defaults", "make_critic"]
