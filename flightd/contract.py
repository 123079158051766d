"""The policy contract: what a trained policy expects of the sensor and promises about its action.

It travels inside the ONNX file as ``metadata_props`` (string key → string value, all
keys prefixed ``flightd.``). ``forestsim export`` writes it; the daemon reads it at
start-up and refuses to fly a policy whose contract does not fit its sensor and config
(:meth:`PolicyContract.check_against`). Pure Python: no onnx/onnxruntime import here.

Conventions (see :mod:`flightd.frames`): beam ``k`` of ``n_beams`` looks at
``beam0_deg + k·360/n`` degrees CCW from body forward (REP 103); the action is
``(vx, vy)`` in body FLU, each in [−1, 1], multiplied by ``action_scale_m_s``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from flightd.perception import CLOSE_GAPS_WINDOW_DEG, PerceptionConfig, PerceptionError

PREFIX = "flightd."
SCHEMA = "flightd.policy/1"
# keys added after schema 1 was first written; older files without them get the default
OPTIONAL = {"obs_extra": "none", "close_gaps_m": 0.0,
            "close_gaps_window_deg": CLOSE_GAPS_WINDOW_DEG}
OBS_EXTRA_SIZE = {"none": 0, "body_velocity_xy": 2}


class ContractError(ValueError):
    """The policy's contract is missing, malformed, or does not fit the sensor/config."""


