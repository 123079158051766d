"""Pictures of a flight: trees, LiDAR rays, the path and the outcome (matplotlib, Agg).

``render_frame`` gives one RGB array (Gymnasium ``rgb_array``); ``save_episode`` writes a
PNG of the whole flight or an animated GIF (Pillow) of it.

What the LiDAR saw is drawn by what answered: each return is put on the obstacle whose
outline it lies on (trunks, branches and shrubs in their own colours), and a return on no
obstacle is the ground's (a tilted scan plane or rising terrain) — a phantom, drawn apart.
Where the policy's perception closed a gap (``flightd.perception.close_gaps``), the range the
policy was given instead is drawn as a magenta point: the wall it saw, not the LiDAR.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.patches import Circle

from flightd.perception import PerceptionConfig, scan_to_ranges
from forestsim.sim.world import OUTCOMES, BatchWorld

OUTCOME_COLOURS = {"success": "tab:green", "collision": "tab:red", "out_of_bounds": "tab:orange",
                   "timeout": "tab:purple", "running": "tab:blue", "aborted": "tab:gray"}


# obstacle kinds (forestsim.sim.forest): face colour, edge colour, label
KIND_STYLE = {0: ("saddlebrown", "k", "trunk"), 1: ("darkolivegreen", "darkolivegreen", "branch"),
              2: ("limegreen", "darkgreen", "shrub twig")}
GROUND = -1  # a return on no obstacle
RETURN_COLOURS = {0: "tab:red", 1: "darkorange", 2: "gold", GROUND: "tab:cyan"}
# a return this close to an outline is that obstacle's: range noise is cm, and a sample's
# origin lags the drone's position now by up to one revolution's travel (0.1 m at 1 m/s)
HIT_TOLERANCE_M = 0.2
CLOSED_COLOUR = "magenta"  # a beam the perception closed: the range the policy was given


def classify_returns(pos: np.ndarray, hits: np.ndarray, trees_xy: np.ndarray,
                     trees_r: np.ndarray, kinds: np.ndarray | None = None) -> np.ndarray:
    """The kind of obstacle each return point in ``hits`` (K, 2) lies on, or ``GROUND``
    where it lies on none (within :data:`HIT_TOLERANCE_M` of no outline)."""
    out = np.full(len(hits), GROUND, dtype=np.int64)
    if not len(hits) or not len(trees_r):
        return out
    near = np.hypot(trees_xy[:, 0] - pos[0], trees_xy[:, 1] - pos[1]) < 20.0
    xy, r = trees_xy[near], trees_r[near]
    k = np.zeros(len(trees_r), dtype=np.int64) if kinds is None else np.asarray(kinds)
    k = k[near]
    if not len(r):
        return out
    gap = np.abs(np.hypot(hits[:, None, 0] - xy[None, :, 0],
                          hits[:, None, 1] - xy[None, :, 1]) - r[None, :])
    best = gap.argmin(axis=1)
    on = gap[np.arange(len(hits)), best] < HIT_TOLERANCE_M
    out[on] = k[best[on]]
    return out


def _draw(ax, trees_xy, trees_r, path, pos, rays, goal_x, half_w, title, outcome, radius,
          kinds=None, closed=None):
    xlo, xhi = -4.0, goal_x + 4.0
    m = (trees_xy[:, 0] > xlo - 1) & (trees_xy[:, 0] < xhi + 1) & (np.abs(trees_xy[:, 1]) < 14)
    kind = np.zeros(len(trees_r), dtype=np.int64) if kinds is None else np.asarray(kinds)
    shaped = bool((kind[m] > 0).any())
    for k, (face, edge, label) in KIND_STYLE.items():
        mk = m & (kind == k)
        if mk.any():
            ax.add_collection(PatchCollection(
                [Circle(c, r) for c, r in zip(trees_xy[mk], trees_r[mk])], facecolor=face,
                edgecolor=edge, lw=0.6 if k == 2 else 0.3))
            if shaped:  # a legend entry per kind, only where there is more than trunks
                ax.scatter([], [], s=12, c=face, edgecolors=edge, label=label)
    if rays is not None and len(rays):
        hit, ends = rays
        segs = [[pos, p] for p in ends[~hit]]
        ax.add_collection(LineCollection(segs, colors="0.6", lw=0.2, alpha=0.25))
        what = classify_returns(pos, ends[hit], trees_xy, trees_r, kinds)
        for k, colour in RETURN_COLOURS.items():
            pts = ends[hit][what == k]
            if len(pts):
                ax.add_collection(LineCollection([[pos, p] for p in pts], colors=colour,
                                                 lw=0.3, alpha=0.35))
                ax.scatter(pts[:, 0], pts[:, 1], s=4 if k == GROUND else 2, c=colour,
                           marker="x" if k == GROUND else ".", zorder=4,
                           label="ground return" if k == GROUND else None)
    if closed is not None and len(closed):
        ax.scatter(closed[:, 0], closed[:, 1], s=2, c=CLOSED_COLOUR, marker=".", zorder=4,
                   label="closed gap (as the policy saw it)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7)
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


def _rev_row(world: BatchWorld, i: int) -> int | None:
    """World ``i``'s row in the latest revolution batch (``None``: it had none)."""
    rows = list(world.last_rev_idx)
    return rows.index(i) if world.last_rev is not None and i in rows else None


