"""The safety supervisor: unit tests of each transition, then stateful property tests."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from flightd.config import defaults as shipped_defaults
from flightd.config import with_overrides
from flightd.control import (
    altitude_hold_up,
    inside_box,
    limit_acceleration,
    limit_speed,
    point_in_polygon,
    to_engage_frame,
)
from flightd.safety import (
    AbortRequest,
    Command,
    LidarFault,
    LidarRevolution,
    LinkLost,
    PolicyFailure,
    PolicyOutput,
    Request,
    State,
    Supervisor,
    Tick,
)
from flightd.vehicle_state import VehicleState, at_origin

ALT = 2.0  # default target altitude


def defaults():
    """The shipped config with the pilot-switch window at 0, so the tests below see each
    rule alone (the window has its own tests)."""
    return with_overrides(shipped_defaults(), safety={"pilot_switch_after_s": 0.0})


def test_an_offboard_right_after_the_hover_stream_starts_is_pxs_own_not_the_pilots() -> None:
    # a restarted daemon (or a restored link): its hover stream clears PX4's offboard-loss
    # failsafe and PX4 returns to the OFFBOARD the pilot had chosen; flightd sees POSCTL,
    # then OFFBOARD one heartbeat later. That must not engage the policy.
    sup = Supervisor(shipped_defaults())
    sup.handle(LidarRevolution(0.0))
    sup.handle(fly(0.0, "POSCTL"))  # standby: the hover stream starts
    d = sup.handle(fly(1.0, "OFFBOARD"))
    assert d.state == State.HANDING_BACK and d.request == Request.HOLD
    assert kinds(d) == ["unexpected_offboard"] and "failsafe" in d.events[0].reason
    # later, a real pilot switch (after PX4 went to HOLD and standby resumed) engages
    sup.handle(fly(1.5, "HOLD"))
    for t in (2.0, 2.5, 3.0, 3.5):
        sup.handle(LidarRevolution(t))
        sup.handle(fly(t, "HOLD"))
    assert sup.state == State.STANDBY
    sup.handle(LidarRevolution(3.9))
    assert sup.handle(fly(4.0, "OFFBOARD")).state == State.ENGAGED


def fly(t: float, mode: str = "POSCTL", **kw) -> VehicleState:
    base = {"armed": True, "in_air": True, "down_m": -ALT, "health_ok": True}
    base.update(kw)
    return update(t=t, flight_mode=mode, **base)


def update(t: float, **kw) -> VehicleState:
    """A vehicle state: link up, healthy, at the origin, unless ``kw`` says otherwise."""
    return at_origin(t, **kw)


def engaged(cfg=None, **kw) -> tuple[Supervisor, float]:
    """A pilot-mode supervisor the pilot has just engaged at t = 1.0."""
    sup = Supervisor(cfg or defaults())
    sup.handle(LidarRevolution(0.9))
    sup.handle(fly(0.95, **kw))
    d = sup.handle(fly(1.0, "OFFBOARD", **kw))
    assert d.state == State.ENGAGED, d
    return sup, 1.0


def kinds(d) -> list[str]:
    return [e.kind for e in d.events]


# ----------------------------------------------------------------------------- control
def test_limit_speed_keeps_direction() -> None:
    f, left = limit_speed(3.0, 4.0, 1.0)
    assert math.isclose(math.hypot(f, left), 1.0) and math.isclose(f / left, 0.75)
    assert limit_speed(0.3, 0.4, 1.0) == (0.3, 0.4)


def test_limit_acceleration_is_a_vector_limit() -> None:
    out = limit_acceleration((1.0, 1.0), (0.0, 0.0), 0.1, 0.6)
    assert math.isclose(math.hypot(*out), 0.06)
    assert limit_acceleration((0.01, 0.0), (0.0, 0.0), 0.1, 0.6) == (0.01, 0.0)


def test_altitude_hold_clips_and_signs() -> None:
    assert altitude_hold_up(1.0, 2.0, 1.0, 0.5) == 0.5  # too low → climb, clipped
    assert altitude_hold_up(2.2, 2.0, 1.0, 0.5) == pytest.approx(-0.2)
    assert altitude_hold_up(float("nan"), 2.0, 1.0, 0.5) == 0.0


def test_engage_frame_axes() -> None:
    # heading east (90°): moving east is forward, moving north is left (CCW of east)
    assert to_engage_frame(0.0, 3.0, (0.0, 0.0), 90.0) == pytest.approx((3.0, 0.0))
    assert to_engage_frame(2.0, 0.0, (0.0, 0.0), 90.0) == pytest.approx((0.0, 2.0))
    assert to_engage_frame(11.0, 5.0, (10.0, 5.0), 0.0) == pytest.approx((1.0, 0.0))


def test_fence_shapes_with_margin() -> None:
    assert inside_box((0.0, 0.0), (-5, 60), (-10, 10), 1.0)
    assert not inside_box((59.5, 0.0), (-5, 60), (-10, 10), 1.0)
    square = [(-5, -5), (5, -5), (5, 5), (-5, 5)]
    assert point_in_polygon((0, 0), square, 1.0)
    assert point_in_polygon((4.5, 0), square, 0.0)
    assert not point_in_polygon((4.5, 0), square, 1.0)
    assert not point_in_polygon((6, 0), square)


# ----------------------------------------------------------------------------- pilot mode
def test_idle_until_armed_and_in_air_then_hover_stream() -> None:
    sup = Supervisor(defaults())
    d = sup.handle(update(t=0.0, armed=False, in_air=False, flight_mode="POSCTL"))
    assert d.state == State.IDLE and d.command == Command.NONE and d.velocity is None
    d = sup.handle(fly(0.1))
    assert d.state == State.STANDBY and d.command == Command.HOVER and d.velocity.is_zero()
    assert kinds(d) == ["standby"]
    # pilot mode never asks for OFFBOARD, however long it streams
    for i in range(50):
        sup.handle(LidarRevolution(0.2 + i * 0.1))
        d = sup.handle(fly(0.2 + i * 0.1))
        assert d.request is None and d.command == Command.HOVER


def test_pilot_switch_to_offboard_engages_and_policy_flies() -> None:
    sup, t = engaged()
    d = sup.handle(PolicyOutput(t + 0.1, 0.8, 0.0))
    assert d.command == Command.POLICY
    assert d.velocity.forward == pytest.approx(0.6 * 0.1)  # acceleration-limited from rest
    assert d.velocity.up == pytest.approx(0.0)  # at target altitude


def test_vehicle_already_in_offboard_is_handed_back_not_flown() -> None:
    sup = Supervisor(defaults())
    sup.handle(LidarRevolution(0.0))
    d = sup.handle(fly(0.0, "OFFBOARD"))
    assert d.state == State.HANDING_BACK and d.request == Request.HOLD
    assert d.command == Command.HOVER
    d = sup.handle(PolicyOutput(0.05, 1.0, 0.0))
    assert d.command == Command.HOVER


def test_rc_override_stops_policy_and_needs_new_switch() -> None:
    sup, t = engaged()
    sup.handle(PolicyOutput(t + 0.1, 0.8, 0.0))
    d = sup.handle(fly(t + 0.2, "POSCTL"))
    assert "rc_override" in kinds(d) and d.state == State.STANDBY
    assert d.command != Command.POLICY
    for i in range(10):  # policy keeps talking, pilot stays in POSCTL: no policy command
        tt = t + 0.3 + i * 0.1
        sup.handle(LidarRevolution(tt))
        assert sup.handle(PolicyOutput(tt, 1.0, 0.0)).command == Command.HOVER
        assert sup.handle(fly(tt, "POSCTL")).command == Command.HOVER
    d = sup.handle(fly(t + 1.4, "OFFBOARD"))
    assert d.state == State.ENGAGED and "engaged" in kinds(d)
    assert sup.handle(PolicyOutput(t + 1.45, 1.0, 0.0)).command == Command.POLICY


def test_engagement_refused_without_fresh_lidar() -> None:
    sup = Supervisor(defaults())
    sup.handle(fly(0.0))
    d = sup.handle(fly(1.0, "OFFBOARD"))
    assert d.state == State.STOPPING and "lidar_stale" in kinds(d)
    assert sup.handle(PolicyOutput(1.05, 1.0, 0.0)).command == Command.HOVER


# ----------------------------------------------------------------------------- auto mode
def auto_cfg(**safety):
    """Auto engagement; the take-off settle time is 0 unless given, so these tests see the
    streaming rule alone (the settle rule has its own tests below)."""
    return with_overrides(defaults(), vehicle={"engagement": "auto"},
                          safety={"takeoff_settle_s": 0.0, **safety})


def _auto_standby(sup: Supervisor, t: float, **kw):
    """A revolution and a vehicle state at ``t``; the vehicle's decision, carrying the
    revolution's request if that one made it (timers run on every event)."""
    first = sup.handle(LidarRevolution(t))
    d = sup.handle(fly(t, **kw))
    return replace(d, request=first.request or d.request)


