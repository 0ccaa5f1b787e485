"""The SITL world: vehicles, the walking person, the feeds and the faults on one simulated clock.

:class:`SitlWorld` is pure (no sockets, no asyncio, no wall clock): a test calls
``world.step_until(t)`` and trades datagrams with ``world.deliver(...)`` /
``world.drain_outbox()``; the asyncio shell (:func:`aircap.sim_sitl.cmd_sitl.serve`) binds
the UDP endpoints, paces the clock with ``--speed`` and carries the datagrams.

Each tick (``tick_hz``, 120 Hz with JSBSim physics) the world

1. hands every inbound datagram whose (fault-delayed) delivery time has come to its core,
2. steps each vehicle core to the tick's time (PX4-like cores step their own model at
   ``Px4Config.physics_dt_s``; Tello cores their kinematic model),
3. steps the person (``aircap.task.person.PersonBatch``, one scene) at ``person_hz``
   (its turning rule is rate-independent; between steps the feeds extrapolate with its
   velocity),
4. collects the cores' outputs (replies, telemetry, Tello state), FOLLOW_TARGET of the person
   at ``follow_target_hz`` on every MAVLink vehicle link and to ``follow_target_addrs``, and
   mocap ODOMETRY of every body at ``mocap_hz`` to ``mocap_addr``; each goes through the
   link's :class:`~aircap.sim_sitl.faults.FaultyLink` into the outbox.

Endpoints (``world.endpoints``: key -> local address):
``("px4", i)`` 127.0.0.1:(14580 + i), sending to 127.0.0.1:(14540 + i) as PX4 SITL does;
``("tello", j)`` (127.0.0.(2 + j), 8889) answering the sender, state to (sender, 8890);
``("mocap",)`` and ``("gcs",)`` on ephemeral ports of 127.0.0.1 (send-only).

Simulated time is what every message carries (the PX4 cores stream SYSTEM_TIME and
answer TIMESYNC with it). Same config and seed, same run: every random draw (person, link
faults, wind, GPS) comes from generators spawned from ``seed`` (``numpy.random.SeedSequence``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .faults import (
    TELLO_BATTERY,
    Battery,
    BatteryConfig,
    FaultedModel,
    FaultyLink,
    Gps,
    GpsConfig,
    LinkFaultConfig,
    Wind,
    WindConfig,
)
from .feeds import FollowTargetFeed, MocapFeed
from .vehicle_model import ResponseShaping

Addr = tuple[str, int]
KINDS = ("px4", "tello")
DYNAMICS = ("jsbsim", "kinematic")
TELEMETRY = ("px4", "campaign")
AUTOPILOTS = ("px4", "ardupilot")  # what the MAVLink ("px4"-kind) vehicles speak


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of the world. ``battery`` None: the kind's default pack, full."""

    kind: str = "px4"
    spawn_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    battery: BatteryConfig | None = None
    bind_ip: str = ""  # Tello only; "" = 127.0.0.(2 + tello index)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"VehicleSpec.kind must be one of {KINDS}, got {self.kind!r}")
        s = tuple(float(v) for v in self.spawn_enu_m)
        if len(s) != 3 or not all(math.isfinite(v) for v in s):
            raise ValueError(f"VehicleSpec.spawn_enu_m must be 3 finite numbers, got "
                             f"{self.spawn_enu_m!r}")
        if s[2] < 0:
            raise ValueError("VehicleSpec.spawn_enu_m: z must be >= 0 (ground at z = 0)")
        object.__setattr__(self, "spawn_enu_m", s)
        if not math.isfinite(self.yaw_rad):
            raise ValueError("VehicleSpec.yaw_rad must be finite")
        if self.battery is not None and not isinstance(self.battery, BatteryConfig):
            raise ValueError("VehicleSpec.battery must be a BatteryConfig")
        if self.bind_ip and not self.bind_ip.startswith("127."):
            raise ValueError(f"VehicleSpec.bind_ip must be a loopback address, got "
                             f"{self.bind_ip!r}")


