"""flightd-monitor shows the OBSTACLE_DISTANCE sectors that ride on the scan payload."""

from __future__ import annotations

import io
import math

import numpy as np
from rich.console import Console

from flightd.monitor import MonitorState, obstacle_sectors, render_dashboard, sector_strip
from flightd.obstacle import CollisionPreventionConfig, revolution_to_obstacle_distance
from flightd.perception import PerceptionConfig
from flightd.telemetry import decode_sample, encode_sample, scan_payload


def _payload(pcfg: PerceptionConfig) -> dict:
    # trunks 1.5 m ahead and 3 m to the right; the rear blanked
    od = revolution_to_obstacle_distance(np.array([0.0, 90.0, 180.0]), np.array([1.5, 3.0, 0.4]),
                                         pcfg, CollisionPreventionConfig())
    scan = scan_payload([1.5, 3.0], 0.0, math.pi, t=1.0)
    scan["obstacle_distance"] = {k: od.as_fields()[k] for k in (
        "distances", "increment_f", "angle_offset", "min_distance", "max_distance")}
    return scan


def test_sectors_fold_strip_and_dashboard():
    pcfg = PerceptionConfig(blanked_sectors_deg=((175.0, 185.0),))
    env = decode_sample(encode_sample("scan", _payload(pcfg), seq=1))  # through the wire format
    st = MonitorState()
    st.apply("scan", env)
    sec = obstacle_sectors(st.obstacles)
    assert len(sec) == 72 and sec[0] == 1.5 and sec[18] == 3.0 and math.isinf(sec[1])
    assert [math.isnan(r) for r in sec].count(True) == 3  # 172.5…187.5: elements 35–37
    strip = sector_strip(sec)
    assert strip[0] == "#" and strip[18] == "+" and strip[35:38] == "???" and strip[1] == "."
    buf = io.StringIO()
    Console(file=buf, width=140).print(render_dashboard(st, "d1", {}))
    text = buf.getvalue()
    assert "PX4 sectors" in text and "nearest 1.50 m at 0° cw, 3 unknown" in text
    assert strip in text


def test_a_scan_without_sectors_shows_none():
    st = MonitorState()
    st.apply("scan", {"data": scan_payload([2.0], 0.0, 1.0)})
    assert st.obstacles is None
    buf = io.StringIO()
    Console(file=buf, width=140).print(render_dashboard(st, "d1", {}))
    assert "PX4 sectors" not in buf.getvalue()
