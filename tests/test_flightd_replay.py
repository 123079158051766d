"""Replay sources: RPLCAP through the real decoder; LaserScan from real ROS 1/2 bags and MCAP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from testlib import TS, laserscan

from flightd.app import SAMPLE_RECORDING
from flightd.perception import PerceptionConfig, scan_to_ranges
from flightd.replay import (
    LASERSCAN,
    ReplayError,
    detect_format,
    laserscan_to_revolution,
    open_replay,
    replay_bag,
    replay_capture,
)

N = 360


def obstacle_ranges(k: int) -> np.ndarray:
    """5 m everywhere, a 1 m obstacle at laser-frame CCW +90° (index for angle_min = -π),
    and invalid samples of every kind."""
    r = np.full(N, 5.0, dtype=np.float32)
    r[270] = 1.0  # angle -π + 270° = +90° CCW: the laser's left
    r[0] = np.inf
    r[1] = np.nan
    r[2] = 0.05  # below range_min
    r[3] = 20.0 + k  # above range_max
    return r


def write_ros1(path: Path, n: int = 5, topic: str = "/scan") -> Path:
    from rosbags.rosbag1 import Writer

    with Writer(path) as w:
        conn = w.add_connection(topic, LASERSCAN, typestore=TS)
        for k in range(n):
            t = 100.0 + 0.1 * k
            w.write(conn, int(t * 1e9), TS.serialize_ros1(laserscan(t, obstacle_ranges(k)),
                                                          LASERSCAN))
    return path


def write_ros2(path: Path, n: int = 5, storage: str = "sqlite3",
               topics: tuple[str, ...] = ("/scan",)) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = [w.add_connection(tp, LASERSCAN, typestore=TS) for tp in topics]
        extra = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS)
        for k in range(n):
            t = 200.0 + 0.1 * k
            for c in conns:
                w.write(c, int(t * 1e9), TS.serialize_cdr(laserscan(t, obstacle_ranges(k)),
                                                          LASERSCAN))
            w.write(extra, int(t * 1e9),
                    TS.serialize_cdr(TS.types["std_msgs/msg/String"](data="hi"),
                                     "std_msgs/msg/String"))
    return path


def check_revolution(rev, t: float) -> None:
    assert rev.t == pytest.approx(t, abs=1e-6)
    assert rev.angle_cw_deg.shape == (N,) and rev.distance_m.shape == (N,)
    # every invalid kind became 0
    assert rev.distance_m[0] == 0 and rev.distance_m[1] == 0
    assert rev.distance_m[2] == 0 and rev.distance_m[3] == 0
    # CCW +90° in the laser frame is CW 270° for the sensor
    assert rev.angle_cw_deg[270] == pytest.approx(270.0)
    assert rev.distance_m[270] == pytest.approx(1.0)
    # and perception puts it on the body's left (beam 90 of 360, upright, no mount yaw)
    ranges = scan_to_ranges(rev.angle_cw_deg, rev.distance_m, PerceptionConfig())
    assert int(np.argmin(ranges)) == 90 and ranges[90] == pytest.approx(1.0)


def test_laserscan_conversion_angles_and_invalids() -> None:
    rev = laserscan_to_revolution(laserscan(1.5, obstacle_ranges(0)))
    check_revolution(rev, 1.5)
    assert np.all((rev.angle_cw_deg >= 0) & (rev.angle_cw_deg < 360))


def test_ros1_bag(tmp_path: Path) -> None:
    revs = list(open_replay(write_ros1(tmp_path / "scan.bag")))
    assert len(revs) == 5
    for k, rev in enumerate(revs):
        check_revolution(rev, 100.0 + 0.1 * k)
    assert detect_format(tmp_path / "scan.bag") == "bag"


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_directory(tmp_path: Path, storage: str) -> None:
    bag = write_ros2(tmp_path / "bag2", storage=storage)
    revs = list(open_replay(bag))
    assert len(revs) == 5
    for k, rev in enumerate(revs):
        check_revolution(rev, 200.0 + 0.1 * k)


def test_bare_mcap_file(tmp_path: Path) -> None:
    bag = write_ros2(tmp_path / "bagm", storage="mcap")
    (mcap,) = bag.glob("*.mcap")
    assert detect_format(mcap) == "bag"
    revs = list(open_replay(mcap))
    assert len(revs) == 5
    check_revolution(revs[0], 200.0)


def test_topic_choice_and_errors(tmp_path: Path) -> None:
    bag = write_ros2(tmp_path / "two", topics=("/scan", "/scan_rear"))
    with pytest.raises(ReplayError, match="several LaserScan topics"):
        list(replay_bag(bag))
    assert len(list(replay_bag(bag, topic="/scan_rear"))) == 5
    with pytest.raises(ReplayError, match="no sensor_msgs/msg/LaserScan on topic '/nope'"):
        list(replay_bag(bag, topic="/nope"))
    only_chatter = write_ros2(tmp_path / "none", topics=())
    with pytest.raises(ReplayError, match=r"no sensor_msgs/msg/LaserScan messages.*/chatter"):
        list(replay_bag(only_chatter))


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="not found"):
        detect_format(tmp_path / "missing.bag")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"hello world")
    with pytest.raises(ReplayError, match="unknown recording format"):
        open_replay(junk)
    fake_bag = tmp_path / "fake.bag"
    fake_bag.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 20)
    with pytest.raises(ReplayError, match="cannot open"):
        list(open_replay(fake_bag))


def test_shipped_capture_replays_through_the_real_decoder() -> None:
    assert SAMPLE_RECORDING.stat().st_size < 1_000_000
    assert detect_format(SAMPLE_RECORDING) == "capture"
    revs = list(replay_capture(SAMPLE_RECORDING))
    assert len(revs) >= 100
    dt = np.diff([r.t for r in revs[1:]])
    assert np.median(dt) == pytest.approx(0.1, abs=0.01)  # 600 rpm
    for r in revs[1:]:
        assert r.angle_cw_deg.min() >= 0 and r.angle_cw_deg.max() < 360
        valid = r.distance_m > 0
        assert 0.05 < valid.mean() < 0.9  # trunks return, open forest does not
        assert r.distance_m[valid].max() <= 12.0 + 0.01  # the generator's range limit
        # the driver reports a quality per sample; a no-return sample has quality 0
        assert r.quality is not None and r.quality.shape == r.distance_m.shape
        assert not r.quality[~valid].any() and r.quality[valid].all()


def test_a_bag_reports_no_qualities(tmp_path: Path) -> None:
    (rev, *_) = replay_bag(write_ros1(tmp_path / "q.bag"))
    assert rev.quality is None


def test_truncated_capture_is_tolerated(tmp_path: Path) -> None:
    data = SAMPLE_RECORDING.read_bytes()
    cut = tmp_path / "cut.rplcap"
    cut.write_bytes(data[: len(data) // 3 + 7])  # cut mid-record, as on power loss
    revs = list(open_replay(cut))
    assert 20 < len(revs) < 60
