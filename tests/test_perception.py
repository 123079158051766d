"""Revolution → observation: binning, filling, normalisation, conventions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.perception import (
    PerceptionConfig,
    PerceptionError,
    fill_invalid,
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
