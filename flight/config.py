"""Configuration of `aircap fly`: one frozen dataclass per component, loaded from TOML.

A flight config describes one drone (``[drone]``) or several flown from one process
(``[[drones]]``); everything else (``[flight]``, ``[swarm]``, ``[mocap]``,
``[follow_target]``) is shared. Every value is checked here with a ``ValueError`` that names
the file, the field and the fix, so a bad config stops before anything is armed.

Exit code for a config error: :data:`aircap.flight.exitcodes.CONFIG_ERROR` (2).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from aircap.flight.detector_source import DetectorConfig

VEHICLES = ("px4", "ardupilot", "tello", "kinematic")
END_ACTIONS = ("land", "return", "hold")
CLOCKS = ("monotonic", "sim")
POSE_SOURCES = ("telemetry", "mocap")
PERSON_SOURCES = ("follow_target", "mocap", "detector", "none")


def _finite_pos(owner: str, name: str, v, allow_zero: bool = False) -> None:
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v >= 0 if allow_zero else v > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{owner}.{name} must be a finite number {bound}, got {v!r}")


def _port(owner: str, name: str, v, allow_zero: bool = False) -> None:
    lo = 0 if allow_zero else 1
    if not (isinstance(v, int) and not isinstance(v, bool) and lo <= v <= 65535):
        raise ValueError(f"{owner}.{name} must be a UDP port {lo}..65535, got {v!r}")


def _addr(owner: str, name: str, v) -> None:
    if not (isinstance(v, str) and v and " " not in v):
        raise ValueError(f"{owner}.{name} must be a host name or IP address, got {v!r}")


def _signing_key(owner: str, text) -> None:
    """A MAVLink 2 signing key: 32 bytes as 64 hex digits ("" = unsigned)."""
    if not isinstance(text, str):
        raise ValueError(f"{owner}.signing_key_hex must be a string of 64 hex digits")
    if not text:
        return
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{owner}.signing_key_hex must be hex digits") from None
    if len(key) != 32:
        raise ValueError(f"{owner}.signing_key_hex must be 32 bytes (64 hex digits), "
                         f"got {len(key)}")


def _allow_sources(owner: str, entries) -> None:
    from aircap.flight.mavwire import SourceAllowList

    if isinstance(entries, str) or not isinstance(entries, tuple | list):
        raise ValueError(f"{owner}.allow_sources must be a list of addresses, networks or "
                         f"address:port, e.g. [\"127.0.0.1\", \"10.0.0.0/24\"]")
    SourceAllowList(entries, f"{owner}.allow_sources")


def parse_hostport(text: str, owner: str = "config") -> tuple[str, int]:
    """'127.0.0.1:15000' -> ('127.0.0.1', 15000); ValueError naming the owner otherwise."""
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit() or not (0 < int(port) <= 65535):
        raise ValueError(f"{owner}: {text!r} is not HOST:PORT (e.g. 127.0.0.1:15001)")
    return host, int(port)


@dataclass(frozen=True)
class TelloConfig:
    """Where one Tello (or its emulator) listens and where we listen for its state.

    ``max_speed_m_s`` is the speed that ``rc`` share 100 means (Tello SDK: rc a b c d in
    -100..100; the SDK 2.0 ``speed`` command range is 10..100 cm/s, so the default 1.0 m/s
    matches ``speed 100``). ``max_yaw_rate_rad_s`` is the yaw rate of share 100.
    """

    address: str = "192.168.10.1"
    cmd_port: int = 8889
    local_address: str = "0.0.0.0"
    local_cmd_port: int = 0  # 0 = any free port (replies come back to it)
    state_port: int = 8890
    max_speed_m_s: float = 1.0
    max_yaw_rate_rad_s: float = 1.7453292519943295  # 100 deg/s at share 100
    keepalive_s: float = 3.0  # a command at least this often (it lands after 15 s)
    command_timeout_s: float = 1.0
    command_retries: int = 2

    def __post_init__(self):
        o = "tello"
        _addr(o, "address", self.address)
        _addr(o, "local_address", self.local_address)
        _port(o, "cmd_port", self.cmd_port)
        _port(o, "local_cmd_port", self.local_cmd_port, allow_zero=True)
        _port(o, "state_port", self.state_port)
        for n in ("max_speed_m_s", "max_yaw_rate_rad_s", "keepalive_s", "command_timeout_s"):
            _finite_pos(o, n, getattr(self, n))
        if self.keepalive_s >= 15.0:
            raise ValueError("tello.keepalive_s must be < 15 (the Tello lands after 15 s)")
        if not (isinstance(self.command_retries, int) and 0 <= self.command_retries <= 10):
            raise ValueError("tello.command_retries must be an int in 0..10")


@dataclass(frozen=True)
class DroneConfig:
    """One vehicle: what it is and how to reach it.

    ``signing_key_hex``: the vehicle link's 32-byte MAVLink 2 signing key (64 hex digits),
    the one the autopilot holds (SETUP_SIGNING); when set, MAVSDK talks to the vehicle
    through :mod:`aircap.flight.signing_relay` (outgoing frames signed, unsigned, forged or
    replayed incoming frames dropped and counted). ArduPilot only: PX4 v1.14 does not
    implement signing. ``signing_link_id``: the link id signed into outgoing frames.
    """

    id: int = 1
    vehicle: str = "px4"
    url: str = "udpin://0.0.0.0:14540"  # MAVSDK connection URL (px4 / ardupilot)
    tello: TelloConfig = field(default_factory=TelloConfig)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # kinematic vehicle only
    start_yaw_rad: float = 0.0
    log: str = ""  # flight-log path; "" = <flight.log_dir>/drone<id>.parquet
    signing_key_hex: str = ""  # vehicle-link MAVLink 2 signing key; "" = unsigned
    signing_link_id: int = 0  # 0..255
    # The vehicle's velocity response [tau_s, delay_s, accel_xy_m_s2] as `aircap identify`
    # prints it; () = the one measured for this vehicle kind (aircap.safety.airframe).
    response: tuple = ()

    def __post_init__(self):
        if not (isinstance(self.id, int) and not isinstance(self.id, bool) and 1 <= self.id <= 249):
            raise ValueError(f"drone.id must be an int in 1..249 (MAVLink system id), got {self.id!r}")
        if self.vehicle not in VEHICLES:
            raise ValueError(f"drone.vehicle must be one of {VEHICLES}, got {self.vehicle!r}")
        if self.vehicle in ("px4", "ardupilot"):
            if not isinstance(self.url, str) or "://" not in self.url:
                raise ValueError(
                    f"drone.url must be a MAVSDK URL such as udpin://0.0.0.0:14540, got {self.url!r}"
                )
        if len(self.start_enu_m) != 3 or not all(math.isfinite(v) for v in self.start_enu_m):
            raise ValueError("drone.start_enu_m must be 3 finite numbers (ENU m)")
        if not math.isfinite(self.start_yaw_rad):
            raise ValueError("drone.start_yaw_rad must be finite")
        self._check_signing()
        self.velocity_response()

    def velocity_response(self):
        """The drone's aircap.safety.airframe.VelocityResponse from ``response``, or None."""
        if not self.response:
            return None
        from aircap.safety.airframe import VelocityResponse

        r = self.response
        if not isinstance(r, tuple | list) or len(r) != 3:
            raise ValueError("drone.response must be [tau_s, delay_s, accel_xy_m_s2] "
                             f"(as `aircap identify LOG` prints it), got {r!r}")
        try:
            return VelocityResponse(*r, source=f"drone {self.id}'s response")
        except (TypeError, ValueError) as e:
            raise ValueError(f"drone.response: {e}") from None

    def _check_signing(self) -> None:
        n = self.signing_link_id
        if not (isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= 255):
            raise ValueError(f"drone.signing_link_id must be an int in 0..255, got {n!r}")
        k = self.signing_key_hex
        if not isinstance(k, str):
            raise ValueError("drone.signing_key_hex must be a string of 64 hex digits")
        if not k:
            return
        try:
            key = bytes.fromhex(k)
        except ValueError:
            raise ValueError("drone.signing_key_hex must be hex digits (64 of them: a 32-byte "
                             "MAVLink 2 signing key)") from None
        if len(key) != 32:
            raise ValueError(f"drone.signing_key_hex must be 32 bytes (64 hex digits), "
                             f"got {len(key)} bytes")
        if self.vehicle == "px4":
            raise ValueError(
                "drone.signing_key_hex: PX4 v1.14 does not implement MAVLink 2 signing (it "
                "neither checks signatures nor signs what it sends, so a signed link would "
                "drop all its telemetry); remove the key for vehicle = \"px4\" "
                "(docs/fly-px4.md, 'Signing the vehicle link')")
        if self.vehicle != "ardupilot":
            raise ValueError(f"drone.signing_key_hex: vehicle link signing is for "
                             f"vehicle = \"ardupilot\", not {self.vehicle!r}")
        from aircap.flight.signing_relay import parse_udp_url

        try:
            parse_udp_url(self.url)
        except ValueError as e:
            raise ValueError(f"drone.url: {e} (needed with drone.signing_key_hex)") from None

    @property
    def signing_key(self) -> bytes | None:
        """The vehicle link's signing key, or None (unsigned)."""
        return bytes.fromhex(self.signing_key_hex) if self.signing_key_hex else None


