"""The simulator's compiled perception steps 1–4 (forestsim.sim.bin_fill) against the daemon's
numpy reference (flightd.perception._bin_fill_rows), bit for bit, and the bounded
normalisation the pipeline ends with."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.perception import (
    PerceptionConfig,
    PerceptionError,
    _bin_fill_rows,
    _normalise_inplace,
    scan_to_observation,
)
from forestsim.sim.bin_fill import bin_fill_rows

# angles that sit on bin edges, on the wrap, and outside [0, 360)
EDGE_ANGLES = np.array([0.0, -0.0, 0.5, -0.5, 359.5, 359.999999, 360.0, 360.5, -360.0, 719.5,
                        -719.5, 1e-300, -1e-300, 179.5, 180.5, 1e6 + 0.5, -1e6 - 0.5])


def same_bits(got: tuple[np.ndarray, tuple], want: tuple[np.ndarray, tuple]) -> None:
    assert got[1] == want[1]
    assert got[0].shape == want[0].shape
    np.testing.assert_array_equal(got[0].view(np.int64), want[0].view(np.int64))


def revolution(rng: np.random.Generator, rows: int, samples: int, edges: bool):
    angle = np.sort(rng.uniform(0.0, 360.0, (rows, samples)), axis=-1)
    angle += rng.normal(0.0, 0.3, angle.shape)  # jitter past the wrap, both ways
    if edges:
        pick = rng.random(angle.shape) < 0.2
        angle[pick] = rng.choice(EDGE_ANGLES, pick.sum())
    dist = rng.uniform(0.1, 20.0, (rows, samples))
    u = rng.random(dist.shape)
    dist[u < 0.15] = 0.0  # no return
    dist[(u >= 0.15) & (u < 0.2)] = np.nan
    dist[(u >= 0.2) & (u < 0.22)] = -1.0
    dist[(u >= 0.22) & (u < 0.24)] = np.inf
    # whole sectors without a return: runs of empty bins longer and shorter than the fill gap
    for r in range(rows):
        if rng.random() < 0.5:
            lo = rng.uniform(0.0, 360.0)
            dist[r, np.abs(((angle[r] - lo) + 180.0) % 360.0 - 180.0) < rng.uniform(0, 20)] = 0
    return angle, dist


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 5), samples=st.integers(1, 700),
       n=st.sampled_from([4, 90, 360, 720, 361]), gap=st.integers(0, 6),
       mount=st.sampled_from([0.0, 90.0, -45.5, 180.0, 0.25]), upside=st.booleans(),
       edges=st.booleans())
def test_the_compiled_steps_give_the_references_bits(seed, rows, samples, n, gap, mount,
                                                     upside, edges) -> None:
    cfg = PerceptionConfig(n_beams=n, max_fill_gap_beams=gap, mount_yaw_deg=mount,
                           upside_down=upside)
    angle, dist = revolution(np.random.default_rng(seed), rows, samples, edges)
    same_bits(bin_fill_rows(angle, dist, cfg), _bin_fill_rows(angle, dist, cfg))


@pytest.mark.parametrize("lead", [(), (3,), (2, 3)])
def test_leading_shapes_and_rows_without_a_return(lead) -> None:
    cfg = PerceptionConfig()
    rng = np.random.default_rng(7)
    angle = np.broadcast_to(np.linspace(0.0, 360.0, 400, endpoint=False), (*lead, 400)).copy()
    dist = rng.uniform(0.2, 18.0, (*lead, 400))
    if lead:
        dist.reshape(-1, 400)[0] = 0.0  # one row sees nothing: all range max
    got = bin_fill_rows(angle, dist, cfg)
    same_bits(got, _bin_fill_rows(angle, dist, cfg))
    if lead:
        assert (got[0][0] == cfg.range_max_m).all()


def test_a_hand_computed_revolution() -> None:
    # 8 beams of 45°; returns CW at 0° (2 m) and 1° (1 m) share beam 0, CW 90° is body 270°:
    # beam 6; everything else is empty. Fill gap 2: beam 7 sits between 6 and 0, so it takes
    # the nearer (1 m); beams 1–5 are a run of 5, longer than 2: range max
    cfg = PerceptionConfig(n_beams=8, max_fill_gap_beams=2)
    angle = np.array([0.0, 1.0, 90.0, 200.0])
    dist = np.array([2.0, 1.0, 3.0, 0.0])
    ranges, lead = bin_fill_rows(angle, dist, cfg)
    assert lead == ()
    np.testing.assert_array_equal(ranges, [[1.0, 16, 16, 16, 16, 16, 3.0, 1.0]])


def test_blanked_sectors_odd_angles_empty_and_scalar_revolutions_take_the_reference() -> None:
    rng = np.random.default_rng(3)
    angle, dist = revolution(rng, 2, 360, edges=False)
    blanked = PerceptionConfig(blanked_sectors_deg=((170.0, 190.0),))
    same_bits(bin_fill_rows(angle, dist, blanked), _bin_fill_rows(angle, dist, blanked))
    angle[0, 5] = np.nan
    angle[1, 9] = np.inf
    cfg = PerceptionConfig()
    with np.errstate(invalid="ignore"):  # the reference's own warnings about those angles
        same_bits(bin_fill_rows(angle, dist, cfg), _bin_fill_rows(angle, dist, cfg))
    for empty in (np.zeros((2, 0)), np.zeros(0)):
        same_bits(bin_fill_rows(empty, empty, cfg), _bin_fill_rows(empty, empty, cfg))
    same_bits(bin_fill_rows(np.float64(10.0), np.float64(3.0), cfg),
              _bin_fill_rows(np.float64(10.0), np.float64(3.0), cfg))


def test_mismatched_shapes_are_the_references_error() -> None:
    with pytest.raises(PerceptionError, match="differ in shape"):
        bin_fill_rows(np.zeros(10), np.zeros(11), PerceptionConfig())


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rmax=st.sampled_from([16.0, 12.0, 10.0, 6.0, 25.0]),
       rmin=st.sampled_from([0.0, 0.15, 1.0]))
def test_bounded_normalisation_equals_the_clipped_one(seed, rmax, rmin) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(rmin, rmax, 500)
    x[:4] = [rmin, rmax, np.nextafter(rmax, 0.0), np.nextafter(rmin, rmax)]
    clipped = _normalise_inplace(x.copy(), rmax, centred=False)
    bounded = _normalise_inplace(x.copy(), rmax, centred=False, bounded=True)
    np.testing.assert_array_equal(bounded.view(np.int32), clipped.view(np.int32))
    assert bounded.min() >= -1.0 and bounded.max() <= 1.0


def test_the_simulators_observation_is_the_daemons() -> None:
    from forestsim.presets import apply_preset, load_preset
    from forestsim.sim.config import WorldConfig, realistic_sensor
    from forestsim.sim.world import BatchWorld

    base = WorldConfig().with_(sensor=vars(realistic_sensor()))
    field = WorldConfig.from_dict(apply_preset(base.to_dict(), load_preset("field")))
    for cfg in (base, field):
        w = BatchWorld(cfg, 6)
        w.reset_envs(range(6), range(6))
        for _ in range(12):
            w.step(np.tile([1.0, 0.0], (6, 1)))
        rev, idx = w.last_rev, w.last_rev_idx
        assert len(idx)
        daemon = np.stack([scan_to_observation(rev.angle_cw_deg[k], rev.distance_m[k],
                                               w.perception) for k in range(len(idx))])
        np.testing.assert_array_equal(w.obs[idx], daemon)
