"""Decoders: the real captures bit for bit, encoder round trips for every format, resync,
and hypothesis properties (garbage never raises, memory stays bounded, chunking does not
matter, a corrupted capsule never yields a sample)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rplidar_driver import encode as E
from rplidar_driver import protocol as P
from rplidar_driver.core import LidarProtocol, Revolution
from rplidar_driver.decode import (
    DECODERS,
    DenseDecoder,
    ExpressDecoder,
    HQDecoder,
    NodeBatch,
    StandardDecoder,
    UltraDecoder,
    vbs_decode,
)

DATA = Path(__file__).parent / "data" / "rplidar"
CAPTURES = [("pyrplidar_express_legacy_0x82_5capsules", ExpressDecoder, 84),
            ("pyrplidar_ultra_0x84_5capsules", UltraDecoder, 132)]


def _expected(name: str) -> dict[str, np.ndarray]:
    exp = json.loads((DATA / f"{name}.expected.json").read_text())
    nodes = [n for pair in exp["expected"] for n in pair["nodes"]]
    return {k: np.array([n[k] for n in nodes]) for k in
            ("angle_z_q14", "dist_mm_q2", "quality", "flag")}


@pytest.mark.parametrize(("name", "decoder", "plen"), CAPTURES)
def test_real_capture_decodes_exactly(name, decoder, plen) -> None:
    raw = (DATA / f"{name}.bin").read_bytes()
    exp = _expected(name)
    d = decoder()
    b = d.feed(raw)
    assert len(b) == exp["angle_z_q14"].shape[0] == (len(raw) // plen - 1) * d.samples_per_packet
    np.testing.assert_array_equal(b.angle_q14, exp["angle_z_q14"])
    np.testing.assert_array_equal(b.dist_q2, exp["dist_mm_q2"])
    np.testing.assert_array_equal(b.quality, exp["quality"])
    np.testing.assert_array_equal(b.start, (exp["flag"] & 1).astype(bool))
    assert d.stats.bytes_skipped == 0 and d.stats.checksum_failures == 0


@pytest.mark.parametrize(("name", "decoder", "plen"), CAPTURES)
def test_real_capture_byte_by_byte_and_through_core(name, decoder, plen) -> None:
    raw = (DATA / f"{name}.bin").read_bytes()
    d = decoder()
    parts = [d.feed(raw[i:i + 1]) for i in range(len(raw))]
    b = NodeBatch.concat([p for p in parts if len(p)])
    np.testing.assert_array_equal(b.angle_q14, _expected(name)["angle_z_q14"])
    # through the protocol core with the descriptor in front
    proto = LidarProtocol(emit_nodes=True)
    proto.send(P.express_scan(2))
    desc = P.Descriptor(plen, 1, decoder.answer_type).encode()
    proto.receive_data(desc + raw, t=10.0)
    nodes = [e for e in proto.events() if hasattr(e, "batch")]
    np.testing.assert_array_equal(nodes[0].batch.dist_q2, _expected(name)["dist_mm_q2"])


def test_worked_examples_from_captures() -> None:
    """Cabin 0 of the first express capsule: 607 mm at 324.281° − 5.75° = 318.53°."""
    raw = (DATA / "pyrplidar_express_legacy_0x82_5capsules.bin").read_bytes()
    b = ExpressDecoder().feed(raw)
    assert b.distance_mm[:2].tolist() == [607.0, 604.0]
    assert abs(b.angle_deg[0] - 318.53) < 0.01 and abs(b.angle_deg[1] - 319.12) < 0.01
    raw = (DATA / "pyrplidar_ultra_0x84_5capsules.bin").read_bytes()
    b = UltraDecoder().feed(raw)
    assert b.distance_mm[:3].tolist() == [277.0, 278.0, 278.0]
    np.testing.assert_allclose(b.angle_deg[:3], [71.889, 72.263, 72.653], atol=0.01)


def test_vbs_decode_reference_values() -> None:
    v, lvl = vbs_decode(np.array([0x1E0, 0x20B, 0x504, 0xD00]))
    assert v.tolist() == [480, 534, 2064, 16384] and lvl.tolist() == [0, 1, 2, 4]
    m = np.arange(4096)
    assert (vbs_decode(E.vbs_encode(vbs_decode(m)[0]))[0] == vbs_decode(m)[0]).all()


# --- synthetic streams for every format ----------------------------------------------------
def _capsule_stream(at: int, n_caps: int, rng: np.random.Generator) -> tuple[bytes, list]:
    spp = P.SAMPLES_PER_PACKET[at]
    step_q6 = int(360 * 64 / 25)  # 25 capsules per revolution
    starts = [(i * step_q6 + 1000) % (360 * 64) for i in range(n_caps + 1)]
    dists = [rng.integers(0, 8000, spp) for _ in range(n_caps + 1)]
    out = []
    for i in range(n_caps):
        if at == P.ANS_CAPSULED:
            out.append(E.encode_express(starts[i], dists[i], rng.integers(0, 64, spp), i == 0))
        elif at == P.ANS_ULTRA_CAPSULED:
            out.append(E.encode_ultra(starts[i], dists[i], int(dists[i + 1][0]), i == 0))
        else:
            out.append(E.encode_dense(starts[i], dists[i], i == 0))
    return b"".join(out), dists


def _hq_stream(n: int, rng: np.random.Generator) -> bytes:
    return b"".join(E.encode_hq(rng.integers(0, 65536, 96), rng.integers(0, 40000, 96),
                                rng.integers(0, 256, 96), rng.random(96) < 0.01, i)
                    for i in range(n))


def _std_stream(n: int, rng: np.random.Generator) -> bytes:
    ang = np.sort(rng.uniform(0, 360, n))
    return E.encode_standard(ang, rng.integers(0, 12000, n), rng.integers(0, 64, n),
                             np.arange(n) == 0)


def _stream(at: int, n: int, seed: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    if at == P.ANS_MEASUREMENT:
        return _std_stream(n * 20, rng)
    if at == P.ANS_HQ:
        return _hq_stream(n, rng)
    return _capsule_stream(at, n, rng)[0]


def test_standard_roundtrip_exact() -> None:
    rng = np.random.default_rng(3)
    ang = np.round(rng.uniform(0, 360, 500) * 64) / 64
    dist = rng.integers(0, 16000, 500)
    b = StandardDecoder().feed(E.encode_standard(ang, dist, np.full(500, 47), np.arange(500) == 0))
    np.testing.assert_array_equal(b.dist_q2, np.clip(dist * 4, 0, 0xFFFF))
    np.testing.assert_allclose(b.angle_deg, ang, atol=90 / 16384)


def test_express_roundtrip_angles_and_distances() -> None:
    rng = np.random.default_rng(4)
    raw, dists = _capsule_stream(P.ANS_CAPSULED, 10, rng)
    b = ExpressDecoder().feed(raw)
    assert len(b) == 9 * 32
    np.testing.assert_array_equal(b.distance_mm.reshape(9, 32), np.array(dists[:9]))


def test_ultra_roundtrip_within_quantisation() -> None:
    rng = np.random.default_rng(5)
    raw, dists = _capsule_stream(P.ANS_ULTRA_CAPSULED, 10, rng)
    b = UltraDecoder().feed(raw)
    want = np.array(dists[:9]).ravel()
    got = b.distance_mm
    ok = got > 0  # predictions out of the 10-bit range are sent as "no return"
    assert ok.mean() > 0.5
    # VBS resolution is 1..16 mm depending on range
    assert np.all(np.abs(got[ok] - want[ok]) <= np.maximum(16, want[ok] * 0.002))


def test_dense_and_hq_roundtrip() -> None:
    rng = np.random.default_rng(6)
    raw, dists = _capsule_stream(P.ANS_DENSE_CAPSULED, 6, rng)
    b = DenseDecoder().feed(raw)
    np.testing.assert_array_equal(b.distance_mm.reshape(5, 40), np.array(dists[:5]))
    a = rng.integers(0, 65536, 96)
    d = rng.integers(0, 40000, 96)
    raw = E.encode_hq(a, d, np.full(96, 9), np.arange(96) == 5)
    b = HQDecoder().feed(raw + raw)
    assert len(b) == 192
    np.testing.assert_array_equal(b.angle_q14[:96], a)
    np.testing.assert_array_equal(b.dist_q2[96:], d)
    assert b.start.tolist().count(True) == 2


@pytest.mark.parametrize("at", sorted(DECODERS))
def test_resync_after_dropped_and_inserted_bytes(at: int) -> None:
    raw = _stream(at, 12)
    plen = P.PACKET_LEN[at]
    clean = DECODERS[at]().feed(raw)
    # drop one byte inside packet 3, insert 3 junk bytes before packet 7
    mutated = raw[:3 * plen + 10] + raw[3 * plen + 11:7 * plen] + b"\x01\x02\x03" + raw[7 * plen:]
    d = DECODERS[at]()
    b = d.feed(mutated)
    assert d.stats.resyncs >= 1 and d.stats.bytes_skipped > 0
    spp = P.SAMPLES_PER_PACKET[at]
    lag = 1 if at in (P.ANS_CAPSULED, P.ANS_ULTRA_CAPSULED, P.ANS_DENSE_CAPSULED) else 0
    # recovered: only packets touching the damage (and, for capsules, their predecessor) lost
    assert len(b) >= len(clean) - (2 + 2 * lag) * spp - (2 if at == P.ANS_MEASUREMENT else 0)
    # the tail of the stream decodes exactly as the clean one
    k = 4 * spp
    np.testing.assert_array_equal(b.dist_q2[-k:], clean.dist_q2[-k:])
    np.testing.assert_array_equal(b.angle_q14[-k:], clean.angle_q14[-k:])


@pytest.mark.parametrize("at", [P.ANS_CAPSULED, P.ANS_ULTRA_CAPSULED, P.ANS_DENSE_CAPSULED])
def test_checksum_failure_drops_capsule_and_predecessor(at: int) -> None:
    raw = bytearray(_stream(at, 8))
    plen = P.PACKET_LEN[at]
    raw[4 * plen + 40] ^= 0x10
    d = DECODERS[at]()
    b = d.feed(bytes(raw))
    spp = P.SAMPLES_PER_PACKET[at]
    assert d.stats.checksum_failures == 1
    assert len(b) == (7 - 2) * spp  # pairs (3,4) and (4,5) are gone


# --- property tests ---------------------------------------------------------------------------
_FAST = settings(max_examples=60, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@_FAST
@given(data=st.binary(max_size=6000), at=st.sampled_from(sorted(DECODERS)),
       cuts=st.lists(st.integers(0, 6000), max_size=8))
def test_garbage_never_raises_and_memory_is_bounded(data: bytes, at: int, cuts: list) -> None:
    d = DECODERS[at]()
    edges = sorted({0, len(data), *[c for c in cuts if c <= len(data)]})
    for a, b in itertools.pairwise(edges):
        batch = d.feed(data[a:b])
        assert isinstance(batch, NodeBatch)
        assert np.all(batch.angle_q14 >= 0) and np.all(batch.angle_q14 < 65536)
        assert np.all(batch.dist_q2 >= 0)
        assert d._tail.shape[0] < d.packet_len
    s = d.stats
    assert s.bytes_in == len(data)
    assert s.bytes_skipped + s.packets * d.packet_len + d._tail.shape[0] == len(data)


@_FAST
@given(data=st.binary(max_size=3000), pre=st.sampled_from([b"", b"\xa5\x5a\x05\x00\x00\x40\x81",
                                                          b"\xa5\x5a\x84\x00\x00\x40\x84"]))
def test_core_never_raises_on_garbage(data: bytes, pre: bytes) -> None:
    for req in (P.get_info(), P.scan(), P.express_scan(2), P.get_lidar_conf(0x70)):
        proto = LidarProtocol()
        proto.send(req)
        proto.receive_data(pre + data, t=1.0)
        proto.receive_data(data[::-1], t=2.0)
        proto.events()
        assert len(proto._buf) <= proto.max_buffer


@_FAST
@given(at=st.sampled_from(sorted(DECODERS)), seed=st.integers(0, 1000),
       cuts=st.lists(st.integers(1, 400), min_size=1, max_size=30))
def test_chunking_does_not_change_the_result(at: int, seed: int, cuts: list) -> None:
    raw = _stream(at, 6, seed)
    whole = DECODERS[at]().feed(raw)
    d = DECODERS[at]()
    parts, pos, i = [], 0, 0
    while pos < len(raw):
        step = cuts[i % len(cuts)]
        parts.append(d.feed(raw[pos:pos + step]))
        pos += step
        i += 1
    got = NodeBatch.concat([p for p in parts if len(p)])
    np.testing.assert_array_equal(got.angle_q14, whole.angle_q14)
    np.testing.assert_array_equal(got.dist_q2, whole.dist_q2)


@_FAST
@given(at=st.sampled_from([P.ANS_CAPSULED, P.ANS_ULTRA_CAPSULED, P.ANS_DENSE_CAPSULED, P.ANS_HQ]),
       seed=st.integers(0, 10_000),
       hits=st.lists(st.tuples(st.integers(0, 11), st.integers(0, 10_000), st.integers(1, 255)),
                     min_size=1, max_size=6, unique_by=lambda h: h[0]))
def test_corrupted_capsule_never_yields_a_valid_sample(at: int, seed: int, hits: list) -> None:
    """One byte changed in each hit capsule: no sample of a damaged capsule comes out, and
    every sample that does come out is one the clean stream also produced."""
    raw = bytearray(_stream(at, 12, seed))
    plen = P.PACKET_LEN[at]
    clean = DECODERS[at]().feed(bytes(raw))
    clean_set = set(zip(clean.angle_q14.tolist(), clean.dist_q2.tolist()))
    for cap, off, x in hits:
        raw[cap * plen + off % plen] ^= x
    d = DECODERS[at]()
    b = d.feed(bytes(raw))
    assert set(zip(b.angle_q14.tolist(), b.dist_q2.tolist())) <= clean_set
    assert len(b) <= len(clean) - len(hits) * P.SAMPLES_PER_PACKET[at]


def test_core_assembles_revolutions_with_sample_times() -> None:
    rng = np.random.default_rng(0)
    n = 3000
    ang = np.mod(np.arange(n) * 0.3 + 10.0, 360.0)
    start = np.r_[True, ang[1:] < ang[:-1]]
    raw = E.encode_standard(ang, rng.integers(1, 5000, n), np.full(n, 20), start)
    proto = LidarProtocol()
    proto.send(P.scan(), P.ScanMode(0, "Standard", 500.0, 12.0, P.ANS_MEASUREMENT))
    proto.receive_data(P.Descriptor(5, 1, 0x81).encode(), t=0.0)
    scans = []
    for i in range(0, len(raw), 500):
        proto.receive_data(raw[i:i + 500], t=1.0 + i)
        scans += [e.scan for e in proto.events() if isinstance(e, Revolution)]
    # first (partial, 1167 samples) is dropped; then full 1200-sample revolutions
    assert [len(s) for s in scans] == [1200]
    s = scans[0]
    assert s.mode == "Standard" and s.angle_deg.min() < 0.3 and s.angle_deg.max() > 359.6
    assert np.all(np.diff(s.t_sample) > 0) and s.timestamp == s.t_sample[-1]
    np.testing.assert_allclose(s.ccw_angles_deg(), np.mod(-s.angle_deg, 360.0))
    assert s.distance_m.dtype == np.float64 and np.all(s.valid)
    assert proto.stats.revolutions == 1
