"""The safety supervisor: a pure, synchronous state machine between the policy and the vehicle.

It has no I/O, no asyncio and no clock (every event carries its time), because it is the part
that must never be wrong: deterministic, it can be driven through random event sequences by
``tests/test_flightd_safety.py``. Every state change is a row of :func:`transition_table`.

Inputs (:data:`Event`): vehicle state updates and link loss, LiDAR revolutions / faults,
policy outputs / failures, abort requests and clock ticks. Output: what to command —
nothing, a hover (zero-velocity) stream, or the policy's velocity after speed,
acceleration and altitude limits — an optional mode request (OFFBOARD, hold, land,
return) and the list of transitions, each with a reason, for the log and telemetry.

States::

    IDLE ──armed & in air──▶ STANDBY ──pilot selects OFFBOARD──▶ ENGAGED
                               │ (auto: ENGAGING, we request OFFBOARD)   │ breach / goal /
                               ▲                                         ▼ fault / abort
                               └──mode left OFFBOARD── HANDING_BACK ◀── STOPPING
    (auto: every disengagement ends in LOCKED_OUT until restart)

Rules:

* ``pilot`` engagement never arms or takes off. While armed and in the air it streams a
  hover setpoint so PX4 will accept OFFBOARD, and it engages only on the pilot's switch
  *into* OFFBOARD (an edge; a vehicle found already in OFFBOARD is handed back to hold).
  An edge within ``pilot_switch_after_s`` of the hover stream's start is not the pilot's:
  PX4 whose offboard-loss failsafe fired (daemon restarted, link restored) returns to the
  OFFBOARD the pilot had selected by itself as soon as setpoints flow again, and flightd
  sees that only at PX4's next 1 Hz heartbeat; it is handed back to hold, never flown.
* ``auto`` engagement requests OFFBOARD itself once armed, in the air, healthy and with
  fresh LiDAR, after streaming for ``offboard_stream_s`` — and only once the take-off has
  *finished*: PX4 is out of AUTO.TAKEOFF and its landed state is no longer "taking off",
  and the altitude has been inside the fence band (less its margin) with a vertical speed
  of at most ``settle_vertical_speed_m_s`` for ``takeoff_settle_s``. PX4 reports "in air"
  at take-off detection, about 0.2 m into the climb: engaging then would breach the
  altitude floor at once. Once auto has disengaged for any reason it never takes control
  again until restart (LOCKED_OUT).
* RC override: the moment the mode leaves OFFBOARD without our request, the command is
  NONE. Re-engagement needs a new switch into OFFBOARD (pilot) or never happens (auto).
* Geofence (engage frame, shrunk by the margin, plus the altitude band): breach → zero
  velocity for ``stop_s``, then the breach action. The geofence always wins: it replaces a
  pending goal or fault action, and no policy velocity is commanded while breached.
* Stale LiDAR, driver fault, policy failure → hover for ``fault_hover_s``, then hold.
* Link lost (explicit, ``connected=False`` or no state for ``link_timeout_s``) → NONE.
* Goal reached (distance along the engage heading) → zero velocity, then hold or land.
* Abort (from telemetry, only if enabled there) → stop, hold, and never engage again.
* A policy velocity is only ever commanded in ENGAGED with the vehicle in OFFBOARD.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar

from flightd.config import Config
from flightd.control import (
    ZERO,
    Velocity,
    altitude_hold_up,
    inside_box,
    limit_acceleration,
    limit_speed,
    point_in_polygon,
    to_engage_frame,
)
from flightd.vehicle_state import VehicleState

OFFBOARD = "OFFBOARD"


# ---------------------------------------------------------------------------- events
@dataclass(frozen=True)
class _Alarm:
    """An event that carries a reason for humans (``DEFAULT`` when none is given)."""

    t: float
    reason: str = ""
    DEFAULT: ClassVar[str] = ""

    def __post_init__(self) -> None:
        if not self.reason:
            object.__setattr__(self, "reason", self.DEFAULT)


class LinkLost(_Alarm):
    DEFAULT = "vehicle link lost"


class LidarFault(_Alarm):
    DEFAULT = "LiDAR driver fault"


class PolicyFailure(_Alarm):
    DEFAULT = "policy failure"


class AbortRequest(_Alarm):
    DEFAULT = "abort requested"


@dataclass(frozen=True)
class LidarRevolution:
    t: float


@dataclass(frozen=True)
class PolicyOutput:
    """The policy's velocity in body FLU, m/s (already multiplied by the action scale)."""

    t: float
    forward: float
    left: float


