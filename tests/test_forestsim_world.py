"""forestsim.sim.world: kinematics (paper eqs. 1–3), rewards, termination, tunnelling, observation.

Every expected value is computed here by hand from the paper / ``forestsim.sim.config``'s
docstring, never by calling the code under test, so a wrong sign, a per-axis limit or a
missing ½·a·dt² term fails a test. Worlds with hand-placed trees are built with
:func:`testlib.place_trees`, which refreshes the per-revolution near-tree list the per-step
collision test uses (``world._scan``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from testlib import place_trees

import flightd.perception
import forestsim.sim.world
from flightd.perception import scan_to_observation
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.world import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT, BatchWorld

CFG = WorldConfig()
DT = CFG.drone.dt_s
VMAX = CFG.drone.max_speed_m_s
AMAX = CFG.drone.max_acc_m_s2
R_BODY = CFG.drone.drone_radius_m


# ----------------------------------------------------------------------------- helpers
def make_world(cfg: WorldConfig = CFG, n: int = 1, trees=(), pos=(0.0, 0.0), vel=(0.0, 0.0)):
    w = BatchWorld(cfg, n)
    for i in range(n):
        w.reset_env(i, 1000 + i)
        place_trees(w, i, list(trees), pos, vel)
    return w


def ref_step(x0, v0, action, vmax=VMAX, amax=AMAX, dt=DT):
    """Paper eqs. (1)–(3) with forestsim's documented norm limits, in plain Python floats."""
    ax_, ay_ = (min(1.0, max(-1.0, float(c))) for c in action)
    rx, ry = ax_ * vmax, ay_ * vmax
    n = math.hypot(rx, ry)
    if n > vmax:
        rx, ry = rx * vmax / n, ry * vmax / n
    accx, accy = (rx - v0[0]) / dt, (ry - v0[1]) / dt  # eq. (1)
    na = math.hypot(accx, accy)
    if na > amax:
        accx, accy = accx * amax / na, accy * amax / na
    vx, vy = v0[0] + accx * dt, v0[1] + accy * dt  # eq. (2)
    x = x0[0] + vx * dt + accx * dt * dt / 2  # eq. (3), with the new v
    y = x0[1] + vy * dt + accy * dt * dt / 2
    return (x, y), (vx, vy)