def test_auto_waits_while_px4_is_still_taking_off() -> None:
    # PX4 says "in air" at take-off detection, 0.2 m up: AUTO.TAKEOFF and landed state
    # TAKING_OFF must hold engagement back however long the stream has run
    sup = Supervisor(auto_cfg(takeoff_settle_s=2.0))
    for i in range(60):
        t = i * 0.1
        d = _auto_standby(sup, t, mode="TAKEOFF", landed_state="TAKING_OFF", down_m=-0.2 - t / 4,
                          vd=-0.4)
        assert d.request is None and d.state == State.STANDBY, (t, d)
    # take-off done: LOITER at 2 m, steady. Engagement 2 s later, not before.
    requests = []
    for i in range(60, 100):
        t = i * 0.1
        d = _auto_standby(sup, t, mode="HOLD", landed_state="IN_AIR", vd=0.05)
        if d.request == Request.START_OFFBOARD:
            requests.append(t)
    assert requests and requests[0] == pytest.approx(8.0, abs=0.11), requests
    assert sup.state == State.ENGAGING


@pytest.mark.parametrize("bad", [
    {"down_m": -0.8},  # below the band's floor (1 m) + margin (1 m)
    {"down_m": -4.5},  # above its ceiling (5 m) − margin
    {"vd": -0.6},  # still climbing
    {"landed_state": "TAKING_OFF"},
    {"mode": "TAKEOFF"},
    {"down_m": float("nan")},
])
def test_auto_never_engages_outside_the_band_or_while_climbing(bad) -> None:
    sup = Supervisor(auto_cfg(takeoff_settle_s=1.0))
    kw = {"mode": "HOLD", "landed_state": "IN_AIR", "vd": 0.0, **bad}
    for i in range(100):
        d = _auto_standby(sup, i * 0.1, **kw)
        assert d.request is None, (bad, d)
    assert sup.state == State.STANDBY