@dataclass(frozen=True)
class Tick:
    t: float


Event = (VehicleState | LinkLost | LidarRevolution | LidarFault | PolicyOutput
         | PolicyFailure | AbortRequest | Tick)


# ---------------------------------------------------------------------------- outputs
class State(str, enum.Enum):
    IDLE = "idle"  # no link, or not armed and in the air: nothing to do
    STANDBY = "standby"  # armed, in the air: hover stream, waiting to engage
    ENGAGING = "engaging"  # auto: OFFBOARD requested, waiting for it
    ENGAGED = "engaged"  # the policy flies
    STOPPING = "stopping"  # zero velocity before the mode request
    HANDING_BACK = "handing_back"  # mode requested, still in OFFBOARD: zero velocity
    LOCKED_OUT = "locked_out"  # auto after a disengagement, or after abort: never again


class Command(str, enum.Enum):
    NONE = "none"  # send nothing (stop commanding)
    HOVER = "hover"  # zero-velocity setpoint stream
    POLICY = "policy"  # the (limited) policy velocity


class Request(str, enum.Enum):
    START_OFFBOARD = "start_offboard"
    HOLD = "hold"
    LAND = "land"
    RETURN = "return"


#: Transition kinds that are safety events (the rest are the normal course of a flight:
#: standby, engaged, request, handed_back, landed).
SAFETY_KINDS = frozenset({
    "rc_override", "unexpected_offboard", "link_lost", "lidar_stale", "lidar_fault",
    "policy_failure", "unhealthy", "geofence_breach", "goal_reached", "abort",
})

_ACTIONS = {"hold": Request.HOLD, "land": Request.LAND, "return": Request.RETURN}


@dataclass(frozen=True)
class Transition:
    """One event of the supervisor's log: a state change or a notable decision."""

    t: float
    kind: str  # machine-readable: engaged, rc_override, geofence_breach, lidar_stale, ...
    old: State
    new: State
    reason: str  # for humans

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": self.kind, "from": self.old.value, "to": self.new.value,
                "reason": self.reason}


@dataclass(frozen=True)
class Decision:
    state: State
    command: Command
    velocity: Velocity | None  # body FLU; None with Command.NONE
    request: Request | None = None
    events: tuple[Transition, ...] = ()


# ---------------------------------------------------------------------------- the table
class Trigger(str, enum.Enum):
    """What the supervisor has found out; the table says what each means in each state."""

    FLYING = "flying"  # armed and in the air
    LANDED = "landed"  # disarmed or on the ground
    OFFBOARD_SWITCH = "offboard_switch"  # OFFBOARD we may fly: the pilot's switch, our request
    OFFBOARD_FOUND = "offboard_found"  # OFFBOARD nobody we know selected
    MODE_LEFT = "mode_left"  # the flight mode left OFFBOARD
    LINK_DOWN = "link_down"
    FAULT = "fault"  # LiDAR stale or faulty, policy failure
    ABORT = "abort"
    BREACH = "breach"  # outside the geofence less its margin
    GOAL = "goal"
    STOP_DONE = "stop_done"  # the zero-velocity time before the mode request is over
    AUTO_READY = "auto_ready"  # auto: take-off finished, everything healthy, stream long enough


@dataclass(frozen=True)
class Rule:
    """One cell of the table. ``effect``: ``go`` (to ``to``), ``stop`` (zero velocity for the
    ``hold`` time of ``cfg.safety``, then ``action``), ``disengage`` (control is gone: locked
    out, standby or idle), ``note`` (an event, no state change), ``engage``, ``hand_back``
    (hover and request hold), ``divert`` (the pending action becomes the breach action),
    ``request`` (request the pending action). ``kind`` and ``reason`` (a template) replace the
    trigger's; ``say`` is appended to the reason."""

    effect: str
    to: State | None = None
    kind: str = ""
    reason: str = ""
    say: str = ""
    hold: str = ""
    action: str = ""  # hold, or the config's "breach" / "goal" action


