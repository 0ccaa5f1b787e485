"""``aircap sitl``: simulated PX4-like and Tello-like vehicles and the walking person on loopback.

    aircap sitl --vehicles 2 --tello 1 --speed 1 --duration 600
    aircap sitl --scenario docs/examples/scenario_faults.toml --speed 5

It prints every endpoint it serves, then runs until the duration ends or SIGINT/SIGTERM.
``--speed X`` paces simulated time at X times the wall clock (X = 1 real time; 0 = as fast
as the CPU allows). Simulated time is what every message carries; the PX4-like vehicles
publish it with SYSTEM_TIME and answer TIMESYNC.

:func:`serve` is the asyncio shell around :class:`~aircap.sim_sitl.world.SitlWorld`: it binds
one UDP socket per world endpoint, feeds received datagrams to the world, steps the world
to the paced time and sends what the world's outbox holds. Tests use it directly.
"""

from __future__ import annotations

import asyncio
import math
import signal
import sys
import time

MAX_STEP_WALL_S = 0.02  # at most this much wall time stepping before the loop breathes
MAX_LAG_SIM_S = 0.25  # behind the paced clock by more: slow the clock, do not burst


def default_vehicles(n_px4: int, n_tello: int):
    """PX4-like vehicles on an 8 m circle around the person's start, facing it (the
    reference's reset), Tellos on a 6 m circle; all on the ground."""
    from .world import VehicleSpec

    out = []
    for i in range(n_px4):
        a = -math.pi / 2 + 2 * math.pi * i / max(n_px4, 1)
        out.append(VehicleSpec("px4", (round(8 * math.cos(a), 3), round(8 * math.sin(a), 3),
                                       0.0), yaw_rad=a + math.pi))
    for j in range(n_tello):
        a = math.pi / 2 + 2 * math.pi * j / max(n_tello, 1)
        out.append(VehicleSpec("tello", (round(6 * math.cos(a), 3), round(6 * math.sin(a), 3),
                                         0.0), yaw_rad=a + math.pi))
    return tuple(out)


async def serve(world, speed: float = 1.0, duration_s: float | None = None,
                stop: asyncio.Event | None = None, ready=None) -> dict:
    """Run ``world`` on loopback until ``duration_s`` (simulated) or ``stop`` is set.

    ``ready``: optional callable, called with {key: bound address} once every socket is
    bound (tests use it to learn ephemeral ports). Returns a summary dict.
    """
    from .tello_udp import UdpEndpoint

    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    eps = {}
    try:
        for key, local in world.endpoints.items():
            eps[key] = await UdpEndpoint(key, local, world.deliver).open()
        if ready is not None:
            ready({k: e.local for k, e in eps.items()})
        wall0, sim0 = loop.time(), world.t
        sim_start = sim0
        cpu0 = time.process_time()
        lagging = 0.0
        while not stop.is_set() and (duration_s is None or world.t < duration_s - 1e-9):
            target = sim0 + (loop.time() - wall0) * speed if speed > 0 else math.inf
            if target - world.t > MAX_LAG_SIM_S:
                # The CPU cannot keep this pace: let simulated time run slower rather than
                # stepping a long burst with no input delivered (clients would see gaps).
                lagging += target - world.t - MAX_LAG_SIM_S
                sim0 -= target - world.t - MAX_LAG_SIM_S
                target = world.t + MAX_LAG_SIM_S
            if duration_s is not None:
                target = min(target, duration_s)
            t_break = time.perf_counter() + MAX_STEP_WALL_S
            while world.t + 1e-9 < target:
                world.step()
                if world.outbox and len(world.outbox) > 256:
                    _flush(world, eps)
                if time.perf_counter() > t_break:
                    break
            _flush(world, eps)
            if speed > 0:
                delay = wall0 + (world.t + world.dt - sim0) / speed - loop.time()
                if delay > 0:
                    try:
                        await asyncio.wait_for(stop.wait(), delay)
                    except TimeoutError:
                        pass
                    continue
            await asyncio.sleep(0)
        wall = loop.time() - wall0
        return {"sim_s": world.t, "wall_s": wall,
                "realtime_factor": (world.t - sim_start) / wall if wall > 0 else math.inf,
                "cpu_s": time.process_time() - cpu0,
                "sent": sum(e.sent for e in eps.values()),
                "received": sum(e.received for e in eps.values()),
                "socket_errors": sum(e.errors for e in eps.values()),
                "lag_dropped_sim_s": lagging}
    finally:
        for e in eps.values():
            e.close()