def test_auto_settle_restarts_when_the_altitude_moves_again() -> None:
    sup = Supervisor(auto_cfg(takeoff_settle_s=2.0))
    for i in range(15):  # 1.4 s steady ...
        assert _auto_standby(sup, i * 0.1, mode="HOLD", vd=0.0).request is None
    _auto_standby(sup, 1.5, mode="HOLD", vd=0.5)  # ... then a gust: not steady
    times = [i * 0.1 for i in range(16, 50)
             if _auto_standby(sup, i * 0.1, mode="HOLD", vd=0.0).request is not None]
    assert times and times[0] == pytest.approx(3.6, abs=0.11), times


def test_pilot_engagement_does_not_wait_for_the_settle() -> None:
    # the pilot's switch is the pilot's decision: engaged at once, as before
    cfg = with_overrides(defaults(), safety={"takeoff_settle_s": 5.0})
    sup = Supervisor(cfg)
    sup.handle(LidarRevolution(0.9))
    sup.handle(fly(0.95, landed_state="IN_AIR"))
    assert sup.handle(fly(1.0, "OFFBOARD", landed_state="IN_AIR")).state == State.ENGAGED


def test_auto_requests_offboard_after_streaming_then_locks_out_after_override() -> None:
    sup = Supervisor(auto_cfg())
    sup.handle(LidarRevolution(0.0))
    d = sup.handle(fly(0.0))
    assert d.state == State.STANDBY and d.request is None
    sup.handle(LidarRevolution(0.5))
    assert sup.handle(Tick(0.5)).request is None  # streaming for 1 s first (PX4 needs it)
    d = sup.handle(LidarRevolution(1.0))  # any event may carry a request: timers run on all
    assert d.request == Request.START_OFFBOARD and d.state == State.ENGAGING
    assert sup.handle(fly(1.0)).request is None
    assert sup.handle(Tick(1.05)).request is None  # asked once, retried only after 2 s
    d = sup.handle(fly(1.1, "OFFBOARD"))
    assert d.state == State.ENGAGED
    d = sup.handle(fly(1.2, "POSCTL"))
    assert d.state == State.LOCKED_OUT and d.command == Command.NONE
    for i in range(40):
        tt = 1.3 + i * 0.1
        sup.handle(LidarRevolution(tt))
        d = sup.handle(fly(tt, "OFFBOARD" if i % 2 else "POSCTL"))
        assert d.command == Command.NONE and d.request is None