def _rays(world: BatchWorld, i: int) -> tuple[np.ndarray, np.ndarray] | None:
    """World ``i``'s latest revolution: (returned?, ray end points) — a beam without a
    return drawn to the range limit."""
    rev, k = world.last_rev, _rev_row(world, i)
    if k is None:
        return None
    d = rev.distance_m[k]
    ang = np.deg2rad(np.mod(-rev.angle_cw_deg[k], 360.0))
    hit = d > 0
    d = np.where(hit, d, world.cfg.sensor.range_max_m)
    return hit, world.pos[i] + np.stack([d * np.cos(ang), d * np.sin(ang)], axis=1)


def _closed(world: BatchWorld, i: int) -> np.ndarray | None:
    """World ``i``'s beams that its perception closed in the latest revolution: the points
    at the ranges the policy was given (``None``: no revolution, or no gap closing)."""
    pc, rev, k = world.perception, world.last_rev, _rev_row(world, i)
    if not pc.close_gaps_m or k is None:
        return None
    seen = scan_to_ranges(rev.angle_cw_deg[k], rev.distance_m[k], pc)
    raw = scan_to_ranges(rev.angle_cw_deg[k], rev.distance_m[k], replace(pc, close_gaps_m=0.0))
    beam = np.flatnonzero(seen < raw)
    ang = np.deg2rad(pc.beam_angles_deg()[beam])
    return world.pos[i] + seen[beam, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def render_frame(world: BatchWorld, i: int, path: np.ndarray | None = None,
                 dpi: int = 80) -> np.ndarray:
    """RGB uint8 image of world ``i`` now."""
    xy, r = world.forest_of(i)
    fig, ax = plt.subplots(figsize=(10, 3.6), dpi=dpi)
    outcome = OUTCOMES[int(world.outcome[i])]
    _draw(ax, xy, r, path, world.pos[i], _rays(world, i), world.cfg.task.goal_x_m,
          world.cfg.task.corridor_half_width_m,
          f"t = {world.steps[i] * world.cfg.drone.dt_s:5.1f} s   {outcome}", outcome,
          world.cfg.drone.drone_radius_m, world.kinds_of(i), _closed(world, i))
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def save_flight_png(path_out: str | Path, trees_xy: np.ndarray, trees_r: np.ndarray,
                    path: np.ndarray, outcome: str, goal_x: float, title: str = "",
                    radius: float = 0.2, rays: tuple[np.ndarray, np.ndarray] | None = None,
                    kinds: np.ndarray | None = None, closed: np.ndarray | None = None) -> Path:
    """A still picture of a whole flight (used by ``forestsim render`` and the SITL demo);
    ``rays`` as :func:`_rays` gives them, ``kinds`` the obstacles' (default: all trunks),
    ``closed`` as :func:`_closed`."""
    fig, ax = plt.subplots(figsize=(12, 4.2), dpi=110)
    pos = path[-1] if len(path) else np.zeros(2)
    _draw(ax, trees_xy, trees_r, path, pos, rays, goal_x, PerceptionConfig.range_max_m,
          title or f"outcome: {outcome}", outcome, radius, kinds, closed)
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
