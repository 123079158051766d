"""Revolution → observation: binning, filling, normalisation, conventions."""

import warnings

import numpy as np
import perception_reference as ref  # the per-scan reference implementation, frozen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.frames import lidar_cw_to_body_ccw_deg, wrap_deg
from flightd.perception import (
    PerceptionConfig,
    PerceptionError,
    bin_min,
    fill_invalid,
    in_sectors,
    normalise,
    scan_to_observation,
    scan_to_ranges,
)


def test_normalisation_is_the_papers_half_range_rule():
    obs = normalise(np.array([0.0, 8.0, 16.0, 30.0]), 16.0)
    assert obs.tolist() == [-1.0, 0.0, 1.0, 1.0]
    assert obs.dtype == np.float32


def test_min_per_bin_keeps_the_nearest_return():
    cfg = PerceptionConfig(n_beams=4)
    # sensor CW 0° and 0.4° both fall in beam 0 (forward); the nearer wins
    r = scan_to_ranges(np.array([0.0, 0.4, 90.0, 180.0, 270.0]),
                       np.array([5.0, 3.0, 7.0, 9.0, 11.0]), cfg)
    # CW 90° (right) is body 270° = beam 3; CW 270° (left) is body 90° = beam 1
    assert r.tolist() == [3.0, 11.0, 9.0, 7.0]


def test_bin_edges_are_centred_on_the_beam():
    cfg = PerceptionConfig(n_beams=360)
    # body 0.49° and 359.51° both belong to beam 0; body 0.51° to beam 1
    r = scan_to_ranges(np.array([359.51, 0.49, 359.49]), np.array([2.0, 3.0, 4.0]), cfg)
    assert r[0] == 2.0 and r[1] == 4.0


def test_invalid_short_gap_takes_the_nearer_neighbour_long_gap_is_open_space():
    cfg = PerceptionConfig(n_beams=360, max_fill_gap_beams=2)
    ang = np.arange(360.0)
    d = np.full(360, 5.0)
    d[10] = 0.0  # one dropout on a trunk (CW 10° = body 350°)
    d[100:150] = 0.0  # a long run of no-return: open space
    d[11] = 4.0
    r = scan_to_ranges(ang, d, cfg)
    assert r[350] == 4.0  # body 350 ← CW 10, neighbours body 349 (CW 11 = 4.0) and 351 (5.0)
    body = np.mod(-np.arange(100, 150), 360)
    assert np.all(r[body] == 16.0)


def test_all_invalid_is_all_open_space_and_never_nan():
    cfg = PerceptionConfig()
    r = scan_to_ranges(np.arange(360.0), np.zeros(360), cfg)
    assert np.all(r == 16.0)


def test_blanked_sector_is_ignored_and_filled_from_its_edges():
    cfg = PerceptionConfig(n_beams=360, blanked_sectors_deg=((170.0, 190.0),))
    ang = np.arange(360.0)
    d = np.full(360, 9.0)
    d[180] = 0.3  # the drone's own leg, straight behind
    r = scan_to_ranges(ang, d, cfg)
    assert r[180] == 9.0 and r.min() == 9.0


def test_ranges_are_clipped_to_the_sensor_limits():
    cfg = PerceptionConfig(n_beams=4)
    r = scan_to_ranges(np.array([0.0, 90.0, 180.0, 270.0]), np.array([0.05, 40.0, 1.0, 1.0]), cfg)
    assert r[0] == 0.15 and r[3] == 16.0


def test_batch_dimension_matches_single_calls():
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, 360, (3, 500))
    d = np.where(rng.random((3, 500)) < 0.1, 0.0, rng.uniform(0.1, 20, (3, 500)))
    cfg = PerceptionConfig()
    batch = scan_to_observation(ang, d, cfg)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], scan_to_observation(ang[i], d[i], cfg))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.one_of(st.just(0.0), st.floats(0, 100))),
                min_size=0, max_size=400))
def test_any_revolution_gives_a_finite_observation_in_range(samples):
    ang = np.array([s[0] for s in samples], dtype=float)
    d = np.array([s[1] for s in samples], dtype=float)
    obs = scan_to_observation(ang, d, PerceptionConfig())
    assert obs.shape == (360,) and np.all(np.isfinite(obs))
    assert obs.min() >= -1.0 and obs.max() <= 1.0