_NEVER_AGAIN = "; will not take control again"
_IN_CONTROL = (State.ENGAGED, State.STOPPING, State.HANDING_BACK)
_FLYING_STATES = (State.STANDBY, State.ENGAGING, *_IN_CONTROL)


def transition_table(auto: bool) -> dict[tuple[State, Trigger], Rule]:
    """Every state change of the supervisor, for ``pilot`` or ``auto`` engagement."""
    T, S = Trigger, State
    table = {
        (S.IDLE, T.FLYING): Rule("go", S.STANDBY, "standby",
                                 "armed and in the air: streaming hover setpoints"
                                 + ("" if auto else "; waiting for the pilot to select OFFBOARD")),
        (S.STANDBY, T.OFFBOARD_SWITCH): Rule("engage"),
        (S.ENGAGING, T.OFFBOARD_SWITCH): Rule("engage"),
        (S.ENGAGING, T.OFFBOARD_FOUND): Rule("engage"),
        (S.STANDBY, T.OFFBOARD_FOUND): Rule("hand_back", S.HANDING_BACK, "unexpected_offboard",
                                            say="; hover, request hold"),
        (S.ENGAGED, T.FAULT): Rule("stop", hold="fault_hover_s", action="hold"),
        (S.ENGAGING, T.FAULT): Rule("go", S.STANDBY, say="; not engaging"),
        (S.ENGAGED, T.ABORT): Rule("stop", hold="stop_s", action="hold"),
        (S.ENGAGED, T.BREACH): Rule("stop", kind="geofence_breach", reason="geofence breach: {why}",
                                    hold="stop_s", action="breach"),
        (S.STOPPING, T.BREACH): Rule("divert"),
        (S.HANDING_BACK, T.BREACH): Rule("divert"),
        (S.ENGAGED, T.GOAL): Rule("stop", kind="goal_reached", hold="stop_s", action="goal"),
        (S.STOPPING, T.STOP_DONE): Rule("request", S.HANDING_BACK, "request",
                                        "requesting {pending}"),
        (S.HANDING_BACK, T.MODE_LEFT): Rule("disengage", kind="handed_back",
                                            reason="vehicle in {mode} after our {pending}"),
    }
    for st in (S.ENGAGED, S.STOPPING):
        table[st, T.MODE_LEFT] = Rule("disengage", kind="rc_override",
                                      reason="flight mode left OFFBOARD (now {mode}): "
                                             "pilot or PX4 took over")
    for st in _FLYING_STATES:
        table[st, T.LANDED] = Rule("go", S.IDLE, "landed", "vehicle disarmed or on the ground")
    for st in (S.IDLE, S.STANDBY, S.ENGAGING, *_IN_CONTROL):
        to = S.LOCKED_OUT if auto and st in _IN_CONTROL else S.IDLE
        table[st, T.LINK_DOWN] = Rule("go", to, "link_lost", say="; stopped commanding")
    for st in (S.IDLE, S.STANDBY, S.ENGAGING):
        table[st, T.ABORT] = Rule("go", S.LOCKED_OUT, say="; will not take control")
    for st in (S.STOPPING, S.HANDING_BACK, S.LOCKED_OUT):
        table[st, T.ABORT] = Rule("note")
    if auto:
        table[S.STANDBY, T.AUTO_READY] = Rule(
            "request", S.ENGAGING, "request",
            "auto engagement: take-off finished, altitude {alt:.1f} m steady; requesting OFFBOARD")
        for st in _IN_CONTROL:
            table[st, T.MODE_LEFT] = replace(table[st, T.MODE_LEFT], to=S.LOCKED_OUT,
                                             say=_NEVER_AGAIN)
    return table


# ---------------------------------------------------------------------------- supervisor
#: Before the first state: never heard from, at the origin (so the geometry stays finite).
_NO_VEHICLE = VehicleState(t=-math.inf, north_m=0.0, east_m=0.0, down_m=0.0, yaw_deg=0.0, vd=0.0)


