"""The scripted pilot's language: ``ACTION[:ARG]@WHEN`` items, parsed into :class:`PilotStep`."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from forestsim.sitl.px4.protocol import MODES


@dataclass(frozen=True)
class PilotStep:
    """One scripted pilot action: ``action`` (with optional ``arg``) at ``anchor`` + ``delay_s``."""

    action: str
    arg: str | None
    anchor: str  # "start" | "armed" | "airborne" | "offboard"
    delay_s: float


RETRY_S = 1.0  # a pilot action PX4 refused is tried again this much later


def retry_step(i: int, step: PilotStep) -> tuple[str, PilotStep]:
    """Script item ``i`` (``step``, refused now) tried again :data:`RETRY_S` later: the
    event to stamp with the time now, and the step that replaces item ``i``."""
    anchor = f"retry{i}"
    return anchor, PilotStep(step.action, step.arg, anchor, RETRY_S)


_ACTIONS = {
    "arm",
    "disarm",
    "takeoff",
    "offboard",
    "mode",
    "sticks",
    "land",
    "rtl",
    "hold",
    "link_down",
    "link_up",
}
_ANCHORS = {"start", "armed", "airborne", "offboard"}


def parse_script(text: str | Iterable[str]) -> list[PilotStep]:
    """Parse a pilot script such as ``"arm@0.5,takeoff:3@1,offboard@6,sticks:2@offboard+4"``.

    Each item is ``ACTION[:ARG]@WHEN``; WHEN is seconds after start, or ``EVENT+SECONDS`` with
    EVENT one of start/armed/airborne/offboard (the first time that happened). Actions: arm,
    disarm, takeoff[:ALT_M], offboard (pilot flips to OFFBOARD), mode:NAME (mode switch to a
    MAVSDK flight-mode name), sticks[:SECONDS] (deflect the sticks), land, rtl, hold,
    link_down, link_up. Raises ValueError naming the bad item.
    """
    items = [s.strip() for s in (text.split(",") if isinstance(text, str) else text)]
    steps: list[PilotStep] = []
    for item in items:
        if not item:
            continue
        if "@" not in item:
            raise ValueError(f"pilot script item {item!r}: missing '@WHEN' (e.g. 'arm@0.5')")
        what, when = item.rsplit("@", 1)
        action, _, arg = what.partition(":")
        action = action.strip().lower()
        if action not in _ACTIONS:
            raise ValueError(
                f"pilot script item {item!r}: unknown action {action!r} "
                f"(expected one of {', '.join(sorted(_ACTIONS))})"
            )
        anchor, delay_txt = "start", when
        if "+" in when:
            anchor, delay_txt = when.split("+", 1)
            anchor = anchor.strip().lower()
            if anchor not in _ANCHORS:
                raise ValueError(
                    f"pilot script item {item!r}: unknown event {anchor!r} "
                    f"(expected one of {', '.join(sorted(_ANCHORS))})"
                )
        try:
            delay = float(delay_txt)
        except ValueError:
            raise ValueError(f"pilot script item {item!r}: {delay_txt!r} is not seconds") from None
        if not math.isfinite(delay) or delay < 0:
            raise ValueError(f"pilot script item {item!r}: time must be a finite number >= 0")
        if action == "mode" and arg.strip().upper() not in MODES:
            raise ValueError(
                f"pilot script item {item!r}: unknown flight mode {arg!r} "
                f"(expected one of {', '.join(MODES)})"
            )
        if action in ("takeoff", "sticks") and arg:
            try:
                float(arg)
            except ValueError:
                raise ValueError(f"pilot script item {item!r}: {arg!r} is not a number") from None
        steps.append(PilotStep(action, arg.strip() or None, anchor, delay))
    return steps
