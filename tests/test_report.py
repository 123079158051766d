"""``flightd report``: the page of a real flight log (tests/flightlog_fixture.py), its pure
parts (outcome, map frame math, a file cut short), the command line, and the page as a real
headless Chromium renders it."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import flightlog_fixture as fx
import numpy as np
import pytest

from flightd import flightlog, report
from flightd.perception import PerceptionConfig

PLOTS = ("map", "obstacle", "velocity", "safety", "latency", "vehicle")


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    return fx.write_flight(tmp_path_factory.mktemp("flight") / "flight.mcap")


@pytest.fixture(scope="module")
def page(flight) -> tuple[Path, str]:
    out = report.write_report(flight)
    return out, out.read_text(encoding="utf-8")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightd.cli", *args], capture_output=True,
                          text=True, timeout=120)


# ---------------------------------------------------------------------------- the outcome
def _ev(t, kind, frm, to, reason=""):
    return {"t": t, "kind": kind, "from": frm, "to": to, "reason": reason}


ENGAGE = _ev(3.0, "engaged", "standby", "engaged")


@pytest.mark.parametrize("events, final, truncated, want", [
    ([ENGAGE, _ev(9.0, "goal_reached", "engaged", "stopping"),
      _ev(9.5, "request", "stopping", "handing_back"),
      _ev(9.8, "handed_back", "handing_back", "standby")], "standby", False, "goal reached"),
    ([ENGAGE, _ev(5.0, "rc_override", "engaged", "standby")], "standby", False,
     "pilot took over"),
    ([ENGAGE, _ev(5.0, "lidar_stale", "engaged", "stopping"),
      _ev(5.1, "rc_override", "stopping", "standby")], "standby", False,
     "stopped by safety: lidar stale"),
    ([ENGAGE, _ev(5.0, "geofence_breach", "engaged", "stopping")], "stopping", False,
     "stopped by safety: geofence breach"),
    ([ENGAGE, _ev(5.0, "link_lost", "engaged", "idle")], "idle", False,
     "stopped by safety: vehicle link lost"),
    ([ENGAGE], "engaged", False, "ended while engaged"),
    ([ENGAGE], "engaged", True, "file cut short while engaged"),
    ([_ev(0.0, "standby", "idle", "standby")], "standby", False,
     "never engaged (final state standby)"),
    ([ENGAGE, _ev(5.0, "rc_override", "engaged", "standby"),
      _ev(7.0, "engaged", "standby", "engaged"), _ev(9.0, "goal_reached", "engaged", "stopping")],
     "stopping", False, "goal reached (engagement 2 of 2)"),
])
def test_outcome_is_how_the_last_engagement_ended(events, final, truncated, want):
    assert report.outcome(report.engagements(events), final, truncated) == want


def test_an_engagement_ends_at_its_first_event_out_of_engaged():
    engs = report.engagements([ENGAGE, _ev(4.0, "geofence_breach", "engaged", "stopping"),
                               _ev(4.2, "geofence_breach", "stopping", "stopping"),
                               _ev(4.5, "rc_override", "stopping", "standby")])
    assert [(g.t_start, g.t_end, g.end_kind) for g in engs] == [(3.0, 4.0, "geofence_breach")]


@pytest.mark.parametrize("flight_kw, want", [
    ({"lidar_stops_s": 20.0}, "stopped by safety: lidar stale (engagement 2 of 2)"),
    ({"pilot": [(3.0, "OFFBOARD")], "goal_m": 0.0, "duration_s": 10.0}, "ended while engaged"),
    ({"pilot": [(3.0, "OFFBOARD"), (8.0, "POSCTL")], "duration_s": 10.0}, "pilot took over"),
    ({"pilot": [], "duration_s": 5.0}, "never engaged (final state standby)"),
])
def test_outcome_of_flights_the_supervisor_decided(tmp_path, flight_kw, want):
    log = flightlog.read_flight(fx.write_flight(tmp_path / "f.mcap", fx.Flight(**flight_kw)))
    assert report.FlightReport.of(log).summary()["outcome"] == want


def test_summary_of_the_default_flight(flight):
    rep = report.FlightReport.of(flightlog.read_flight(flight))
    s = rep.summary()
    assert s["outcome"] == "goal reached (engagement 2 of 2)"
    assert s["overrides (RC)"] == "1"
    assert s["safety events"] == "2"  # rc_override, goal_reached
    assert s["engagements"].startswith("2 ")
    # the supervisor declared the goal at 14 m along the second engagement's heading
    assert 14.0 <= rep.engagements[-1].distance_m <= 14.5
    assert s["distance along the engage heading"].startswith(
        f"{rep.engagements[-1].distance_m:.1f} m (last engagement)")
    assert re.fullmatch(r"[0-9a-f]{64}", s["policy sha256"])
    assert s["policy"].endswith("forest_v2.onnx")
    assert "yaw 90°" in s["LiDAR mounting"] and "recorded config" in s["LiDAR mounting"]
    assert s["file"].endswith("complete")
    assert s["battery voltage"].startswith("16.")


# ---------------------------------------------------------------------------- the map
def test_scan_to_world_hand_computed():
    """Facing east (yaw 90°) at N 10 E 5, the sensor's 0° mark to the left (mount 90°)."""
    pc = PerceptionConfig(mount_yaw_deg=90.0)
    pts = report.scan_to_world([0.0, 90.0, 180.0, 45.0], [2.0, 1.0, 0.0, 20.0], 10.0, 5.0,
                               90.0, pc)
    # CW 0° → body 90° (left) → north; CW 90° → body 0° (forward) → east; 0 m and 20 m dropped
    np.testing.assert_allclose(pts, [[12.0, 5.0], [10.0, 6.0]], atol=1e-12)
    flipped = report.scan_to_world([90.0], [1.0], 10.0, 5.0, 90.0,
                                   PerceptionConfig(mount_yaw_deg=90.0, upside_down=True))
    np.testing.assert_allclose(flipped, [[10.0, 4.0]], atol=1e-12)  # body 180° → west
    blanked = report.scan_to_world([0.0, 90.0], [2.0, 1.0], 10.0, 5.0, 90.0,
                                   PerceptionConfig(mount_yaw_deg=90.0,
                                                    blanked_sectors_deg=((80.0, 100.0),)))
    np.testing.assert_allclose(blanked, [[10.0, 6.0]], atol=1e-12)


