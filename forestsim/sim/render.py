"""Pictures of a flight: trees, LiDAR rays, the path and the outcome (matplotlib, Agg).

``render_frame`` gives one RGB array (Gymnasium ``rgb_array``); ``save_episode`` writes a
PNG of the whole flight or an animated GIF (Pillow) of it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.patches import Circle

from flightd.perception import PerceptionConfig
from forestsim.sim.world import OUTCOMES, BatchWorld

OUTCOME_COLOURS = {"success": "tab:green", "collision": "tab:red", "out_of_bounds": "tab:orange",
                   "timeout": "tab:purple", "running": "tab:blue", "aborted": "tab:gray"}


def _draw(ax, trees_xy, trees_r, path, pos, rays, goal_x, half_w, title, outcome, radius):
    xlo, xhi = -4.0, goal_x + 4.0
    m = (trees_xy[:, 0] > xlo - 1) & (trees_xy[:, 0] < xhi + 1) & (np.abs(trees_xy[:, 1]) < 14)
    ax.add_collection(PatchCollection([Circle(c, r) for c, r in zip(trees_xy[m], trees_r[m])],
                                      facecolor="saddlebrown", edgecolor="k", lw=0.3))
    if rays is not None and len(rays):
        segs = [[pos, p] for p in rays]
        ax.add_collection(LineCollection(segs, colors="tab:red", lw=0.3, alpha=0.35))
    if path is not None and len(path) > 1:
        ax.plot(path[:, 0], path[:, 1], color=OUTCOME_COLOURS.get(outcome, "tab:blue"), lw=1.8)
    ax.add_patch(Circle(pos, radius, color="tab:blue", zorder=5))
    ax.axvline(goal_x, color="tab:green", ls="--", lw=1)
    ax.axvline(0.0, color="0.6", ls=":", lw=1)
    ax.set_xlim(xlo, xhi)
    ax.set_ylim(-min(half_w, 10.0), min(half_w, 10.0))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (forward)")
    ax.set_ylabel("y [m] (left)")
    ax.set_title(title)


def _rays(world: BatchWorld, i: int) -> np.ndarray | None:
    rev = world.last_rev
    if rev is None or i not in list(world.last_rev_idx):
        return None
    k = list(world.last_rev_idx).index(i)
    d = rev.distance_m[k]
    ang = np.deg2rad(np.mod(-rev.angle_cw_deg[k], 360.0))
    d = np.where(d > 0, d, world.cfg.sensor.range_max_m)
    return world.pos[i] + np.stack([d * np.cos(ang), d * np.sin(ang)], axis=1)


def render_frame(world: BatchWorld, i: int, path: np.ndarray | None = None,
                 dpi: int = 80) -> np.ndarray:
    """RGB uint8 image of world ``i`` now."""
    xy, r = world.forest_of(i)
    fig, ax = plt.subplots(figsize=(10, 3.6), dpi=dpi)
    outcome = OUTCOMES[int(world.outcome[i])]
    _draw(ax, xy, r, path, world.pos[i], _rays(world, i), world.cfg.task.goal_x_m,
          world.cfg.task.corridor_half_width_m,
          f"t = {world.steps[i] * world.cfg.drone.dt_s:5.1f} s   {outcome}", outcome,
          world.cfg.drone.drone_radius_m)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def save_flight_png(path_out: str | Path, trees_xy: np.ndarray, trees_r: np.ndarray,
                    path: np.ndarray, outcome: str, goal_x: float, title: str = "",
                    radius: float = 0.2, rays: np.ndarray | None = None) -> Path:
    """A still picture of a whole flight (used by ``forestsim render`` and the SITL demo)."""
    fig, ax = plt.subplots(figsize=(12, 4.2), dpi=110)
    pos = path[-1] if len(path) else np.zeros(2)
    _draw(ax, trees_xy, trees_r, path, pos, rays, goal_x, PerceptionConfig.range_max_m,
          title or f"outcome: {outcome}", outcome, radius)
    fig.tight_layout()
    out = Path(path_out)
    fig.savefig(out)
    plt.close(fig)
    return out


def save_gif(path_out: str | Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    from PIL import Image

    out = Path(path_out)
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(out, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return out
