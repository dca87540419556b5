"""Render rollouts of any task: an animated GIF (written with pillow) and still PNGs (matplotlib).

Input is a stacked sequence of world pytrees (leading time axis), e.g. ``rollout(...).worlds``
or the ``pipeline_state`` of a scan over ``env.step``; one env only (index a batch first).
Drawn: the arena, agents with velocity arrows, communication edges, and, when the world has
them (looked up by field name, so new tasks render without changes here), the evader
(``evader``, ``evader_vel``) with its sensing radius, resource pools (``pools`` with
``remaining`` units, shaded by the remaining fraction) and obstacles (``obstacles``), plus the
step number ``t``.

Choices: no pyplot (a private Agg canvas per figure, so nothing global changes); worlds with
n = 3 are drawn projected onto the first two axes; on the torus an edge is drawn only when its
minimum-image segment does not wrap.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
from PIL import Image
from hepn_jax.errors import ConfigError

_AGENT = "#1f77b4"
_EDGE = "#9ecae1"
_EVADER = "#d62728"
_POOL = "#2ca02c"
_OBSTACLE = "#7f7f7f"


def _config(env_or_config: Any):
    return getattr(env_or_config, "config", env_or_config)


def _to_numpy(worlds: Any) -> Any:
    return jax.tree.map(np.asarray, worlds)


def _frame(worlds: Any, i: int) -> Any:
    return jax.tree.map(lambda a: a[i], worlds)


def num_frames(worlds: Any) -> int:
    """Length of the leading (time) axis of a stacked world pytree."""
    return int(np.asarray(worlds.pos).shape[0])


def _edges(pos: np.ndarray, cfg) -> np.ndarray:
    diff = pos[None, :, :] - pos[:, None, :]
    dist = np.sqrt(np.sum(diff * diff, axis=-1))
    if cfg.arena == "torus":
        wrapped = diff - 2.0 * cfg.arena_size * np.round(diff / (2.0 * cfg.arena_size))
        linked = np.sqrt(np.sum(wrapped * wrapped, axis=-1)) < cfg.comm_radius
        linked &= np.isclose(dist, np.sqrt(np.sum(wrapped * wrapped, axis=-1)))
    else:
        linked = dist < cfg.comm_radius
    if getattr(cfg, "comm_global", False):
        linked = np.ones_like(linked)
    i, j = np.nonzero(np.triu(linked, k=1))
    return np.stack([pos[i, :2], pos[j, :2]], axis=1)


def draw_world(ax, world: Any, env_or_config: Any, title: str | None = None) -> None:
    """Draw one world (numpy or JAX arrays, no time axis) on the matplotlib axes ``ax``."""
    cfg = _config(env_or_config)
    world = _to_numpy(world)
    size = float(cfg.arena_size)
    ax.set_aspect("equal")
    pad = 0.05 * size
    ax.set_xlim(-size - pad, size + pad)
    ax.set_ylim(-size - pad, size + pad)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_frame_on(False)
    if cfg.arena == "disk":
        ax.add_patch(Circle((0, 0), size, fill=False, lw=1.5, color="k"))
    else:
        ax.add_patch(Rectangle((-size, -size), 2 * size, 2 * size, fill=False, lw=1.5, color="k",
                               ls="--" if cfg.arena == "torus" else "-"))
    if hasattr(world, "obstacles"):
        radius = float(getattr(cfg, "obstacle_radius", 1.0))
        for c in np.atleast_2d(world.obstacles):
            ax.add_patch(Circle(tuple(c[:2]), radius, color=_OBSTACLE, alpha=0.8))
    if hasattr(world, "pools"):
        radius = float(getattr(cfg, "pool_radius", 1.0))
        capacity = float(getattr(cfg, "pool_capacity", 1.0))
        remaining = np.atleast_1d(getattr(world, "remaining", np.full(len(world.pools), capacity)))
        for c, left in zip(np.atleast_2d(world.pools), remaining):
            frac = float(np.clip(left / capacity, 0.0, 1.0))
            ax.add_patch(Circle(tuple(c[:2]), radius, color=_POOL, alpha=0.15 + 0.6 * frac))
            ax.add_patch(Circle(tuple(c[:2]), radius, fill=False, color=_POOL, lw=1.0))
            ax.text(c[0], c[1], f"{left:.0f}", ha="center", va="center", fontsize=7)
    pos, vel = world.pos[:, :2], world.vel[:, :2]
    ax.add_collection(LineCollection(_edges(world.pos, cfg), colors=_EDGE, linewidths=0.6,
                                     zorder=1))
    ax.scatter(pos[:, 0], pos[:, 1], s=18, color=_AGENT, zorder=3)
    arrow = 0.08 * size                                 # arrow length at top speed
    ax.quiver(pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1], color=_AGENT, angles="xy",
              scale_units="xy", scale=float(cfg.max_speed) / arrow, width=0.004, zorder=4)
    if hasattr(world, "evader"):
        e = np.asarray(world.evader)[:2]
        sense = getattr(cfg, "evader_sense_radius", None)
        if sense is not None:
            ax.add_patch(Circle(tuple(e), float(sense), fill=False, color=_EVADER, ls=":", lw=0.8))
        ax.scatter([e[0]], [e[1]], s=70, marker="*", color=_EVADER, zorder=5)
        if hasattr(world, "evader_vel"):
            ev = np.asarray(world.evader_vel)[:2]
            ax.quiver([e[0]], [e[1]], [ev[0]], [ev[1]], color=_EVADER, angles="xy",
                      scale_units="xy", scale=float(getattr(cfg, "evader_speed", 1.0)) / arrow,
                      width=0.005, zorder=5)
    step = int(np.asarray(world.t)) if hasattr(world, "t") else None
    label = title or ""
    if step is not None:
        label = f"{label}  step {step}".strip()
    ax.set_title(label, fontsize=9)


def _figure(world, env_or_config, title, dpi) -> Image.Image:
    fig = Figure(figsize=(4, 4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
    draw_world(ax, world, env_or_config, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    buf.seek(0)
    return Image.open(buf).convert("RGB")


def save_png(worlds: Any, env_or_config: Any, path: str | Path, index: int = -1,
             title: str | None = None, dpi: int = 100) -> Path:
    """Write frame ``index`` of the stacked ``worlds`` as a PNG; returns the path."""
    worlds = _to_numpy(worlds)
    path = Path(path)
    _figure(_frame(worlds, index), env_or_config, title, dpi).save(path, format="PNG")
    return path


def save_gif(worlds: Any, env_or_config: Any, path: str | Path, fps: int = 10, stride: int = 1,
             title: str | None = None, dpi: int = 80) -> Path:
    """Write every ``stride``-th frame of the stacked ``worlds`` as an animated GIF (pillow)."""
    if not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"invalid config: stride={stride!r}; allowed: an integer >= 1")
    if not fps > 0:
        raise ConfigError(f"invalid config: fps={fps!r}; allowed: a number > 0")
    worlds = _to_numpy(worlds)
    frames = [_figure(_frame(worlds, i), env_or_config, title, dpi)
              for i in range(0, num_frames(worlds), stride)]
    path = Path(path)
    frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:],
                   duration=int(1000 / fps), loop=0)
    return path


def render_rollout(worlds: Any, env_or_config: Any, gif_path: str | Path | None = None,
                   png_path: str | Path | None = None, **kwargs) -> dict[str, Path]:
    """Write the GIF and/or the last-frame PNG of a rollout; returns the written paths."""
    out = {}
    title = kwargs.pop("title", None)
    if gif_path is not None:
        out["gif"] = save_gif(worlds, env_or_config, gif_path, title=title, **kwargs)
    if png_path is not None:
        out["png"] = save_png(worlds, env_or_config, png_path, title=title)
    return out
