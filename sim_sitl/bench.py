"""``aircap bench sitl``: real-time factor of the SITL world.

What one measured run includes (per simulated tick, all in one process on one core):
every vehicle's PX4-like protocol core (state machine, failsafe checks) and physics
(JSBSim F450 + our controller at 120 Hz, or the kinematic model at 50 Hz), the walking
person, and *full telemetry*: every stream of ``Px4Vehicle.poll()`` at PX4's default
rates encoded by pymavlink, FOLLOW_TARGET at 10 Hz on every link and mocap ODOMETRY of every
body at 50 Hz, all pushed through the (clean) fault links into the outbox, which is
drained each tick. No sockets (sendto would add ~5 us per datagram).

The fifth line, ``2 x kinematic CAMPAIGN``, is a different world on purpose: the long-
campaign configuration :func:`aircap.sim_sitl.world.campaign_config` (kinematic physics
ticked at 10 Hz in 50 Hz sub-steps, the PX4 streams at the rates a flight client needs:
pose 10 Hz, the rest 0.5-2 Hz; person at 2 Hz; FOLLOW_TARGET 10 Hz to the flight app only;
no mocap). Its JSON entry has ``"telemetry": "campaign"``; the four PX4-rate lines have
``"telemetry": "px4"``. It is timed over 10x the simulated seconds (it is that much faster).
Each case is timed ``--repeats`` times (default 3) in a row on the same world and the
fastest stretch is reported, as ``timeit`` does.

Before timing, each vehicle is armed and sent a takeoff over MAVLink (COMMAND_LONG through
``world.deliver``) and flown up, so the controller and JSBSim run airborne (a vehicle
resting on the ground is parked and costs almost nothing). JSON:
``{"results": [{"vehicles": N, "dynamics": D, "realtime_factor": X, ...}]}`` where
``realtime_factor`` is simulated seconds per wall second; ``real_autopilots`` holds the
real PX4 SIH's and ArduCopter's (one vehicle each, their own physics, asked for
``--real-speed``, each in a private network namespace), measured in the same run; the extra fields give simulated
seconds per CPU second of this process (``realtime_factor_cpu``: the figure to compare on a
shared, loaded machine), where the CPU time goes (``time_shares``: physics models, PX4
cores' ``poll()`` = telemetry encoding, the rest = PX4 state machines, world, feeds,
person) and the same world with every PX4 stream and feed off (``*_no_telemetry*``).
"""

from __future__ import annotations

import gc
import json
import math
import time

CASES = ((1, "jsbsim", "px4"), (2, "jsbsim", "px4"), (10, "jsbsim", "px4"),
         (2, "kinematic", "px4"), (2, "kinematic", "campaign"))


def _command(sysid: int, cmd: int, *params) -> bytes:
    from pymavlink.dialects.v20 import common as mav2

    class _W:
        buf = b""

        def write(self, b):
            self.buf = bytes(b)

    w = _W()
    m = mav2.MAVLink(w, srcSystem=255, srcComponent=190)
    p = list(params) + [0.0] * (7 - len(params))
    m.command_long_send(sysid, 1, cmd, 0, *p)
    return w.buf


def airborne_world(n: int, dynamics: str, seed: int = 0, climb_s: float = 12.0,
                   telemetry: bool = True, campaign: bool = False):
    """A world with n PX4-like vehicles armed, taken off and hovering (for benches/tests).

    ``telemetry`` False sets every PX4 stream to 0 Hz and turns the feeds off (the
    physics-and-protocol-only figure the bench prints next to the full one). ``campaign``
    True: :func:`~aircap.sim_sitl.world.campaign_config` (``dynamics`` must be kinematic).
    """
    from .cmd_sitl import default_vehicles
    from .px4 import DEFAULT_STREAM_RATES_HZ
    from .world import SitlWorld, WorldConfig, campaign_config

    extra = {}
    if not telemetry:
        extra = {"px4_stream_rates_hz": tuple((k, 0.0) for k, _ in DEFAULT_STREAM_RATES_HZ),
                 "mocap_hz": 0.0, "follow_target_hz": 0.0}
    if campaign:
        if dynamics != "kinematic":
            raise ValueError("airborne_world: the campaign configuration is kinematic")
        cfg = campaign_config(default_vehicles(n, 0), seed=seed, **extra)
    else:
        cfg = WorldConfig(vehicles=default_vehicles(n, 0), dynamics=dynamics, seed=seed, **extra)
    w = SitlWorld(cfg)
    w.step_until(1.0)
    for core in w.px4:
        w.deliver(("px4", core.instance), _command(core.system_id, 400, 1.0), ("127.0.0.1", 1))
    w.step_until(1.5)
    for core in w.px4:
        w.deliver(("px4", core.instance), _command(core.system_id, 22, *([float("nan")] * 6),
                                                   float(w.origin.alt_m + 2.5)),
                  ("127.0.0.1", 1))
    w.step_until(1.5 + climb_s)
    w.drain_outbox()
    return w


