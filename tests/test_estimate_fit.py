"""The estimate model fitted to PX4's measured velocity error (forestsim.sitl.estimate_fit,
tools/fit_px4_estimate.py): it recovers a known Gauss–Markov error; the tool prints it and
refuses bad input with one line."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightd.frames import ned_velocity_to_body_flu
from forestsim.sim.config import EstimateConfig
from forestsim.sitl.estimate_fit import correlation_time, error_stats, fit_estimate

ROOT = Path(__file__).resolve().parents[1]


def gauss_markov(rng, n: int, dt: float, std: float, tau: float) -> np.ndarray:
    phi = math.exp(-dt / tau)
    x = np.empty(n)
    x[0] = std * rng.standard_normal()
    innov = std * math.sqrt(1 - phi * phi) * rng.standard_normal(n)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + innov[k]
    return x


def synthetic_flights(n_flights=24, seconds=40.0, dt=0.02, sf=0.06, sl=0.14, tau=1.2,
                      bias=0.05, heading=3.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(seconds / dt)
    t = np.arange(n) * dt
    out = []
    for _ in range(n_flights):
        b = bias * rng.standard_normal(2)
        f = gauss_markov(rng, n, dt, sf, tau) + b[0]
        le = gauss_markov(rng, n, dt, sl, tau) + b[1]
        y = np.full(n, heading * rng.standard_normal())
        out.append(error_stats(t, f, le, y))
    return out


def test_the_error_is_turned_into_the_command_frame_as_flightd_turns_velocity():
    # heading east (90° clockwise from north): north is to the left, east is forward
    f, le = zip(*(ned_velocity_to_body_flu(dn, de, 90.0) for dn, de in ((1.0, 0.0), (0.0, 1.0))))
    assert np.allclose(f, [0.0, 1.0]) and np.allclose(le, [1.0, 0.0])


def test_correlation_time_of_a_gauss_markov_process():
    rng = np.random.default_rng(1)
    x = gauss_markov(rng, 20000, 0.02, 0.1, 1.0)
    assert correlation_time(np.arange(20000) * 0.02, x) == pytest.approx(1.0, rel=0.2)
    assert math.isnan(correlation_time(np.arange(5) * 0.02, np.ones(5)))


def test_the_fit_recovers_a_known_error():
    fit = fit_estimate(synthetic_flights())
    assert fit.velocity_noise_std_m_s == pytest.approx(0.06, rel=0.15)
    assert fit.velocity_noise_lateral_scale == pytest.approx(0.14 / 0.06, rel=0.15)
    assert fit.velocity_error_tau_s == pytest.approx(1.2, rel=0.25)
    assert fit.velocity_bias_std_m_s == pytest.approx(0.05, abs=0.025)
    assert fit.heading_error_std_deg == pytest.approx(3.0, rel=0.4)
    assert fit.flown
    # no bias: what the noise alone puts into a flight's mean is not taken for one
    assert fit_estimate(synthetic_flights(bias=0.0, seed=2)).velocity_bias_std_m_s < 0.02
    with pytest.raises(ValueError, match="no flight"):
        fit_estimate([None])


def test_the_tool_prints_the_fit_and_refuses_bad_input(tmp_path):
    res = tmp_path / "real.jsonl"
    res.write_text("\n".join(json.dumps({"episode": k, "estimate_error": s})
                             for k, s in enumerate(synthetic_flights(8))) + "\n")
    tool = [sys.executable, str(ROOT / "tools" / "fit_px4_estimate.py")]
    out = subprocess.run([*tool, str(res), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    fit = EstimateConfig(**json.loads(out.stdout))
    assert fit.velocity_noise_lateral_scale > 1.5
    table = subprocess.run([*tool, str(res)], capture_output=True, text=True).stdout
    assert "8 flights" in table and "--world estimate.preset=px4_matched" in table
    for args, msg in (([str(tmp_path / "none.jsonl")], "no such file"),
                      ([str(tmp_path / "empty.jsonl")], "no flight with estimate samples")):
        (tmp_path / "empty.jsonl").write_text('{"episode": 0, "estimate_error": null}\n')
        bad = subprocess.run([*tool, *args], capture_output=True, text=True)
        assert bad.returncode == 2 and msg in bad.stderr and "Traceback" not in bad.stderr