def _flush(world, eps) -> None:
    for key, data, addr in world.drain_outbox():
        eps[key].send(data, addr)


def add_arguments(p) -> None:
    p.add_argument("--vehicles", type=int, default=None,
                   help="number of PX4-like MAVLink vehicles (default 1, or the scenario's); "
                        "--vehicles 0 serves the person and its feeds alone, to pair with a "
                        "real autopilot's SITL")
    p.add_argument("--tello", type=int, default=None,
                   help="number of Tello-like vehicles on 127.0.0.2, 127.0.0.3, ... (default 0)")
    p.add_argument("--scenario", default=None, help="scenario TOML (vehicles, fence, faults)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second (1 = real time, 0 = flat out)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds to run (default: the scenario's, else until ^C)")
    p.add_argument("--dynamics", choices=("jsbsim", "kinematic"), default=None,
                   help="physics of the PX4-like vehicles (default jsbsim)")
    p.add_argument("--seed", type=int, default=None, help="fault randomness seed")
    p.add_argument("--person-seed", type=int, default=None, help="walking person's seed")
    p.add_argument("--mocap", default=None, metavar="HOST:PORT",
                   help="where mocap ODOMETRY goes (default 127.0.0.1:14600)")
    p.add_argument("--telemetry", choices=("px4", "campaign"), default=None,
                   help="PX4 stream rates: px4 = PX4's onboard link (default), campaign = what "
                        "a flight client needs (pose 10 Hz, the rest 0.5-2 Hz)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default=None,
                   help="what the MAVLink vehicles speak: px4 (default) or ardupilot (an "
                        "ArduCopter-like emulation: ArduCopter modes, GUIDED, telemetry on "
                        "request; vehicle i then sends to 127.0.0.1:14550+i like ArduPilot SITL)")
    p.add_argument("--ekf-delay", type=float, default=None, metavar="S",
                   help="ardupilot: seconds after boot before its EKF uses GPS and it can arm "
                        "(default 35, as ArduCopter SITL)")
    p.add_argument("--response", choices=("real", "none"), default=None,
                   help="velocity response of the MAVLink vehicles: real (default: shaped "
                        "to the real PX4 / ArduCopter SITL's, measured) or none (the "
                        "physics' own, faster)")
    p.add_argument("--campaign", action="store_true",
                   help="long-campaign preset (world.campaign_config): kinematic physics at "
                        "10 Hz in 50 Hz sub-steps, campaign telemetry, person at 2 Hz, "
                        "FOLLOW_TARGET to the flight app only, mocap off unless --mocap")