def _timed(w, sim_s: float, split: bool):
    """Run sim_s; returns (wall, datagrams, shares) with shares the CPU time spent in the
    physics models, in the PX4 cores' poll (telemetry encoding) and in the rest (CPU time of
    this thread, so that a busy shared machine does not skew them)."""
    acc = {"physics": 0.0, "px4_poll": 0.0}
    cpu0 = time.thread_time()
    if split:
        pc = time.thread_time

        def wrap(obj, name, key):
            f = getattr(obj, name)

            def g(*a):
                t = pc()
                r = f(*a)
                acc[key] += pc() - t
                return r
            setattr(obj, name, g)
        for core in w.px4:
            wrap(core.model, "step", "physics")
            wrap(core, "poll", "px4_poll")
    t0_sim, t0 = w.t, time.perf_counter()
    datagrams = 0
    while w.t < t0_sim + sim_s - 1e-9:
        w.step()
        datagrams += len(w.outbox)
        w.outbox.clear()
    wall = time.perf_counter() - t0
    cpu = time.thread_time() - cpu0
    shares = {}
    if split and cpu > 0:
        shares = {k: round(v / cpu, 3) for k, v in acc.items()}
        shares["rest"] = round(1.0 - sum(shares.values()), 3)
    return wall, datagrams, shares


def measure(n: int, dynamics: str, sim_s: float = 10.0, split: bool = True,
            telemetry: str = "px4", repeats: int = 3) -> dict:
    campaign = telemetry == "campaign"
    w = airborne_world(n, dynamics, campaign=campaign)
    airborne = sum(not c.state.on_ground for c in w.px4)
    # best of `repeats` consecutive stretches of sim_s (as timeit takes the minimum: on a
    # shared machine the slow runs measure the neighbours), after collecting the previous
    # cases' garbage (JSBSim worlds) so that it is not collected inside the timing
    wall = cpu = math.inf
    datagrams = 0
    for _ in range(repeats):
        gc.collect()
        cpu0 = time.process_time()
        wall_k, datagrams, _ = _timed(w, sim_s, False)
        cpu_k = time.process_time() - cpu0
        wall, cpu = min(wall, wall_k), min(cpu, cpu_k)
    r = {"vehicles": n, "dynamics": dynamics, "telemetry": telemetry,
         "label": f"{n} x {dynamics}" + (" CAMPAIGN (10 Hz tick, 50 Hz sub-steps, pose 10 Hz, "
                                         "no mocap)" if campaign else
                                         " (PX4-rate telemetry, mocap 50 Hz)"),
         "realtime_factor": round(sim_s / wall, 2),
         # on a shared machine the process may get a fraction of a core: sim s per CPU s
         "realtime_factor_cpu": round(sim_s / cpu, 2) if cpu > 0 else None,
         "sim_s": sim_s, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "repeats": repeats,
         "tick_hz": w.cfg.effective_tick_hz, "airborne": airborne,
         "datagrams_per_sim_s": round(datagrams / sim_s, 1)}
    if split:  # second pass, instrumented: where the time goes (adds a little overhead)
        _, _, r["time_shares"] = _timed(w, sim_s, True)
        w2 = airborne_world(n, dynamics, telemetry=False, campaign=campaign)
        wall2 = c2 = math.inf
        for _ in range(repeats):
            gc.collect()
            c0 = time.process_time()
            wall_k, _, _ = _timed(w2, sim_s, False)
            wall2, c2 = min(wall2, wall_k), min(c2, time.process_time() - c0)
        r["realtime_factor_no_telemetry"] = round(sim_s / wall2, 2)
        r["realtime_factor_no_telemetry_cpu"] = round(sim_s / c2, 2) if c2 > 0 else None
    return r


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.add_argument("--sim-seconds", type=float, default=10.0,
                   help="simulated seconds timed per case (default 10)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed stretches per case; the fastest is reported (default 3)")
    p.add_argument("--no-split", action="store_true",
                   help="skip the instrumented pass and the no-telemetry pass")
    p.add_argument("--no-real", action="store_true",
                   help="skip the real autopilots' lines (PX4 1.14 SIH, ArduCopter 4.7 from "
                        "$AIRCAP_AUTOPILOTS or ../shared/autopilots, when found)")
    p.add_argument("--real-speed", type=float, default=20.0,
                   help="speed-up asked of the real autopilots (default 20)")
    p.add_argument("--cases", default="",
                   help="comma list like 1:jsbsim,2:kinematic,2:kinematic:campaign "
                        "(default: the five standard)")