def test_auto_does_not_request_when_unhealthy() -> None:
    sup = Supervisor(auto_cfg())
    for i in range(30):
        sup.handle(LidarRevolution(i * 0.1))
        d = sup.handle(fly(i * 0.1, health_ok=False))
        assert d.request is None


# ----------------------------------------------------------------------------- geofence
def test_geofence_breach_zero_then_hold_then_handed_back() -> None:
    sup, t = engaged()
    sup.handle(PolicyOutput(t + 0.05, 0.0, 1.0))
    d = sup.handle(fly(t + 0.1, "OFFBOARD", north_m=0.0, east_m=-9.5))  # heading N: west = left
    assert d.state == State.STOPPING and "geofence_breach" in kinds(d)
    assert d.command == Command.HOVER and d.velocity.is_zero()
    assert sup.handle(PolicyOutput(t + 0.2, 1.0, 1.0)).command == Command.HOVER
    d = sup.handle(Tick(t + 0.1 + 0.5))
    assert d.request == Request.HOLD and d.state == State.HANDING_BACK
    assert sup.handle(Tick(t + 0.7)).request is None
    sup.handle(fly(t + 1.0, "OFFBOARD", east_m=-9.5))  # PX4 did not switch yet
    assert sup.handle(Tick(t + 1.7)).request == Request.HOLD  # retried until answered
    d = sup.handle(fly(t + 1.8, "HOLD", east_m=-9.5))
    assert "handed_back" in kinds(d) and d.state == State.STANDBY


@pytest.mark.parametrize("action,request_", [("land", Request.LAND), ("return", Request.RETURN)])
def test_breach_action_configurable(action: str, request_: Request) -> None:
    cfg = with_overrides(defaults(), geofence={"breach_action": action})
    sup, t = engaged(cfg)
    sup.handle(fly(t + 0.1, "OFFBOARD", down_m=-4.5))  # above 5 - 1 m margin
    assert sup.handle(Tick(t + 0.7)).request == request_


def test_polygon_fence_in_engage_frame() -> None:
    poly = ((-2.0, -2.0), (10.0, -2.0), (10.0, 2.0), (-2.0, 2.0))
    cfg = with_overrides(defaults(), geofence={"shape": "polygon", "polygon": poly,
                                               "margin_m": 0.5}, goal={"distance_m": 0.0})
    sup, t = engaged(cfg, north_m=100.0, east_m=50.0, yaw_deg=90.0)  # engaged facing east
    d = sup.handle(fly(t + 0.1, "OFFBOARD", north_m=100.0, east_m=58.0, yaw_deg=90.0))
    assert d.state == State.ENGAGED  # 8 m forward: inside
    d = sup.handle(fly(t + 0.2, "OFFBOARD", north_m=100.0, east_m=59.8, yaw_deg=90.0))
    assert "geofence_breach" in kinds(d)


def test_geofence_wins_over_pending_goal_action() -> None:
    cfg = with_overrides(defaults(), goal={"distance_m": 5.0, "action": "land"})
    sup, t = engaged(cfg)
    d = sup.handle(fly(t + 0.1, "OFFBOARD", north_m=5.2))
    assert "goal_reached" in kinds(d)
    d = sup.handle(fly(t + 0.2, "OFFBOARD", north_m=5.2, east_m=-9.6))
    assert "geofence_breach" in kinds(d)
    assert sup.handle(Tick(t + 0.7)).request == Request.HOLD  # breach action, not goal's land