def test_fill_invalid_wraps_around_the_seam():
    r = np.full(8, np.inf)
    r[1], r[6] = 2.0, 3.0
    out = fill_invalid(r, 16.0, max_gap=3)
    # run 7,0 (length 2) lies between 6 (3.0) and 1 (2.0); run 2..5 (length 4) is open
    assert out[7] == 2.0 and out[0] == 2.0 and np.all(out[2:6] == 16.0)


def test_bad_config_is_refused_with_a_message():
    with pytest.raises(PerceptionError, match="range_min_m < range_max_m"):
        PerceptionConfig(range_min_m=5, range_max_m=1)
    with pytest.raises(PerceptionError, match="differ in shape"):
        scan_to_ranges(np.zeros(3), np.zeros(4), PerceptionConfig())


# ---------------------------------------------------------------- reference
# The per-scan reference implementations, frozen: tests/perception_reference.py.
# The fast code must agree with them bit for bit; see the hypothesis tests below.

# ------------------------------------------------ fast implementation == reference

ANGLE_SPECIALS = np.array([0.0, -0.0, 360.0, -360.0, 720.0, -1e-60, 1e-300, -1e-320, 180.0,
                           np.nextafter(360.0, 0.0), -np.nextafter(360.0, 0.0), 0.5, -0.5,
                           1e15, -1e15, 2.0**52 + 2.0, -(2.0**53), 1e300])
DIST_SPECIALS = np.array([0.0, -0.0, -1.0, np.nan, np.inf, -np.inf, 1e-9, 0.15, 16.0, 17.0,
                          1e300])
SHAPES = st.sampled_from(["1d", "rows", "grid"])
# 169, 237, 255: 360 / (360 / n) rounds below n, so mod(a + w/2, 360) = 360 would bin wrongly
N_BEAMS = st.one_of(st.sampled_from([4, 5, 7, 90, 169, 180, 237, 255, 359, 360, 361, 500, 720]),
                    st.integers(4, 720))
SECTORS = st.lists(st.tuples(st.floats(0, 360), st.floats(0, 360)), max_size=3).map(tuple)