def run(args) -> int:
    cases = CASES
    if args.cases:
        try:
            cases = tuple(_case(c) for c in args.cases.split(","))
        except ValueError:
            print("aircap bench sitl: --cases like 1:jsbsim,2:kinematic,2:kinematic:campaign",
                  flush=True)
            return 2
    results = []
    for n, dyn, tel in cases:
        sim_s = args.sim_seconds * (10.0 if tel == "campaign" else 1.0)
        r = measure(n, dyn, sim_s, split=not args.no_split, telemetry=tel,
                    repeats=max(1, args.repeats))
        results.append(r)
        if not args.json:
            name = dyn + (" CAMPAIGN" if tel == "campaign" else "")
            print(f"{n:3d} x {name:18s}: {r['realtime_factor']:8.1f}x real time "
                  f"({r['realtime_factor_cpu']:.1f}x per CPU second; "
                  f"{r['sim_s']:g} sim s in {r['wall_s']:.2f} s wall, tick {r['tick_hz']:g} Hz, "
                  f"{r['airborne']}/{n} airborne, {r['datagrams_per_sim_s']:.0f} datagrams/sim s)",
                  flush=True)
            if "time_shares" in r:
                sh = r["time_shares"]
                print(f"      CPU: physics {sh['physics']:.0%}, PX4 telemetry encoding "
                      f"{sh['px4_poll']:.0%}, rest {sh['rest']:.0%}; without telemetry "
                      f"{r['realtime_factor_no_telemetry']:.1f}x "
                      f"({r['realtime_factor_no_telemetry_cpu']:.1f}x per CPU second)", flush=True)
    real = [] if args.no_real else real_autopilots(args.real_speed, args.sim_seconds)
    if not args.json:
        for r in real:
            if "error" in r:
                print(f"real {r['kind']:9s}: not measured ({r['error']})", flush=True)
            else:
                print(f"real {r['kind']:9s}: {r['realtime_factor']:8.1f}x real time (asked "
                      f"{r['speed_asked']:g}x; {r['sim_s']:g} sim s in {r['wall_s']:g} s wall, "
                      f"{r['cpu_s']} CPU s, 1 vehicle, its own physics)", flush=True)
    if args.json:
        print(json.dumps({"results": results, "real_autopilots": real}))
    return 0


def real_autopilots(speed: float, seconds: float) -> list[dict]:
    """The real PX4 SIH's and ArduCopter's real-time factor at ``speed`` (each in its own
    network namespace), beside the emulation's; one dict per autopilot found, with
    ``error`` where it could not be measured."""
    from .autopilots import APM_NAME, PX4_NAME, autopilots_dir, rtf_in_netns

    base = autopilots_dir()
    out = []
    for kind, name, exe in (("px4", PX4_NAME, "bin/px4"), ("ardupilot", APM_NAME, "arducopter")):
        if (base / name / exe).exists():
            out.append(rtf_in_netns(kind, speed, seconds))
    return out


def _case(text: str) -> tuple[int, str, str]:
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(text)
    n, dyn, tel = int(parts[0]), parts[1], parts[2] if len(parts) == 3 else "px4"
    if n < 1 or dyn not in ("jsbsim", "kinematic") or tel not in ("px4", "campaign") or \
            (tel == "campaign" and dyn != "kinematic"):
        raise ValueError(text)
    return n, dyn, tel