def build_world_config(args):
    """WorldConfig and duration from the command line (and scenario). Raises ValueError."""
    import dataclasses

    from .scenario import _addr, load_scenario
    from .world import WorldConfig

    duration = args.duration
    if args.scenario:
        sc = load_scenario(args.scenario)
        cfg = sc.world
        if duration is None:
            duration = sc.duration_s
        if args.vehicles is not None or args.tello is not None:
            cfg = dataclasses.replace(cfg, vehicles=default_vehicles(args.vehicles or 0,
                                                                     args.tello or 0))
    else:
        n, m = (1 if args.vehicles is None else args.vehicles), (args.tello or 0)
        if n < 0 or m < 0:
            raise ValueError("--vehicles/--tello: counts must be >= 0 (0 and 0: the person "
                             "and its feeds alone)")
        if n > 32 or m > 32:
            raise ValueError("--vehicles/--tello: at most 32 of each")
        cfg = WorldConfig(vehicles=default_vehicles(n, m))
    over = {}
    if getattr(args, "campaign", False):
        from .world import campaign_config

        preset = campaign_config(cfg.vehicles)
        for f in ("dynamics", "tick_hz", "kinematic_substep_s", "telemetry", "person_hz",
                  "mocap_hz", "follow_target_hz", "follow_target_on_vehicle_links"):
            over[f] = getattr(preset, f)
        if args.mocap:
            over["mocap_hz"] = 10.0
        if args.dynamics == "jsbsim":
            raise ValueError("--campaign is kinematic; drop --dynamics jsbsim")
    if getattr(args, "telemetry", None):
        over["telemetry"] = args.telemetry
    autopilot = getattr(args, "autopilot", None)
    if autopilot:
        over["autopilot"] = autopilot
        if autopilot == "ardupilot" and cfg.mav_client_base_port == 14540:
            if len(cfg.vehicles) > 30:  # 14550 + i must stay below the local 14580 + i
                raise ValueError("--autopilot ardupilot: at most 30 vehicles on 14550+i")
            over["mav_client_base_port"] = 14550  # ArduPilot SITL's UDP output port
        if autopilot == "ardupilot" and cfg.px4_params:
            raise ValueError("--autopilot ardupilot: the scenario sets PX4 parameters; give it "
                             "[scenario] autopilot = 'ardupilot' instead")
    if getattr(args, "ekf_delay", None) is not None:
        if not (math.isfinite(args.ekf_delay) and 0 <= args.ekf_delay <= 600):
            raise ValueError("--ekf-delay must be in [0, 600] s")
        over["ekf_gps_delay_s"] = args.ekf_delay
    if args.dynamics:
        over["dynamics"] = args.dynamics
    if getattr(args, "response", None):
        over["response"] = args.response
    if args.seed is not None:
        over["seed"] = args.seed
    if args.person_seed is not None:
        over["person_seed"] = args.person_seed
    if args.mocap:
        over["mocap_addr"] = _addr("--mocap", "--mocap", args.mocap)
    if over:
        cfg = dataclasses.replace(cfg, **over)
    if args.speed < 0 or not math.isfinite(args.speed):
        raise ValueError("--speed must be >= 0 (0 = as fast as possible)")
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ValueError("--duration must be > 0")
    return cfg, duration


def run(args) -> int:
    from .world import SitlWorld

    try:
        cfg, duration = build_world_config(args)
    except ValueError as e:
        print(f"aircap sitl: {e}", file=sys.stderr)
        return 2
    world = SitlWorld(cfg)
    flavour = "ArduCopter-like" if cfg.autopilot == "ardupilot" else "PX4-like"
    what = (f"{len(world.px4)} {flavour}, {len(world.tellos)} Tello-like vehicle(s)"
            if cfg.vehicles else "the person and its feeds alone (no vehicle)")
    print(f"aircap sitl: {what}; "
          f"speed {args.speed:g}x; duration {'unbounded' if duration is None else duration}")
    for line in world.describe_endpoints():
        print("  " + line)
    sys.stdout.flush()

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # pragma: no cover - non-POSIX
                pass
        return await serve(world, args.speed, duration, stop)

    try:
        summary = asyncio.run(main())
    except OSError as e:
        print(f"aircap sitl: cannot bind a socket ({e}); is another SITL running?",
              file=sys.stderr)
        return 1
    try:
        print(f"aircap sitl: stopped at t = {summary['sim_s']:.2f} s simulated after "
              f"{summary['wall_s']:.2f} s wall ({summary['realtime_factor']:.1f}x), sent "
              f"{summary['sent']} datagrams, received {summary['received']}")
    except BrokenPipeError:  # e.g. piped into head
        pass
    return 0
