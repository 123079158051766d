"""flightd's configuration: YAML in, frozen dataclasses out, validated once at start-up.

Strict because it decides how far and how fast a drone may fly: an unknown key (a typo
such as ``max_sped_m_s``) is an error, every value is type- and range-checked, and every
error names the key and the YAML line. The sections are dataclasses, the perception and
telemetry ones those of their modules; every default is declared there once and shown in
``examples/flightd.example.yaml`` (a test keeps the two in step).

Frames: geofence and goal are expressed in the *engage frame* — origin at the point where
the policy took control, ``forward`` along the heading at that moment, ``left`` 90° CCW of
it (REP 103, see :mod:`flightd.frames`). Altitudes are PX4 local altitudes (``-down`` of
the local NED frame, whose origin is normally the take-off point).
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from flightd import overrides
from flightd.obstacle import CollisionPreventionConfig
from flightd.odometry import OdometryConfig
from flightd.perception import PerceptionConfig
from flightd.recorder import RecorderConfig
from flightd.telemetry import TelemetryConfig

#: Where the shipped policy and sample recording live.
DATA_DIR = Path(str(resources.files("flightd") / "data"))
#: The policy flown by default; in the source tree a link to policies/forest_v5.onnx.
SHIPPED_POLICY = DATA_DIR / "policy.onnx"
EXAMPLE_CONFIG = DATA_DIR / "flightd.example.yaml"

#: Connection URL schemes MAVSDK 4.x accepts (bare udp:// and tcp:// are deprecated upstream).
URL_SCHEMES = (
    "udpin://",
    "udpout://",
    "tcpin://",
    "tcpout://",
    "serial://",
    "serial_flowcontrol://",
)


class ConfigError(ValueError):
    """A configuration problem; ``str()`` is the user-facing message (key and line)."""

    def __init__(self, message: str, *, key: str | None = None, line: int | None = None,
                 source: str | None = None) -> None:
        self.key, self.line, self.source = key, line, source
        where = source or "config"
        if line == _CLI_LINE:
            where = "command line (--set)"
        elif line is not None:
            where += f":{line}"
        super().__init__(f"{where}: {key + ': ' if key else ''}{message}")


_CLI_LINE = -1  # marks a value that came from a command-line override


class _FieldError(ValueError):
    """Raised inside ``__post_init__``: names the offending field of that section."""

    def __init__(self, field_name: str, message: str) -> None:
        self.field_name = field_name
        super().__init__(message)


def _check(cond: bool, field_name: str, message: str) -> None:
    if not cond:
        raise _FieldError(field_name, message)


# ---------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class LidarConfig:
    """The RPLIDAR and how it is mounted (mounting is applied by perception)."""

    port: str = "/dev/ttyUSB0"
    baud: int | Literal["auto"] = "auto"  # "auto": the driver probes 115200 / 256000
    mode: str = "auto"  # scan mode name from the device ("auto": the device's typical mode)
    # mounting: perception applies it, so its defaults are perception's
    mount_yaw_deg: float = PerceptionConfig.mount_yaw_deg  # body CCW angle of the 0° mark
    upside_down: bool = PerceptionConfig.upside_down
    # Body CCW sectors (start, end) in degrees to ignore: the drone's own arms and legs.
    blanked_sectors_deg: tuple[tuple[float, float], ...] = PerceptionConfig.blanked_sectors_deg
    stale_timeout_s: float = 0.3  # no revolution for longer → hover, then hold
    scan_rate_hz: float = 10.0  # revolutions per second (the A2's motor default)

    def __post_init__(self) -> None:
        if self.baud != "auto":
            _check(self.baud > 0, "baud", f"must be 'auto' or a positive integer, got {self.baud}")
        _check(1.0 <= self.scan_rate_hz <= 50.0, "scan_rate_hz",
               f"must be in [1, 50] Hz, got {self.scan_rate_hz}")
        _check(0.05 <= self.stale_timeout_s <= 5.0, "stale_timeout_s",
               f"must be in [0.05, 5] s, got {self.stale_timeout_s}")
        for s in self.blanked_sectors_deg:
            _check(all(0.0 <= a <= 360.0 for a in s), "blanked_sectors_deg",
                   f"sector angles must be in [0, 360] degrees, got {list(s)}")


@dataclass(frozen=True)
class PolicySection:
    """Which ONNX policy to fly. ``path: null`` = the policy shipped in the package."""

    path: str | None = None

    @property
    def resolved_path(self) -> Path:
        return Path(self.path).expanduser() if self.path else SHIPPED_POLICY


#: The command's acceleration limit where no policy says one (bridge mode): the paper's vehicle.
DEFAULT_MAX_ACC_M_S2 = 0.6


@dataclass(frozen=True)
class VehicleConfig:
    """The MAVLink link and how the daemon may move the vehicle."""

    url: str = "udpin://0.0.0.0:14540"  # or serial:///dev/ttyTHS1:921600
    # pilot: never arms or takes off; takes control only when the pilot selects OFFBOARD.
    # auto (SITL/bench only): requests OFFBOARD itself once armed, in the air and healthy.
    engagement: Literal["pilot", "auto"] = "pilot"
    target_altitude_m: float = 2.0  # local altitude held while the policy flies
    altitude_gain_per_s: float = 1.0  # vertical speed = gain × altitude error
    max_speed_m_s: float = 1.0  # horizontal speed limit on every command
    # horizontal acceleration limit on every command; None = the policy's (its contract's
    # max_acc_m_s2), without a policy (bridge mode) DEFAULT_MAX_ACC_M_S2
    max_acc_m_s2: float | None = None
    max_vertical_speed_m_s: float = 0.5
    health_timeout_s: float = 30.0  # wait this long for PX4 health at start-up
    link_timeout_s: float = 1.0  # no vehicle state for longer = link lost

    @property
    def acc_limit_m_s2(self) -> float:
        """The acceleration limit in force: the configured one, else the default."""
        return DEFAULT_MAX_ACC_M_S2 if self.max_acc_m_s2 is None else self.max_acc_m_s2

    def __post_init__(self) -> None:
        _check(self.url.startswith(URL_SCHEMES), "url",
               f"must be a MAVSDK URL such as udpin://0.0.0.0:14540 or "
               f"serial:///dev/ttyTHS1:921600, got {self.url!r}")
        _check(0.3 <= self.target_altitude_m <= 120.0, "target_altitude_m",
               f"must be in [0.3, 120] m, got {self.target_altitude_m}")
        _check(0.0 < self.altitude_gain_per_s <= 5.0, "altitude_gain_per_s",
               f"must be in (0, 5] 1/s, got {self.altitude_gain_per_s}")
        _check(0.0 < self.max_speed_m_s <= 15.0, "max_speed_m_s",
               f"must be in (0, 15] m/s, got {self.max_speed_m_s}")
        _check(self.max_acc_m_s2 is None or 0.0 < self.max_acc_m_s2 <= 10.0, "max_acc_m_s2",
               f"must be in (0, 10] m/s² or null (the policy's), got {self.max_acc_m_s2}")
        _check(0.0 < self.max_vertical_speed_m_s <= 5.0, "max_vertical_speed_m_s",
               f"must be in (0, 5] m/s, got {self.max_vertical_speed_m_s}")
        _check(self.health_timeout_s > 0, "health_timeout_s", "must be > 0")
        _check(0.1 <= self.link_timeout_s <= 10.0, "link_timeout_s",
               f"must be in [0.1, 10] s, got {self.link_timeout_s}")


@dataclass(frozen=True)
class GeofenceConfig:
    """A fence around the engage point, in the engage frame, plus an altitude band.

    A breach is declared ``margin_m`` *before* the boundary (the fence is shrunk by the
    margin) so the vehicle has room to stop: zero velocity, then ``breach_action``.
    """

    shape: Literal["box", "polygon"] = "box"
    # box: extents along the engage heading (forward) and to its left, metres
    forward_min_m: float = -5.0
    forward_max_m: float = 60.0
    left_min_m: float = -10.0
    left_max_m: float = 10.0
    # polygon: [forward_m, left_m] vertices (>= 3), used when shape is "polygon"
    polygon: tuple[tuple[float, float], ...] = ()
    min_altitude_m: float = 1.0
    max_altitude_m: float = 5.0
    margin_m: float = 1.0
    breach_action: Literal["hold", "land", "return"] = "hold"

    def __post_init__(self) -> None:
        _check(self.margin_m >= 0, "margin_m", f"must be >= 0, got {self.margin_m}")
        if self.shape == "box":
            for lo, hi in (("forward_min_m", "forward_max_m"), ("left_min_m", "left_max_m")):
                a, b = getattr(self, lo), getattr(self, hi)
                msg = (f"the box [{lo}, {hi}] = [{a}, {b}] shrunk by margin_m {self.margin_m} "
                       "must contain the engage point 0")
                _check(a + self.margin_m < 0, lo, msg)
                _check(b - self.margin_m > 0, hi, msg)
        else:
            _check(len(self.polygon) >= 3, "polygon",
                   f"shape 'polygon' needs >= 3 [forward_m, left_m] vertices, got "
                   f"{len(self.polygon)}")
            from flightd.control import point_in_polygon  # local: avoids an import cycle

            _check(point_in_polygon((0.0, 0.0), self.polygon, self.margin_m), "polygon",
                   "the polygon (shrunk by margin_m) must contain the engage point (0, 0)")
        _check(self.min_altitude_m + 2 * self.margin_m < self.max_altitude_m, "max_altitude_m",
               f"altitude band [{self.min_altitude_m}, {self.max_altitude_m}] m is too narrow "
               f"for margin {self.margin_m} m")


@dataclass(frozen=True)
class GoalConfig:
    """The mission: fly ``distance_m`` along the engage heading, then ``action``."""

    distance_m: float = 50.0  # 0 = no goal (fly until the fence or the pilot stops it)
    action: Literal["hold", "land"] = "hold"

    def __post_init__(self) -> None:
        _check(self.distance_m >= 0, "distance_m", f"must be >= 0, got {self.distance_m}")


@dataclass(frozen=True)
class SafetyConfig:
    """Timings of the safety supervisor (see :mod:`flightd.safety`)."""

    fault_hover_s: float = 1.0  # hover this long after a fault, then request hold
    stop_s: float = 0.5  # zero velocity this long after a breach / goal, then the action
    request_retry_s: float = 1.0  # repeat an unanswered mode request this often
    offboard_stream_s: float = 1.0  # auto: stream setpoints this long before OFFBOARD (PX4)
    takeoff_settle_s: float = 2.0  # auto: take-off finished and altitude steady this long first
    settle_vertical_speed_m_s: float = 0.3  # auto: "steady" = vertical speed at most this
    pilot_switch_after_s: float = 2.0  # pilot: an OFFBOARD this soon after standby is PX4's own

    def __post_init__(self) -> None:
        for name in ("fault_hover_s", "stop_s", "request_retry_s", "offboard_stream_s",
                     "takeoff_settle_s", "pilot_switch_after_s"):
            v = getattr(self, name)
            _check(0.0 <= v <= 30.0, name, f"must be in [0, 30] s, got {v}")
        _check(self.request_retry_s > 0, "request_retry_s", "must be > 0")
        v = self.settle_vertical_speed_m_s
        _check(0.0 < v <= 5.0, "settle_vertical_speed_m_s", f"must be in (0, 5] m/s, got {v}")


@dataclass(frozen=True)
class Config:
    """The whole configuration. Build it with :func:`load_config`.

    ``perception``, ``telemetry`` and ``odometry`` are the modules' own dataclasses; the
    fields named in :attr:`DERIVED` are not keys of their YAML section but copied from
    elsewhere in the file.
    """

    vehicle_id: str = TelemetryConfig.vehicle_id
    lidar: LidarConfig = field(default_factory=LidarConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    policy: PolicySection = field(default_factory=PolicySection)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    geofence: GeofenceConfig = field(default_factory=GeofenceConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    collision_prevention: CollisionPreventionConfig = field(
        default_factory=CollisionPreventionConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)

    #: section → {field: where its value comes from}
    DERIVED: typing.ClassVar[dict[str, dict[str, str]]] = {
        "perception": {"mount_yaw_deg": "lidar.mount_yaw_deg",
                       "upside_down": "lidar.upside_down",
                       "blanked_sectors_deg": "lidar.blanked_sectors_deg"},
        "telemetry": {"vehicle_id": "vehicle_id"},
    }

    def __post_init__(self) -> None:
        for section, sources in self.DERIVED.items():  # their own checks run (vehicle_id's)
            values = {name: self._get(src) for name, src in sources.items()}
            object.__setattr__(self, section, replace(getattr(self, section), **values))
        g = self.geofence
        _check(g.min_altitude_m + g.margin_m <= self.vehicle.target_altitude_m
               <= g.max_altitude_m - g.margin_m, "vehicle.target_altitude_m",
               f"{self.vehicle.target_altitude_m} m is outside the geofence altitude band "
               f"[{g.min_altitude_m}, {g.max_altitude_m}] m shrunk by its margin {g.margin_m} m")
        # PX4 drops OBSTACLE_DISTANCE older than 0.5 s: one per revolution must come sooner
        _check(not self.collision_prevention.enabled or self.lidar.scan_rate_hz >= 2.5,
               "lidar.scan_rate_hz", f"{self.lidar.scan_rate_hz} Hz is too slow for "
               "collision_prevention (PX4 treats data older than 0.5 s as none): >= 2.5 Hz, "
               "or collision_prevention.enabled: false")

    def _get(self, dotted: str) -> Any:
        obj: Any = self
        for part in dotted.split("."):
            obj = getattr(obj, part)
        return obj

    def telemetry_config(self) -> TelemetryConfig:
        """The :class:`flightd.telemetry.TelemetryConfig` of this config."""
        return self.telemetry

    def perception_config(self) -> PerceptionConfig:
        """The :class:`flightd.perception.PerceptionConfig` of this config."""
        return self.perception


# ---------------------------------------------------------------------------- loading
_SCALARS: dict[Any, str] = {
    bool: "a boolean", int: "an integer", float: "a number", str: "a string"
}


class _Located:
    """A YAML value with its line, built from ``yaml.compose`` nodes."""

    __slots__ = ("line", "value")

    def __init__(self, value: Any, line: int | None) -> None:
        self.value, self.line = value, line


def _from_node(node: yaml.Node, constructor: yaml.constructor.SafeConstructor,
               source: str = "config", prefix: str = "") -> _Located:
    line = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out: dict[str, tuple[int, _Located]] = {}
        for k_node, v_node in node.value:
            key = constructor.construct_object(k_node, deep=True)
            k_line = k_node.start_mark.line + 1
            if not isinstance(key, str):
                raise ConfigError(f"keys must be strings, got {key!r}", line=k_line,
                                  source=source)
            full = f"{prefix}.{key}" if prefix else key
            if key in out:
                raise ConfigError("duplicate key", key=full, line=k_line, source=source)
            out[key] = (k_line, _from_node(v_node, constructor, source, full))
        return _Located(out, line)
    if isinstance(node, yaml.SequenceNode):
        return _Located([_from_node(n, constructor, source, f"{prefix}[{i}]")
                         for i, n in enumerate(node.value)], line)
    return _Located(constructor.construct_object(node, deep=True), line)


def _plain(loc: _Located) -> Any:
    if isinstance(loc.value, dict):
        return {k: _plain(v) for k, (_, v) in loc.value.items()}
    if isinstance(loc.value, list):
        return [_plain(v) for v in loc.value]
    return loc.value


def _convert(value: _Located, tp: Any, key: str, source: str) -> Any:
    """Check and convert one YAML value to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    v = value.value

    def fail(what: str) -> ConfigError:
        shown = _plain(value)
        return ConfigError(f"must be {what}, got {shown!r}", key=key, line=value.line,
                           source=source)

    if origin is typing.Union or origin is types.UnionType:
        if v is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, key, source)
            except ConfigError:
                pass
        alts = " or ".join(_describe(a) for a in args if a is not type(None))
        raise fail(alts + (" or null" if type(None) in args else ""))
    if origin is Literal:
        if v in args and type(v) is type(args[args.index(v)]):
            return v
        raise fail("one of " + ", ".join(repr(a) for a in args))
    if origin is tuple:
        if not isinstance(v, list):
            raise fail("a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(x, args[0], f"{key}[{i}]", source) for i, x in enumerate(v))
        if len(v) != len(args):
            raise fail(f"a list of {len(args)} items")
        return tuple(_convert(x, a, f"{key}[{i}]", source) for i, (x, a) in enumerate(zip(v, args)))
    if tp is bool:
        if isinstance(v, bool):
            return v
        raise fail("true or false")
    if tp is int:
        if isinstance(v, int) and not isinstance(v, bool):
            return v
        raise fail("an integer")
    if tp is float:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
        raise fail("a finite number")
    if tp is str:
        if isinstance(v, str):
            return v
        raise fail("a string")
    if is_dataclass(tp):
        return _build(tp, value, key, source)
    raise TypeError(f"unsupported config type {tp!r} for {key}")  # a bug in this module


def _describe(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return _SCALARS.get(tp, getattr(tp, "__name__", str(tp)))


def _build(cls: type, loc: _Located, prefix: str, source: str) -> Any:
    if loc.value is None:
        loc = _Located({}, loc.line)
    if not isinstance(loc.value, dict):
        raise ConfigError(f"must be a mapping of keys, got {_plain(loc)!r}",
                          key=prefix or None, line=loc.line, source=source)
    hints = typing.get_type_hints(cls)
    derived = Config.DERIVED.get(prefix, {})
    names = {f.name for f in fields(cls)} - set(derived)
    kwargs: dict[str, Any] = {}
    for key, (key_line, val) in loc.value.items():
        full = f"{prefix}.{key}" if prefix else key
        if key in derived:
            raise ConfigError(f"is not set here but as {derived[key]}", key=full,
                              line=key_line, source=source)
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"unknown key (known keys here: {known})", key=full,
                              line=key_line, source=source)
        kwargs[key] = _convert(val, hints[key], full, source)
    try:
        return cls(**kwargs)
    except ValueError as e:  # a section's own check; ``field_name`` names the field, if known
        name = getattr(e, "field_name", None)
        if not name:
            raise ConfigError(str(e), key=prefix or None, line=loc.line,
                              source=source) from None
        full = f"{prefix}.{name}" if prefix else name
        message = str(e)
        for lead in (full + " ", name + " "):  # the module's own message may name it too
            if message.startswith(lead):
                message = message[len(lead):]
                break
        raise ConfigError(message, key=full, line=_line_of(loc, name), source=source) from None


def _line_of(loc: _Located, dotted: str) -> int | None:
    """Line of the value at ``dotted`` below ``loc``; the nearest existing parent's otherwise."""
    line = loc.line
    for part in dotted.split("."):
        if not isinstance(loc.value, dict) or part not in loc.value:
            break
        loc = loc.value[part][1]
        line = loc.line
    return line


def _compose(text: str, source: str) -> _Located:
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as e:
        line = e.problem_mark.line + 1 if e.problem_mark else None
        raise ConfigError(f"invalid YAML: {e.problem}", line=line, source=source) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"invalid YAML: {e}", source=source) from None
    if node is None:
        return _Located({}, 1)
    try:
        return _from_node(node, yaml.constructor.SafeConstructor(), source)
    except yaml.constructor.ConstructorError as e:
        line = e.problem_mark.line + 1 if e.problem_mark else None
        raise ConfigError(f"invalid YAML value: {e.problem}", line=line, source=source) from None