@dataclass(frozen=True)
class FlightConfig:
    """What every drone of this process does."""

    policy: str = "policies/2.3.onnx"
    rate_hz: float = 10.0  # policy rate (paper: 10 Hz); 1..50
    altitude_m: float = 6.0  # take-off altitude above the origin
    fence: str = ""  # fence file (.plan, .geojson, .toml); "" = none (refused unless allow_no_fence)
    allow_no_fence: bool = False
    upload_fence: bool = True  # also upload the fence to the autopilot (PX4/ArduPilot)
    origin_lla: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # PX4 SITL default
    pose_source: str = "telemetry"
    person_source: str = "follow_target"
    end: str = "land"  # at the end, on Ctrl-C or SIGTERM: land | return | hold
    duration_s: float = 0.0  # tracking time; 0 = until Ctrl-C / SIGTERM
    clock: str = "monotonic"
    log_dir: str = "flightlogs"
    require_person: bool = True  # pre-flight: person seen before arming
    face_person_gain: float = 1.5  # yaw P-gain for yaw_mode "face_person" policies (1/s)
    # timeouts (s): every vehicle call has one
    connect_timeout_s: float = 20.0
    health_timeout_s: float = 30.0
    command_timeout_s: float = 5.0
    takeoff_timeout_s: float = 40.0
    land_timeout_s: float = 60.0
    person_timeout_s: float = 20.0
    setpoint_timeout_s: float = 0.5  # one set_velocity_body call
    watchdog_s: float = 0.5  # loop stall (monotonic s) after which the watchdog holds
    link_lost_s: float = 2.0  # no telemetry for this long -> link lost (exit 4)
    control_socket: str = ""  # unix socket for `aircap policy swap`; "" = the runtime's default
    arm_timeout_s: float = 60.0  # ArduPilot refuses to arm until its EKF uses GPS: retried
    watch_dir: str = ""  # a folder whose new .onnx files are swapped in; "" = off
    # Feeds that steer the team (person feed, mocap, swarm) must be MAVLink-2 signed: an
    # unsigned one refuses the flight (false: a warning at pre-flight and in --check).
    require_signed_feeds: bool = False
    # Team size the policy must have been trained for; 0 = the drones of this process plus
    # the swarm peers. 1 lets single-drone policies (1.x) fly each drone of a team on its
    # own (teammates then only matter to the safety layer).
    policy_team_size: int = 0

    def __post_init__(self):
        o = "flight"
        if not isinstance(self.policy, str) or not self.policy:
            raise ValueError("flight.policy must name an ONNX file")
        _finite_pos(o, "rate_hz", self.rate_hz)
        if not 1.0 <= self.rate_hz <= 50.0:
            raise ValueError(f"flight.rate_hz must be in 1..50 Hz, got {self.rate_hz}")
        _finite_pos(o, "altitude_m", self.altitude_m)
        if len(self.origin_lla) != 3 or not all(math.isfinite(v) for v in self.origin_lla):
            raise ValueError("flight.origin_lla must be [lat_deg, lon_deg, alt_m]")
        if not (-90 <= self.origin_lla[0] <= 90 and -180 <= self.origin_lla[1] <= 180):
            raise ValueError("flight.origin_lla: latitude in -90..90, longitude in -180..180")
        for name, allowed in (("pose_source", POSE_SOURCES), ("person_source", PERSON_SOURCES),
                              ("end", END_ACTIONS), ("clock", CLOCKS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"flight.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        _finite_pos(o, "duration_s", self.duration_s, allow_zero=True)
        if not (isinstance(self.policy_team_size, int) and 0 <= self.policy_team_size <= 64):
            raise ValueError("flight.policy_team_size must be an int in 0..64 (0 = derive)")
        _finite_pos(o, "face_person_gain", self.face_person_gain)
        for f in fields(self):
            if f.name.endswith("_timeout_s") or f.name in ("watchdog_s", "link_lost_s"):
                _finite_pos(o, f.name, getattr(self, f.name))

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SwarmConfig:
    """The teammate channel: MAVLink ODOMETRY over UDP, optionally signed.

    ``bind`` is where this process listens; ``peers`` where it sends. With several drones
    in one process each drone gets ``bind`` port + index. ``signing_key_hex``: 32-byte
    MAVLink 2 signing key (64 hex digits); when set, unsigned, badly signed or replayed
    packets are dropped and counted. ``allow_sources``: the peers' addresses (or
    networks) that may send; empty = any.
    """

    enabled: bool = False
    bind: str = "127.0.0.1:15000"
    peers: tuple[str, ...] = ()
    signing_key_hex: str = ""
    rate_hz: float = 10.0
    allow_sources: tuple[str, ...] = ()

    def __post_init__(self):
        parse_hostport(self.bind, "swarm.bind")
        for p in self.peers:
            parse_hostport(p, "swarm.peers")
        _signing_key("swarm", self.signing_key_hex)
        _allow_sources("swarm", self.allow_sources)
        _finite_pos("swarm", "rate_hz", self.rate_hz)

    @property
    def signing_key(self) -> bytes | None:
        return bytes.fromhex(self.signing_key_hex) if self.signing_key_hex else None


@dataclass(frozen=True)
class FeedConfig:
    """A MAVLink UDP feed we listen to (mocap ODOMETRY, or FOLLOW_TARGET).

    ``signing_key_hex``: the feed's MAVLink 2 signing key (64 hex digits); when set, only
    frames signed with it and newer than their stream's last are read, the rest dropped
    and counted (unsigned / forged / replayed). ``allow_sources``: sender addresses or
    networks (``"10.0.0.5"``, ``"10.0.0.0/24"``, ``"127.0.0.1:14651"``); empty = any.
    """

    bind: str = "127.0.0.1:14600"
    person_id: int = 0  # mocap body id of the person
    sysid: int = 250  # FOLLOW_TARGET sender system id (0 = any)
    signing_key_hex: str = ""
    allow_sources: tuple[str, ...] = ()

    def __post_init__(self):
        parse_hostport(self.bind, "feed.bind")
        if not (isinstance(self.person_id, int) and 0 <= self.person_id <= 255):
            raise ValueError("feed.person_id must be an int 0..255")
        if not (isinstance(self.sysid, int) and 0 <= self.sysid <= 255):
            raise ValueError("feed.sysid must be an int 0..255")
        _signing_key("feed", self.signing_key_hex)
        _allow_sources("feed", self.allow_sources)

    @property
    def signing_key(self) -> bytes | None:
        return bytes.fromhex(self.signing_key_hex) if self.signing_key_hex else None

    def allow_list(self):
        from aircap.flight.mavwire import SourceAllowList

        return SourceAllowList(self.allow_sources)


@dataclass(frozen=True)
class AppConfig:
    drones: tuple[DroneConfig, ...]
    flight: FlightConfig = field(default_factory=FlightConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    mocap: FeedConfig = field(default_factory=lambda: FeedConfig(bind="127.0.0.1:14600"))
    follow_target: FeedConfig = field(default_factory=lambda: FeedConfig(bind="127.0.0.1:14650"))
    source: str = "<flags>"
    # [detector]: the camera person source (flight.person_source = "detector")
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    # [safety] and [failsafe] tables: aircap.safety's SafetyConfig / FailsafeConfig fields
    # (vehicle assumptions, margins, timeouts), validated here by the safety package.
    safety: tuple[tuple[str, object], ...] = ()
    failsafe: tuple[tuple[str, object], ...] = ()
    # [integrity]: what a policy file needs before it may fly (aircap.runtime.integrity:
    # pinned_sha256 = ["..."], public_keys_hex = ["..."] for Ed25519 NAME.onnx.sig files);
    # enforced at load and before every swap.
    integrity: tuple[tuple[str, object], ...] = ()
    # [plausibility]: aircap.safety.plausibility PlausibilityConfig fields (the gate on
    # every person and teammate estimate).
    plausibility: tuple[tuple[str, object], ...] = ()

    def __post_init__(self):
        if not self.drones:
            raise ValueError("config has no drone: add [drone] or [[drones]]")
        ids = [d.id for d in self.drones]
        if len(set(ids)) != len(ids):
            raise ValueError(f"drone ids must be unique, got {ids}")
        if any(d.vehicle == "tello" for d in self.drones) and self.flight.pose_source != "mocap":
            raise ValueError("a Tello has no position sensor: set flight.pose_source = \"mocap\"")
        if self.flight.person_source == "detector" and not self.detector.camera:
            raise ValueError("flight.person_source = \"detector\" needs detector.camera (a "
                             "stream URL; {index} / {id} name the drone), e.g. "
                             "aircap fly --target detector --camera http://127.0.0.1:8554/cam/0")
        sc = self.safety_config()  # raise now (ValueError naming the key) rather than at arming
        self.failsafe_config()
        self.integrity_config()
        pc = self.plausibility_config()
        if pc.person_max_speed_m_s > sc.person_max_speed_m_s:
            raise ValueError(
                f"plausibility.person_max_speed_m_s ({pc.person_max_speed_m_s:g}) must not "
                f"exceed safety.person_max_speed_m_s ({sc.person_max_speed_m_s:g}): the "
                f"keep-out grows with an estimate's age at the safety layer's speed")

    def plausibility_config(self):
        from aircap.safety.plausibility import PlausibilityConfig

        return PlausibilityConfig.from_dict(dict(self.plausibility), "[plausibility]")

    def feed_signing(self) -> dict[str, bool]:
        """Each feed this config listens to that steers the team -> whether it is signed."""
        fl = self.flight
        out = {}
        if fl.person_source == "follow_target":
            out["follow_target"] = bool(self.follow_target.signing_key_hex)
        if fl.person_source == "mocap" or fl.pose_source == "mocap":
            out["mocap"] = bool(self.mocap.signing_key_hex)
        if self.swarm.enabled:
            out["swarm"] = bool(self.swarm.signing_key_hex)
        return out

    def safety_config(self, drone: DroneConfig | None = None):
        """aircap.safety SafetyConfig from [safety] (tick_s defaults to the policy period);
        for ``drone``, the vehicle model and fence margin derived from its airframe's
        velocity response (aircap.safety.airframe.for_vehicle), keys set in [safety]
        kept as they are."""
        return self.airframe(drone)[0]

    def airframe(self, drone: DroneConfig | None = None):
        """(SafetyConfig, VelocityResponse or None) for ``drone`` (see safety_config)."""
        from aircap.safety.config import SafetyConfig

        d = {"tick_s": self.flight.period_s, **dict(self.safety)}
        base = SafetyConfig.from_dict(d, "[safety]")
        if drone is None:
            return base, None
        from aircap.safety.airframe import for_vehicle

        return for_vehicle(drone.vehicle, base, tuple(dict(self.safety)),
                           drone.velocity_response())

    def integrity_config(self):
        """aircap.runtime IntegrityConfig from [integrity], or None when nothing is required."""
        if not self.integrity:
            return None
        from aircap.runtime.integrity import IntegrityConfig

        return IntegrityConfig.from_dict(dict(self.integrity), "[integrity]")

    def failsafe_config(self):
        from aircap.safety.failsafe import FailsafeConfig

        return FailsafeConfig.from_dict(dict(self.failsafe), "[failsafe]")

    def log_path(self, drone: DroneConfig) -> Path:
        if drone.log:
            return Path(drone.log)
        return Path(self.flight.log_dir) / f"drone{drone.id}.parquet"


def _build(cls, table: dict, where: str):
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table")
    known = {f.name: f for f in fields(cls) if not f.name.startswith("_")}
    kw = {}
    for k, v in table.items():
        if k not in known:
            raise ValueError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(known))})")
        if k == "tello":
            v = _build(TelloConfig, v, f"{where}.tello")
        elif isinstance(v, list):
            v = tuple(float(x) if isinstance(x, int | float) and k.endswith(("_m", "_lla")) else x
                      for x in v)
        elif isinstance(v, int) and not isinstance(v, bool) and known[k].type in ("float", float):
            v = float(v)
        kw[k] = v
    try:
        return cls(**kw)
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None