# Velocity setpoint shaping per (autopilot, physics), so that the emulated vehicle sent the
# commands a real autopilot got in a flight responds as that autopilot did (identified as
# `aircap identify` does; aircap.safety.airframe.MEASURED): PX4 1.14 SIH velocity tau 0.82 s
# + delay 0.1 s, yaw ~0.3 s behind; ArduCopter 4.7 tau 0.91 s, yaw ~0.4 s behind, and its
# 3 m/s step from a hover (63 % in 1.07 s, 90 % in 1.62 s) is jerk-limited, not a lag: a
# lag with acceleration and jerk limits gets within ~20 % of both (0.74 s; 1.25 s / 1.7 s).
# tests/test_sitl_response.py and the parity session (tests/test_autopilots_real.py) check.
RESPONSE_SHAPING: dict[tuple[str, str], ResponseShaping] = {
    # (tau, accel, yaw delay, lead = the physics' own lag, delay, jerk)
    ("px4", "jsbsim"): ResponseShaping(0.74, 3.0, 0.2, 0.45, 0.0),
    ("px4", "kinematic"): ResponseShaping(0.78, 3.0, 0.25, 0.25, 0.1),
    ("ardupilot", "jsbsim"): ResponseShaping(0.5, 2.8, 0.1, 0.45, 0.0, 2.8),
    ("ardupilot", "kinematic"): ResponseShaping(0.5, 2.8, 0.3, 0.25, 0.1, 2.8),
}