def test_goal_reached_lands() -> None:
    cfg = with_overrides(defaults(), goal={"distance_m": 5.0, "action": "land"})
    sup, t = engaged(cfg, yaw_deg=45.0)
    d = sup.handle(fly(t + 0.1, "OFFBOARD", north_m=3.6, east_m=3.6, yaw_deg=45.0))
    assert "goal_reached" in kinds(d) and d.velocity.is_zero()
    assert sup.handle(Tick(t + 0.6)).request == Request.LAND


# ----------------------------------------------------------------------------- faults
def test_stale_lidar_hovers_then_holds() -> None:
    sup, t = engaged()
    sup.handle(PolicyOutput(t, 0.5, 0.0))
    assert sup.handle(Tick(t - 0.1 + 0.3)).state == State.ENGAGED
    d = sup.handle(Tick(t + 0.25))  # last revolution at 0.9 → 0.35 s old
    assert "lidar_stale" in kinds(d) and d.command == Command.HOVER
    assert sup.handle(fly(t + 1.0, "OFFBOARD")).request is None
    assert sup.handle(Tick(t + 1.25)).request == Request.HOLD


@pytest.mark.parametrize("event,kind", [
    (LidarFault(1.1, "serial port gone"), "lidar_fault"),
    (PolicyFailure(1.1, "NaN in action"), "policy_failure"),
    (PolicyOutput(1.1, float("nan"), 0.0), "policy_failure"),
    (PolicyOutput(1.1, 0.0, float("inf")), "policy_failure"),
])
def test_faults_hover_then_hold(event, kind) -> None:
    sup, _ = engaged()
    d = sup.handle(event)
    assert kind in kinds(d) and d.command == Command.HOVER and d.velocity.is_zero()
    assert sup.handle(fly(1.5, "OFFBOARD")).request is None
    assert sup.handle(Tick(2.1)).request == Request.HOLD


@pytest.mark.parametrize("event", [
    LinkLost(1.1),
    update(t=1.1, connected=False),
    Tick(2.2),  # no vehicle state for > 1 s
])
def test_link_lost_stops_commanding(event) -> None:
    sup, _t = engaged()
    sup.handle(LidarRevolution(1.05))
    d = sup.handle(event)
    assert "link_lost" in kinds(d) and d.command == Command.NONE and d.velocity is None
    assert sup.handle(PolicyOutput(2.25, 1.0, 0.0)).command == Command.NONE


def test_link_restored_in_offboard_hands_back() -> None:
    sup, _t = engaged()
    sup.handle(LinkLost(1.1))
    sup.handle(LidarRevolution(1.2))
    d = sup.handle(fly(1.2, "OFFBOARD"))
    assert d.state == State.HANDING_BACK and d.request == Request.HOLD


def test_abort_stops_and_never_engages_again() -> None:
    sup, _t = engaged()
    d = sup.handle(AbortRequest(1.1, "operator abort"))
    assert "abort" in kinds(d) and d.velocity.is_zero()
    assert sup.handle(Tick(1.6)).request == Request.HOLD
    d = sup.handle(fly(1.7, "HOLD"))
    assert d.state == State.LOCKED_OUT
    sup.handle(LidarRevolution(1.8))
    assert sup.handle(fly(1.8, "OFFBOARD")).command == Command.NONE


def test_landing_in_offboard_goes_idle() -> None:
    sup, _t = engaged()
    d = sup.handle(update(t=1.1, armed=True, in_air=False, flight_mode="OFFBOARD"))
    assert d.state == State.IDLE and d.command == Command.NONE