def _off_trunk_m(pts: np.ndarray) -> np.ndarray:
    trees = fx.trees_ne()
    d = np.hypot(pts[:, None, 0] - trees[None, :, 0], pts[:, None, 1] - trees[None, :, 1])
    return np.abs(d - trees[None, :, 2]).min(axis=1)


def test_map_points_lie_on_the_trunks(flight):
    rep = report.FlightReport.of(flightlog.read_flight(flight))
    pts, n_raw = rep.map_points()
    assert n_raw > 10_000 and 200 < len(pts) <= report.MAP_MAX_POINTS
    # one cell (0.1 m: its centre is within 0.071 m of any point in it) and the pose's age
    assert _off_trunk_m(pts).max() < 0.12
    # the recorded mounting matters: drawn as mounted at 0°, the map misses the trunks
    wrong = report.map_points(rep.log, rep.poses, PerceptionConfig(), rep.offset_s)[0]
    assert np.median(_off_trunk_m(wrong)) > 0.5


# ---------------------------------------------------------------------------- the page
def test_page_is_self_contained_and_has_every_plot(page):
    _, text = page
    # url(#id): an SVG clip path of the same figure
    assert not re.search(r"<script|<link|<iframe|<img|@import|url\((?!#)|\bsrc=", text, re.I)
    # the only URLs are XML namespace names (never fetched)
    urls = set(re.findall(r"https?://[^\s\"'<>]+", text))
    assert urls <= {"http://www.w3.org/2000/svg", "http://www.w3.org/1999/xlink"}, urls
    for name in PLOTS:
        m = re.search(rf'data-plot="{name}"><h2>[^<]*</h2>(<svg.*?</svg>)', text, re.S)
        assert m, name
        assert m.group(1).count("<path") > 20, name
    assert "goal reached (engagement 2 of 2)" in text
    assert len(text) < 1_000_000  # the map is decimated


def test_vehicle_state_without_the_extra_fields(tmp_path):
    log = flightlog.read_flight(fx.write_flight(tmp_path / "f.mcap",
                                                fx.Flight(extras=False, duration_s=8.0)))
    rep = report.FlightReport.of(log)
    assert rep.poses.extras == {}
    text = report.render_html(rep)
    assert 'data-plot="vehicle"' not in text and "battery" not in text
    assert 'data-plot="map"' in text