@dataclass(frozen=True)
class PolicyContract:
    schema: str = SCHEMA
    # observation
    obs_input: str = "obs"
    n_beams: int = PerceptionConfig.n_beams
    beam_angle_convention: str = "body_ccw_from_forward"
    beam0_deg: float = 0.0
    binning: str = "min_per_bin"
    range_min_m: float = PerceptionConfig.range_min_m
    range_max_m: float = PerceptionConfig.range_max_m
    obs_offset_m: float = PerceptionConfig.range_max_m / 2  # obs = (r - offset) / scale
    obs_scale_m: float = PerceptionConfig.range_max_m / 2
    invalid_fill: str = "neighbour_then_max"
    # gap closing (flightd.perception.close_gaps): 0 = off; the daemon's perception applies
    # the policy's values
    close_gaps_m: float = 0.0
    close_gaps_window_deg: float = CLOSE_GAPS_WINDOW_DEG
    # inputs after the beams: "none", or "body_velocity_xy" = the measured body FLU
    # velocity (forward, left) / action_scale_m_s, clipped to [-1, 1]
    obs_extra: str = "none"
    # action
    action_output: str = "action"
    action_meaning: str = "body_velocity_xy"
    action_frame: str = "body_flu"
    action_low: float = -1.0
    action_high: float = 1.0
    action_scale_m_s: float = 1.0
    max_acc_m_s2: float = 0.6
    # timing
    decision_rate_hz: float = 10.0  # one decision per LiDAR revolution
    control_rate_hz: float = 50.0  # simulator physics / setpoint rate the policy was trained with
    scan_rate_hz: float = 10.0
    # provenance
    training_commit: str = "unknown"
    training_seed: int = 0
    training_steps: int = 0
    created_by: str = "forestsim"

    # ------------------------------------------------------------------ serialisation
    def to_metadata(self) -> dict[str, str]:
        return {PREFIX + k: json.dumps(v) for k, v in asdict(self).items()}

    @classmethod
    def from_metadata(cls, meta: dict[str, str]) -> PolicyContract:
        """Parse ``metadata_props``. Every missing or malformed key is named in the error."""
        schema = meta.get(PREFIX + "schema")
        if schema is None:
            raise ContractError(
                "policy has no flightd contract in its ONNX metadata (key 'flightd.schema' "
                "missing): export it with 'forestsim export'"
            )
        kwargs: dict[str, Any] = {}
        problems: list[str] = []
        for f in fields(cls):
            key = PREFIX + f.name
            if key not in meta:
                if f.name in OPTIONAL:
                    kwargs[f.name] = OPTIONAL[f.name]
                else:
                    problems.append(f"missing key {key!r}")
                continue
            try:
                value = json.loads(meta[key])
            except json.JSONDecodeError:
                problems.append(f"key {key!r} is not JSON: {meta[key]!r}")
                continue
            want = {"str": str, "int": int, "float": (int, float)}[str(f.type)]
            if not isinstance(value, want) or isinstance(value, bool):
                problems.append(f"key {key!r} should be {f.type}, got {value!r}")
                continue
            kwargs[f.name] = float(value) if f.type == "float" else value
        if problems:
            raise ContractError("policy contract is malformed: " + "; ".join(problems))
        contract = cls(**kwargs)
        if contract.schema != SCHEMA:
            raise ContractError(f"policy contract schema {contract.schema!r} is not {SCHEMA!r}")
        return contract

    def perception(self, base: PerceptionConfig) -> PerceptionConfig:
        """``base`` with the perception steps this contract sets (gap closing) filled in: the
        observation the policy was trained on."""
        return replace(base, close_gaps_m=self.close_gaps_m,
                       close_gaps_window_deg=self.close_gaps_window_deg)

    @property
    def obs_size(self) -> int:
        """Length of the policy's input vector."""
        return self.n_beams + OBS_EXTRA_SIZE.get(self.obs_extra, 0)

    # ------------------------------------------------------------------ checks
    def check_against(
        self,
        *,
        n_beams: int | None = None,
        range_min_m: float | None = None,
        range_max_m: float | None = None,
        scan_rate_hz: float | None = None,
        max_speed_m_s: float | None = None,
        max_acc_m_s2: float | None = None,
        close_gaps_m: float | None = None,
        close_gaps_window_deg: float | None = None,
    ) -> None:
        """Raise :class:`ContractError` naming every mismatch with the sensor/config.

        Checked against what flightd computes (:mod:`flightd.perception` bins, fills and
        normalises one way; one decision per revolution; a body FLU velocity action) and
        against the arguments: the perception settings, the LiDAR's revolution rate and the
        vehicle's acceleration limit. :data:`INFORMATIONAL` lists the fields that are not.
        """
        problems: list[str] = []

        def need(ok: bool, name: str, message: str) -> None:
            if not ok:
                problems.append(f"{name}: {message}")

        need(self.beam_angle_convention == "body_ccw_from_forward", "beam_angle_convention",
             f"unknown beam angle convention {self.beam_angle_convention!r}")
        need(self.beam0_deg == 0.0, "beam0_deg",
             f"beam 0 looks {self.beam0_deg}° from forward; flightd's beam 0 looks forward (0°)")
        need(self.binning == "min_per_bin", "binning", f"unknown binning {self.binning!r}")
        need(self.invalid_fill == "neighbour_then_max", "invalid_fill",
             f"unknown invalid fill {self.invalid_fill!r} (flightd fills 'neighbour_then_max')")
        for name, value in (("close_gaps_m", close_gaps_m),
                            ("close_gaps_window_deg", close_gaps_window_deg)):
            try:  # perception's own bounds on the setting, not a second copy of them
                PerceptionConfig(**{name: getattr(self, name)})
            except PerceptionError as e:
                need(False, name, str(e))
            if value is not None:
                need(abs(value - getattr(self, name)) <= 1e-6, name,
                     f"policy was trained with perception.{name} {getattr(self, name)}, "
                     f"config says {value} (leave it out to take the policy's)")
        need(self.obs_extra in OBS_EXTRA_SIZE, "obs_extra",
             f"unknown extra observation {self.obs_extra!r}")
        for name in ("obs_offset_m", "obs_scale_m"):
            need(abs(getattr(self, name) - self.range_max_m / 2) <= 1e-6, name,
                 f"normalisation (r - {self.obs_offset_m}) / {self.obs_scale_m} is not "
                 f"the half-range rule for range_max {self.range_max_m}")
        for name, want in (("action_meaning", "body_velocity_xy"), ("action_frame", "body_flu")):
            need(getattr(self, name) == want, name,
                 f"action {self.action_meaning!r} in frame {self.action_frame!r} is not "
                 "'body_velocity_xy' in 'body_flu'")
        for name in ("action_low", "action_high"):
            need(-1.0 <= self.action_low < self.action_high <= 1.0, name,
                 f"action range [{self.action_low}, {self.action_high}] is not inside [-1, 1]")
        need(self.action_scale_m_s > 0, "action_scale_m_s",
             f"must be > 0, got {self.action_scale_m_s}")
        need(abs(self.decision_rate_hz - self.scan_rate_hz) <= 1e-6, "decision_rate_hz",
             f"policy decides at {self.decision_rate_hz} Hz, flightd decides once per LiDAR "
             f"revolution ({self.scan_rate_hz} Hz in the policy's training)")
        if n_beams is not None:
            need(n_beams == self.n_beams, "n_beams",
                 f"policy expects {self.n_beams} beams, perception gives {n_beams}")
        if range_min_m is not None:
            need(abs(range_min_m - self.range_min_m) <= 1e-6, "range_min_m",
                 f"policy was trained with range_min {self.range_min_m} m, "
                 f"config says {range_min_m} m")
        if range_max_m is not None:
            need(abs(range_max_m - self.range_max_m) <= 1e-6, "range_max_m",
                 f"policy was trained with range_max {self.range_max_m} m, "
                 f"config says {range_max_m} m")
        if scan_rate_hz is not None:
            need(0.5 * self.scan_rate_hz <= scan_rate_hz <= 2.0 * self.scan_rate_hz,
                 "scan_rate_hz", f"sensor scans at {scan_rate_hz} Hz, policy was trained at "
                 f"{self.scan_rate_hz} Hz (more than a factor 2 apart)")
        if max_speed_m_s is not None:
            need(max_speed_m_s > 0, "max_speed_m_s", f"must be > 0, got {max_speed_m_s}")
        if max_acc_m_s2 is not None:
            need(abs(max_acc_m_s2 - self.max_acc_m_s2) <= 1e-6, "max_acc_m_s2",
                 f"policy was trained with max_acc {self.max_acc_m_s2} m/s², config "
                 f"vehicle.max_acc_m_s2 says {max_acc_m_s2} m/s²")
        if problems:
            raise ContractError("policy does not fit this drone: " + "; ".join(problems))


#: Contract fields that describe the policy but are not checked: the simulator's physics and
#: setpoint rate (PX4 runs its own velocity loop) and the provenance. ``schema``,
#: ``obs_input`` and ``action_output`` are checked when the file is loaded (``flightd.policy``).
INFORMATIONAL = ("control_rate_hz", "training_commit", "training_seed", "training_steps",
                 "created_by")
