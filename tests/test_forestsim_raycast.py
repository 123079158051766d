"""forestsim.sim.raycast: the interval-pruned cast equals brute force and a hand-written
reference, at every angle (exactly 0/90/180/270° included), across the 0/360 seam, from
origins touching or inside a trunk, beyond range, and inside the world with every sensor
realism switch on (jitter, random phase, per-revolution timing, mounting error,
upside-down sensor)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from testlib import place_trees

from flightd.perception import PerceptionConfig
from forestsim.sim import kernel
from forestsim.sim.config import WorldConfig, realistic_sensor
from forestsim.sim.forest import PAD_XY
from forestsim.sim.raycast import HAVE_COMPILED_CAST, cast_brute, cast_intervals, cast_linear
from forestsim.sim.world import BatchWorld

M = 360
RES = 360.0 / M
RANGE = 16.0
CFG = WorldConfig()


def hand_cast(o: tuple[float, float], angle_rad: float, trees) -> float:
    """Independent reference: solve |o + t·u − c|² = r² for the smallest t ≥ 0."""
    best = math.inf
    ux, uy = math.cos(angle_rad), math.sin(angle_rad)
    for cx, cy, r in trees:
        fx, fy = o[0] - cx, o[1] - cy
        b = 2.0 * (fx * ux + fy * uy)
        c = fx * fx + fy * fy - r * r
        if c <= 0.0:  # origin inside or on the trunk
            return 0.0
        disc = b * b - 4.0 * c
        if disc < 0.0:
            continue
        t = (-b - math.sqrt(disc)) / 2.0
        if t >= 0.0:
            best = min(best, t)
    return best


def ccw_cast(origins: np.ndarray, trees_xy: np.ndarray, trees_r: np.ndarray,
             phase_deg: np.ndarray | None = None) -> np.ndarray:
    """cast_intervals with nominal CCW beams ``phase + j·res`` (S worlds) — and the compiled
    cast the simulator steps with (``cast_linear``), which must agree exactly."""
    S = len(origins)
    phase = np.zeros(S) if phase_deg is None else phase_deg
    ang = np.deg2rad(phase[:, None] + np.arange(M)[None, :] * RES)

    def index_of_angle(a, world):
        return (np.rad2deg(a) - phase[world]) / RES

    got = cast_intervals(origins, 0.0, None, ang, index_of_angle, 0.0, trees_xy, trees_r, RANGE)
    compiled = cast_linear(origins, np.zeros(S), None, ang, np.zeros(S), phase, 1.0, RES, 0.0,
                           trees_xy, trees_r, RANGE)
    assert_same(compiled, got)
    return got, ang


def capped(t: np.ndarray) -> np.ndarray:
    return np.where(t <= RANGE, t, np.inf)


def assert_same(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
    fin = np.isfinite(a)
    np.testing.assert_allclose(a[fin], b[fin], rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- pure cast
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), spread=st.floats(1.0, 25.0))
def test_intervals_equal_brute_and_hand_reference(seed, n, spread):
    rng = np.random.default_rng(seed)
    S = 2
    xy = rng.uniform(-spread, spread, (S, n, 2))
    r = rng.uniform(0.05, 0.8, (S, n))
    origins = rng.uniform(-2, 2, (S, 2))
    phase = rng.uniform(0, 1, S)
    got, ang = ccw_cast(origins, xy, r, phase)
    assert_same(got, capped(cast_brute(origins, ang, xy, r)))
    for s in range(S):
        trees = list(zip(xy[s, :, 0], xy[s, :, 1], r[s]))
        for j in range(0, M, 7):
            assert_same(got[s, j:j + 1], capped(np.array([hand_cast(origins[s], ang[s, j],
                                                                    trees)])))


@pytest.mark.parametrize(("beam", "cx", "cy"), [(0, 5.0, 0.0), (90, 0.0, 5.0),
                                               (180, -5.0, 0.0), (270, 0.0, -5.0)])
def test_axis_beams_exact(beam, cx, cy):
    xy = np.array([[[cx, cy]]])
    r = np.array([[0.3]])
    got, ang = ccw_cast(np.zeros((1, 2)), xy, r)
    assert got[0, beam] == pytest.approx(4.7, abs=1e-12)
    # neighbours hit slightly farther, the opposite side sees nothing
    assert got[0, (beam + 1) % M] > 4.7 and got[0, (beam - 1) % M] > 4.7
    assert np.isinf(got[0, (beam + 180) % M])
    assert_same(got, capped(cast_brute(np.zeros((1, 2)), ang, xy, r)))


def test_tangent_trees_at_axis_angles():
    """Trees whose edge just grazes an axis beam (rays along x/y exactly)."""
    trees = [(6.0, 0.3, 0.3 + 1e-9), (-0.3, 7.0, 0.3 - 1e-9), (-8.0, -0.5, 0.5),
             (0.25, -9.0, 0.25)]
    xy = np.array([[t[:2] for t in trees]])
    r = np.array([[t[2] for t in trees]])
    got, ang = ccw_cast(np.zeros((1, 2)), xy, r)
    assert_same(got, capped(cast_brute(np.zeros((1, 2)), ang, xy, r)))
    assert np.isfinite(got[0, 0]) and np.isinf(got[0, 90])


@pytest.mark.parametrize("cy", [0.0, -0.3, 0.3, -0.9])
def test_tree_straddling_the_seam(cy):
    xy = np.array([[[4.0, cy]]])
    r = np.array([[1.0]])
    got, ang = ccw_cast(np.zeros((1, 2)), xy, r)
    ref = capped(cast_brute(np.zeros((1, 2)), ang, xy, r))
    assert_same(got, ref)
    assert np.isfinite(got[0, 359]) and np.isfinite(got[0, 0]) and np.isfinite(got[0, 1])
    hand = [hand_cast((0.0, 0.0), ang[0, j], [(4.0, cy, 1.0)]) for j in range(M)]
    assert_same(got[0], capped(np.array(hand)))


@pytest.mark.parametrize("gap", [1e-9, 1e-6, 1e-3, 0.05])
def test_origin_very_close_to_a_trunk(gap):
    """Closer than √2·r the original missed the outer beams; here every beam agrees."""
    r = 0.5
    xy = np.array([[[r + gap, 0.0], [0.0, -(r + gap)]]])
    rr = np.array([[r, r]])
    got, ang = ccw_cast(np.zeros((1, 2)), xy, rr)
    assert_same(got, capped(cast_brute(np.zeros((1, 2)), ang, xy, rr)))
    assert got[0, 0] == pytest.approx(gap, abs=1e-9)
    # nearly half of all beams see one of the two trunks
    assert np.isfinite(got[0]).sum() > 170


def test_origin_inside_a_trunk_sees_it_at_zero_on_every_beam():
    xy = np.array([[[0.1, 0.05], [5.0, 0.0]]])
    r = np.array([[0.3, 0.3]])
    got, _ = ccw_cast(np.zeros((1, 2)), xy, r)
    np.testing.assert_array_equal(got, np.zeros((1, M)))


def test_beyond_range_is_invalid():
    """Bark 16.05 m away → no return; 15.95 m → a return; a trunk whose centre is in
    range but whose off-axis hit points are beyond 16 m is cut per beam."""
    xy = np.array([[[16.55, 0.0], [0.0, 16.45], [-16.2, 0.0]]])
    r = np.array([[0.5, 0.5, 0.5]])
    got, ang = ccw_cast(np.zeros((1, 2)), xy, r)
    assert np.isinf(got[0, 0])
    assert got[0, 90] == pytest.approx(15.95, abs=1e-12)
    assert got[0, 180] == pytest.approx(15.7, abs=1e-12)
    assert_same(got, capped(cast_brute(np.zeros((1, 2)), ang, xy, r)))
    assert (got[np.isfinite(got)] <= RANGE).all()


def test_padding_trees_are_never_hit():
    xy = np.array([[[PAD_XY, PAD_XY], [3.0, 0.0]]])
    r = np.array([[0.0, 0.4]])
    got, _ = ccw_cast(np.zeros((1, 2)), xy, r)
    assert np.isfinite(got).sum() == np.isfinite(
        capped(cast_brute(np.zeros((1, 2)), _, xy[:, 1:], r[:, 1:]))).sum()


# ----------------------------------------------------------------------------- in the world
def test_world_revolution_matches_hand_reference_in_sensor_convention():
    """Default sensor: sample j is at clockwise angle j, i.e. body CCW −j; metres; 0 for
    no return (beyond 16 m)."""
    trees = [(5.0, 0.0, 0.3), (0.0, 3.0, 0.4), (-2.0, -2.0, 0.5), (0.0, -15.8, 0.5),
             (-12.0, 11.0, 0.5), (2.0, 0.2, 0.15)]
    w = BatchWorld(CFG, 1)
    w.reset_env(0, 0)
    place_trees(w, 0, trees, pos=(0.5, -0.2))
    rev = w.last_rev
    np.testing.assert_allclose(rev.angle_cw_deg[0], np.arange(M) * RES, atol=1e-12)
    for j in range(M):
        t = hand_cast((0.5, -0.2), math.radians(-j * RES), trees)
        expect = t if t <= RANGE else 0.0
        assert rev.distance_m[0, j] == pytest.approx(expect, abs=1e-9), j
    assert (rev.distance_m == 0).sum() > 100  # open sky is invalid, not 16 m


class CheckedWorld(BatchWorld):
    """A world that checks every revolution it takes (the compiled step's, in
    ``forestsim.sim.kernel``): recomputed from the state at that moment, its exact ranges must
    equal brute force on the same rays *and* the numpy reference (``cast_intervals``), its
    sample origins must lie within the move radius, and the revolution the world reports
    must be those ranges through the sensor model."""

    checked = 0

    def _perceive(self, idx):
        p, s = self._params(), self._state()
        for i in np.asarray(idx).tolist():
            (angle, exact, ux, uy, ox, oy, mx, my, move, txy, tr) = kernel.exact_revolution(
                i, p, s, int(self.rev_count[i]) - 1)
            ang = np.arctan2(uy, ux)[None]
            np.testing.assert_allclose(np.hypot(ux, uy), 1.0, rtol=0, atol=1e-13)
            origins = np.stack([ox, oy], axis=1)[None]
            fxy, fr = self.forest_of(i)  # the whole forest: the cull must lose nothing
            ref = capped(cast_brute(origins, ang, fxy[None], fr[None]))
            assert_same(exact[None], ref)
            mount = np.array([self.perception.mount_yaw_deg + self.mount_err_deg[i]])
            sign = 1.0 if self.perception.upside_down else -1.0
            c0 = kernel.first_draw(p, int(self.rev_count[i]) - 1)
            phase = np.array([kernel.revolution_phase(p, self.noise_key[i], c0)])

            def index_of_angle(a_rad, world, mount=mount, sign=sign, phase=phase):
                return ((np.rad2deg(a_rad) - mount[world]) * sign - phase[world]) / RES

            margin = 0.5 * self.cfg.sensor.angle_jitter_deg / RES + 1e-9
            via_numpy = cast_intervals(np.array([[mx, my]]), move, origins, ang,
                                       index_of_angle, margin, txy[None], tr[None], RANGE)
            assert_same(via_numpy, ref)
            dist = np.hypot(ox - mx, oy - my)
            assert (dist <= move + 1e-9).all()
            expect = kernel.sensor_ranges(p, self.noise_key[i], int(self.rev_count[i]) - 1,
                                          exact)
            np.testing.assert_array_equal(self._rev_dist[i], expect)
            np.testing.assert_array_equal(self._rev_angle[i], angle)
            CheckedWorld.checked += 1
        super()._perceive(idx)


@pytest.fixture
def checked_world():
    CheckedWorld.checked = 0
    return CheckedWorld


def test_the_compiled_cast_is_in_use():
    """numba is part of the sim extra; without it the simulator falls back to numpy
    (correct, several times slower)."""
    assert HAVE_COMPILED_CAST


@pytest.mark.parametrize("perception", [
    None,
    PerceptionConfig(mount_yaw_deg=30.0, upside_down=True),
    PerceptionConfig(mount_yaw_deg=-117.0),
])
def test_world_cast_with_all_realism_switches_equals_brute(checked_world, perception):
    sensor = realistic_sensor()
    cfg = CFG.with_(sensor={**vars(sensor), "angle_jitter_deg": 2.5,
                            "mount_yaw_error_deg": 5.0})
    w = checked_world(cfg, 4, perception=perception)
    for i in range(4):
        w.reset_env(i, 31 + i)
    rng = np.random.default_rng(1)
    for _ in range(60):
        w.step(np.clip(rng.normal([0.7, 0.0], 0.6, (4, 2)), -1, 1))
    assert checked_world.checked >= 4 * (1 + 60 // w.sps) - 4


def test_world_cast_near_trunks_with_per_rev_timing(checked_world):
    """Moving fast past trunks with per-revolution timing: sample origins spread over
    the last 0.1 s; trees right at the body and straddling the seam behind the drone."""
    cfg = CFG.with_(sensor={**vars(realistic_sensor()), "angle_jitter_deg": 1.0},
                    drone={"max_speed_m_s": 9.0, "drone_radius_m": 0.0})
    w = checked_world(cfg, 1)
    w.reset_env(0, 0)
    trees = [(1.0, 0.33, 0.3), (1.4, -0.36, 0.3), (-1.0, 0.0, 0.5), (4.0, 0.02, 0.2)]
    place_trees(w, 0, trees)
    w.vel[0] = (9.0, 0.0)
    w.vcmd[0] = (9.0, 0.0)
    for _ in range(12):
        w.step(np.array([[1.0, 0.0]]))
    assert checked_world.checked >= 3


def test_jitter_is_bounded_and_reported_angles_differ_from_nominal():
    cfg = CFG.with_(sensor={"angle_jitter_deg": 0.5, "random_phase": True})
    w = BatchWorld(cfg, 1)
    w.reset_env(0, 4)
    a = w.last_rev.angle_cw_deg[0]
    nominal = np.arange(M) * RES
    err = (a - nominal + 180.0) % 360.0 - 180.0
    assert np.abs(err).max() <= 0.5 + RES + 1e-9  # ±jitter (true+reported) plus phase
    assert np.abs(err).std() > 0.01


@pytest.mark.parametrize("mount", [0.0, 1.0])
def test_mount_yaw_error_is_drawn_per_episode(mount):
    cfg = CFG.with_(sensor={"mount_yaw_error_deg": mount})
    w = BatchWorld(cfg, 1)
    errs = set()
    for s in range(5):
        w.reset_env(0, s)
        errs.add(float(w.mount_err_deg[0]))
    assert (len(errs) == 5) if mount else (errs == {0.0})


def test_bearing_approximation_is_within_the_cast_slack():
    """The compiled cast finds a trunk's beams from a polynomial atan2; the interval's slack
    must cover its error with room to spare, at every angle incl. the axes and octants."""
    from forestsim.sim.raycast import ANGLE_SLACK_DEG, _atan2_approx

    a = np.concatenate([np.linspace(-np.pi, np.pi, 200_001),
                        np.arange(-8, 9) * np.pi / 4])
    err = max(abs(math.remainder(_atan2_approx(math.sin(t) * rr, math.cos(t) * rr)
                                 - math.atan2(math.sin(t), math.cos(t)), 2 * math.pi))
              for t, rr in zip(a[::50].tolist() + a[-17:].tolist(), [0.3, 7.0, 15.9] * 10**5))
    assert err < 2e-6
    assert math.degrees(err) * 10 < ANGLE_SLACK_DEG


def test_revolution_along_a_bent_path_keeps_every_sample_origin_in_the_cast_bound(
        checked_world):
    """Per-revolution timing when the path bends within the revolution (here out and back:
    the chord is zero): every sample's origin must still lie within the cast's move
    radius, and the cast must still equal brute force (half the chord would miss trunks)."""
    cfg = CFG.with_(sensor={**vars(realistic_sensor()), "noise_std_m": 0.0,
                            "dropout_prob": 0.0})
    w = checked_world(cfg, 1)
    w.reset_env(0, 0)
    trees = [(1.2, 0.9, 0.3), (-0.8, 0.5, 0.2), (0.4, -0.7, 0.25), (2.5, 0.1, 0.4)]
    place_trees(w, 0, trees)
    path = np.array([(0.0, 0.0), (0.3, 0.2), (0.6, 0.4), (0.6, 0.4), (0.3, 0.2), (0.0, 0.0)])
    assert len(path) == w.sps + 1
    w.hist[0] = path
    before = checked_world.checked
    w._scan(np.array([0]))
    assert checked_world.checked == before + 1
