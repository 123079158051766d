"""systemd/flightd.service and flightd-bridge.service: clean `systemd-analyze verify` and
offline security exposure <= 2.0.

Skipped (with the reason) where systemd-analyze is not installed; CI installs it
(`apt-get install -y systemd`). It needs no running systemd (not PID 1 is fine).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "flightd.service"
BRIDGE = ROOT / "systemd" / "flightd-bridge.service"
units = pytest.mark.parametrize("unit", [UNIT, BRIDGE], ids=["flightd", "bridge"])
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None,
    reason="systemd-analyze not installed (apt-get install -y systemd); unit not checked",
)


def directives(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k, []).append(v)
    return out


@pytest.fixture
def checkable_unit(tmp_path, unit: Path) -> Path:
    """The unit with ExecStart pointed at an existing interpreter (verify checks that the
    binary exists; on the drone it is /opt/flightd/venv/bin/flightd)."""
    text = unit.read_text()
    fixed, n = re.subn(
        r"^ExecStart=/opt/flightd/venv/bin/flightd ",
        f"ExecStart={sys.executable} -m flightd.cli ",
        text,
        flags=re.M,
    )
    assert n == 1, "ExecStart no longer points at /opt/flightd/venv/bin/flightd"
    p = tmp_path / unit.name
    p.write_text(fixed)
    return p


@units
def test_unit_has_the_required_service_settings(unit):
    d = directives(unit.read_text())
    assert d["Type"] == ["notify"]
    assert d["Restart"] == ["on-failure"]
    assert d["WatchdogSec"] and d["WatchdogSec"][0].endswith("s")
    assert d["SupplementaryGroups"] == ["dialout"]
    assert "/etc/flightd/flightd.yaml" in d["ExecStart"][0]
    assert d["ConfigurationDirectory"] == ["flightd"]
    assert "PrivateNetwork" not in d  # MAVLink over UDP and Zenoh need the network
    assert "PrivateUsers" not in d  # would map dialout to nobody and lose the serial ports
    assert d["NoNewPrivileges"] == ["yes"] and d["ProtectSystem"] == ["strict"]


@units
def test_documentation_is_a_page_the_install_puts_beside_the_daemon(unit):
    """Documentation= names a file that ``pip install`` (pyproject's data-files) writes into
    the venv ExecStart runs from, so ``systemctl help flightd`` opens it on the drone."""
    tomllib = pytest.importorskip("tomllib")
    d = directives(unit.read_text())
    (doc,) = d["Documentation"]
    venv = Path(d["ExecStart"][0].split()[0]).parents[1]
    data_files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "data-files"]
    installed = {f"file://{venv / target / Path(src).name}": ROOT / src
                 for target, srcs in data_files.items() for src in srcs}
    assert doc in installed, (doc, sorted(installed))
    assert installed[doc].is_file()


@needs_analyze
@units
def test_systemd_analyze_verify_is_clean(checkable_unit):
    r = subprocess.run(
        [ANALYZE, "verify", "--man=no", str(checkable_unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    # verify returns 0 on unknown keys and bad values too, so any output counts as a failure
    assert r.returncode == 0 and r.stderr.strip() == "" and r.stdout.strip() == "", r.stderr


@needs_analyze
@units
def test_security_exposure_at_most_2(checkable_unit):
    r = subprocess.run(
        # --threshold is on the internal 0-100 scale: 20 = exposure 2.0
        [ANALYZE, "security", "--offline=true", "--threshold=20", str(checkable_unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.0
    assert r.returncode == 0, r.stdout[-2000:]


def test_bridge_unit_runs_the_bridge_and_excludes_the_daemon():
    d = directives(BRIDGE.read_text())
    assert d["ExecStart"][0].split()[1] == "--bridge"
    assert d["Conflicts"] == ["flightd.service"]
    # the rest is the daemon's unit: the same hardening
    ours, theirs = directives(UNIT.read_text()), d
    for k in ("CapabilityBoundingSet", "DeviceAllow", "IPAddressAllow", "RestrictAddressFamilies"):
        assert ours[k] == theirs[k], k


#: Settings that give a service a writable path of its own under ProtectSystem=strict
#: (ConfigurationDirectory= stays read-only there; PrivateTmp= is private and gone at stop).
WRITABLE = ("StateDirectory", "LogsDirectory", "RuntimeDirectory", "CacheDirectory",
            "ReadWritePaths")


def test_the_daemon_writes_only_its_state_directory_and_the_recorder_writes_inside_it():
    from flightd.recorder import RecorderConfig

    d = directives(UNIT.read_text())
    assert d["ProtectSystem"] == ["strict"] and d["ProtectHome"] == ["yes"]
    writable = {k: v for k, v in d.items() if k in WRITABLE}
    assert writable == {"StateDirectory": ["flightd"]}, writable
    state = Path("/var/lib") / d["StateDirectory"][0]  # what systemd sets $STATE_DIRECTORY to
    flights = RecorderConfig().resolved_dir({"STATE_DIRECTORY": str(state), "HOME": "/nonexistent"})
    assert flights.is_relative_to(state) and flights != state, flights