def test_speed_and_acceleration_limits_and_altitude_hold() -> None:
    sup = Supervisor(defaults())  # engaging at 1.9 m, below min 1 m + margin 1 m: breach
    sup.handle(LidarRevolution(0.9))
    sup.handle(fly(0.95, down_m=-1.9))
    assert "geofence_breach" in kinds(sup.handle(fly(1.0, "OFFBOARD", down_m=-1.9)))
    sup, t = engaged(down_m=-2.6)
    speeds = []
    for i in range(1, 40):
        tt = t + i * 0.1
        sup.handle(LidarRevolution(tt))
        sup.handle(fly(tt, "OFFBOARD", down_m=-2.6))
        d = sup.handle(PolicyOutput(tt, 3.0, 3.0))
        assert d.command == Command.POLICY
        speeds.append(d.velocity.horizontal_speed)
        assert d.velocity.up == pytest.approx(-0.5)  # 0.6 m too high, clipped to max 0.5
    assert all(b - a <= 0.06 + 1e-9 for a, b in itertools.pairwise(speeds))
    assert max(speeds) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- properties
MODES = ["OFFBOARD", "POSCTL", "HOLD", "LAND", "ALTCTL", "RETURN_TO_LAUNCH"]
CONTROL = (State.ENGAGED, State.STOPPING, State.HANDING_BACK)
ENGAGED_SEEN = [0]  # policy commands seen by the property test (it must not be vacuous)