@dataclass
class _Status:
    """Everything the supervisor remembers between events."""

    state: State = State.IDLE
    vehicle: VehicleState = _NO_VEHICLE
    link_up: bool = False
    last_rev_t: float = -math.inf
    lidar_fault: str | None = None
    policy_failure: str | None = None
    aborted: str | None = None
    standby_since: float = 0.0
    settled_since: float | None = None  # take-off finished and altitude steady since then
    # engagement
    origin: tuple[float, float] = (0.0, 0.0)
    heading_deg: float = 0.0
    desired: tuple[float, float] | None = None
    cmd: tuple[float, float] = (0.0, 0.0)
    last_cmd_t: float | None = None
    # stopping / handing back
    stop_until: float = 0.0
    pending: Request | None = None
    pending_kind: str = ""
    last_request_t: float = -math.inf


class Supervisor:
    """Feed it events with :meth:`handle`; act on the returned :class:`Decision`.

    State changes happen only in :meth:`_fire`, by :func:`transition_table`; the rest of the
    class finds out which :class:`Trigger` an event or the passing time amounts to."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.auto = cfg.vehicle.engagement == "auto"
        self.table = transition_table(self.auto)
        self.s = _Status()

    # ------------------------------------------------------------------ public
    @property
    def state(self) -> State:
        return self.s.state

    def handle(self, event: Event) -> Decision:
        """Apply one event and return what to do now. ``event.t`` must not go backwards."""
        ev: list[Transition] = []
        request: Request | None = None
        s = self.s
        t = event.t

        if isinstance(event, VehicleState):
            request = self._on_vehicle(event, ev)
        elif isinstance(event, LinkLost):
            self._link_down(t, event.reason, ev)
        elif isinstance(event, LidarRevolution):
            s.last_rev_t = t
            s.lidar_fault = None  # the driver recovered: revolutions flow again
        elif isinstance(event, LidarFault):
            s.lidar_fault = event.reason
            self._fire(t, Trigger.FAULT, "lidar_fault", event.reason, ev)
        elif isinstance(event, PolicyFailure):
            s.policy_failure = event.reason
            self._fire(t, Trigger.FAULT, "policy_failure", event.reason, ev)
        elif isinstance(event, PolicyOutput):
            if not (math.isfinite(event.forward) and math.isfinite(event.left)):
                s.policy_failure = f"policy output not finite: ({event.forward}, {event.left})"
                self._fire(t, Trigger.FAULT, "policy_failure", s.policy_failure, ev)
            else:
                s.policy_failure = None
                s.desired = (float(event.forward), float(event.left))
        elif isinstance(event, AbortRequest):
            first = s.aborted is None
            s.aborted = event.reason
            if first or self.table.get((s.state, Trigger.ABORT), Rule("")).effect != "note":
                self._fire(t, Trigger.ABORT, "abort", event.reason, ev)
        elif not isinstance(event, Tick):
            raise TypeError(f"not a supervisor event: {event!r}")

        # timers, checked on every event
        if s.link_up and t - s.vehicle.t > self.cfg.vehicle.link_timeout_s:
            self._link_down(t, f"no vehicle state for {t - s.vehicle.t:.2f} s", ev)
        age = t - s.last_rev_t
        if age > self.cfg.lidar.stale_timeout_s:
            self._fire(t, Trigger.FAULT, "lidar_stale", f"no LiDAR revolution for {age:.2f} s", ev)
        self._check_mission(t, ev)
        request = self._timers(t, ev) or request
        return self._decide(t, request, ev)

    # ------------------------------------------------------------------ transitions
    def _fire(self, t: float, trigger: Trigger, kind: str, reason: str, ev: list[Transition],
              **ctx: Any) -> Request | None:
        """Apply the table's rule for ``trigger`` in the current state (none: nothing happens);
        return the mode request it makes now, if any."""
        s = self.s
        rule = self.table.get((s.state, trigger))
        if rule is None:
            return None
        kind = rule.kind or kind
        ctx.setdefault("pending", s.pending.value if s.pending else "request")
        reason = (rule.reason.format(**ctx) if rule.reason else reason) + rule.say
        if rule.effect == "go":
            self._go(t, rule.to, kind, reason, ev)
        elif rule.effect == "note":
            ev.append(Transition(t, kind, s.state, s.state, reason))
        elif rule.effect == "stop":
            action = (self.cfg.geofence.breach_action if rule.action == "breach"
                      else self.cfg.goal.action if rule.action == "goal" else rule.action)
            self._stop(t, kind, reason, getattr(self.cfg.safety, rule.hold), _ACTIONS[action], ev)
        elif rule.effect == "disengage":
            s.pending = None
            to = rule.to
            if to is None and s.aborted:
                to, reason = State.LOCKED_OUT, reason + _NEVER_AGAIN
            elif to is None:
                flying = s.vehicle.armed and s.vehicle.in_air and s.link_up
                to = State.STANDBY if flying else State.IDLE
            self._go(t, to, kind, reason, ev)
        elif rule.effect == "engage":
            self._engage(t, ev)
        elif rule.effect == "hand_back":
            s.stop_until = t
            s.pending = Request.HOLD
            s.pending_kind = kind
            s.last_request_t = t
            self._go(t, rule.to, kind, reason, ev)
            return Request.HOLD
        elif rule.effect == "divert":
            s.pending = _ACTIONS[self.cfg.geofence.breach_action]
            s.pending_kind = "geofence_breach"
            ev.append(Transition(t, "geofence_breach", s.state, s.state,
                                 f"geofence breach while stopping: {ctx['why']}; "
                                 f"action is now {s.pending.value}"))
            if s.state == State.HANDING_BACK:
                s.last_request_t = t
                return s.pending
        elif rule.effect == "request":
            request = s.pending if trigger == Trigger.STOP_DONE else Request.START_OFFBOARD
            s.last_request_t = t
            self._go(t, rule.to, kind, reason, ev)
            return request
        else:
            raise AssertionError(f"unknown rule effect {rule.effect!r}")
        return None

    def _go(self, t: float, new: State, kind: str, reason: str, ev: list[Transition]) -> None:
        ev.append(Transition(t, kind, self.s.state, new, reason))
        self.s.state = new
        if new == State.STANDBY:
            self.s.standby_since = t

    def _link_down(self, t: float, reason: str, ev: list[Transition]) -> None:
        s = self.s
        was_up, s.link_up = s.link_up, False
        if (s.state, Trigger.LINK_DOWN) not in self.table or (not was_up and s.state == State.IDLE):
            return  # nothing to stop: no new event
        s.vehicle = replace(s.vehicle, connected=False)
        s.pending = None
        self._fire(t, Trigger.LINK_DOWN, "link_lost", reason, ev)

    def _stop(self, t: float, kind: str, reason: str, hold_s: float, action: Request,
              ev: list[Transition]) -> None:
        """Zero velocity now; request ``action`` after ``hold_s``."""
        s = self.s
        s.stop_until = t + hold_s
        s.pending = action
        s.pending_kind = kind
        s.desired = None
        s.cmd = (0.0, 0.0)
        self._go(t, State.STOPPING, kind, f"{reason}; zero velocity, then {action.value}", ev)

    # ------------------------------------------------------------------ vehicle updates
    def _on_vehicle(self, u: VehicleState, ev: list[Transition]) -> Request | None:
        s = self.s
        t = u.t
        prev_mode = s.vehicle.flight_mode if s.link_up else None
        if not u.connected:
            s.vehicle = replace(s.vehicle, t=t)
            self._link_down(t, "vehicle reports link down", ev)
            return None
        s.vehicle = u
        self._track_settle(u)
        restored = not s.link_up
        s.link_up = True
        flying = u.armed and u.in_air
        in_offboard = u.flight_mode == OFFBOARD
        if s.state in _IN_CONTROL:
            if not in_offboard:
                self._fire(t, Trigger.MODE_LEFT, "", "", ev, mode=u.flight_mode)
            elif not flying:
                self._fire(t, Trigger.LANDED, "", "", ev)
            return None
        if not flying:
            self._fire(t, Trigger.LANDED, "", "", ev)
            return None
        self._fire(t, Trigger.FLYING, "", "", ev)
        if not in_offboard:
            return None
        edge = (s.state == State.STANDBY and not self.auto and prev_mode is not None
                and prev_mode != OFFBOARD and not restored)
        early = t - s.standby_since < self.cfg.safety.pilot_switch_after_s
        if edge and not early:
            return self._fire(t, Trigger.OFFBOARD_SWITCH, "", "", ev)
        # OFFBOARD that we did not see being selected (start-up, link restored, or auto
        # without our request), or PX4 returning to OFFBOARD by itself as our hover stream
        # clears its offboard-loss failsafe: hover and hand back rather than fly
        why = ("vehicle entered OFFBOARD within "
               f"{self.cfg.safety.pilot_switch_after_s:g} s of our hover stream starting "
               "(PX4 returning to OFFBOARD as its failsafe clears, not a pilot's switch)"
               if edge else "vehicle is in OFFBOARD without an engagement we saw")
        return self._fire(t, Trigger.OFFBOARD_FOUND, "unexpected_offboard", why, ev)

    def _track_settle(self, u: VehicleState) -> None:
        """When did the take-off finish and the altitude become steady inside the band?"""
        s, g, sc = self.s, self.cfg.geofence, self.cfg.safety
        alt = -u.down_m
        settled = (
            u.armed and u.in_air and u.flight_mode != "TAKEOFF"
            and u.landed_state not in ("TAKING_OFF", "LANDING", "ON_GROUND")
            and math.isfinite(alt) and math.isfinite(u.vd)
            and g.min_altitude_m + g.margin_m <= alt <= g.max_altitude_m - g.margin_m
            and abs(u.vd) <= sc.settle_vertical_speed_m_s
        )
        if not settled:
            s.settled_since = None
        elif s.settled_since is None:
            s.settled_since = u.t

    def settled(self, t: float) -> bool:
        """Take-off finished and the altitude steady in the band for ``takeoff_settle_s``."""
        since = self.s.settled_since
        return since is not None and t - since >= self.cfg.safety.takeoff_settle_s

    def _engage(self, t: float, ev: list[Transition]) -> None:
        s = self.s
        v = s.vehicle
        refuse = None
        if s.aborted:
            refuse = ("abort", f"engagement refused: {s.aborted}")
        elif t - s.last_rev_t > self.cfg.lidar.stale_timeout_s:
            refuse = ("lidar_stale", "engagement refused: no fresh LiDAR revolution")
        elif s.lidar_fault:
            refuse = ("lidar_fault", f"engagement refused: {s.lidar_fault}")
        elif s.policy_failure:
            refuse = ("policy_failure", f"engagement refused: {s.policy_failure}")
        elif not v.health_ok:
            refuse = ("unhealthy", "engagement refused: vehicle health not ok")
        s.origin = (v.north_m, v.east_m)
        s.heading_deg = v.yaw_deg
        s.desired = None
        s.cmd = (0.0, 0.0)
        s.last_cmd_t = None
        if refuse:
            self._go(t, State.ENGAGED, "engaged", "OFFBOARD selected", ev)
            self._stop(t, refuse[0], refuse[1], self.cfg.safety.fault_hover_s, Request.HOLD, ev)
            return
        self._go(t, State.ENGAGED, "engaged",
                 f"OFFBOARD: policy in control at N {v.north_m:.1f} E {v.east_m:.1f}, "
                 f"heading {v.yaw_deg:.0f}°", ev)
        self._check_mission(t, ev)

    # ------------------------------------------------------------------ mission checks
    def breach(self) -> str | None:
        """Why the current position is outside the fence (shrunk by its margin), or None."""
        s, g = self.s, self.cfg.geofence
        p = to_engage_frame(s.vehicle.north_m, s.vehicle.east_m, s.origin, s.heading_deg)
        alt = -s.vehicle.down_m
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(alt)):
            return "vehicle position unknown (not finite)"
        if g.shape == "box":
            inside = inside_box(p, (g.forward_min_m, g.forward_max_m),
                                (g.left_min_m, g.left_max_m), g.margin_m)
        else:
            inside = point_in_polygon(p, g.polygon, g.margin_m)
        if not inside:
            return (f"position forward {p[0]:.1f} m, left {p[1]:.1f} m is outside the "
                    f"{g.shape} fence less its {g.margin_m} m margin")
        if not (g.min_altitude_m + g.margin_m <= alt <= g.max_altitude_m - g.margin_m):
            return (f"altitude {alt:.1f} m is outside [{g.min_altitude_m}, "
                    f"{g.max_altitude_m}] m less its {g.margin_m} m margin")
        return None

    def distance_along(self) -> float:
        """Distance flown along the engage heading since engagement (m)."""
        s = self.s
        return to_engage_frame(s.vehicle.north_m, s.vehicle.east_m, s.origin, s.heading_deg)[0]

    def _check_mission(self, t: float, ev: list[Transition]) -> None:
        """The geofence (it always wins over a goal, fault or abort action), then the goal."""
        s = self.s
        if s.state not in _IN_CONTROL:
            return
        why = self.breach()
        if why is not None:
            if s.pending_kind not in ("geofence_breach", "unexpected_offboard") or (
                    s.state == State.ENGAGED):
                self._fire(t, Trigger.BREACH, "geofence_breach", "", ev, why=why)
            return
        goal = self.cfg.goal
        if goal.distance_m > 0 and s.state == State.ENGAGED:
            d = self.distance_along()
            if d >= goal.distance_m:
                self._fire(t, Trigger.GOAL, "goal_reached",
                           f"goal reached: {d:.1f} m along the engage heading", ev)

    # ------------------------------------------------------------------ timers
    def _timers(self, t: float, ev: list[Transition]) -> Request | None:
        s = self.s
        retry = self.cfg.safety.request_retry_s
        if s.state == State.STOPPING and t >= s.stop_until and s.pending is not None:
            return self._fire(t, Trigger.STOP_DONE, "request", "", ev)
        if s.state == State.HANDING_BACK and s.pending and t - s.last_request_t >= retry:
            s.last_request_t = t
            return s.pending
        if (s.state == State.STANDBY and s.link_up
                and t - s.standby_since >= self.cfg.safety.offboard_stream_s
                and self.settled(t) and s.vehicle.health_ok
                and t - s.last_rev_t <= self.cfg.lidar.stale_timeout_s
                and not s.lidar_fault and not s.policy_failure and not s.aborted):
            return self._fire(t, Trigger.AUTO_READY, "request", "", ev, alt=-s.vehicle.down_m)
        if s.state == State.ENGAGING and t - s.last_request_t >= 2 * retry:
            s.last_request_t = t
            return Request.START_OFFBOARD
        return None

    # ------------------------------------------------------------------ output
    def _decide(self, t: float, request: Request | None, ev: list[Transition]) -> Decision:
        s = self.s
        st = s.state
        if st in (State.IDLE, State.LOCKED_OUT) or not s.link_up:
            return Decision(st, Command.NONE, None, None, tuple(ev))
        if st in (State.STANDBY, State.ENGAGING, State.STOPPING, State.HANDING_BACK):
            return Decision(st, Command.HOVER, ZERO, request, tuple(ev))
        # ENGAGED (and by construction in OFFBOARD, link up, armed, in air, inside the fence)
        if s.desired is None:
            s.last_cmd_t = t
            return Decision(st, Command.HOVER, ZERO, request, tuple(ev))
        vc = self.cfg.vehicle
        want = limit_speed(s.desired[0], s.desired[1], vc.max_speed_m_s)
        dt = 0.0 if s.last_cmd_t is None else min(0.5, max(0.0, t - s.last_cmd_t))
        s.cmd = limit_acceleration(want, s.cmd, dt, vc.acc_limit_m_s2)
        s.last_cmd_t = t
        up = altitude_hold_up(-s.vehicle.down_m, vc.target_altitude_m, vc.altitude_gain_per_s,
                              vc.max_vertical_speed_m_s)
        return Decision(st, Command.POLICY, Velocity(s.cmd[0], s.cmd[1], up, 0.0), request,
                        tuple(ev))

    # ------------------------------------------------------------------ introspection
    def snapshot(self) -> dict[str, Any]:
        """A JSON-friendly view for telemetry and the status line."""
        s = self.s
        return {
            "state": s.state.value, "engagement": self.cfg.vehicle.engagement,
            "flight_mode": s.vehicle.flight_mode, "link_up": s.link_up,
            "distance_m": self.distance_along() if s.state != State.IDLE else 0.0,
            "pending": s.pending.value if s.pending else None, "aborted": s.aborted,
        }
