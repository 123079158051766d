"""PX4's velocity-estimate error against the ground truth, and the simulator's estimate model
fitted to it (:class:`forestsim.sim.config.EstimateConfig`).

The error is what the policy cannot see and PX4 flies (its velocity controller drives the
*estimate* to the setpoint): estimate − truth, in the command frame (PX4's estimated heading:
forward, left, as :func:`flightd.frames.ned_velocity_to_body_flu` turns it), sampled while
PX4 is in OFFBOARD. One flight gives :func:`error_stats`; several
give :func:`fit_estimate`, the simulator's first-order Gauss–Markov model: a per-axis
stationary std (forward, and left as a multiple of it), one correlation time, a per-flight
constant bias and heading error. Pure functions, no I/O: the samples come in as arrays.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from forestsim.sim.config import EstimateConfig

#: The delay of the velocity input is not fitted here (it needs the daemon's stamps); this
#: is PX4's telemetry age as measured at the vehicle.
VELOCITY_DELAY_S = 0.04


def correlation_time(t: np.ndarray, x: np.ndarray, max_lag_s: float = 6.0) -> float:
    """Where the autocorrelation of ``x`` (samples at times ``t``, resampled to their median
    interval) first falls below 1/e, in seconds; ``nan`` when it never does within
    ``max_lag_s`` or there are too few samples."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    if len(t) < 20:
        return math.nan
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return math.nan
    grid = np.arange(t[0], t[-1], dt)
    v = np.interp(grid, t, x)
    v = v - v.mean()
    var = float(np.mean(v * v))
    if var <= 0:
        return math.nan
    for k in range(1, min(len(v) - 1, int(max_lag_s / dt))):
        if float(np.mean(v[:-k] * v[k:])) / var < math.exp(-1.0):
            return k * dt
    return math.nan


def error_stats(t: Iterable[float], fwd: Iterable[float], left: Iterable[float],
                yaw_err_deg: Iterable[float]) -> dict[str, float] | None:
    """One flight's velocity error (forward, left: m/s, command frame) and heading error
    (estimated − true, °): mean, std and correlation time per axis, the heading error's mean;
    ``None`` with fewer than 20 samples."""
    t, f, le, y = (np.asarray(list(a), float) for a in (t, fwd, left, yaw_err_deg))
    if len(t) < 20:
        return None
    return {"forward_mean_m_s": float(f.mean()), "forward_std_m_s": float(f.std()),
            "left_mean_m_s": float(le.mean()), "left_std_m_s": float(le.std()),
            "forward_tau_s": correlation_time(t, f), "left_tau_s": correlation_time(t, le),
            "yaw_mean_deg": float(y.mean()), "duration_s": float(t[-1] - t[0])}


def fit_estimate(flights: Iterable[Mapping[str, float]], flown: bool = True) -> EstimateConfig:
    """The estimate model of several flights' :func:`error_stats`:

    * noise std (forward) = the RMS of the flights' forward stds; the lateral scale = the RMS
      of their left stds over it;
    * correlation time = the median of the flights' per-axis times;
    * bias std = the RMS of the flights' mean errors over both axes, less what the noise alone
      gives a mean over a flight of duration T (variance ≈ σ²·2τ/T), floored at 0;
    * heading error std = the RMS of the flights' mean heading errors.
    """
    fl = [f for f in flights if f]
    if not fl:
        raise ValueError("no flight with estimate samples to fit")
    sf = math.sqrt(np.mean([f["forward_std_m_s"] ** 2 for f in fl]))
    sl = math.sqrt(np.mean([f["left_std_m_s"] ** 2 for f in fl]))
    taus = [f[k] for f in fl for k in ("forward_tau_s", "left_tau_s") if math.isfinite(f[k])]
    tau = float(np.median(taus)) if taus else 0.0
    means2 = np.mean([f[k] ** 2 for f in fl for k in ("forward_mean_m_s", "left_mean_m_s")])
    noise_mean2 = np.mean([(sf ** 2 + sl ** 2) / 2 * 2 * tau / max(f["duration_s"], 1e-9)
                           for f in fl])
    bias = math.sqrt(max(0.0, float(means2 - noise_mean2)))
    heading = math.sqrt(np.mean([f["yaw_mean_deg"] ** 2 for f in fl]))
    return EstimateConfig(velocity_bias_std_m_s=round(bias, 3),
                          velocity_noise_std_m_s=round(sf, 3),
                          velocity_noise_lateral_scale=round(sl / sf, 2) if sf > 0 else 1.0,
                          velocity_error_tau_s=round(tau, 2), velocity_delay_s=VELOCITY_DELAY_S,
                          heading_error_std_deg=round(heading, 1), flown=flown)


__all__ = ["VELOCITY_DELAY_S", "correlation_time", "error_stats", "fit_estimate"]