class SupervisorMachine(RuleBasedStateMachine):
    """Random event sequences; a simple model checks the supervisor's safety rules."""

    def __init__(self) -> None:
        super().__init__()
        self.t = 0.0

    @initialize(auto=st.booleans(), action=st.sampled_from(["hold", "land", "return"]))
    def setup(self, auto: bool, action: str) -> None:
        self.cfg = with_overrides(
            defaults(), vehicle={"engagement": "auto" if auto else "pilot"},
            geofence={"breach_action": action, "forward_max_m": 12.0, "left_min_m": -6.0,
                      "left_max_m": 6.0},
            goal={"distance_m": 9.0})
        self.auto = auto
        self.sup = Supervisor(self.cfg)
        self.link = False
        self.mode: str | None = None  # last mode reported over a live link
        self.flying = False
        self.pos = (0.0, 0.0, -ALT, 0.0)  # north, east, down, yaw
        self.last_rev = -math.inf
        self.may_engage = not auto  # pilot: needs a fresh switch into OFFBOARD
        self.ever_disengaged = False
        self.aborted = False
        self.origin = None
        self.last_policy = None  # (t, forward, left)
        self.decision = None

    # -- helpers
    def _step(self, dt: float) -> None:
        self.t += dt

    def _apply(self, event) -> None:
        before = self.sup.state
        d = self.sup.handle(event)
        self.decision = d
        for e in d.events:
            if e.kind == "engaged":
                self.origin = (self.pos[0], self.pos[1], self.pos[3])
        if before in CONTROL and d.state not in CONTROL:
            self.ever_disengaged = True
            self.may_engage = False  # override, hand-back, link loss, landing: needs a new switch
        ENGAGED_SEEN[0] += d.command == Command.POLICY
        self._check(d, before)

    def _breached(self) -> bool:
        g = self.cfg.geofence
        p = to_engage_frame(self.pos[0], self.pos[1], self.origin[:2], self.origin[2])
        alt = -self.pos[2]
        return not (inside_box(p, (g.forward_min_m, g.forward_max_m),
                               (g.left_min_m, g.left_max_m), g.margin_m)
                    and g.min_altitude_m + g.margin_m <= alt <= g.max_altitude_m - g.margin_m)

    def _check(self, d, before) -> None:
        in_offboard = self.link and self.mode == "OFFBOARD"
        if d.command == Command.POLICY:
            # never commands outside OFFBOARD, without link, or on the ground
            assert in_offboard and self.flying, (d, self.mode, self.link)
            assert d.state == State.ENGAGED
            # the pilot must have switched into OFFBOARD since any override (auto: never)
            assert self.may_engage
            assert not self.aborted
            assert not (self.auto and self.ever_disengaged)
            # the geofence always wins
            assert self.origin is not None and not self._breached()
            # stale LiDAR never flies
            assert self.t - self.last_rev <= self.cfg.lidar.stale_timeout_s
            v = d.velocity
            assert math.isfinite(v.forward) and math.isfinite(v.left) and math.isfinite(v.up)
            assert v.horizontal_speed <= self.cfg.vehicle.max_speed_m_s + 1e-9
            assert abs(v.up) <= self.cfg.vehicle.max_vertical_speed_m_s + 1e-9
        else:
            assert d.velocity is None or d.velocity.is_zero()
        if not self.link:
            assert d.command == Command.NONE
        if d.request == Request.START_OFFBOARD:
            assert self.auto and not self.ever_disengaged and not self.aborted
            assert self.flying and self.link

    # -- rules
    def _tick_unless_rare(self, dt: float, dice: int) -> bool:
        """Step ``dt``; unless ``dice`` is 0, just tick (so faults are rarer than normal
        flight and engagements happen) and say so."""
        self._step(dt)
        if dice:
            self._apply(Tick(self.t))
        return bool(dice)

    def _vehicle(self, dt, armed, in_air, mode, dn, de, down, yaw, health) -> None:
        self._step(dt)
        in_air = in_air and armed
        prev_mode = self.mode if self.link else None
        self.pos = (self.pos[0] + dn, self.pos[1] + de, down, yaw)
        if (not self.auto and mode == "OFFBOARD" and prev_mode is not None
                and prev_mode != "OFFBOARD"):
            self.may_engage = True
        if self.auto and self.sup.state == State.ENGAGING and mode == "OFFBOARD":
            self.may_engage = True
        self.link, self.mode, self.flying = True, mode, armed and in_air
        self.last_vehicle_t = self.t
        self._apply(update(t=self.t, armed=armed, in_air=in_air, flight_mode=mode,
                                  north_m=self.pos[0], east_m=self.pos[1], down_m=down,
                                  yaw_deg=yaw, health_ok=health))

    @rule(dt=st.floats(0.0, 0.4),
          armed=st.booleans(), in_air=st.booleans(), mode=st.sampled_from(MODES),
          dn=st.floats(-3, 3), de=st.floats(-3, 3), down=st.floats(-6, -0.5),
          yaw=st.floats(-180, 180), health=st.booleans())
    def vehicle_any(self, dt, armed, in_air, mode, dn, de, down, yaw, health) -> None:
        """Any vehicle state at all."""
        self._vehicle(dt, armed, in_air, mode, dn, de, down, yaw, health)

    @rule(dt=st.floats(0.0, 0.15), mode=st.sampled_from(["same", "same", "OFFBOARD", "POSCTL"]),
          dn=st.floats(-0.6, 0.6), de=st.floats(-0.6, 0.6), down=st.floats(-3.2, -1.8),
          dyaw=st.floats(-5, 5))
    def vehicle_flying(self, dt, mode, dn, de, down, dyaw) -> None:
        """The common case: flying, healthy, small moves (so engagements happen)."""
        if mode == "same":
            mode = self.mode or "POSCTL"
        self._vehicle(dt, True, True, mode, dn, de, down, self.pos[3] + dyaw, True)

    @rule(fwd=st.floats(-3, 3), left=st.floats(-3, 3), n=st.integers(1, 12))
    def engagement_attempt(self, fwd, left, n) -> None:
        """A realistic engagement: pilot flips to OFFBOARD (auto: waits for our request),
        then ``n`` pipeline cycles at 10 Hz. Random events interleave with these."""
        down = -ALT
        self.vehicle_flying(0.05, "POSCTL", 0.0, 0.0, down, 0.0)
        for _ in range(12 if self.auto else 1):
            self.cycle(0.1, 0.0, 0.0)
            if self.sup.state == State.ENGAGING:
                break
        self.vehicle_flying(0.05, "OFFBOARD", 0.0, 0.0, down, 0.0)
        for _ in range(n):
            self.cycle(0.1, fwd, left)
            self.vehicle_flying(0.0, "same", 0.3 * fwd, 0.3 * left, down, 0.0)

    @rule(dt=st.floats(0.0, 0.15), fwd=st.floats(-3, 3), left=st.floats(-3, 3))
    def cycle(self, dt, fwd, left) -> None:
        """One pipeline cycle: a revolution, then the policy's output for it."""
        self.revolution(dt)
        self._apply(PolicyOutput(self.t, fwd, left))

    @rule(dt=st.floats(0.0, 0.4), dice=st.integers(0, 5))
    def disconnect(self, dt, dice) -> None:
        if self._tick_unless_rare(dt, dice):
            return
        self.link = False
        self._apply(update(t=self.t, connected=False))

    @rule(dt=st.floats(0.0, 0.4), dice=st.integers(0, 5))
    def link_lost(self, dt, dice) -> None:
        if self._tick_unless_rare(dt, dice):
            return
        self.link = False
        self._apply(LinkLost(self.t))

    @rule(dt=st.floats(0.0, 0.2))
    def revolution(self, dt) -> None:
        self._step(dt)
        self.last_rev = self.t
        self._apply(LidarRevolution(self.t))

    @rule(dt=st.floats(0.0, 0.2),
          fwd=st.one_of(st.floats(-3, 3), st.sampled_from([math.nan, math.inf, -math.inf])),
          left=st.floats(-3, 3))
    def policy(self, dt, fwd, left) -> None:
        self._step(dt)
        self._apply(PolicyOutput(self.t, fwd, left))

    @rule(dt=st.floats(0.0, 0.4), dice=st.integers(0, 5))
    def lidar_fault(self, dt, dice) -> None:
        if self._tick_unless_rare(dt, dice):
            return
        self._apply(LidarFault(self.t))

    @rule(dt=st.floats(0.0, 0.4), dice=st.integers(0, 5))
    def policy_failure(self, dt, dice) -> None:
        if self._tick_unless_rare(dt, dice):
            return
        self._apply(PolicyFailure(self.t))

    @rule(dt=st.one_of(st.floats(0.0, 0.3), st.floats(0.0, 2.0)))
    def tick(self, dt) -> None:
        self._step(dt)
        self._apply(Tick(self.t))

    @rule(dt=st.floats(0.0, 0.4), dice=st.integers(0, 20))
    def abort(self, dt, dice) -> None:
        if self._tick_unless_rare(dt, dice):  # rare: an abort latches for the rest of the run
            return
        self.aborted = True
        self._apply(AbortRequest(self.t))

    @invariant()
    def link_timeout_respected(self) -> None:
        if self.decision is not None and self.link and self.t - getattr(
            self, "last_vehicle_t", -math.inf
        ) > self.cfg.vehicle.link_timeout_s:
            assert self.decision.command == Command.NONE
            self.link = False