def _same_bits(a, b) -> bool:
    """Equal shape, dtype and bits (so −0.0 ≠ 0.0 and NaN == NaN of the same pattern)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    return a.tobytes() == b.tobytes()


def _lead(kind: str, rng: np.random.Generator) -> tuple[int, ...]:
    if kind == "1d":
        return ()
    if kind == "rows":
        return (int(rng.integers(1, 13)),)
    return (int(rng.integers(1, 4)), int(rng.integers(1, 4)))


def _revolutions(rng, lead, samples, n_beams, cfg, special_angles):
    """Sensor-convention batches with every kind of row the simulator or a sensor makes."""
    rows = int(np.prod(lead)) if lead else 1
    res = 360.0 / max(samples, 1)
    j = np.arange(samples)
    ang = np.empty((rows, samples))
    dist = rng.uniform(0.05, 20.0, (rows, samples))
    for i in range(rows):
        a_mode = rng.integers(0, 5)
        if a_mode == 0:  # one revolution as the sensor reports it, in [0, 360)
            ang[i] = np.mod(rng.uniform(0, res) + j * res + rng.uniform(-0.3, 0.3, samples), 360)
        elif a_mode == 1:  # unwrapped: a little below 0 and beyond 360
            ang[i] = j * res + rng.uniform(-2.0, 2.0, samples)
        elif a_mode == 2:  # anywhere
            ang[i] = rng.uniform(-1e3, 1e3, samples)
        elif a_mode == 3:  # exactly on (body) bin edges, and an ulp either side
            w = 360.0 / n_beams
            edge = (rng.integers(0, n_beams, samples) + 0.5) * w
            edge = np.where(rng.random(samples) < 0.3, np.nextafter(edge, -np.inf), edge)
            edge = np.where(rng.random(samples) < 0.3, np.nextafter(edge, np.inf), edge)
            sign = 1.0 if cfg.upside_down else -1.0
            ang[i] = sign * (edge - cfg.mount_yaw_deg)
        else:  # near every beam's centre in turn: with valid distances, no empty bin
            w = 360.0 / n_beams
            centre = (j % n_beams) * w + rng.uniform(-0.25, 0.25, samples) * w
            sign = 1.0 if cfg.upside_down else -1.0
            ang[i] = sign * (centre - cfg.mount_yaw_deg)
        d_mode = rng.integers(0, 6)
        if d_mode == 0:  # random dropouts
            dist[i, rng.random(samples) < rng.uniform(0, 0.9)] = 0.0
        elif d_mode == 1:  # no return at all
            dist[i] = 0.0
        elif d_mode == 2 and samples:  # a single valid sample
            keep = rng.integers(0, samples)
            dist[i, np.arange(samples) != keep] = 0.0
        elif d_mode == 3:  # open sky through body 0° (a gap across the seam)
            body = np.mod(-ang[i] if not cfg.upside_down else ang[i], 360.0)
            half = rng.uniform(0.5, 40.0)
            dist[i, (body < half) | (body > 360.0 - half)] = 0.0
        elif d_mode == 4:  # negative, NaN, inf, beyond the range
            pick = rng.random(samples) < 0.3
            dist[i, pick] = rng.choice(DIST_SPECIALS, int(pick.sum()))
        # d_mode 5: every sample valid
    if special_angles and samples:
        pick = rng.random((rows, samples)) < 0.05
        ang[pick] = rng.choice(ANGLE_SPECIALS, int(pick.sum()))
    return ang.reshape(*lead, samples), dist.reshape(*lead, samples)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=SHAPES, samples=st.integers(0, 800),
       n_beams=N_BEAMS, gap=st.integers(0, 5), sectors=SECTORS, upside_down=st.booleans(),
       mount=st.one_of(st.just(0.0), st.sampled_from([90.0, -45.5, 359.9, 720.25]),
                       st.floats(-720, 720)),
       specials=st.booleans())
def test_scan_to_observation_is_bit_identical_to_the_reference(
        seed, kind, samples, n_beams, gap, sectors, upside_down, mount, specials):
    rng = np.random.default_rng(seed)
    cfg = PerceptionConfig(n_beams=n_beams, max_fill_gap_beams=gap, blanked_sectors_deg=sectors,
                           upside_down=upside_down, mount_yaw_deg=mount)
    ang, dist = _revolutions(rng, _lead(kind, rng), samples, n_beams, cfg, specials)
    ang0, dist0 = ang.copy(), dist.copy()
    ranges = scan_to_ranges(ang, dist, cfg)
    assert _same_bits(ranges, ref.scan_to_ranges(ang, dist, cfg))
    obs = scan_to_observation(ang, dist, cfg)
    assert _same_bits(obs, ref.scan_to_observation(ang, dist, cfg))
    assert _same_bits(ang, ang0) and _same_bits(dist, dist0)  # inputs untouched


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 70), n_beams=N_BEAMS)
def test_simulator_sized_batches_are_bit_identical_to_the_reference(seed, rows, n_beams):
    # what forestsim hands over: 360 samples per revolution, jittered, ~30 % no return
    rng = np.random.default_rng(seed)
    cfg = PerceptionConfig(n_beams=n_beams)
    ang = np.mod(rng.uniform(0, 1, (rows, 1)) + np.arange(360) + rng.uniform(-0.15, 0.15,
                                                                              (rows, 360)), 360)
    dist = np.where(rng.random((rows, 360)) < 0.3, 0.0, rng.uniform(0.1, 20.0, (rows, 360)))
    assert _same_bits(scan_to_observation(ang, dist, cfg),
                      ref.scan_to_observation(ang, dist, cfg))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=SHAPES, n_beams=N_BEAMS)
def test_nan_and_inf_angles_land_where_they_always_did(seed, kind, n_beams):
    # garbage in: NaN angles go to whatever bin the platform's float → int cast gives
    rng = np.random.default_rng(seed)
    cfg = PerceptionConfig(n_beams=n_beams)
    ang, dist = _revolutions(rng, _lead(kind, rng), 400, n_beams, cfg, True)
    ang[rng.random(ang.shape) < 0.1] = np.nan
    ang[rng.random(ang.shape) < 0.05] = np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "invalid value encountered in cast"
        assert _same_bits(scan_to_observation(ang, dist, cfg),
                          ref.scan_to_observation(ang, dist, cfg))


def test_bad_distances_raise_no_warning():
    # NaN/inf/negative distances are invalid samples, silently (as before)
    ang = np.tile(np.arange(360.0), (64, 1))
    dist = np.resize(DIST_SPECIALS, (64, 360))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs = scan_to_observation(ang, dist, PerceptionConfig())
    assert _same_bits(obs, ref.scan_to_observation(ang, dist, PerceptionConfig()))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=SHAPES, samples=st.integers(0, 600),
       n_beams=N_BEAMS, wide=st.booleans())
def test_bin_min_is_bit_identical_to_the_reference(seed, kind, samples, n_beams, wide):
    rng = np.random.default_rng(seed)
    lead = _lead(kind, rng)
    shape = (*lead, samples)
    ang = rng.uniform(-1e3, 1e3, shape) if wide else rng.uniform(0, 360, shape)
    if samples:
        pick = rng.random(shape) < 0.05
        ang[pick] = rng.choice(ANGLE_SPECIALS, int(pick.sum()))
    dist = rng.uniform(0, 20, shape)
    pick = rng.random(shape) < 0.1
    dist[pick] = rng.choice(DIST_SPECIALS, int(pick.sum()))  # NaN even where valid
    valid = rng.random(shape) < rng.uniform(0, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # NaN minima warn in both
        assert _same_bits(bin_min(ang, dist, valid, n_beams),
                          ref.bin_min(ang, dist, valid, n_beams))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kind=SHAPES, n_beams=N_BEAMS,
       gap=st.one_of(st.integers(0, 5), st.integers(0, 800)),
       always=st.sampled_from([None, "beams", "rows"]))
def test_fill_invalid_is_bit_identical_to_the_reference(seed, kind, n_beams, gap, always):
    rng = np.random.default_rng(seed)
    lead = _lead(kind, rng)
    rows = int(np.prod(lead)) if lead else 1
    r = rng.uniform(0.1, 20, (rows, n_beams))
    for i in range(rows):
        mode = rng.integers(0, 6)
        if mode == 0:
            r[i, rng.random(n_beams) < rng.uniform(0, 1)] = np.inf
        elif mode == 1:  # all invalid
            r[i] = np.inf
        elif mode == 2:  # one valid bin
            r[i, np.arange(n_beams) != rng.integers(0, n_beams)] = np.inf
        elif mode == 3:  # a gap across the seam
            k = rng.integers(1, n_beams)
            r[i, :rng.integers(0, k + 1)] = np.inf
            r[i, k:] = np.inf
        elif mode == 4:  # NaN and -inf count as invalid, -0.0 and negatives as valid
            pick = rng.random(n_beams) < 0.3
            r[i, pick] = rng.choice([np.nan, -np.inf, np.inf, -0.0, 0.0, -3.0], int(pick.sum()))
        # mode 5: all valid
    r = r.reshape(*lead, n_beams)
    mask = None
    if always == "beams":
        mask = rng.random(n_beams) < 0.3
    elif always == "rows":
        mask = rng.random((rows, n_beams)) < 0.3
    r0 = r.copy()
    assert _same_bits(fill_invalid(r, 16.0, gap, mask), ref.fill_invalid(r, 16.0, gap, mask))
    assert _same_bits(r, r0)


@pytest.mark.parametrize("n_beams", [169, 237, 255, 338, 360])
def test_an_angle_whose_shifted_value_rounds_to_360_stays_in_beam_0(n_beams):
    hw = 360.0 / n_beams / 2.0
    body = np.array([360.0 - hw, np.nextafter(360.0 - hw, 0.0), np.nextafter(360.0 - hw, 400.0)])
    dist, valid = np.array([1.0, 2.0, 3.0]), np.ones(3, bool)
    assert _same_bits(bin_min(body, dist, valid, n_beams),
                      ref.bin_min(body, dist, valid, n_beams))
    cfg = PerceptionConfig(n_beams=n_beams, upside_down=True)  # body = sensor angle
    assert _same_bits(scan_to_ranges(body, dist, cfg), ref.scan_to_ranges(body, dist, cfg))


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=50),
       range_max=st.sampled_from([16.0, 12.0, 25.5, 1e-3, 3.0, 10.0]), tile=st.integers(1, 600),
       seed=st.integers(0, 2**32 - 1))
def test_normalise_is_bit_identical_to_the_reference(values, range_max, tile, seed):
    typical = np.random.default_rng(seed).uniform(0.0, 2.0 * range_max, 500)
    # ranges where (r − h)·(1/h) and (r − h)/h differ even after the float32 rounding
    tricky = [2.1078677773475643, 2.394185364246368, 1.592992097139359, 1.6659040749073033]
    r = np.concatenate([np.tile(np.array(values, dtype=np.float64), tile), typical, tricky])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert _same_bits(normalise(r, range_max), ref.normalise(r, range_max))


@settings(max_examples=100, deadline=None)
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=40),
       tile=st.sampled_from([1, 30, 2000]), mount=st.floats(-1e4, 1e4),
       upside_down=st.booleans())
def test_angle_wrap_is_bit_identical_to_np_mod(values, tile, mount, upside_down):
    # tile ≥ 1024 elements takes the fast floor-based path, smaller arrays np.mod itself
    a = np.tile(np.concatenate([values, ANGLE_SPECIALS]), tile)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # np.mod(inf) is invalid
        w = wrap_deg(a)
        assert _same_bits(w, ref.wrap_deg(a))
        assert _same_bits(lidar_cw_to_body_ccw_deg(a, mount, upside_down),
                          ref.lidar_cw_to_body_ccw_deg(a, mount, upside_down))
        for x in values[:5]:
            assert _same_bits(wrap_deg(x), ref.wrap_deg(x))
    finite = np.isfinite(w)
    assert np.all((w[finite] >= 0.0) & (w[finite] < 360.0))


def test_angles_a_hair_below_a_multiple_of_360_wrap_exactly():
    # where the rounded quotient a/360 reaches the next integer, floor overshoots by one
    k = np.arange(-3000, 3000) * 360.0
    a = np.concatenate([np.nextafter(k, -np.inf), np.nextafter(k, np.inf), k,
                        k - 1e-12, k + 1e-12, -np.geomspace(1e-320, 1e-6, 500)])
    assert _same_bits(wrap_deg(a), ref.wrap_deg(a))
    rng = np.random.default_rng(0)
    for lo in (2.0**50, 2.0**51, 2.0**52, 2.0**53, 2.0**58):  # where floor(a/360)·360 rounds
        big = rng.uniform(lo, 2.0 * lo, 2000) * rng.choice([-1.0, 1.0], 2000)
        assert _same_bits(wrap_deg(big), ref.wrap_deg(big))
    assert _same_bits(in_sectors(a, ((350.0, 10.0),)), ref.in_sectors(a, ((350.0, 10.0),)))


def test_empty_batch_gives_an_empty_observation():
    # (the per-scan reference, tests/perception_reference.py, raises numpy's reshape error here)
    obs = scan_to_observation(np.zeros((0, 360)), np.zeros((0, 360)), PerceptionConfig())
    assert obs.shape == (0, 360) and obs.dtype == np.float32


def test_outputs_are_fresh_arrays():
    cfg = PerceptionConfig(blanked_sectors_deg=((170.0, 190.0),))
    ang, dist = np.tile(np.arange(360.0), (4, 1)), np.full((4, 360), 5.0)
    first = scan_to_ranges(ang, dist, cfg)
    first[:] = -1.0  # must not leak into a cache or the next call
    assert _same_bits(scan_to_ranges(ang, dist, cfg), ref.scan_to_ranges(ang, dist, cfg))
    assert not np.shares_memory(scan_to_observation(ang, dist, cfg), ang)
