"""forestsim.learn.planner (the expert's cost-to-go map), the planned expert, and the "px4"
vehicle model that mirrors flightd's command limiter followed by PX4's tracking lag."""

from __future__ import annotations

import math

import numpy as np

from flightd.control import limit_acceleration, limit_speed
from forestsim.learn.env import EVAL_DOMAIN
from forestsim.learn.expert import Planner, expert_actions
from forestsim.learn.planner import PlanConfig, clearance_grid, plan
from forestsim.sim.config import DroneConfig, WorldConfig
from forestsim.sim.world import COLLISION, RUNNING, SUCCESS, BatchWorld

BODY = 0.2


def test_clearance_grid_is_exact_body_to_bark_distance_capped():
    xs = np.arange(-2.0, 2.01, 0.1)
    ys = np.arange(-2.0, 2.01, 0.1)
    c = clearance_grid(xs, ys, np.array([[0.0, 0.0]]), np.array([0.5]), BODY, cap=0.8)
    i, j = np.argmin(abs(xs - 1.0)), np.argmin(abs(ys - 0.0))
    assert math.isclose(c[i, j], 1.0 - 0.5 - BODY, abs_tol=1e-9)
    assert c[0, 0] == 0.8  # far corner: capped
    assert c[np.argmin(abs(xs)), np.argmin(abs(ys))] < 0  # inside the trunk


def test_cost_is_blocked_in_trunks_and_detours_around_a_wall():
    # a wall of trunks across y ∈ [-6, 6] at x = 5, with one gap at y = 4
    ys = [y for y in np.arange(-6.0, 6.01, 1.0) if abs(y - 4.0) > 0.1]
    xy = np.array([[5.0, y] for y in ys])
    r = np.full(len(xy), 0.4)
    m = plan(xy, r, goal_x=10.0, half_width=8.0, body_r=BODY)
    i, j = round((5.0 - m.x0) / m.res), round((0.0 - m.y0) / m.res)
    assert np.isinf(m.cost[i, j])  # inside a trunk: blocked
    assert m.lookup(np.array([5.0]), np.array([0.0]))[0] >= 1e3  # ... and a wall to lookup
    c0 = m.lookup(np.array([0.0]), np.array([0.0]))[0]
    # no straight line: the path goes through the gap 4 m to the side, or round the wall
    assert c0 > 10.0 + 4.0 + 0.5
    # from the gap's mouth it is cheaper than from straight behind the wall's middle
    assert m.lookup(np.array([4.0]), np.array([4.0]))[0] < m.lookup(np.array([4.0]),
                                                                     np.array([0.0]))[0]
    # on open ground the cost falls 1 m per metre towards the far edge
    a, b = m.lookup(np.array([11.0, 12.0]), np.array([-7.0, -7.0]))
    assert math.isclose(a - b, 1.0, abs_tol=1e-6)


def test_soft_clearance_makes_paths_near_bark_dearer():
    xy, r = np.array([[3.0, 0.0]]), np.array([0.3])
    tight = plan(xy, r, 8.0, 4.0, BODY, PlanConfig(soft_weight=0.0))
    soft = plan(xy, r, 8.0, 4.0, BODY)
    x, y = np.array([3.0]), np.array([0.6])  # 0.1 m of clearance
    assert soft.lookup(x, y)[0] > tight.lookup(x, y)[0] + 0.5


def test_planned_expert_does_not_stall_where_the_myopic_one_does():
    """Eight held-out forests of the training world: the planned expert reaches the goal in
    every one, never colliding (the myopic expert times out in ~18 % of forests)."""
    cfg = WorldConfig(action_repeat=5, observe_velocity=True,
                      drone=DroneConfig(velocity_tau_s=0.15))
    w = BatchWorld(cfg, 8)
    for i in range(8):
        w.reset_env(i, np.random.SeedSequence([EVAL_DOMAIN, 2024, i]))
    pl = Planner()
    for _ in range(500):
        if not (w.outcome == RUNNING).any():
            break
        w.step(expert_actions(w, horizon_s=2.0, margin_m=0.5, planner=pl, model_vehicle=True))
    assert not np.any(w.outcome == COLLISION)
    assert np.all(w.outcome == SUCCESS)
    assert len(pl.maps) == 8