def test_a_file_cut_short_gives_a_report_that_says_so(flight, tmp_path):
    cut = fx.truncate_copy(flight, tmp_path / "cut.mcap", 0.6)
    out = report.write_report(cut)
    text = out.read_text(encoding="utf-8")
    assert "TRUNCATED" in text and "was cut short" in text
    rep = report.FlightReport.of(flightlog.read_flight(cut))
    assert rep.log.truncated and rep.t_end - rep.t_start < 25.0
    assert rep.summary()["outcome"] == "file cut short while engaged (engagement 2 of 2)"


@pytest.mark.parametrize("fraction", [0.02, 0.1])
def test_a_file_cut_right_after_its_start_still_gives_a_page(flight, tmp_path, fraction):
    cut = fx.truncate_copy(flight, tmp_path / "cut.mcap", fraction)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing drawn on empty data may complain either
        text = report.write_report(cut).read_text(encoding="utf-8")
    assert "TRUNCATED" in text
    assert all(f'data-plot="{name}"' in text for name in PLOTS[:5])


# ---------------------------------------------------------------------------- command line
def test_cli_writes_the_page_beside_the_flight(flight, tmp_path):
    src = tmp_path / "f.mcap"
    shutil.copy(flight, src)
    r = _cli("report", str(src))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "f.html").is_file() and r.stdout.strip() == str(tmp_path / "f.html")
    r = _cli("report", str(src), "--out", str(tmp_path / "x.html"))
    assert r.returncode == 0 and (tmp_path / "x.html").stat().st_size > 100_000


@pytest.mark.parametrize("content, message", [
    (None, "flight log not found"),
    (b"hello, not a flight", "not an MCAP file"),
])
def test_cli_bad_input_is_one_line_exit_2(tmp_path, content, message):
    p = tmp_path / "in.mcap"
    if content is not None:
        p.write_bytes(content)
    r = _cli("report", str(p))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and message in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "in.html").exists()