def _apply_override(root: _Located, dotted: str, raw: str) -> None:
    """``section.key=value`` from the command line, parsed by :mod:`flightd.overrides`."""
    try:
        key, raw = overrides.split(f"{dotted}={raw}")
    except overrides.OverrideError as e:
        raise ConfigError(str(e), source="command line") from None
    parts = key.split(".")
    node = root
    for p in parts[:-1]:
        if not isinstance(node.value, dict):
            raise ConfigError("is not a section", key=key, line=_CLI_LINE)
        if p not in node.value or node.value[p][1].value is None:
            node.value[p] = (_CLI_LINE, _Located({}, _CLI_LINE))
        node = node.value[p][1]
    if not isinstance(node.value, dict):
        raise ConfigError("is not a section", key=key, line=_CLI_LINE)
    node.value[parts[-1]] = (_CLI_LINE, _located(overrides.parse_value(raw)))


def _located(value: Any) -> _Located:
    """A command-line value as the loader's tree (every node marked as from the command line)."""
    if isinstance(value, dict):
        return _Located({k: (_CLI_LINE, _located(v)) for k, v in value.items()}, _CLI_LINE)
    if isinstance(value, list):
        return _Located([_located(v) for v in value], _CLI_LINE)
    return _Located(value, _CLI_LINE)