def config_from_dict(d: dict, source: str = "<dict>") -> AppConfig:
    """Build an AppConfig from a parsed TOML document; ValueError names source and field."""
    try:
        allowed = {"drone", "drones", "flight", "swarm", "mocap", "follow_target", "safety",
                   "failsafe", "detector", "integrity", "plausibility"}
        for k in d:
            if k not in allowed:
                raise ValueError(f"unknown table [{k}] (known: {', '.join(sorted(allowed))})")
        if "drone" in d and "drones" in d:
            raise ValueError("use either [drone] or [[drones]], not both")
        raw = d.get("drones", [d["drone"]] if "drone" in d else [])
        drones = tuple(_build(DroneConfig, t, f"drones[{i}]") for i, t in enumerate(raw))
        kw = {}
        if "flight" in d:
            kw["flight"] = _build(FlightConfig, d["flight"], "flight")
        if "swarm" in d:
            kw["swarm"] = _build(SwarmConfig, d["swarm"], "swarm")
        if "mocap" in d:
            kw["mocap"] = _build(FeedConfig, {"bind": "127.0.0.1:14600", **d["mocap"]}, "mocap")
        if "follow_target" in d:
            kw["follow_target"] = _build(
                FeedConfig, {"bind": "127.0.0.1:14650", **d["follow_target"]}, "follow_target")
        if "detector" in d:
            kw["detector"] = _build(DetectorConfig, d["detector"], "detector")
        for t in ("safety", "failsafe", "integrity", "plausibility"):
            if t in d:
                if not isinstance(d[t], dict):
                    raise ValueError(f"[{t}] must be a table")
                kw[t] = tuple(sorted(d[t].items()))
        return AppConfig(drones=drones, source=source, **kw)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def load_config(path) -> AppConfig:
    """Load a flight config from TOML (see docs/fly-px4.md for every key)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ValueError(f"{p}: cannot read config ({e.strerror})") from None
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    cfg = config_from_dict(d, str(p))
    # Relative paths in a config file are relative to the file.
    fl = cfg.flight
    base = p.parent

    def rel(s: str) -> str:
        return s if (not s or Path(s).is_absolute() or Path(s).exists()) else str(base / s)

    fl = replace(fl, policy=rel(fl.policy), fence=rel(fl.fence))
    det = cfg.detector
    if det.model:
        det = replace(det, model=rel(det.model))
    return replace(cfg, flight=fl, detector=det)
