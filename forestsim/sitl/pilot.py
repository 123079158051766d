"""The scripted pilot of a SITL flight: what a safety pilot does with the RC transmitter.

Every SITL flight starts the same way (arm, take off, hand over to the daemon) and the fault
tests differ only in what the pilot does later, so :class:`PilotPlan` says that in words and
turns it into the virtual PX4's script language (``forestsim.sitl.px4.parse_script``).

Engagement, as on the real drone:

* ``pilot`` (flightd's default): the pilot arms, takes off and, ``offboard_after_s`` after
  lift-off, flips the mode switch to OFFBOARD. The daemon streams hover setpoints from
  the moment the vehicle is armed and in the air, so PX4 accepts the switch.
* ``auto`` (SITL / bench): the pilot arms and takes off; the daemon requests OFFBOARD itself.

Later actions are relative to the first OFFBOARD (``sticks_after_s``: the pilot moves the
sticks → PX4 RC override to Position mode; ``mode_switch_after_s``: the pilot flips the
mode switch to ``mode_switch_to``).
"""

from __future__ import annotations

from dataclasses import dataclass

from forestsim.sitl.px4 import MODES, PilotStep, parse_script

__all__ = ["PilotPlan"]


@dataclass(frozen=True)
class PilotPlan:
    """A safety pilot's plan for one flight; :meth:`script` gives the virtual PX4's script."""

    engagement: str = "pilot"  # "pilot": the pilot flips to OFFBOARD; "auto": the daemon does
    arm_at_s: float = 0.5  # seconds after the world started
    takeoff_alt_m: float = 2.5
    offboard_after_s: float = 3.0  # pilot engagement: seconds after lift-off
    sticks_after_s: float | None = None  # seconds after OFFBOARD: deflect the sticks
    sticks_for_s: float = 1.0
    mode_switch_after_s: float | None = None  # seconds after OFFBOARD: flip the mode switch
    mode_switch_to: str = "POSCTL"

    def __post_init__(self) -> None:
        if self.engagement not in ("pilot", "auto"):
            raise ValueError(f"engagement must be 'pilot' or 'auto', got {self.engagement!r}")
        if self.mode_switch_to.upper() not in MODES:
            raise ValueError(f"unknown flight mode {self.mode_switch_to!r} "
                             f"(expected one of {', '.join(MODES)})")
        for name in ("arm_at_s", "takeoff_alt_m", "offboard_after_s", "sticks_for_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def script(self) -> str:
        """The plan in the virtual PX4's script language."""
        items = [f"arm@{self.arm_at_s:g}", f"takeoff:{self.takeoff_alt_m:g}@armed+0.5"]
        if self.engagement == "pilot":
            items.append(f"offboard@airborne+{self.offboard_after_s:g}")
        if self.sticks_after_s is not None:
            items.append(f"sticks:{self.sticks_for_s:g}@offboard+{self.sticks_after_s:g}")
        if self.mode_switch_after_s is not None:
            items.append(f"mode:{self.mode_switch_to.upper()}@offboard+"
                         f"{self.mode_switch_after_s:g}")
        return ",".join(items)

    def steps(self) -> list[PilotStep]:
        """The parsed script (validates it)."""
        return parse_script(self.script())