def test_cli_unwritable_output_is_one_line_exit_2(flight, tmp_path):
    r = _cli("report", str(flight), "--out", str(tmp_path / "no" / "such" / "dir.html"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_without_matplotlib_one_line_names_the_extra(flight, tmp_path):
    code = ("import sys; sys.modules['matplotlib'] = None; from flightd.cli import main; "
            f"raise SystemExit(main(['report', {str(flight)!r}, '--out', "
            f"{str(tmp_path / 'p.html')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr == ("flightd report: drawing the report needs matplotlib: "
                        "pip install 'flightd[report]'\n")


# ---------------------------------------------------------------------------- the comparison
def test_the_other_policys_commands_are_overlaid(flight):
    compare = pytest.importorskip("flightd.compare", reason="flightd.compare is not present")
    rep = report.FlightReport.of(flightlog.read_flight(flight))
    t = [m.data["t"] for m in rep.log.topic("/policy/output")]
    rec = [(m.data["forward"], m.data["left"]) for m in rep.log.topic("/policy/output")]
    c = compare.Comparison(policy="other.onnx", t=t, recorded=rec,
                           replayed=[(f * 0.5, left) for f, left in rec],
                           segments=[(t[50], t[80], 0.5)], threshold_m_s=0.2)
    plain, overlaid = report.render_html(rep), report.render_html(rep, c)
    assert "other.onnx (open loop)" in overlaid and "other.onnx" not in plain
    assert overlaid.count("<path") > plain.count("<path")


def test_the_fixture_is_what_the_policy_flew(flight):
    """The comparison of the fixture with the policy that flew it finds no difference: the
    log's observations and outputs are those its revolutions give."""
    compare = pytest.importorskip("flightd.compare", reason="flightd.compare is not present")
    c = compare.compare_flight(flightlog.read_flight(flight), fx.POLICY)
    assert c.summary()["n"] > 300 and c.summary()["max_dv_m_s"] == 0.0
    assert c.rebuilt_differs == 0 and c.segments == []


def test_cli_policy_overlays_another_policy(flight, tmp_path):
    pytest.importorskip("flightd.compare", reason="flightd.compare is not present")
    other = fx.REPO / "policies" / "forest_ppo_v1.onnx"
    out = tmp_path / "cmp.html"
    r = _cli("report", str(flight), "--policy", str(other), "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text(encoding="utf-8")
    assert "forest_ppo_v1.onnx (open loop)" in text and "differs by &gt; 0.2 m/s" in text
    assert re.search(r"compared with forest_ppo_v1\.onnx</th><td>[1-9][0-9]* of [1-9][0-9]* "
                     r"revolutions differ by more than 0\.2 m/s, in [1-9][0-9]* segments", text)
    r = _cli("report", str(flight), "--policy", str(tmp_path / "none.onnx"), "--out", str(out))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not found" in r.stderr


def test_a_config_that_cannot_be_read_gives_the_defaults_and_says_so(tmp_path):
    log = flightlog.read_flight(fx.write_flight(
        tmp_path / "f.mcap", fx.Flight(duration_s=4.0, config_text="lidar: [unclosed")))
    s = report.FlightReport.of(log).summary()
    assert s["LiDAR mounting"].startswith("yaw 0°, upright (defaults: ")
    assert "not YAML" in s["LiDAR mounting"]


# ---------------------------------------------------------------------------- a real browser
_GEOMETRY = """<script>
const out = [];
for (const s of document.querySelectorAll('section.plot')) {
  const svg = s.querySelector('svg'); const r = svg.getBoundingClientRect();
  out.push({plot: s.dataset.plot, x: r.left + scrollX, y: r.top + scrollY, w: r.width,
            h: r.height, paths: svg.querySelectorAll('path').length,
            uses: svg.querySelectorAll('use').length});
}
const pre = document.createElement('pre'); pre.id = 'geometry';
pre.textContent = JSON.stringify({plots: out, height: document.documentElement.scrollHeight});
document.body.appendChild(pre);
</script>"""


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


def _run_browser(exe: str, *args: str, home: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
         "--force-device-scale-factor=1", f"--user-data-dir={home / 'profile'}", *args],
        capture_output=True, text=True, timeout=120, env={"HOME": str(home), "PATH": "/usr/bin"})


@pytest.mark.skipif(_chromium() is None, reason="no chromium / chromium-browser / google-chrome")
def test_the_page_renders_in_a_headless_browser(page, tmp_path):
    from PIL import Image

    exe = _chromium()
    _, text = page
    probe = tmp_path / "probe.html"
    probe.write_text(text.replace("</body>", _GEOMETRY + "</body>"), encoding="utf-8")
    dom = _run_browser(exe, "--window-size=1200,1000", "--dump-dom", probe.as_uri(), home=tmp_path)
    assert dom.returncode == 0, dom.stderr[-2000:]
    m = re.search(r'<pre id="geometry">(.*?)</pre>', dom.stdout, re.S)
    assert m, dom.stdout[-2000:]
    geo = json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    plots = {p["plot"]: p for p in geo["plots"]}
    assert set(plots) == set(PLOTS)
    for p in plots.values():
        assert p["w"] > 600 and p["h"] > 150, p  # laid out at the page's width
        assert p["paths"] > 20, p
    assert plots["map"]["uses"] > 200  # the LiDAR points (one marker each)

    shot = tmp_path / "page.png"
    height = int(geo["height"]) + 20
    r = _run_browser(exe, f"--window-size=1200,{height}", f"--screenshot={shot}",
                     probe.as_uri(), home=tmp_path)
    assert r.returncode == 0 and shot.is_file(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int16)
    assert img.shape[0] >= height - 20
    for name, p in plots.items():
        x0, y0 = int(p["x"]), int(p["y"])
        region = img[y0:y0 + int(p["h"]), x0:x0 + int(p["w"])]
        ink = (region < 235).any(axis=2).mean()  # drawn, not white
        colour = (region.max(axis=2) - region.min(axis=2) > 60).mean()  # coloured, not grey
        assert ink > 0.02, (name, ink)
        assert colour > 0.002, (name, colour)
    # the space between two plots is page background
    gap = img[int(plots["map"]["y"] + plots["map"]["h"]) + 2:int(plots["obstacle"]["y"]) - 40]
    assert gap.size and (gap > 235).all(axis=2).mean() > 0.5
