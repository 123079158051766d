"""Software-in-the-loop pieces: virtual hardware that the real flightd stack talks to.

``forestsim.sitl.px4`` is a virtual PX4 multicopter over MAVLink/UDP (:class:`VirtualPX4`).
flightd never imports this package; it only sees MAVLink on a UDP port.
"""

from forestsim.sitl.px4 import (
    PilotStep,
    Px4Control,
    Px4Model,
    Px4Process,
    VirtualPX4,
    parse_script,
)

__all__ = ["PilotStep", "Px4Control", "Px4Model", "Px4Process", "VirtualPX4", "parse_script"]
