"""A virtual PX4 multicopter that speaks MAVLink 2 over UDP (pymavlink), for SITL and tests.

flightd is tested against a real MAVLink vehicle process with the real mavsdk library, and the
forest SITL needs a vehicle whose pose follows the daemon's velocity setpoints with a PX4-like
lag; real PX4 SITL needs a build tree, this needs pymavlink and little CPU.

What it does (the PX4 behaviour it mimics is that of PX4 v1.14+ offboard control):

* Like PX4 SITL it *sends* to ``host:port`` (default ``127.0.0.1:14540``) from its own socket;
  the client listens with ``udpin://0.0.0.0:<port>`` and replies to the vehicle's source port.
* Streams: HEARTBEAT 1 Hz (PX4 custom modes, ARMED flag; one extra heartbeat right after a mode
  or arming change so clients see it without waiting up to a second — real PX4 waits),
  SYS_STATUS 5 Hz (gyro/accel/mag/baro/GPS/RC/PREARM present+enabled+healthy), HOME_POSITION
  0.5 Hz and on request, EXTENDED_SYS_STATE 5 Hz, LOCAL_POSITION_NED / ATTITUDE /
  ATTITUDE_QUATERNION 25 Hz, GLOBAL_POSITION_INT 10 Hz, GPS_RAW_INT / RC_CHANNELS 5 Hz,
  BATTERY_STATUS 1 Hz, STATUSTEXT on events.
* Commands (COMMAND_LONG and COMMAND_INT, each answered with COMMAND_ACK): arm/disarm,
  DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL
  (ACK only), GET_HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES; legacy SET_MODE; PARAM_* for a
  small parameter table; TIMESYNC.
* PX4 offboard rules: OFFBOARD is accepted only while a setpoint stream (gaps < 0.5 s) has been
  present for ``offboard_min_stream_s`` (1.0 s, like PX4); in OFFBOARD a setpoint gap longer than
  ``COM_OF_LOSS_T`` runs the ``COM_OBL_RC_ACT`` failsafe (default 0 = Position mode = POSCTL).
  SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED and the body frames (BODY_NED,
  BODY_OFFSET_NED, BODY_FRD: forward/right rotated by the current yaw); velocity, position, yaw
  and yaw-rate fields honour ``type_mask``.
* Physics at 50 Hz: first-order velocity lag (``tau_s`` 0.3 s) towards the mode's target velocity,
  yaw-rate lag 0.15 s, ground clamp, takeoff to ``MIS_TAKEOFF_ALT``, position hold in HOLD,
  LAND with auto-disarm after ``COM_DISARM_LAND``, RTL (climb, return, land), geofence
  (``GF_MAX_HOR_DIST`` / ``GF_MAX_VER_DIST`` → ``GF_ACTION``), optional data-link-loss failsafe.
* A scriptable pilot (:func:`parse_script`): arm, take off, flip the mode switch, deflect the
  sticks (→ POSCTL when ``COM_RC_OVERRIDE`` allows it; 3 by default here, as PX4's offboard guide
  recommends), land/rtl/hold, drop and restore the link — at absolute times or relative to an
  event (``sticks@offboard+4``).

Limits (it is not a simulator of PX4 internals): no attitude dynamics, no EKF, no preflight
checks beyond the PREARM bit, fixed stream rates, commands accepted from any system id.

Use in-process (``VirtualPX4(port).start()``, accessors for pose/velocity/mode and a log of
received setpoints with receive timestamps) or as a process::

    python -m forestsim.sitl.px4 --port 14540 --script "arm@0.5,takeoff@1" --control-port 0

The process prints one JSON line ``{"event": "ready", ...}`` with its control port; the control
port takes JSON requests over UDP (:class:`Px4Control`) so a test can read the state of, and
script, a vehicle running in another process.

Rooms: :mod:`.protocol` (modes, parameters), :mod:`.records`, :mod:`.script` (the pilot's
language), :mod:`.model` (mode logic and physics) with :mod:`.mavlink_io` (its messages),
:mod:`.link` (the UDP vehicle), :mod:`.process` (the process, its control port and ``main``).
"""

from __future__ import annotations

from forestsim.sitl.px4.link import VirtualPX4
from forestsim.sitl.px4.model import PX4_SIH_RESPONSE, PX4_SIH_STOCK_RESPONSE, Px4Model
from forestsim.sitl.px4.process import Px4Control, Px4Process, main
from forestsim.sitl.px4.protocol import DEFAULT_PARAMS, MODES, custom_mode, mode_from_custom
from forestsim.sitl.px4.records import ModeChange, Setpoint, Snapshot
from forestsim.sitl.px4.script import PilotStep, parse_script, retry_step

__all__ = [
    "DEFAULT_PARAMS",
    "MODES",
    "PX4_SIH_RESPONSE",
    "PX4_SIH_STOCK_RESPONSE",
    "ModeChange",
    "PilotStep",
    "Px4Control",
    "Px4Model",
    "Px4Process",
    "Setpoint",
    "Snapshot",
    "VirtualPX4",
    "custom_mode",
    "main",
    "mode_from_custom",
    "parse_script",
    "retry_step",
]