def parse_config(text: str, *, source: str = "config",
                 overrides: Mapping[str, str] | None = None) -> Config:
    """Validate YAML text into a :class:`Config`; ``overrides`` are ``{"a.b": "yaml value"}``."""
    root = _compose(text, source)
    if not isinstance(root.value, dict):
        raise ConfigError("the top level must be a mapping of sections", line=root.line,
                          source=source)
    for dotted, raw in (overrides or {}).items():
        _apply_override(root, dotted, raw)
    return _build(Config, root, "", source)


def load_config(path: str | Path | None = None, *,
                overrides: Mapping[str, str] | None = None) -> Config:
    """Load and validate a config file (``None``: all defaults) plus CLI overrides."""
    if path is None:
        return parse_config("{}", source="defaults", overrides=overrides)
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("config file not found", source=str(p)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file: {e}", source=str(p)) from None
    return parse_config(text, source=str(p), overrides=overrides)


def defaults() -> Config:
    """All defaults (what an empty config file gives)."""
    return Config()


def config_dict(cfg: Config) -> dict[str, Any]:
    """Every section's fields as plain YAML types (tuples → lists): a config file that loads
    back to ``cfg`` (so the :attr:`Config.DERIVED` copies are left out)."""

    def plain(v: Any, section: str = "") -> Any:
        if is_dataclass(v):
            skip = Config.DERIVED.get(section, {})
            return {f.name: plain(getattr(v, f.name), f.name) for f in fields(v)
                    if f.name not in skip}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def config_yaml(cfg: Config) -> str:
    """:func:`config_dict` as YAML text, in section order (what a flight log records)."""
    return yaml.safe_dump(config_dict(cfg), sort_keys=False, default_flow_style=False)


def with_overrides(cfg: Config, **sections: Mapping[str, Any]) -> Config:
    """Programmatic replace of section fields (tests, tools): ``with_overrides(c, goal={...})``."""
    changes = {name: replace(getattr(cfg, name), **values) for name, values in sections.items()}
    return replace(cfg, **changes)


__all__ = [
    "EXAMPLE_CONFIG",
    "SHIPPED_POLICY",
    "URL_SCHEMES",
    "Config",
    "ConfigError",
    "GeofenceConfig",
    "GoalConfig",
    "LidarConfig",
    "PolicySection",
    "SafetyConfig",
    "VehicleConfig",
    "config_dict",
    "config_yaml",
    "defaults",
    "load_config",
    "parse_config",
    "with_overrides",
]