# ----------------------------------------------------------------------------- kinematics
finite = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    v0=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    action=st.tuples(finite, finite),
    x0=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
)
def test_one_step_follows_paper_equations(v0, action, x0):
    w = make_world(pos=x0, vel=v0)
    w.step(np.array([action]))
    (x, y), (vx, vy) = ref_step(x0, v0, action)
    np.testing.assert_allclose(w.vel[0], (vx, vy), rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.pos[0], (x, y), rtol=0, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(actions=st.lists(st.tuples(finite, finite), min_size=1, max_size=40))
def test_action_sequence_matches_reference(actions):
    w = make_world()
    x, v = (0.0, 0.0), (0.0, 0.0)
    for a in actions:
        w.step(np.array([a]))
        x, v = ref_step(x, v, a)
    np.testing.assert_allclose(w.pos[0], x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(w.vel[0], v, rtol=0, atol=1e-10)


def test_acceleration_clamp_is_on_the_norm_and_exact():
    """From rest, full diagonal request: |a| = max_acc exactly, along the diagonal."""
    w = make_world()
    w.step(np.array([[1.0, 1.0]]))
    a = w.vel[0] / DT
    assert math.hypot(*a) == pytest.approx(AMAX, abs=1e-12)
    assert a[0] == pytest.approx(a[1], abs=1e-15)
    # eq. (3) with the new v: x = v·dt + a·dt²/2 = 1.5·a·dt² per axis
    np.testing.assert_allclose(w.pos[0], 1.5 * a * DT * DT, rtol=1e-12)


def test_small_change_is_reached_in_one_step():
    """|v_req − v0| / dt below max_acc: no clamp, v = v_req exactly (eq. 1 then 2)."""
    v0 = (0.5, -0.2)
    w = make_world(vel=v0)
    dv = 0.9 * AMAX * DT / math.sqrt(2)
    w.step(np.array([[(v0[0] + dv) / VMAX, (v0[1] - dv) / VMAX]]))
    np.testing.assert_allclose(w.vel[0], (v0[0] + dv, v0[1] - dv), rtol=0, atol=1e-14)


def test_speed_limit_is_on_the_norm():
    """Full diagonal for long enough: the speed settles at max_speed, not √2·max_speed."""
    w = make_world()
    for _ in range(200):
        w.step(np.array([[1.0, 1.0]]))
    assert math.hypot(*w.vel[0]) == pytest.approx(VMAX, abs=1e-12)
    assert w.vel[0, 0] == pytest.approx(VMAX / math.sqrt(2), abs=1e-12)
    # straight ahead: every axis may use the whole limit
    w2 = make_world()
    for _ in range(200):
        w2.step(np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(w2.vel[0], (VMAX, 0.0), atol=1e-12)


def test_actions_are_clipped_to_the_box():
    big = make_world(vel=(0.3, 0.1))
    one = make_world(vel=(0.3, 0.1))
    big.step(np.array([[7.0, -40.0]]))
    one.step(np.array([[1.0, -1.0]]))
    np.testing.assert_array_equal(big.vel, one.vel)
    np.testing.assert_array_equal(big.pos, one.pos)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_action_array_is_not_mutated(dtype):
    w = make_world()
    a = np.array([[0.7, -3.0]], dtype=dtype)
    before = a.copy()
    for _ in range(7):  # the original flipped the y sign on every reuse
        w.step(a)
    np.testing.assert_array_equal(a, before)


def test_velocity_lag_first_order():
    """velocity_tau_s > 0: the tracked command is v_req·(1 − (1−α)^n), α = 1 − e^(−dt/τ);
    with a loose acceleration limit the velocity follows it exactly."""
    tau = 0.15
    cfg = CFG.with_(drone={"velocity_tau_s": tau, "max_acc_m_s2": 1e6})
    w = make_world(cfg)
    alpha = 1.0 - math.exp(-DT / tau)
    for n in range(1, 30):
        w.step(np.array([[0.8, -0.4]]))
        frac = 1.0 - (1.0 - alpha) ** n
        np.testing.assert_allclose(w.vel[0], (0.8 * frac, -0.4 * frac), rtol=1e-12, atol=1e-14)
    # and the lag is really there: after one step far from the request
    w1 = make_world(cfg)
    w1.step(np.array([[1.0, 0.0]]))
    assert w1.vel[0, 0] == pytest.approx(alpha, rel=1e-12)
    assert w1.vel[0, 0] < 0.2


def test_velocity_lag_and_acceleration_limit_compose():
    tau = 0.1
    cfg = CFG.with_(drone={"velocity_tau_s": tau})
    w = make_world(cfg)
    alpha = 1.0 - math.exp(-DT / tau)
    req = (1.0 / math.hypot(1.0, 0.5), 0.5 / math.hypot(1.0, 0.5))  # norm-limited first
    cmd, x, v = (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)
    for _ in range(60):
        w.step(np.array([[1.0, 0.5]]))
        cmd = (cmd[0] + alpha * (req[0] - cmd[0]), cmd[1] + alpha * (req[1] - cmd[1]))
        x, v = ref_step(x, v, (cmd[0] / VMAX, cmd[1] / VMAX))
    np.testing.assert_allclose(w.vel[0], v, atol=1e-10)
    np.testing.assert_allclose(w.pos[0], x, atol=1e-10)


# ----------------------------------------------------------------------------- rewards
def one_step_reward(trees=(), pos=(0.0, 0.0), vel=(0.0, 0.0), action=None):
    w = make_world(trees=trees, pos=pos, vel=vel)
    a = np.array([action if action is not None else (vel[0] / VMAX, vel[1] / VMAX)])
    _, rew, term, trunc = w.step(a)
    return w, float(rew[0]), bool(term[0]), bool(trunc[0])


def test_reward_speed_term():
    _, r, term, _ = one_step_reward(vel=(0.5, 0.0))  # constant speed: a = 0, y stays 0
    assert r == pytest.approx(0.8 * 0.5, abs=1e-12)
    assert not term


def test_reward_backward_is_tripled_penalty():
    _, r, _, _ = one_step_reward(vel=(-0.5, 0.0))
    assert r == pytest.approx(0.8 * -0.5 * 3.0, abs=1e-12)


def test_reward_uses_velocity_after_the_step():
    _, r, _, _ = one_step_reward(vel=(0.0, 0.0), action=(1.0, 0.0))
    assert r == pytest.approx(0.8 * AMAX * DT, abs=1e-12)


@pytest.mark.parametrize("y", [2.0, -3.5])
def test_reward_off_centre(y):
    _, r, _, _ = one_step_reward(pos=(0.0, y))
    assert r == pytest.approx(-0.1 * abs(y), abs=1e-12)


@pytest.mark.parametrize(("clearance", "expected"), [(0.10, -0.25), (0.149, -0.25),
                                                     (0.151, 0.0), (0.30, 0.0)])
def test_reward_near_tree_measured_from_the_body(clearance, expected):
    """A trunk whose bark is ``clearance`` from the drone's body (radius 0.2 m)."""
    rt = 0.3
    tree = (0.0, 0.0 + R_BODY + rt + clearance, rt)
    w, r, term, _ = one_step_reward(trees=[tree], pos=(0.0, 0.0))
    assert r == pytest.approx(expected, abs=1e-12)
    assert not term
    assert w.min_clearance[0] == pytest.approx(clearance, abs=1e-12)


@pytest.mark.parametrize(("clearance", "expected"), [(0.10, -1.0 * (1 - 0.10 / 0.8)),
                                                     (0.40, -0.5), (0.79, -1.0 * (1 - 0.79 / 0.8)),
                                                     (0.81, 0.0)])
def test_graded_near_tree_term_grows_as_the_bark_nears(clearance, expected):
    cfg = CFG.with_(task={"near_tree_m": 0.8, "reward_near_tree": -1.0,
                          "near_tree_graded": True})
    rt = 0.3
    w = make_world(cfg, trees=[(0.0, R_BODY + rt + clearance, rt)])
    _, rew, term, _ = w.step(np.array([[0.0, 0.0]]))
    assert float(rew[0]) == pytest.approx(expected, abs=1e-12)
    assert not term[0]


@pytest.mark.parametrize("task", [{"near_tree_graded": "yes"},
                                  {"near_tree_graded": True, "near_tree_m": 0.0}])
def test_graded_near_tree_settings_are_checked(task):
    with pytest.raises(ValueError, match="near_tree_graded"):
        WorldConfig.from_dict({"task": task})


def test_reward_near_tree_counts_once_per_step_not_per_tree():
    """Two trunks both within 0.15 m: the paper's term is a single −0.25."""
    rt = 0.2
    d = R_BODY + rt + 0.1
    _, r, _, _ = one_step_reward(trees=[(0.0, d, rt), (0.0, -d, rt)])
    assert r == pytest.approx(-0.25, abs=1e-12)


def test_reward_collision_and_episode_end():
    """Body touching a trunk: −1.5 for the collision (plus −0.25: it is also within
    0.15 m — the components are summed, config.py), episode terminated as a collision."""
    rt = 0.3
    tree = (0.0, R_BODY + rt - 0.05, rt)  # 5 cm overlap
    w, r, term, trunc = one_step_reward(trees=[tree])
    assert r == pytest.approx(-1.5 - 0.25, abs=1e-12)
    assert term and not trunc
    assert w.outcome[0] == COLLISION


def test_reward_components_add_up():
    y, vx, clearance, rt = 1.5, 0.6, 0.05, 0.25
    tree = (0.0, y + R_BODY + rt + clearance, rt)
    _, r, term, _ = one_step_reward(trees=[tree], pos=(0.0, y), vel=(vx, 0.0))
    # after the step the drone is at x = vx·dt; the tree is at x = 0: clearance grows a bit
    dist = math.hypot(vx * DT, R_BODY + rt + clearance) - rt - R_BODY
    assert dist < 0.15
    assert r == pytest.approx(0.8 * vx - 0.1 * y - 0.25, abs=1e-12)
    assert not term


def test_action_repeat_sums_physics_step_rewards():
    cfg = CFG.with_(action_repeat=5)
    w = make_world(cfg, pos=(0.0, 1.0))
    _, rew, _, _ = w.step(np.array([[1.0, 0.0]]))
    x, v, total = (0.0, 1.0), (0.0, 0.0), 0.0
    for _ in range(5):
        x, v = ref_step(x, v, (1.0, 0.0))
        total += 0.8 * v[0] - 0.1 * abs(x[1])
    assert rew[0] == pytest.approx(total, abs=1e-12)
    assert w.steps[0] == 5


def test_finished_world_is_frozen_with_zero_reward():
    w = make_world(trees=[(0.0, R_BODY + 0.2, 0.3)])
    w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == COLLISION
    pos = w.pos.copy()
    _, rew, term, _ = w.step(np.array([[1.0, 1.0]]))
    assert rew[0] == 0.0 and term[0]
    np.testing.assert_array_equal(w.pos, pos)


# ----------------------------------------------------------------------------- termination
def test_success_at_goal_x():
    goal = CFG.task.goal_x_m
    w = make_world(pos=(goal - 0.01, 0.0), vel=(1.0, 0.0))
    _, _, term, trunc = w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == SUCCESS and term[0] and not trunc[0]


def test_goal_is_configurable():
    cfg = CFG.with_(task={"goal_x_m": 48.0})
    w = make_world(cfg, pos=(30.5, 0.0), vel=(1.0, 0.0))
    w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == RUNNING
    assert w.crossed_30[0]


def test_not_success_just_short_of_goal():
    goal = CFG.task.goal_x_m
    w = make_world(pos=(goal - 0.05, 0.0), vel=(1.0, 0.0))
    w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == RUNNING


@pytest.mark.parametrize(("pos", "vel"), [((0.0, 15.99), (0.0, 1.0)),
                                          ((0.0, -15.99), (0.0, -1.0)),
                                          ((-15.99, 0.0), (-1.0, 0.0))])
def test_out_of_bounds(pos, vel):
    w = make_world(pos=pos, vel=vel)
    _, _, term, trunc = w.step(np.array([[vel[0], vel[1]]]))
    assert w.outcome[0] == OUT_OF_BOUNDS and term[0] and not trunc[0]


def test_inside_bounds_near_the_edge_keeps_running():
    w = make_world(pos=(0.0, 15.9), vel=(0.0, 0.0))
    w.step(np.array([[0.0, 0.0]]))
    assert w.outcome[0] == RUNNING


def test_timeout_is_truncation_not_termination():
    w = make_world()
    max_steps = round(CFG.task.max_time_s / DT)
    w.steps[0] = max_steps - 2
    _, _, term, trunc = w.step(np.array([[0.0, 0.0]]))
    assert w.outcome[0] == RUNNING and not trunc[0]
    _, _, term, trunc = w.step(np.array([[0.0, 0.0]]))
    assert w.outcome[0] == TIMEOUT and trunc[0] and not term[0]


def test_collision_wins_over_success_on_the_same_step():
    goal = CFG.task.goal_x_m
    w = make_world(trees=[(goal + 0.3, 0.0, 0.15)], pos=(goal - 0.01, 0.0), vel=(1.0, 0.0))
    w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == COLLISION


def first_contact_step(x0: float, speed: float, tx: float, reach: float) -> int:
    """First physics step whose travelled segment [x0 + (n−1)·s, x0 + n·s] on y = 0 comes
    within ``reach`` of a tree at (tx, 0); constant speed, so each step moves s = speed·dt."""
    s = speed * DT
    n = 1
    while x0 + n * s < tx - reach:
        n += 1
    return n


def test_collision_detected_on_the_first_touching_step():
    """Flying at max speed at a trunk: the collision is flagged on the exact physics step
    the body first touches the bark — not at the next laser update."""
    rt, tx = 0.2, 3.013
    w = make_world(trees=[(tx, 0.0, rt)], vel=(VMAX, 0.0))
    expected = first_contact_step(0.0, VMAX, tx, rt + R_BODY)
    assert expected % w.sps != 0  # not on a scan step: a laser-time check would be late
    n = 0
    while w.outcome[0] == RUNNING:
        w.step(np.array([[1.0, 0.0]]))
        n += 1
        assert n < 1000
    assert w.outcome[0] == COLLISION
    assert n == expected


@settings(max_examples=40, deadline=None)
@given(offset=st.floats(0.0, 1.0), lateral=st.floats(-0.049, 0.049))
def test_no_tunnelling_at_9_m_s(offset, lateral):
    """A point drone at 9 m/s moves 0.18 m per step; a 5 cm trunk on its path lies between
    two sampled positions for most offsets. The swept test must still catch it."""
    speed, rt = 9.0, 0.05
    cfg = CFG.with_(drone={"max_speed_m_s": speed, "drone_radius_m": 0.0})
    s = speed * DT
    x0 = 0.0
    tx = 2.0 + offset * s
    w = make_world(cfg, trees=[(tx, lateral, rt)], pos=(x0, 0.0), vel=(speed, 0.0))
    n = 0
    while w.outcome[0] == RUNNING and n < 50:
        w.step(np.array([[1.0, 0.0]]))
        n += 1
    assert w.outcome[0] == COLLISION, f"tunnelled through the trunk (offset {offset})"
    # x crosses the trunk during step n (it touches the near side in that step)
    assert x0 + (n - 1) * s <= tx + math.sqrt(rt * rt - lateral * lateral) + 1e-9
    assert x0 + n * s >= tx - math.sqrt(rt * rt - lateral * lateral) - 1e-9


def test_tunnelling_case_is_really_between_samples():
    """Guard for the test above: the chosen geometry has no sampled position inside the
    trunk, so only a swept test can see the hit."""
    speed, rt = 9.0, 0.05
    s = speed * DT
    tx = 2.0 + 0.5 * s
    positions = [n * s for n in range(30)]
    assert all(abs(p - tx) > rt for p in positions)
    cfg = CFG.with_(drone={"max_speed_m_s": speed, "drone_radius_m": 0.0})
    w = make_world(cfg, trees=[(tx, 0.0, rt)], vel=(speed, 0.0))
    for _ in range(20):
        w.step(np.array([[1.0, 0.0]]))
    assert w.outcome[0] == COLLISION


def test_no_tunnelling_at_max_speed_through_random_forests():
    """Fly straight at max speed through real forests: whenever the episode ends, the
    drone's centre path never came within body+trunk radius of any tree unnoticed."""
    w = BatchWorld(CFG, 8)
    for i in range(8):
        w.reset_env(i, 77 + i)
    w.vel[:] = (VMAX, 0.0)
    w.vcmd[:] = (VMAX, 0.0)
    trees = [w.forest_of(i) for i in range(8)]
    prev = w.pos.copy()
    a = np.tile([1.0, 0.0], (8, 1))
    for _ in range(1600):
        running = w.outcome == RUNNING
        if not running.any():
            break
        w.step(a)
        for i in np.nonzero(running)[0]:
            xy, r = trees[i]
            p0, p1 = prev[i], w.pos[i]
            seg = p1 - p0
            t = np.clip(((xy - p0) @ seg) / max(seg @ seg, 1e-18), 0, 1)
            d = np.hypot(*(xy - (p0 + t[:, None] * seg)).T) - r - R_BODY
            touched = (d <= 0).any()
            assert touched == (w.outcome[i] == COLLISION), f"world {i}"
        prev = w.pos.copy()
    assert (w.outcome == COLLISION).any()  # the forests are dense enough to hit something


# ----------------------------------------------------------------------------- observation
def test_observation_is_flightd_perception_of_last_revolution():
    assert forestsim.sim.world.scan_to_observation is flightd.perception.scan_to_observation
    cfg = CFG.with_(sensor=vars(realistic_sensor()))
    w = BatchWorld(cfg, 3)
    for i in range(3):
        w.reset_env(i, 5 + i)
    rng = np.random.default_rng(0)
    checked = 0
    prev = w.last_rev
    for _ in range(40):
        obs, *_ = w.step(rng.uniform(-1, 1, (3, 2)) + np.array([0.8, 0.0]))
        if w.last_rev is not prev:
            rev, idx = w.last_rev, w.last_rev_idx
            prev = rev
            expect = scan_to_observation(rev.angle_cw_deg, rev.distance_m, w.perception)
            np.testing.assert_array_equal(obs[idx], expect)
            assert obs.dtype == np.float32
            checked += 1
    assert checked >= 7


def test_observation_held_between_revolutions():
    w = make_world(trees=[(4.0, 0.0, 0.3)], vel=(VMAX, 0.0))
    obs0 = w.obs.copy()
    seen = [obs0]
    for _ in range(w.sps):
        obs, *_ = w.step(np.array([[1.0, 0.0]]))
        seen.append(obs)
    for o in seen[1:-1]:
        np.testing.assert_array_equal(o, obs0)
    assert not np.array_equal(seen[-1], obs0)  # the drone moved toward the trunk


def test_observation_sees_a_hand_placed_trunk_in_the_right_beam():
    """Trunk at body bearing 90° (left, +y), bark 3 m away: beam 90 reads (3 − 8)/8."""
    w = make_world(trees=[(0.0, 3.5, 0.5)])
    assert w.obs[0, 90] == pytest.approx((3.0 - 8.0) / 8.0, abs=1e-6)
    assert w.obs[0, 270] == pytest.approx(1.0)
    assert w.obs[0, 0] == pytest.approx(1.0)


def test_batch_worlds_are_independent():
    """World 1's trajectory does not depend on what world 0 does."""
    a = BatchWorld(CFG, 2)
    b = BatchWorld(CFG, 2)
    for w in (a, b):
        w.reset_env(0, 1)
        w.reset_env(1, 2)
    rng = np.random.default_rng(3)
    for _ in range(30):
        act = rng.uniform(-1, 1, (2, 2))
        oa, ra, *_ = a.step(act)
        act_b = act.copy()
        act_b[0] = -act_b[0]
        ob, rb, *_ = b.step(act_b)
        np.testing.assert_array_equal(oa[1], ob[1])
        assert ra[1] == rb[1]


def test_rejects_too_fast_for_the_near_tree_list():
    with pytest.raises(ValueError, match="max_speed"):
        BatchWorld(CFG.with_(drone={"max_speed_m_s": 20.0}), 1)


def test_domain_randomised_lag_and_delay_are_per_episode_and_seeded():
    from forestsim.sim.config import DroneConfig, WorldConfig
    from forestsim.sim.world import BatchWorld

    cfg = WorldConfig(drone=DroneConfig(velocity_tau_range_s=(0.1, 0.4), max_action_delay_steps=3),
                      action_repeat=5)
    w = BatchWorld(cfg, 8)
    for i in range(8):
        w.reset_env(i, 100 + i)
    assert np.all((w.tau_s >= 0.1) & (w.tau_s <= 0.4)) and len(set(w.tau_s)) > 1
    assert np.all((w.delay_steps >= 0) & (w.delay_steps <= 3))
    w2 = BatchWorld(cfg, 8)
    for i in range(8):
        w2.reset_env(i, 100 + i)
    np.testing.assert_array_equal(w.tau_s, w2.tau_s)
    np.testing.assert_array_equal(w.delay_steps, w2.delay_steps)


def test_action_delay_holds_the_previous_command_for_the_delay():
    from forestsim.sim.config import DroneConfig, WorldConfig
    from forestsim.sim.world import BatchWorld

    cfg = WorldConfig(drone=DroneConfig(max_action_delay_steps=5), action_repeat=5)
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 1)
    w.delay_steps[:] = 5  # the whole decision is delayed: nothing moves on the first one
    w.tree_r[:] = 0.0
    w.near_r[:] = 0.0
    w.step(np.array([[1.0, 0.0]]))
    assert np.allclose(w.vel, 0.0)
    w.step(np.array([[1.0, 0.0]]))  # now the first command takes effect
    assert w.vel[0, 0] > 0


# ----------------------------------------------------------------------------- compiled step
def _fly(cfg, n, seeds, threads, steps=40):
    w = BatchWorld(cfg, n, threads=threads)
    w.reset_envs(np.arange(n), seeds)
    rng = np.random.default_rng(9)
    out = []
    for _ in range(steps):
        obs, rew, *_ = w.step(rng.uniform(-1, 1, (n, 2)) + np.array([0.8, 0.0]))
        out.append((obs.copy(), rew.copy(), w.pos.copy()))
    return out


def test_threads_give_bitwise_the_serial_result():
    cfg = CFG.with_(sensor=vars(realistic_sensor()), action_repeat=5)
    a = _fly(cfg, 6, list(range(6)), threads=False)
    b = _fly(cfg, 6, list(range(6)), threads=True)
    for (oa, ra, pa), (ob, rb, pb) in zip(a, b):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(pa, pb)


def test_a_worlds_noisy_revolutions_do_not_depend_on_the_batch():
    """Counter-based revolution noise: world seed 3 flies the same, noise and all, alone
    or as the third of five worlds (with the same actions)."""
    cfg = CFG.with_(sensor=vars(realistic_sensor()))
    w1 = BatchWorld(cfg, 1)
    w5 = BatchWorld(cfg, 5)
    w1.reset_env(0, 3)
    w5.reset_envs(np.arange(5), [10, 11, 3, 12, 13])
    rng = np.random.default_rng(2)
    for _ in range(30):
        a = rng.uniform(-1, 1, (5, 2)) + np.array([0.8, 0.0])
        o1, r1, *_ = w1.step(a[2:3])
        o5, r5, *_ = w5.step(a)
        np.testing.assert_array_equal(o1[0], o5[2])
        assert r1[0] == r5[2]


def test_range_noise_is_gaussian_with_the_configured_std_and_dropouts_at_their_rate():
    """Reported − exact range over many revolutions: mean ≈ 0, std ≈ noise_std_m, normal
    tails (Kolmogorov–Smirnov), and the dropout share ≈ dropout_prob."""
    from scipy import stats

    from forestsim.sim import kernel

    std, drop = 0.05, 0.1
    cfg = CFG.with_(sensor={"noise_std_m": std, "dropout_prob": drop})
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 8)
    p, s = w._params(), w._state()
    _, exact, *_ = kernel.exact_revolution(0, p, s, 0)
    hit = np.isfinite(exact) & (exact < 15.5)
    assert hit.sum() > 100
    diffs, dropped, n = [], 0, 0
    for rev in range(200):
        rep = kernel.sensor_ranges(p, w.noise_key[0], rev, exact)
        dropped += int((rep[hit] == 0.0).sum())
        n += int(hit.sum())
        keep = hit & (rep > 0)
        diffs.append(rep[keep] - exact[keep])
    d = np.concatenate(diffs)
    assert abs(d.mean()) < 0.002
    assert d.std() == pytest.approx(std, rel=0.02)
    assert stats.kstest(d / std, "norm").pvalue > 1e-3
    assert dropped / n == pytest.approx(drop, abs=0.01)
    # neighbouring samples share a Box–Muller pair, but not a value
    rep = kernel.sensor_ranges(p, w.noise_key[0], 0, exact)
    vals = rep[hit][rep[hit] > 0]
    assert len(np.unique(vals)) == len(vals)


def test_normal_quantile_matches_scipy():
    """The range noise's uniform → normal map (Acklam's approximation) against scipy's
    exact quantile, centre and tails, and symmetric."""
    from scipy import stats

    from forestsim.sim import kernel

    u = np.concatenate([np.linspace(1e-9, 1 - 1e-9, 20001), [2**-33, 0.02425, 0.5, 0.97575]])
    got = np.array([kernel.normal_quantile(float(x)) for x in u])
    np.testing.assert_allclose(got, stats.norm.ppf(u), rtol=2e-9, atol=1e-12)
    assert kernel.normal_quantile(0.5) == 0.0
    np.testing.assert_allclose(got[:100], -np.array([kernel.normal_quantile(1 - x)
                                                     for x in u[:100]]), rtol=1e-9)


def test_kernel_arrays_cannot_be_rebound():
    """The compiled step holds the world's arrays: rebinding one is refused (it would be
    silently ignored), assigning into it works."""
    w = make_world()
    with pytest.raises(AttributeError, match="assign into it"):
        w.pos = np.zeros((1, 2))
    w.pos[0] = (1.0, 2.0)
    w.hist[0] = (1.0, 2.0)
    w.step(np.array([[0.0, 0.0]]))
    assert w.pos[0, 0] == pytest.approx(1.0)
    assert w._state().pos is w.pos


def test_non_finite_actions_are_refused_by_name():
    w = BatchWorld(CFG, 3)
    for i in range(3):
        w.reset_env(i, i)
    with pytest.raises(ValueError, match=r"worlds \[1\] got NaN"):
        w.step(np.array([[0.5, 0.0], [np.nan, 0.0], [0.0, 0.0]]))
    assert (w.steps == 0).all()  # nothing moved


def test_evaluation_does_not_depend_on_the_batch_size():
    """``forestsim evaluate`` promises the same result whatever its batch: every episode's
    forest and noise come from its own seed, and worlds never interact (here with the
    realistic sensor and a simple reactive pilot that steers away from the nearest beam)."""
    from forestsim.evaluate import evaluate

    def act(obs):
        ranges = obs[:, :360]
        k = ranges.argmin(axis=1)
        side = np.where((k > 0) & (k < 180), -1.0, 1.0)  # obstacle left → go right
        near = ranges.min(axis=1) < -0.75  # closer than 2 m
        return np.stack([np.full(len(obs), 0.8), np.where(near, 0.8 * side, 0.0)], axis=1)

    cfg = CFG.with_(sensor=vars(realistic_sensor()), action_repeat=5,
                    task={"max_time_s": 20.0})
    a = evaluate(act, cfg, episodes=6, seed=3, batch=2)
    b = evaluate(act, cfg, episodes=6, seed=3, batch=6)
    keys = ("success", "collision", "out_of_bounds", "timeout", "mean_path_m")
    assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    assert a["collision"] + a["success"] + a["timeout"] + a["out_of_bounds"] == 6
