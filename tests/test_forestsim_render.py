"""``forestsim render``: returns are drawn by what answered — an obstacle's kind, or the
ground where they lie on no obstacle."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from forestsim.sim.config import WorldConfig
from forestsim.sim.render import GROUND, _rays, classify_returns, render_frame
from forestsim.sim.world import BatchWorld

ROOT = Path(__file__).resolve().parents[1]


def test_a_return_on_an_outline_is_that_obstacles_and_elsewhere_the_grounds():
    xy = np.array([[5.0, 0.0], [0.0, 3.0]])
    r = np.array([0.5, 0.05])
    kinds = np.array([0, 1])
    hits = np.array([[4.5, 0.0],     # on the trunk's near side
                     [0.0, 2.96],    # on the branch, 1 cm off its outline
                     [9.0, 4.0]])    # on nothing: the ground
    got = classify_returns(np.zeros(2), hits, xy, r, kinds)
    assert got.tolist() == [0, 1, GROUND]
    assert classify_returns(np.zeros(2), hits, xy, r).tolist() == [0, 0, GROUND]


def test_a_steep_slope_shows_ground_returns_in_the_picture():
    cfg = WorldConfig.from_dict({"sensor": {"ground_returns": True},
                                 "forest": {"terrain_grade": 0.4, "trees_per_cell": [5, 5]}})
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 3)
    w.step(np.zeros((1, 2)))
    hit, ends = _rays(w, 0)
    xy, r = w.forest_of(0)
    what = classify_returns(w.pos[0], ends[hit], xy, r)
    # a 0.4 grade meets the plane 2 m up at 5 m uphill: many returns on no trunk
    assert (what == GROUND).sum() > 20 and (what == 0).sum() > 0
    img = render_frame(w, 0)
    assert img.ndim == 3 and img.shape[2] == 3
    # the ground's colour (tab:cyan, #17becf) is in the picture, and only with ground returns
    def cyan(im):
        return (np.abs(im.astype(int) - [23, 190, 207]).sum(axis=2) < 40).sum()

    assert cyan(img) > 10
    flat = BatchWorld(WorldConfig.from_dict({"forest": {"trees_per_cell": [5, 5]}}), 1)
    flat.reset_env(0, 3)
    flat.step(np.zeros((1, 2)))
    assert cyan(render_frame(flat, 0)) == 0


def test_render_cli_draws_the_field_preset(tmp_path):
    out = tmp_path / "f.png"
    res = subprocess.run([sys.executable, "-m", "forestsim.cli", "render",
                          str(ROOT / "policies" / "forest_v2.onnx"), "--preset", "field",
                          "--out", str(out)], capture_output=True, text=True, timeout=300,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    assert out.stat().st_size > 10_000


def test_obstacle_kinds_are_drawn_apart():
    from matplotlib.colors import to_rgb

    from forestsim.sim.render import KIND_STYLE

    def count(im, name):
        rgb = np.array(to_rgb(name)) * 255
        return (np.abs(im.astype(int) - rgb).sum(axis=2) < 25).sum()

    plain = BatchWorld(WorldConfig(), 1)
    plain.reset_env(0, 4)
    shrubs = BatchWorld(WorldConfig.from_dict({"forest": {"shrubs_per_cell": [6, 6],
                                                          "branch_prob": 1.0}}), 1)
    shrubs.reset_env(0, 4)
    assert (shrubs.kinds_of(0) == 2).any() and (shrubs.kinds_of(0) == 1).any()
    twig, branch = KIND_STYLE[2][0], KIND_STYLE[1][0]
    a, b = render_frame(plain, 0, dpi=200), render_frame(shrubs, 0, dpi=200)
    # (the goal line and the path are greens too: the shapes add to them)
    assert count(b, twig) > count(a, twig) + 10
    assert count(b, branch) > count(a, branch) + 500


def test_the_beams_the_perception_closed_are_drawn_where_the_policy_saw_them():
    from matplotlib.colors import to_rgb

    from forestsim.sim.render import CLOSED_COLOUR, _closed

    def count(im):
        rgb = np.array(to_rgb(CLOSED_COLOUR)) * 255
        return (np.abs(im.astype(int) - rgb).sum(axis=2) < 25).sum()

    shrubs = {"forest": {"shrubs_per_cell": [6, 6]}}
    imgs, points = [], []
    for gap in (0.0, 0.6):
        w = BatchWorld(WorldConfig.from_dict({**shrubs, "close_gaps_m": gap}), 1)
        w.reset_env(0, 4)
        for _ in range(10):
            w.step(np.array([[0.3, 0.0]]))
        points.append(_closed(w, 0))
        imgs.append(render_frame(w, 0, dpi=200))
    assert points[0] is None and len(points[1]) > 0
    # each closed beam reads nearer than the LiDAR's return on it: inside the range limit
    assert (np.hypot(*(points[1] - w.pos[0]).T) < w.cfg.sensor.range_max_m).all()
    assert count(imgs[0]) == 0 and count(imgs[1]) > 0