SupervisorMachine.TestCase.settings = settings(
    max_examples=250, stateful_step_count=60, deadline=None,
    suppress_health_check=[HealthCheck.too_slow])
TestSupervisorProperties = SupervisorMachine.TestCase


def test_property_machine_is_not_vacuous() -> None:
    """The random walks above must actually reach policy commands (runs after them)."""
    if ENGAGED_SEEN[0] == 0:
        TestSupervisorProperties().runTest()
    assert ENGAGED_SEEN[0] > 0


def test_the_table_holds_every_state_change() -> None:
    from flightd.safety import Trigger, transition_table

    pilot, auto = transition_table(auto=False), transition_table(auto=True)
    assert (State.STANDBY, Trigger.AUTO_READY) not in pilot
    assert auto[State.STANDBY, Trigger.AUTO_READY].to == State.ENGAGING
    for state in (State.ENGAGED, State.STOPPING, State.HANDING_BACK):
        assert auto[state, Trigger.MODE_LEFT].to == State.LOCKED_OUT  # auto never takes back
        assert pilot[state, Trigger.MODE_LEFT].to is None  # pilot: standby or idle
    assert all((x, Trigger.LINK_DOWN) in pilot for x in State if x != State.LOCKED_OUT)
    assert not any(x == State.LOCKED_OUT and r.to not in (None, State.LOCKED_OUT)
                   for (x, _), r in auto.items())


def test_the_supervisor_reads_no_clock(monkeypatch) -> None:
    import time

    def no_clock() -> float:
        raise AssertionError("the supervisor read a clock")

    for name in ("time", "monotonic", "perf_counter", "monotonic_ns", "time_ns"):
        monkeypatch.setattr(time, name, no_clock)
    sup, t = engaged()
    sup.handle(PolicyOutput(t + 0.1, 1.0, 0.0))
    states = [sup.handle(fly(t + 0.1 * k, "OFFBOARD")).state for k in range(1, 60)]
    assert states[-1] == State.HANDING_BACK and State.STOPPING in states  # stale LiDAR
