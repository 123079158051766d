"""Replay as an experiment: a recorded flight's scans through another policy, open loop.

"Would the other policy have done better here?" Each ``/lidar/revolution`` of a flight log
(:mod:`flightd.flightlog`) is turned into the observation again by flightd's own perception,
with the perception config the flight was flown with (the ``flightd.config`` metadata), and the
other policy acts on it with the body velocity the recorded policy was given
(``/policy/observation``). Its command is compared with the recorded ``/policy/output`` of the
same revolution. Open loop: the other policy's commands never move the drone, so the scans
after a difference are still those the recorded policy flew into — the comparison says where
the policies disagree, not where the other one would have ended up.

Revolutions on which the recorded policy did not act (start-up, a LiDAR fault) are skipped and
counted. Comparing a flight log against the policy that flew it gives |Δv| = 0 everywhere.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from flightd import flightlog
from flightd.contract import ContractError, PolicyContract
from flightd.perception import PerceptionConfig, PerceptionError, normalise, scan_to_ranges
from flightd.policy import Policy, PolicyError, PolicyFailure

log = logging.getLogger("flightd.compare")

#: |Δv| (m/s) above which a revolution counts as one where the policies differ.
THRESHOLD_M_S = 0.2
#: The recorder stamps a revolution, its observation and its output with one clock reading;
#: the tolerance only absorbs rounding, far below a revolution period (0.1 s).
MATCH_TOLERANCE_S = 1e-3
#: Largest difference between a rebuilt and the recorded observation that counts as the same
#: (both are float32 from the same code; JSON carries them exactly).
OBS_TOLERANCE = 1e-6
#: Segments printed in full; the rest are counted.
PRINT_SEGMENTS = 20

REVOLUTION, OBSERVATION, OUTPUT = flightlog.REVOLUTION, "/policy/observation", "/policy/output"


class CompareError(ValueError):
    """A comparison that cannot be made (no revolutions, a policy that does not fit, ...)."""


@dataclass
class Comparison:
    """The other policy's commands beside the recorded ones, revolution by revolution."""

    policy: str  # the other policy's file name
    t: list[float]  # daemon clock (s) of each compared revolution
    recorded: list[tuple[float, float]]  # the recorded /policy/output (forward, left) m/s
    replayed: list[tuple[float, float]]  # the other policy's (forward, left) m/s, open loop
    # (t_start, t_end, max |Δv| m/s) where they differ: [t_start, t_end), t_end the time of the
    # revolution whose command replaced the segment's last one
    segments: list[tuple[float, float, float]]
    threshold_m_s: float  # |Δv| above this counts as "differs"
    recorded_policy: str = ""  # the file name of the policy that flew
    t_start: float | None = None  # daemon clock (s) of the flight log's first message
    skipped: int = 0  # revolutions on which the recorded policy did not act
    failed: int = 0  # revolutions on which the other policy could not act
    # compared revolutions whose rebuilt observation is not the recorded one: then the flight
    # was not flown with the recorded perception config, and the comparison is not like for like
    rebuilt_differs: int = 0

    def dv(self) -> np.ndarray:
        """|Δv| (m/s) of each compared revolution."""
        if not self.t:
            return np.zeros(0)
        d = np.asarray(self.replayed, dtype=np.float64) - np.asarray(self.recorded,
                                                                    dtype=np.float64)
        return np.hypot(d[:, 0], d[:, 1])

    def summary(self) -> dict[str, Any]:
        dv = self.dv()
        return {
            "policy": self.policy,
            "recorded_policy": self.recorded_policy,
            "n": len(self.t),
            "n_differ": int(np.count_nonzero(dv > self.threshold_m_s)),
            "mean_dv_m_s": float(dv.mean()) if dv.size else 0.0,
            "p95_dv_m_s": float(np.percentile(dv, 95)) if dv.size else 0.0,
            "max_dv_m_s": float(dv.max()) if dv.size else 0.0,
            "segments": len(self.segments),
            "threshold_m_s": self.threshold_m_s,
            "skipped": self.skipped,
            "failed": self.failed,
            "rebuilt_differs": self.rebuilt_differs,
        }

    def segment_means(self, seg: tuple[float, float, float]
                      ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Mean recorded and mean replayed (forward, left) m/s over one segment."""
        t = np.asarray(self.t)
        inside = (t >= seg[0]) & (t < seg[1])
        rec = np.asarray(self.recorded, dtype=np.float64)[inside].mean(axis=0)
        rep = np.asarray(self.replayed, dtype=np.float64)[inside].mean(axis=0)
        return (float(rec[0]), float(rec[1])), (float(rep[0]), float(rep[1]))


# ---------------------------------------------------------------------------- the config
def _config_yaml(meta: dict[str, str]) -> str | None:
    """The config YAML of a ``flightd.config`` metadata record (its one value, or ``yaml``)."""
    if "yaml" in meta:
        return meta["yaml"]
    return next(iter(meta.values())) if len(meta) == 1 else None


def recorded_perception(flight: flightlog.FlightLog) -> PerceptionConfig:
    """The perception config the flight was flown with; the defaults (with a warning) where
    the flight log records no config. Only the sections perception reads are loaded, through
    :func:`flightd.config.parse_config`, so a key another version of flightd knows does not
    stop the comparison."""
    import yaml

    from flightd.config import Config, ConfigError, parse_config

    meta = flight.metadata.get(flightlog.META_CONFIG)
    text = _config_yaml(meta) if meta else None
    if text is None:
        log.warning("%s records no config (%s metadata): the default perception config is used",
                    flight.path, flightlog.META_CONFIG)
        return PerceptionConfig()
    source = f"{flight.path} ({flightlog.META_CONFIG})"
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        why = " ".join(str(e).split())
        raise CompareError(f"{source}: the recorded config is not YAML ({why})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("perception") or {}, dict):
        raise CompareError(f"{source}: the recorded config is not a mapping of sections")
    derived = Config.DERIVED["perception"]  # field → "section.key" it is copied from
    own = {f.name for f in fields(PerceptionConfig)} - set(derived)
    part: dict[str, dict[str, Any]] = {
        "perception": {k: v for k, v in (doc.get("perception") or {}).items() if k in own}}
    for src in derived.values():
        section, key = src.split(".")
        if isinstance(doc.get(section), dict) and key in doc[section]:
            part.setdefault(section, {})[key] = doc[section][key]
    try:
        return parse_config(yaml.safe_dump(part), source=source).perception_config()
    except ConfigError as e:  # its line is one of the re-dumped part: left out
        where = f"{e.source}:{e.line}: " if e.line is not None else f"{e.source}: "
        what = str(e).removeprefix(where)
        raise CompareError(f"{source}: the recorded config: {what}") from None


# ---------------------------------------------------------------------------- comparing
class _ByTime:
    """The messages of one topic, found by their ``t`` (nearest within the tolerance)."""

    def __init__(self, messages: list[flightlog.Message]) -> None:
        pairs = sorted(((float(m.data["t"]), m.data) for m in messages
                        if isinstance(m.data.get("t"), (int, float))), key=lambda p: p[0])
        self.t = np.asarray([p[0] for p in pairs], dtype=np.float64)
        self.data = [p[1] for p in pairs]

    def at(self, t: float) -> dict[str, Any] | None:
        if not self.t.size:
            return None
        i = int(np.searchsorted(self.t, t))
        best = min((j for j in (i - 1, i) if 0 <= j < self.t.size),
                   key=lambda j: abs(self.t[j] - t))
        return self.data[best] if abs(self.t[best] - t) <= MATCH_TOLERANCE_S else None


def _velocity(obs: dict[str, Any] | None) -> tuple[float, float] | None:
    v = None if obs is None else obs.get("body_velocity")
    if not isinstance(v, (list, tuple)) or len(v) < 2 or None in v[:2]:
        return None
    return float(v[0]), float(v[1])


def _same_obs(obs: np.ndarray, recorded: Any) -> bool:
    try:
        rec = flightlog.unpack(recorded)
    except (TypeError, ValueError):
        return False
    return rec.shape == obs.shape and bool(np.all(np.abs(rec - obs) <= OBS_TOLERANCE))


def _segments(t: list[float], dv: list[float | None], threshold: float
              ) -> list[tuple[float, float, float]]:
    """Runs of consecutive revolutions that were compared and differ (``None``: not
    compared, which ends a run: nothing is known of it). A run ends at the next revolution,
    when its last command was replaced (the last one in the log: one median period on)."""
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out: list[tuple[float, float, float]] = []
    run: list[int] = []
    for i, d in enumerate([*dv, None]):
        if d is not None and d > threshold:
            run.append(i)
        elif run:
            end = t[i] if i < len(t) else t[-1] + period
            out.append((t[run[0]], end, max(dv[j] for j in run)))
            run = []
    return out


def _flown_perception(flight: flightlog.FlightLog, pcfg: PerceptionConfig) -> PerceptionConfig:
    """``pcfg`` with the perception steps of the policy that flew (its contract, recorded in
    the flight's policy metadata); a flight that records no contract: those steps off."""
    meta = flight.metadata.get(flightlog.META_POLICY, {})
    try:
        c = PolicyContract.from_metadata(meta)
    except ContractError:
        c = PolicyContract()
    return c.perception(pcfg)


def compare_flight(log: flightlog.FlightLog, policy_path: str | Path, *,
                   threshold_m_s: float = THRESHOLD_M_S,
                   max_revolutions: int | None = None) -> Comparison:
    """Run ``log``'s revolutions through the policy at ``policy_path``, open loop, and compare
    its commands with the recorded ones (``max_revolutions``: only the first N revolutions).
    Raises :class:`CompareError` with one line for anything that cannot be compared."""
    if not (math.isfinite(threshold_m_s) and threshold_m_s > 0):
        raise CompareError(f"the |Δv| threshold must be > 0 m/s, got {threshold_m_s}")
    revs = log.topic(REVOLUTION)[:max_revolutions]
    if not revs:
        raise CompareError(f"{log.path}: no {REVOLUTION} messages: no scan to compare on")
    pcfg = recorded_perception(log)
    try:
        policy = Policy(policy_path, pcfg)
    except PolicyError as e:
        raise CompareError(f"{e} (against the perception config of {log.path.name})") from None
    # the other policy sees the scan its own way; the rebuilt observation is checked
    # against the recorded one with the recorded policy's way
    flown = _flown_perception(log, pcfg)
    pcfg = policy.contract.perception(pcfg)
    same_perception = flown == pcfg
    outputs, observations = _ByTime(log.topic(OUTPUT)), _ByTime(log.topic(OBSERVATION))
    all_t: list[float] = []
    all_dv: list[float | None] = []
    c = Comparison(policy=Path(policy_path).name, t=[], recorded=[], replayed=[], segments=[],
                   threshold_m_s=threshold_m_s,
                   recorded_policy=Path(log.metadata.get(flightlog.META_POLICY, {})
                                        .get("path", "")).name,
                   t_start=min((float(m.data["t"]) for m in log.messages
                                if isinstance(m.data.get("t"), (int, float))), default=None))
    for m in revs:
        t = m.data.get("t")
        if not isinstance(t, (int, float)):
            raise CompareError(f"{log.path}: a {REVOLUTION} message without its time t")
        t = float(t)
        all_t.append(t)
        all_dv.append(None)
        out = outputs.at(t)
        if out is None or out.get("forward") is None or out.get("left") is None:
            c.skipped += 1
            continue
        try:
            angle, dist, _ = flightlog.revolution_arrays(m.data)
        except (KeyError, TypeError, ValueError) as e:
            raise CompareError(f"{log.path}: {REVOLUTION} at t={t:.3f} is damaged "
                               f"({type(e).__name__}: {e})") from None
        try:
            ranges = scan_to_ranges(angle, dist, pcfg)
        except PerceptionError as e:
            raise CompareError(f"{log.path}: {REVOLUTION} at t={t:.3f}: {e}") from None
        obs = normalise(ranges, pcfg.range_max_m)
        seen = observations.at(t)
        rebuilt = obs if same_perception else normalise(
            scan_to_ranges(angle, dist, flown), flown.range_max_m)
        if seen is not None and not _same_obs(rebuilt, seen.get("obs")):
            c.rebuilt_differs += 1
        try:
            forward, left = policy.act(obs, _velocity(seen))
        except PolicyFailure:
            c.failed += 1
            continue
        rec = (float(out["forward"]), float(out["left"]))
        c.t.append(t)
        c.recorded.append(rec)
        c.replayed.append((forward, left))
        all_dv[-1] = math.hypot(forward - rec[0], left - rec[1])
    if not c.t:
        why = (f"the recorded policy acted on none of its {len(revs)} revolutions"
               if c.skipped == len(revs) else
               f"{c.policy} could act on none of the {len(revs) - c.skipped} revolutions the "
               "recorded policy acted on (a policy that needs the body velocity, and none "
               "recorded?)")
        raise CompareError(f"{log.path}: nothing to compare: {why}")
    c.segments = _segments(all_t, all_dv, threshold_m_s)
    return c


# ---------------------------------------------------------------------------- output
def _v(v: tuple[float, float]) -> str:
    return f"({v[0]:+.2f}, {v[1]:+.2f})"


def print_comparison(c: Comparison, out: TextIO) -> None:
    """The comparison as a user reads it after the dry-run summary."""
    s = c.summary()
    t0 = c.t_start if c.t_start is not None else c.t[0]
    flown = f" vs the recorded {c.recorded_policy}" if c.recorded_policy else ""
    print(f"comparison, open loop: {c.policy}{flown}: {s['n']} revolutions compared, "
          f"{s['n_differ']} differ by > {c.threshold_m_s:.2f} m/s", file=out)
    notes = [f"{c.skipped} where the recorded policy did not act"] if c.skipped else []
    if c.failed:
        notes.append(f"{c.failed} where {c.policy} could not act")
    if notes:
        print(f"  not compared: {'; '.join(notes)}", file=out)
    if c.rebuilt_differs:
        print(f"  warning: on {c.rebuilt_differs} revolutions the observation rebuilt with the "
              "recorded perception config is not the recorded one: not a like-for-like "
              "comparison", file=out)
    print(f"  |Δv| mean {s['mean_dv_m_s']:.3f} m/s, p95 {s['p95_dv_m_s']:.3f} m/s, "
          f"max {s['max_dv_m_s']:.3f} m/s; {s['segments']} segments where they differ "
          "(forward, left m/s)", file=out)
    for seg in c.segments[:PRINT_SEGMENTS]:
        rec, rep = c.segment_means(seg)
        print(f"  differ t+{seg[0] - t0:7.2f} s for {seg[1] - seg[0]:5.2f} s: max |Δv| "
              f"{seg[2]:.2f} m/s; mean recorded {_v(rec)}, {c.policy} {_v(rep)}", file=out)
    if len(c.segments) > PRINT_SEGMENTS:
        print(f"  ... and {len(c.segments) - PRINT_SEGMENTS} more segments", file=out)


def comparison_json(c: Comparison) -> dict[str, Any]:
    """:meth:`Comparison.summary` plus its segments (times from the start of the flight)."""
    t0 = c.t_start if c.t_start is not None else c.t[0]
    segs = []
    for seg in c.segments:
        rec, rep = c.segment_means(seg)
        segs.append({"t_s": round(seg[0] - t0, 4), "duration_s": round(seg[1] - seg[0], 4),
                     "max_dv_m_s": round(seg[2], 4), "recorded_m_s": [round(v, 4) for v in rec],
                     "replayed_m_s": [round(v, 4) for v in rep]})
    return {**{k: (round(v, 6) if isinstance(v, float) else v)
               for k, v in c.summary().items()}, "segment_list": segs}


def compare_replay(replay: str | Path, policy_path: str | Path, out: TextIO, *,
                   max_revolutions: int | None = None) -> dict[str, Any]:
    """The dry-run's comparison: where ``replay`` is a flight log, compare it against
    ``policy_path``, print it to ``out`` and return ``{"comparison": ...}`` for the JSON
    summary; ``{}`` for any other recording."""
    if not flightlog.is_flight_log(replay):
        return {}
    try:
        flight = flightlog.read_flight(replay)
    except flightlog.FlightLogError as e:
        raise CompareError(str(e)) from None
    c = compare_flight(flight, policy_path, max_revolutions=max_revolutions)
    print_comparison(c, out)
    return {"comparison": comparison_json(c)}
