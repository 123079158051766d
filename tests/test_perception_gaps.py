"""Gap closing (flightd.perception.close_gaps): hand-computed cases, a brute-force reference,
the pipeline step, and the contract that carries it from the simulator to the daemon."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from testlib import write_model

from flightd.contract import ContractError, PolicyContract
from flightd.perception import (
    PerceptionConfig,
    PerceptionError,
    close_gaps,
    normalise,
    scan_to_ranges,
)

N = 360
RMAX = 16.0


def open_scan() -> np.ndarray:
    return np.full(N, RMAX)


def put(r: np.ndarray, deg: int, x: float) -> int:
    """A return on beam ``deg`` where it crosses the line ``x`` metres ahead; its index."""
    k = deg % N
    r[k] = x / math.cos(math.radians(deg))
    return k


def brute(r: np.ndarray, width: float, window: int, rmax: float) -> np.ndarray:
    """The definition, pair by pair and beam by beam (slow, plain Python)."""
    n = len(r)
    out = r.copy()
    th = [2 * math.pi * k / n for k in range(n)]
    for j in range(n):
        if r[j] >= rmax:
            continue
        pj = (r[j] * math.cos(th[j]), r[j] * math.sin(th[j]))
        for k in range(2, min(window, n // 2 - 1) + 1):
            q = (j + k) % n
            if r[q] >= rmax:
                continue
            pq = (r[q] * math.cos(th[q]), r[q] * math.sin(th[q]))
            ex, ey = pq[0] - pj[0], pq[1] - pj[1]
            if ex * ex + ey * ey >= width * width:
                continue
            for m in range(1, k):
                p = (j + m) % n
                den = math.cos(th[p]) * ey - math.sin(th[p]) * ex
                if den == 0:
                    continue
                s = (pj[0] * ey - pj[1] * ex) / den
                if s > 0:
                    out[p] = min(out[p], s)
    return out


def test_two_twigs_half_a_metre_apart_read_as_the_wall_between_them() -> None:
    r = open_scan()
    left, right = put(r, 14, 1.0), put(r, -14, 1.0)  # 2·tan 14° = 0.50 m apart
    closed = close_gaps(r, 0.6, 45, RMAX)
    # the segment x = 1 m: beam k reads 1 / cos(k°)
    for k in (350, 355, 0, 5, 10):
        assert closed[k] == pytest.approx(1.0 / math.cos(math.radians(k)), abs=1e-12)
    assert closed[left] == r[left] and closed[right] == r[right]
    assert (closed[15:346] == RMAX).all()  # nothing outside the pair changes
    # 0.5 m apart is wider than a 0.45 m gap closing: left open
    np.testing.assert_array_equal(close_gaps(r, 0.45, 45, RMAX), r)


def test_the_window_bounds_the_angle_between_a_pair() -> None:
    r = open_scan()
    put(r, 30, 0.26)
    put(r, -30, 0.26)  # 0.30 m apart, but 60°
    np.testing.assert_array_equal(close_gaps(r, 0.6, 45, RMAX), r)
    assert close_gaps(r, 0.6, 60, RMAX)[0] == pytest.approx(0.26, abs=1e-12)


def test_a_trunk_seen_by_consecutive_beams_and_the_open_beyond_are_unchanged() -> None:
    r = open_scan()
    # a 0.3 m trunk 3 m ahead: each beam's range to its near surface
    for k in range(-6, 7):
        a = math.radians(k)
        b = 3.0 * math.cos(a)
        disc = b * b - (9.0 - 0.09)
        if disc >= 0:
            r[k % N] = b - math.sqrt(disc)
    np.testing.assert_array_equal(close_gaps(r, 0.6, 45, RMAX), r)


def test_a_pair_across_beam_zero_is_found() -> None:
    r = open_scan()
    put(r, 5, 2.0)
    put(r, -5, 2.0)
    assert close_gaps(r, 0.6, 45, RMAX)[0] == pytest.approx(2.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([36, 72, 90]),
       width=st.floats(0.2, 1.5), window=st.integers(2, 30), rows=st.integers(1, 4))
def test_the_fast_batch_path_is_the_definition(seed: int, n: int, width: float, window: int,
                                               rows: int) -> None:
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.15, 4.0, (rows, n))
    r[rng.random((rows, n)) < 0.4] = RMAX  # open beams
    got = close_gaps(r, width, window, RMAX)
    for i in range(rows):
        np.testing.assert_allclose(got[i], brute(r[i], width, window, RMAX), rtol=0,
                                   atol=1e-12)
    assert (got <= r).all()


def test_scan_to_ranges_closes_after_filling_and_before_clipping() -> None:
    # a revolution of 720 samples: nothing but two twigs ±14° off the nose at 1.03 m
    angle_cw = np.arange(720) * 0.5
    dist = np.zeros(720)
    for body_deg in (14.04, -14.04):
        dist[round((-body_deg % 360) / 0.5) % 720] = math.hypot(1.0, 0.25)
    off = scan_to_ranges(angle_cw, dist, PerceptionConfig())
    on = scan_to_ranges(angle_cw, dist, PerceptionConfig(close_gaps_m=0.6))
    assert off[0] == RMAX and on[0] == pytest.approx(1.0, abs=1e-3)
    assert (on[20:340] == RMAX).all()
    np.testing.assert_array_equal(scan_to_ranges(angle_cw, dist, PerceptionConfig(
        close_gaps_m=0.0)), off)


@pytest.mark.parametrize("field,value", [("close_gaps_m", -0.1), ("close_gaps_m", 2.5),
                                         ("close_gaps_window_deg", 0.0),
                                         ("close_gaps_window_deg", 120.0)])
def test_a_bad_setting_is_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(PerceptionError, match=field) as e:
        PerceptionConfig(**{field: value})
    assert e.value.field_name == field


def test_the_contract_carries_it_and_old_files_read_as_off() -> None:
    c = PolicyContract(close_gaps_m=0.6, close_gaps_window_deg=30.0)
    assert PolicyContract.from_metadata(c.to_metadata()) == c
    meta = PolicyContract().to_metadata()
    del meta["flightd.close_gaps_m"], meta["flightd.close_gaps_window_deg"]
    old = PolicyContract.from_metadata(meta)
    assert old.close_gaps_m == 0.0 and old.close_gaps_window_deg == 45.0
    c.check_against(close_gaps_m=0.6, close_gaps_window_deg=30.0)
    with pytest.raises(ContractError, match="close_gaps_m: policy was trained with"):
        c.check_against(close_gaps_m=0.0)


def test_the_daemon_sees_the_scan_as_its_policy_was_trained_to(tmp_path) -> None:
    from flightd.app import Pipeline
    from flightd.config import defaults
    from flightd.policy import Policy, PolicyError
    from flightd.replay import Revolution

    cfg = defaults()
    angle_cw = np.arange(720) * 0.5
    dist = np.zeros(720)
    for body_deg in (14.04, -14.04):
        dist[round((-body_deg % 360) / 0.5) % 720] = math.hypot(1.0, 0.25)
    seen = {}
    for gap in (0.0, 0.6):
        path = write_model(tmp_path / f"p{gap}.onnx", PolicyContract(close_gaps_m=gap))
        p = Pipeline(cfg, Policy(path, cfg.perception_config()))
        p.on_revolution(Revolution(0.0, angle_cw, dist), 0.0)
        seen[gap] = p.last_ranges[0]
    assert seen[0.0] == RMAX and seen[0.6] == pytest.approx(1.0, abs=1e-3)
    # a config that names another gap closing than the policy's is refused, by name
    pc = dataclasses.replace(cfg.perception_config(), close_gaps_m=0.3)
    with pytest.raises(PolicyError, match="close_gaps_m"):
        Policy(tmp_path / "p0.6.onnx", pc)


def test_the_simulator_observes_through_the_worlds_gap_closing_and_exports_it() -> None:
    from forestsim.learn.export import contract_for
    from forestsim.sim.config import WorldConfig
    from forestsim.sim.world import BatchWorld

    w = WorldConfig.from_dict({"close_gaps_m": 0.6})
    assert BatchWorld(w, 1).perception.close_gaps_m == 0.6
    assert contract_for(w, commit="x", seed=0, steps=0).close_gaps_m == 0.6
    assert WorldConfig.from_dict(w.to_dict()) == w
    with pytest.raises(PerceptionError, match="close_gaps_m"):
        WorldConfig.from_dict({"close_gaps_m": 5.0})


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([8, 36, 90, 360, 720]),
       width=st.floats(0.05, 2.0), window=st.integers(0, 100), rows=st.integers(1, 5))
def test_the_simulators_compiled_gap_closing_gives_the_references_bits(
        seed: int, n: int, width: float, window: int, rows: int) -> None:
    from flightd.perception import _close_rows
    from forestsim.sim.close_gaps import close_rows

    rng = np.random.default_rng(seed)
    r = rng.uniform(0.15, RMAX, (rows, n))
    u = rng.random((rows, n))
    r[u < 0.3] = RMAX  # open beams
    r[u > 0.8] *= 0.1  # near returns: pairs up to the whole window
    want = _close_rows(r.copy(), width, window, RMAX)
    got = close_rows(r.copy(), width, window, RMAX)
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))


def test_the_simulator_flies_the_compiled_gap_closing_with_the_daemons_answer() -> None:
    from forestsim.sim.config import WorldConfig
    from forestsim.sim.world import BatchWorld

    w = BatchWorld(WorldConfig.from_dict({"close_gaps_m": 0.6}), 4)
    w.reset_envs(range(4), range(4))
    rev = w.last_rev
    daemon = np.stack([scan_to_ranges(rev.angle_cw_deg[k], rev.distance_m[k], w.perception)
                       for k in range(4)])
    open_ = scan_to_ranges(rev.angle_cw_deg, rev.distance_m,
                           dataclasses.replace(w.perception, close_gaps_m=0.0))
    assert (daemon < open_).any()  # these forests have gaps it closes
    np.testing.assert_array_equal(w.obs, normalise(daemon, w.perception.range_max_m))