def test_px4_vehicle_command_is_flightds_limiter_then_a_first_order_lag():
    tau = 0.3
    cfg = WorldConfig(action_repeat=5, drone=DroneConfig(vehicle="px4", velocity_tau_s=tau))
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 1)
    w.tree_r[0] = 0.0
    w.near_r[0] = 0.0
    rng = np.random.default_rng(0)
    cmd = (0.0, 0.0)
    v = np.zeros(2)
    alpha = 1.0 - math.exp(-cfg.drone.dt_s / tau)
    for _ in range(30):
        a = rng.uniform(-1, 1, 2)
        want = limit_speed(a[0], a[1], cfg.drone.max_speed_m_s)  # as flightd.safety does
        cmd = limit_acceleration(want, cmd, 0.1, cfg.drone.max_acc_m_s2)
        for _ in range(5):
            v = v + alpha * (np.array(cmd) - v)
        w.step(a[None])
        assert np.allclose(w.vcmd[0], cmd, atol=1e-12)
        assert np.allclose(w.vel[0], v, atol=1e-12)


def test_px4_vehicle_responds_later_than_the_paper_vehicle_with_the_same_lag():
    def speed_after(vehicle: str, steps: int) -> float:
        cfg = WorldConfig(action_repeat=5,
                          drone=DroneConfig(vehicle=vehicle, velocity_tau_s=0.3))
        w = BatchWorld(cfg, 1)
        w.reset_env(0, 1)
        w.tree_r[0] = 0.0
        w.near_r[0] = 0.0
        for _ in range(steps):
            w.step(np.array([[1.0, 0.0]]))
        return float(w.vel[0, 0])

    assert speed_after("px4", 10) < speed_after("paper", 10) - 0.1
    assert abs(speed_after("px4", 60) - 1.0) < 0.01  # both get there


def test_unknown_vehicle_model_is_refused():
    import pytest

    with pytest.raises(ValueError, match=r"drone\.vehicle"):
        DroneConfig(vehicle="gazebo")


def _pocket_world() -> BatchWorld:
    """One world whose only obstacles are a pocket around the drone at rest at the origin,
    open behind it: a wall 1.2 m ahead and walls 1.2 m to each side, back to x = −1.5."""
    cfg = WorldConfig(action_repeat=5, observe_velocity=True,
                      drone=DroneConfig(velocity_tau_s=0.15))
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 1)
    xy = [(1.2, y) for y in (-0.9, -0.3, 0.3, 0.9)]
    xy += [(x, s * 1.2) for x in (-1.5, -0.9, -0.3, 0.3, 0.9) for s in (-1, 1)]
    w.tree_r[0] = 0.0
    w.tree_xy[0, 0, :len(xy)] = xy
    w.tree_r[0, 0, :len(xy)] = 0.3
    w.near_r[0] = 0.0
    w.near_xy[0, :len(xy)] = xy
    w.near_r[0, :len(xy)] = 0.3
    w.pos[0] = 0.0
    w.vel[0] = 0.0
    w.vcmd[0] = 0.0
    return w


def test_the_stalled_expert_backs_out_of_a_pocket_where_the_myopic_one_hovers():
    w = _pocket_world()
    kw = dict(horizon_s=2.0, margin_m=0.5, model_vehicle=True)
    myopic = expert_actions(w, **kw)[0]
    assert np.hypot(*myopic) < 1e-9  # every way on is into a wall: it hovers
    pl = Planner()
    stalled = expert_actions(w, planner=pl, stall_m=0.3, **kw)[0]
    assert stalled[0] < -0.3  # the map's way out: back, out of the pocket's mouth
    assert len(pl.maps) == 1
    # where the look-ahead does not stall, the map is not consulted: the myopic choice
    w.tree_r[0] = 0.0
    w.near_r[0] = 0.0
    pl = Planner()
    free = expert_actions(w, planner=pl, stall_m=0.3, **kw)[0]
    assert np.allclose(free, expert_actions(w, **kw)[0]) and free[0] > 0.9
    assert not pl.maps