@dataclass(frozen=True)
class WorldConfig:
    vehicles: tuple[VehicleSpec, ...] = (VehicleSpec(),)
    dynamics: str = "jsbsim"  # physics of the PX4-like vehicles (Tellos are kinematic)
    tick_hz: float = 0.0  # 0: 120 Hz for jsbsim, 50 Hz for kinematic
    person_hz: float = 10.0  # the person model's own step; feeds extrapolate in between
    person_seed: int = 0
    person_static: bool = False
    seed: int = 0  # faults (links, wind, GPS)
    origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # PX4 SITL home
    mav_client_base_port: int = 14540
    mav_local_base_port: int = 14580
    mav_host: str = "127.0.0.1"
    tello_state_port: int = 8890
    tello_cmd_port: int = 8889
    mocap_addr: Addr | None = ("127.0.0.1", 14600)
    mocap_hz: float = 50.0
    follow_target_hz: float = 10.0
    follow_target_addrs: tuple[Addr, ...] = (("127.0.0.1", 14650),)  # aircap fly's default
    follow_target_on_vehicle_links: bool = True  # PX4-like vehicles only (ArduPilot never)
    link: LinkFaultConfig = field(default_factory=LinkFaultConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    gps: GpsConfig = field(default_factory=GpsConfig)
    px4_params: tuple[tuple[str, float], ...] = ()
    px4_stream_rates_hz: tuple[tuple[str, float], ...] = ()  # overrides of PX4 stream rates
    fence_zones: tuple = ()  # aircap.sim_sitl.px4.FenceZone, preloaded as if uploaded
    outbox_limit: int = 100_000
    # "px4": PX4's onboard-link stream rates (px4.DEFAULT_STREAM_RATES_HZ, ~214 msgs/s a
    # vehicle); "campaign": what a flight client needs (px4.CAMPAIGN_STREAM_RATES_HZ, ~31
    # msgs/s). px4_stream_rates_hz overrides either.
    telemetry: str = "px4"
    # > 0: kinematic models integrate in sub-steps of at most this many seconds (same
    # trajectory as a world ticking at 1 / kinematic_substep_s, at a coarser tick's cost).
    kinematic_substep_s: float = 0.0
    # "ardupilot": the MAVLink vehicles are ArduCopter-like (sim_sitl.ardupilot), with
    # ardupilot_params (ArduCopter names) instead of px4_params and an EKF that uses GPS
    # ekf_gps_delay_s after boot. Endpoint keys stay ("px4", i).
    autopilot: str = "px4"
    ardupilot_params: tuple[tuple[str, float], ...] = ()
    ekf_gps_delay_s: float = 35.0
    # "real": the MAVLink vehicles shape velocity setpoints so that their response is the
    # real autopilot's (RESPONSE_SHAPING); "none": the physics' own, faster response
    response: str = "real"

    def __post_init__(self):
        # An empty tuple is the person alone (its FOLLOW_TARGET and mocap feeds), to pair with
        # a real autopilot's SITL.
        if not (isinstance(self.vehicles, tuple)
                and all(isinstance(v, VehicleSpec) for v in self.vehicles)):
            raise ValueError("WorldConfig.vehicles must be a tuple of VehicleSpec")
        if len(self.vehicles) > 64:
            raise ValueError("WorldConfig.vehicles: at most 64 vehicles")
        if self.dynamics not in DYNAMICS:
            raise ValueError(f"WorldConfig.dynamics must be one of {DYNAMICS}, got "
                             f"{self.dynamics!r}")
        for name in ("person_hz", "mocap_hz", "follow_target_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1000.0):
                raise ValueError(f"WorldConfig.{name} must be in [0, 1000] Hz (0 = off)")
        if not (math.isfinite(self.tick_hz) and (self.tick_hz == 0 or 10 <= self.tick_hz <= 2000)):
            raise ValueError("WorldConfig.tick_hz must be 0 (auto) or in [10, 2000]")
        if self.telemetry not in TELEMETRY:
            raise ValueError(f"WorldConfig.telemetry must be one of {TELEMETRY}, got "
                             f"{self.telemetry!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"WorldConfig.autopilot must be one of {AUTOPILOTS}, got "
                             f"{self.autopilot!r}")
        if self.autopilot == "ardupilot" and self.px4_params:
            raise ValueError("WorldConfig.px4_params are PX4 parameters; with autopilot = "
                             "'ardupilot' give ardupilot_params (e.g. FENCE_ACTION)")
        if self.autopilot == "px4" and self.ardupilot_params:
            raise ValueError("WorldConfig.ardupilot_params need autopilot = 'ardupilot'")
        if self.response not in ("real", "none"):
            raise ValueError(f"WorldConfig.response must be 'real' or 'none', got "
                             f"{self.response!r}")
        if not (math.isfinite(self.ekf_gps_delay_s) and 0.0 <= self.ekf_gps_delay_s <= 600.0):
            raise ValueError("WorldConfig.ekf_gps_delay_s must be in [0, 600] s")
        if not (math.isfinite(self.kinematic_substep_s) and 0 <= self.kinematic_substep_s <= 0.1):
            raise ValueError("WorldConfig.kinematic_substep_s must be in [0, 0.1] s (0: off)")
        lat, lon, alt = self.origin
        if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise ValueError(f"WorldConfig.origin must be (lat, lon, alt), got {self.origin!r}")
        for name in ("mav_client_base_port", "mav_local_base_port", "tello_state_port",
                     "tello_cmd_port"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 65000):
                raise ValueError(f"WorldConfig.{name} must be a port number, got {v!r}")
        if self.mocap_addr is not None:
            _check_addr("WorldConfig.mocap_addr", self.mocap_addr)
        for a in self.follow_target_addrs:
            _check_addr("WorldConfig.follow_target_addrs", a)
        for name, typ in (("link", LinkFaultConfig), ("wind", WindConfig), ("gps", GpsConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ValueError(f"WorldConfig.{name} must be a {typ.__name__}")

    @property
    def effective_tick_hz(self) -> float:
        if self.tick_hz:
            return float(self.tick_hz)
        return 120.0 if self.dynamics == "jsbsim" else 50.0

    @property
    def num_px4(self) -> int:
        return sum(v.kind == "px4" for v in self.vehicles)

    @property
    def num_tello(self) -> int:
        return sum(v.kind == "tello" for v in self.vehicles)


def _step_one_person(pb, dt: float) -> None:
    """Scalar twin of :meth:`aircap.task.person.PersonBatch.step` for a batch of one.

    The world has one person; for one scene the reference's ~15 numpy calls cost ~50 us a
    step (the largest share of a campaign tick), this ~10 us. Same arithmetic in the same
    order, on the batch's own arrays (so ``world.person`` stays the reference object);
    ``np.hypot`` and the reference's goal / speed / gait functions are called as they are,
    so the random stream and the thresholds see the same numbers.
    ``tests/test_sitl_campaign.py`` checks it against the reference, step by step.
    """
    from aircap.task.person import draw_goals, draw_speeds, gait_phase_rate

    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        pb.dropped_steps += 1
        return
    cfg = pb.cfg
    dt = float(dt)
    pb.time_s += dt
    pos, vel = pb.position, pb.velocity
    vel[:] = 0.0
    if cfg.static:
        return
    sl = float(pb.stand_left_s[0])
    active = not (sl > 0.0)
    pb.stand_left_s[0] = max(sl - dt, 0.0)
    px, py = float(pos[0, 0]), float(pos[0, 1])
    gx, gy = float(pb.goal[0, 0]), float(pb.goal[0, 1])
    dx, dy = gx - px, gy - py
    dist = float(np.hypot(dx, dy))
    heading = math.atan2(dy, dx)
    yaw = float(pb.yaw[0])
    pi = math.pi
    err = (heading - yaw + pi) % (2.0 * pi) - pi
    turning = active and abs(err) > cfg.turn_threshold_rad
    walking = active and not turning
    if walking:
        new_yaw = heading
    elif turning:
        keep = (1.0 - cfg.turn_fraction) ** (cfg.turn_update_hz * dt)
        new_yaw = yaw + err * (1.0 - keep)
    else:
        new_yaw = yaw
    pb.yaw[0] = (new_yaw + pi) % (2.0 * pi) - pi
    step_len = min(float(pb.speed[0]) * dt, dist) if walking else 0.0
    if dist > 1e-12:
        mx, my = dx / dist * step_len, dy / dist * step_len
    else:
        mx = my = 0.0
    px, py = px + mx, py + my
    pos[0, 0], pos[0, 1] = px, py
    vel[0, 0], vel[0, 1] = mx / dt, my / dt
    if active and float(np.hypot(gx - px, gy - py)) < cfg.goal_reach_m:
        pb.goal[0:1] = draw_goals(cfg, pb.rng, pb.goal[0:1].copy())
        pb.speed[0:1] = draw_speeds(cfg, pb.rng, 1)
        pb.goals_reached[0] += 1
    v = step_len / dt
    gs = float(pb.gait_speed[0])
    gs = gs + (v - gs) * (1.0 - math.exp(-dt / cfg.gait_tau_s))
    pb.gait_speed[0] = gs
    pb.phase[0] = (float(pb.phase[0]) + float(gait_phase_rate(gs, cfg.height_m)) * dt) % \
        (2.0 * pi)


def campaign_config(vehicles: tuple[VehicleSpec, ...], **overrides) -> WorldConfig:
    """The long-campaign world (``aircap sitl --campaign``; ``aircap bench sitl``'s
    "kinematic campaign" line): kinematic physics ticked at 10 Hz and integrated in 50 Hz
    sub-steps (the task model's own dynamics rate, so the trajectory is the 50 Hz one),
    campaign telemetry (pose at 10 Hz, the rest at 0.5-2 Hz), the person stepped at 2 Hz
    (it walks straight between goals, so the feeds' extrapolation is exact while walking),
    FOLLOW_TARGET at 10 Hz to ``follow_target_addrs`` only and mocap off. What it leaves
    out next to the default world: PX4-rate streams, FOLLOW_TARGET on the vehicle links,
    mocap ODOMETRY (pass ``mocap_hz`` to have it) and JSBSim's attitude dynamics.
    """
    kw = dict(dynamics="kinematic", tick_hz=10.0, kinematic_substep_s=0.02,
              telemetry="campaign", person_hz=2.0, mocap_hz=0.0, follow_target_hz=10.0,
              follow_target_on_vehicle_links=False)
    kw.update(overrides)
    return WorldConfig(vehicles=vehicles, **kw)


def _check_addr(name, a) -> None:
    if not (isinstance(a, tuple) and len(a) == 2 and isinstance(a[0], str)
            and isinstance(a[1], int) and 1 <= a[1] <= 65535):
        raise ValueError(f"{name}: need (host, port), got {a!r}")


class _Endpoint:
    """A core's link: local address, default destination, fault queues both ways."""

    __slots__ = ("key", "local", "remote", "rx", "tx", "q")

    def __init__(self, key, local: Addr, remote: Addr | None, rx: FaultyLink, tx: FaultyLink,
                 clean: bool = False):
        self.key, self.local, self.remote, self.rx, self.tx = key, local, remote, rx, tx
        # clean links (no loss, latency or drop window): outgoing items wait in this list
        # until the end of the tick instead of the fault heap (same order, same counters)
        self.q: list | None = [] if clean else None


class SitlWorld:
    """N PX4-like and M Tello-like vehicles and one person on a simulated clock."""

    def __init__(self, config: WorldConfig | None = None):
        from aircap.task.person import PersonBatch, PersonConfig

        from .px4 import GeoOrigin, Px4Config, Px4Vehicle
        from .tello import TelloConfig, TelloVehicle

        self.cfg = cfg = config or WorldConfig()
        self.dt = 1.0 / cfg.effective_tick_hz
        self.t = 0.0
        self._tick = 0
        ss = np.random.SeedSequence(cfg.seed)
        self._rngs = iter(np.random.default_rng(s) for s in ss.spawn(4 * len(cfg.vehicles) + 8))
        self.px4: list = []
        self.tellos: list = []
        self.models: list = []  # FaultedModel per vehicle, in cfg.vehicles order
        self.endpoints: dict = {}
        self._ep: dict = {}
        origin = GeoOrigin(*cfg.origin)
        self.origin = origin
        rates = cfg.px4_stream_rates_hz
        if cfg.telemetry == "campaign":
            from .px4 import CAMPAIGN_STREAM_RATES_HZ

            rates = CAMPAIGN_STREAM_RATES_HZ + tuple(rates)
        self._clean = cfg.link.is_clean
        self._rx_pending = 0  # datagrams handed to deliver() not yet given to a core
        shaping = RESPONSE_SHAPING[(cfg.autopilot, cfg.dynamics)] \
            if cfg.response == "real" else ResponseShaping()
        if cfg.autopilot == "ardupilot":
            from .ardupilot import ArduCopterConfig, ArduCopterVehicle

            mav_cls = ArduCopterVehicle
            px4_cfg = ArduCopterConfig(physics_dt_s=self.dt, params=cfg.ardupilot_params,
                                       stream_rates_hz=rates,
                                       ekf_gps_delay_s=cfg.ekf_gps_delay_s,
                                       response=shaping)
        else:
            mav_cls = Px4Vehicle
            px4_cfg = Px4Config(physics_dt_s=self.dt, params=cfg.px4_params,
                                stream_rates_hz=rates, response=shaping)
        for spec in cfg.vehicles:
            if spec.kind == "px4":
                i = len(self.px4)
                model = self._model(spec, cfg.dynamics)
                core = mav_cls(i, model, px4_cfg, origin)
                if cfg.fence_zones:
                    core.fence = list(cfg.fence_zones)
                self.px4.append(core)
                key = ("px4", i)
                self._add_ep(key, (cfg.mav_host, cfg.mav_local_base_port + i),
                             (cfg.mav_host, cfg.mav_client_base_port + i))
            else:
                j = len(self.tellos)
                model = self._model(spec, "tello")
                ip = spec.bind_ip or f"127.0.0.{2 + j}"
                core = TelloVehicle(j, model, TelloConfig(state_port=cfg.tello_state_port),
                                    spec.spawn_enu_m, spec.yaw_rad, battery=model.battery)
                core.step(0.0)  # start its clock at t = 0
                self.tellos.append(core)
                self._add_ep(("tello", j), (ip, cfg.tello_cmd_port), None)
            self.models.append(model)
        # mocap body ids: drone k (in cfg.vehicles order) is id k + 1, so PX4 vehicle i keeps
        # its MAVLink system id i + 1 when the PX4 vehicles come first (the usual layout).
        self.body_ids = [k + 1 for k in range(len(cfg.vehicles))]
        self._add_ep(("mocap",), (cfg.mav_host, 0), cfg.mocap_addr)
        self._add_ep(("gcs",), (cfg.mav_host, 0), None)
        self.person = PersonBatch(PersonConfig(static=cfg.person_static), 1,
                                  np.random.default_rng(cfg.person_seed))
        self._person_dt = 1.0 / cfg.person_hz if cfg.person_hz else math.inf
        self._next_person_t = 0.0
        self._person_t = 0.0  # simulated time the person model has reached
        p = self.person
        self._person_cache = (tuple(float(x) for x in p.position[0]),
                              tuple(float(x) for x in p.velocity[0]), float(p.yaw[0]))
        self.mocap = MocapFeed()
        self.follow = FollowTargetFeed(*cfg.origin)
        self._next_mocap_t = 0.0
        self._next_follow_t = 0.0
        self.outbox: deque = deque()
        self.counters = {"outbox_overflow": 0, "rx_unknown_endpoint": 0, "ticks": 0}

    # -- construction helpers --------------------------------------------------------------
    def _model(self, spec: VehicleSpec, dynamics: str) -> FaultedModel:
        cfg = self.cfg
        # landing speed: PX4's MPC_LAND_SPEED 0.7 m/s, ArduCopter's LAND_SPEED 0.5 m/s
        land = 0.5 if cfg.autopilot == "ardupilot" else 0.7
        if dynamics == "jsbsim":
            from .jsbsim_model import F450Config, JsbsimVehicle

            inner = JsbsimVehicle(F450Config(physics_hz=cfg.effective_tick_hz,
                                             origin_lat_deg=cfg.origin[0],
                                             origin_lon_deg=cfg.origin[1],
                                             origin_alt_m=cfg.origin[2],
                                             land_speed_m_s=land))
        else:
            from .kinematic import KinematicVehicle

            if dynamics == "tello":
                from .tello import tello_kinematic_config

                kcfg = tello_kinematic_config()
            else:
                from .kinematic import KinematicConfig

                kcfg = KinematicConfig(land_speed_m_s=land)
            if cfg.kinematic_substep_s:
                import dataclasses

                kcfg = dataclasses.replace(kcfg, max_substep_s=cfg.kinematic_substep_s)
            inner = KinematicVehicle(kcfg)
        inner.reset(spec.spawn_enu_m, spec.yaw_rad)
        bcfg = spec.battery or (TELLO_BATTERY if spec.kind == "tello" else BatteryConfig())
        wind_rng, gps_rng = next(self._rngs), next(self._rngs)
        wind = Wind(cfg.wind, wind_rng) if (cfg.wind.gust_std_m_s > 0
                                            or any(cfg.wind.mean_enu_m_s)) else None
        g = cfg.gps
        gps = Gps(g, gps_rng) if spec.kind == "px4" else None
        if gps is not None and not (g.noise_std_m or g.drift_m_per_sqrt_s or g.dropout_windows):
            gps = None
        return FaultedModel(inner, 0.0, wind=wind, battery=Battery(bcfg), gps=gps)

    def _add_ep(self, key, local: Addr, remote: Addr | None) -> None:
        ep = _Endpoint(key, local, remote, FaultyLink(self.cfg.link, next(self._rngs)),
                       FaultyLink(self.cfg.link, next(self._rngs)), self._clean)
        self._ep[key] = ep
        self.endpoints[key] = local

    # -- I/O with the shell -----------------------------------------------------------------
    def deliver(self, key, data: bytes, addr: Addr) -> None:
        """A datagram arrived on endpoint ``key`` from ``addr`` (at the current sim time)."""
        ep = self._ep.get(key)
        if ep is None or key[0] not in ("px4", "tello"):
            self.counters["rx_unknown_endpoint"] += 1
            return
        ep.rx.push((bytes(data), addr), self.t)
        self._rx_pending += 1

    def drain_outbox(self) -> list[tuple[object, bytes, Addr]]:
        """(endpoint key, datagram, destination) sent since the last drain, in order."""
        out = list(self.outbox)
        self.outbox.clear()
        return out

    def _send(self, ep: _Endpoint, data: bytes, addr: Addr | None) -> None:
        if addr is None:
            return
        if ep.q is not None:
            ep.q.append((data, addr))
        else:
            ep.tx.push((data, addr), self.t)

    # -- the clock ---------------------------------------------------------------------------
    def step(self) -> None:
        """One tick of ``1 / tick_hz`` simulated seconds."""
        cfg = self.cfg
        now = self.t
        eps = self._ep
        # 1. inbound due now (skipped while nothing was delivered and nothing is in flight)
        if self._rx_pending:
            pending = 0
            for core in self.px4:
                ep = eps[("px4", core.instance)]
                for data, _addr in ep.rx.pop_due(now):
                    core.receive(data, now)
                pending += len(ep.rx)
            for core in self.tellos:
                ep = eps[("tello", core.index)]
                for data, addr in ep.rx.pop_due(now):
                    core.receive(data, addr, now)
                pending += len(ep.rx)
            self._rx_pending = pending
        # 2. physics to the end of the tick
        self._tick += 1
        t1 = self._tick * self.dt
        for core in self.px4:
            core.step(t1)
        for core in self.tellos:
            core.step(t1)
        # 3. person (person_hz 0: never stepped, it stays where it started)
        if cfg.person_hz and t1 >= self._next_person_t:
            _step_one_person(self.person, self._person_dt)
            self._person_t = self._next_person_t + self._person_dt
            self._next_person_t += self._person_dt
            p = self.person
            self._person_cache = (tuple(float(x) for x in p.position[0]),
                                  tuple(float(x) for x in p.velocity[0]), float(p.yaw[0]))
        self.t = t1
        # 4. outputs
        for core in self.px4:
            out = core.poll(t1)
            if out:
                ep = eps[("px4", core.instance)]
                if ep.q is not None:
                    r = ep.remote
                    ep.q.extend([(d, r) for d in out])
                else:
                    for d in out:
                        ep.tx.push((d, ep.remote), t1)
        for core in self.tellos:
            ep = eps[("tello", core.index)]
            for d, addr in core.poll(t1):
                self._push(ep, (d, addr), t1)
        if cfg.follow_target_hz and t1 >= self._next_follow_t:
            self._next_follow_t = max(self._next_follow_t + 1.0 / cfg.follow_target_hz, t1)
            self._emit_follow(t1)
        if cfg.mocap_hz and cfg.mocap_addr is not None and t1 >= self._next_mocap_t:
            self._next_mocap_t = max(self._next_mocap_t + 1.0 / cfg.mocap_hz, t1)
            self._emit_mocap(t1)
        # 5. fault-delayed outputs due now
        box = self.outbox
        for ep in eps.values():
            q = ep.q
            if q:
                n = len(q)
                c = ep.tx.counters
                c["sent"] += n
                c["delivered"] += n
                key = ep.key
                if len(box) + n <= cfg.outbox_limit:
                    box.extend([(key, data, addr) for data, addr in q])
                else:
                    for data, addr in q:
                        if len(box) >= cfg.outbox_limit:
                            box.popleft()
                            self.counters["outbox_overflow"] += 1
                        box.append((key, data, addr))
                q.clear()
            elif q is None and len(ep.tx):
                for data, addr in ep.tx.pop_due(t1):
                    if len(box) >= cfg.outbox_limit:
                        box.popleft()
                        self.counters["outbox_overflow"] += 1
                    box.append((ep.key, data, addr))
        self.counters["ticks"] += 1

    def step_until(self, t: float, max_ticks: int = 10_000_000) -> None:
        n = 0
        while self.t + 1e-9 < t and n < max_ticks:
            self.step()
            n += 1

    @staticmethod
    def _push(ep: _Endpoint, item, t: float) -> None:
        if ep.q is not None:
            ep.q.append(item)
        else:
            ep.tx.push(item, t)

    # -- feeds -------------------------------------------------------------------------------
    def person_state(self):
        """(position ENU, velocity ENU, yaw) of the person's pelvis point at the world time
        (extrapolated with the velocity from the person model's last step, at most one
        ``1 / person_hz`` ago)."""
        pos, vel, yaw = self._person_cache
        dt = self.t - self._person_t
        if dt:
            pos = (pos[0] + vel[0] * dt, pos[1] + vel[1] * dt, pos[2] + vel[2] * dt)
        return pos, vel, yaw

    def _emit_follow(self, t: float) -> None:
        pos, vel, yaw = self.person_state()
        data = self.follow.follow_target(t, pos, vel, yaw)
        push = self._push
        if self.cfg.follow_target_on_vehicle_links and self.cfg.autopilot == "px4":
            for core in self.px4:  # (real ArduPilot never sends FOLLOW_TARGET on its link)
                ep = self._ep[("px4", core.instance)]
                push(ep, (data, ep.remote), t)
        gcs = self._ep[("gcs",)]
        for a in self.cfg.follow_target_addrs:
            push(gcs, (data, a), t)

    def _emit_mocap(self, t: float) -> None:
        ep = self._ep[("mocap",)]
        pos, vel, yaw = self.person_state()
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        push = self._push
        push(ep, (self.mocap.odometry(0, t, pos, vel, (cy, 0.0, 0.0, sy)), ep.remote), t)
        for bid, m in zip(self.body_ids, self.models):
            s = m.state
            push(ep, (self.mocap.odometry(bid, t, s.position_enu_m, s.velocity_enu_m_s,
                                          s.quaternion_enu_flu, s.angular_rate_flu_rad_s),
                      ep.remote), t)

    # -- summaries ---------------------------------------------------------------------------
    def describe_endpoints(self) -> list[str]:
        """Human-readable list of what the world serves (printed by ``aircap sitl``)."""
        c = self.cfg
        lines = []
        for core in self.px4:
            ep = self._ep[("px4", core.instance)]
            lines.append(f"{c.autopilot} {core.instance}: MAVLink sysid {core.system_id} udp "
                         f"{ep.local[0]}:{ep.local[1]} -> {ep.remote[0]}:{ep.remote[1]} "
                         f"(client: udpin://0.0.0.0:{ep.remote[1]})")
        for core in self.tellos:
            ep = self._ep[("tello", core.index)]
            lines.append(f"tello {core.index}: SDK 2.0 udp {ep.local[0]}:{ep.local[1]}, "
                         f"state -> <client>:{c.tello_state_port}")
        if c.mocap_addr is not None and c.mocap_hz:
            lines.append(f"mocap: ODOMETRY (LOCAL_NED, person id 0, drone k id k+1) "
                         f"{c.mocap_hz:g} Hz -> {c.mocap_addr[0]}:{c.mocap_addr[1]}")
        if c.follow_target_hz:
            dests = [f"{a[0]}:{a[1]}" for a in c.follow_target_addrs]
            if c.follow_target_on_vehicle_links and self.px4 and c.autopilot == "px4":
                dests.append(f"every {c.autopilot} link")
            lines.append(f"person: FOLLOW_TARGET sysid 250 {c.follow_target_hz:g} Hz -> "
                         + ", ".join(dests))
        o = c.origin
        lines.append(f"origin: lat {o[0]:.6f} lon {o[1]:.6f} alt {o[2]:.1f} m; "
                     f"tick {self.cfg.effective_tick_hz:g} Hz, dynamics {c.dynamics}"
                     + (f" (sub-steps {c.kinematic_substep_s:g} s)" if c.kinematic_substep_s
                        else "") + f", telemetry {c.telemetry}")
        return lines

    def stats(self) -> dict:
        out = {"t_s": self.t, **self.counters}
        for core in self.px4:
            out[f"px4_{core.instance}_drops"] = sum(core.drops.values())
        for core in self.tellos:
            out[f"tello_{core.index}"] = dict(core.counters)
        links = {}
        for key, ep in self._ep.items():
            links["/".join(map(str, key))] = {"rx": dict(ep.rx.counters),
                                              "tx": dict(ep.tx.counters)}
        out["links"] = links
        return out
