"""The evaluation campaign flown through the SITL: ``aircap eval --sitl [--observe ...]``.

Every method of the fast-model campaign (:mod:`aircap.evaluation.campaign`: policy files,
``orbit``, ``frontal``, ``mpc``) flies the same held-out person trajectories, but through
the whole flight stack instead of the task model:

- the world is :class:`aircap.sim_sitl.world.SitlWorld` in its campaign configuration
  (:func:`~aircap.sim_sitl.world.campaign_config`: kinematic physics in 50 Hz sub-steps,
  campaign telemetry; ticked at 50 Hz) or with JSBSim (``dynamics="jsbsim"``), served on
  loopback by :func:`aircap.sim_sitl.cmd_sitl.serve` at ``speed`` times real time in its own
  thread (:class:`_WorldThread`): PX4-like autopilots speaking real MAVLink;
- the drones of a run are flown by ONE :class:`aircap.flight.app.FlightApp` (the swarm
  config path, a MAVSDK link per vehicle, on the world's simulated time through
  :class:`WorldClock`): pre-flight, take-off, tracking with the safety filter and the
  failsafes in charge, and the end;
- the person is the world's walker seeded with held-out seed r (``person_hz`` 10, the
  recording rate of :func:`aircap.task.person.heldout_trajectories`, so it walks the very
  trajectory the fast campaign replays); the drones see it through FOLLOW_TARGET
  (``observe="mocap"``) or through their cameras (``observe="detector"``: the SITL camera
  server renders each drone's view from the world's mocap feed, and the app's detector
  source runs ArUco + the cooperative person tracker, as ``aircap demo --target detector``);
- each run is scored afterwards from the flight logs against the TRUE person (the recorded
  held-out trajectory, joints included) with the task model's metric definitions
  (:meth:`aircap.task.env.BatchedMocapEnv._evaluate_state`'s numpy path: box centre of the
  projected joints for CPE, in-image joints for visibility, the MoCap model's single- or
  multi-view joint error for MPE), over the ``duration`` seconds after the first tracking
  tick.

Baselines are not ONNX files: :class:`BaselineRuntime` gives orbit / frontal / MPC the
``act(now, obs)`` contract of :class:`aircap.runtime.holder.PolicyRuntime` and the app
flies them through the same code path as a network (the app loads a policy file only when
no runtime is injected).

One run is one SITL world + one FlightApp in one process (``run_sitl_run``); the runs go to
the fast campaign's local process pool or Ray (:func:`aircap.evaluation.campaign.run_tasks`).
Every run gets its own block of 100 loopback ports (``port_base + 100 * slot``) and its own
unix control socket, so parallel runs never collide.

Where the SITL differs from the fast model (said in the report): the drones take off from
the ground 8 m from the person and start tracking some seconds into the trajectory (the
person walks during the take-off), so a run scores a later stretch of the same trajectory;
the fence (50 m square) and the safety layer act; ticks the app could not make on a loaded
machine are not scored (their count is reported).
"""

from __future__ import annotations

import asyncio
import hashlib
import math
import os
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from aircap.evaluation.campaign import COLLISION_M, Job, JobResult

OBSERVE = ("mocap", "detector")
SITL_DYNAMICS = ("kinematic", "jsbsim")
CLOCKS = ("world", "telemetry")
PORTS_PER_RUN = 100
PERSON_DT_S = 0.1  # heldout_trajectories' recording step: the world's person_hz is 1 / this


@dataclass(frozen=True)
class SitlSettings:
    """How the SITL campaign flies (one value for every run)."""

    observe: str = "mocap"  # "mocap": FOLLOW_TARGET of the true person; "detector": cameras
    dynamics: str = "kinematic"  # the campaign world; "jsbsim" for the full airframe model
    speed: float = 8.0  # simulated seconds per wall second of each run
    port_base: int = 30000  # run slot s uses loopback ports port_base + 100 s + (0..99)
    camera_rate_hz: float = 5.0  # detector: frames per simulated second and drone
    timeout_s: float = 0.0  # wall limit of one run; 0 = derived from duration and speed
    keep_logs: bool = True  # keep each run's flight logs under OUT/runs/
    # "world": the app reads the world's simulated time directly (WorldClock); "telemetry":
    # the app's own SimClock, estimated from the telemetry timestamps as `aircap fly
    # --clock sim` does against an external SITL.
    clock: str = "world"
    world_tick_hz: float = 50.0  # kinematic world: ticks per simulated second (50 Hz sub-steps)

    def __post_init__(self):
        if self.observe not in OBSERVE:
            raise ValueError(f"SitlSettings.observe must be one of {OBSERVE}, got {self.observe!r}")
        if self.dynamics not in SITL_DYNAMICS:
            raise ValueError(f"SitlSettings.dynamics must be one of {SITL_DYNAMICS}, got "
                             f"{self.dynamics!r}")
        if not (math.isfinite(self.speed) and 0.1 <= self.speed <= 100.0):
            raise ValueError(f"SitlSettings.speed must be in [0.1, 100], got {self.speed!r}")
        if not (isinstance(self.port_base, int) and 1024 <= self.port_base <= 60000):
            raise ValueError("SitlSettings.port_base must be an int in 1024..60000")
        if not (math.isfinite(self.camera_rate_hz) and 0.5 <= self.camera_rate_hz <= 30.0):
            raise ValueError("SitlSettings.camera_rate_hz must be in [0.5, 30]")
        if not (math.isfinite(self.timeout_s) and self.timeout_s >= 0):
            raise ValueError("SitlSettings.timeout_s must be >= 0 (0 = derived)")
        if not (math.isfinite(self.world_tick_hz) and 10.0 <= self.world_tick_hz <= 500.0):
            raise ValueError("SitlSettings.world_tick_hz must be in [10, 500]")
        if self.clock not in CLOCKS:
            raise ValueError(f"SitlSettings.clock must be one of {CLOCKS}, got {self.clock!r}")

    def run_timeout_s(self, duration_s: float) -> float:
        """Wall limit of one run: take-off and tracking at the set speed, three times over
        (a loaded machine runs slower than asked), plus the link and camera start-up."""
        if self.timeout_s:
            return self.timeout_s
        return 3.0 * (duration_s + 40.0) / self.speed + 90.0

    def slot_ports(self, slot: int) -> int:
        base = self.port_base + PORTS_PER_RUN * (slot % max(1, (65000 - self.port_base)
                                                             // PORTS_PER_RUN))
        return base


# ---------------------------------------------------------------------------- runtime
class BaselineRuntime:
    """orbit / frontal / MPC behind :class:`aircap.runtime.holder.PolicyRuntime`'s contract.

    ``act(now, obs (B, D) or (D,)) -> (commands (B, 4), ok (B,))``: one batched call for all
    drones of the app; commands are heading-frame vx, vy, vz (m/s) and yaw rate (rad/s);
    rows whose observation or action is not finite or whose action is outside the variant's
    action limits are not ok and zero (hold); it never raises. ``active`` carries the
    metadata the app checks at pre-flight (the variant's observation, action, rate,
    camera, team size and altitude band) and a sha256 naming the baseline for the logs.
    """

    def __init__(self, method: str, variant: str):
        from aircap.core.contracts import PolicyMetadata
        from aircap.task.variants import make_config

        cfg = make_config(variant)
        if method == "mpc":
            from aircap.evaluation.mpc import MpcPolicy

            self.policy = MpcPolicy(cfg.observation)
        else:
            from aircap.task.baselines import make_baseline

            self.policy = make_baseline(method, cfg)
        self.method = method
        self.spec = cfg.action
        self.obs_dim = cfg.observation.dim
        self.lim = np.asarray(cfg.action.high, dtype=float) * (1.0 + 1e-9)
        meta = PolicyMetadata(variant=cfg.variant, observation=cfg.observation,
                              action=cfg.action, policy_rate_hz=cfg.policy_rate_hz,
                              camera=cfg.camera.to_dict(), num_drones=cfg.num_drones,
                              train_steps=0, seed=0, config_sha256=cfg.sha256(),
                              altitude_band_m=tuple(cfg.altitude_band_m))
        ident = f"baseline:{method}@{cfg.variant}"
        self.active = SimpleNamespace(metadata=meta, path=ident,
                                      sha256=hashlib.sha256(ident.encode()).hexdigest())
        self.counters = {"ticks": 0, "rows": 0, "rows_not_ok": 0, "errors": 0}

    def act(self, now: float, obs) -> tuple[np.ndarray, np.ndarray]:
        from aircap.runtime.observation import to_command

        self.counters["ticks"] += 1
        o = np.asarray(obs, dtype=np.float64)
        if o.ndim == 1:
            o = o.reshape(1, -1)
        if o.ndim != 2 or o.shape[0] < 1 or o.shape[1] != self.obs_dim:
            b = o.shape[0] if o.ndim >= 1 and o.shape[0] >= 1 else 1
            self.counters["rows_not_ok"] += b
            return np.zeros((b, 4)), np.zeros(b, dtype=bool)
        b = o.shape[0]
        self.counters["rows"] += b
        finite = np.isfinite(o).all(axis=1)
        cmd = np.zeros((b, 4))
        ok = np.zeros(b, dtype=bool)
        if finite.any():
            # Every row goes in (non-finite ones as zeros) so that row i stays agent i for
            # the MPC's per-agent warm start.
            safe = np.where(finite[:, None], o, 0.0).astype(np.float32)
            try:
                a = np.asarray(self.policy(safe), dtype=np.float64)
            except Exception:  # noqa: BLE001 - a baseline must never take the loop down
                self.counters["errors"] += 1
                a = None
            if a is not None and a.shape == (b, self.spec.dim):
                with np.errstate(invalid="ignore"):
                    good = finite & (np.abs(a) <= self.lim).all(axis=1)
                if good.any():
                    cmd[good] = to_command(a[good], safe[good], self.spec)
                ok = good
        self.counters["rows_not_ok"] += int(b - ok.sum())
        return cmd, ok

    def close(self) -> None:
        return None


# ---------------------------------------------------------------------------- one run
@dataclass
class RunOutcome:
    """What one SITL run gives back (picklable)."""

    label: str
    run: int
    ok: bool
    exit_code: int
    error: str = ""
    arrays: dict = field(default_factory=dict)  # per step (T, ...), see score_run
    extra: dict = field(default_factory=dict)
    wall_s: float = 0.0


def _policy_variant(job: Job) -> tuple[str | None, int]:
    """(variant, team size the policy was trained for) of a job; (None, 0) for a policy
    file whose metadata cannot be read (the app's pre-flight then refuses it)."""
    if job.method in ("orbit", "frontal", "mpc"):
        return job.variant or "1.4", 0
    try:
        import onnx

        from aircap.core.contracts import PolicyMetadata

        m = onnx.load(job.method, load_external_data=False)
        meta = PolicyMetadata.from_props({p.key: p.value for p in m.metadata_props})
    except Exception:  # noqa: BLE001 - any unreadable file: flown, refused, reported
        return job.variant, 0
    return job.variant or meta.variant, meta.num_drones


def spawn_points(person_xy, k: int, radius_m: float, rng) -> list[tuple[tuple, float]]:
    """K drones on the ground on a circle about the person (the task model's reset: even
    spread, random base angle, a little jitter for teams), each facing the person."""
    base = rng.uniform(-math.pi, math.pi)
    out = []
    for i in range(k):
        a = base + 2.0 * math.pi * i / k + (rng.uniform(-0.2, 0.2) if k > 1 else 0.0)
        p = (person_xy[0] + radius_m * math.cos(a), person_xy[1] + radius_m * math.sin(a), 0.0)
        out.append((p, math.atan2(math.sin(a + math.pi), math.cos(a + math.pi))))
    return out


def run_sitl_run(job: Job, run: int, seed: int, duration_s: float, settings: SitlSettings,
                 slot: int, out_dir: str) -> RunOutcome:
    """Fly run ``run`` (held-out trajectory ``run``) of ``job`` through the SITL and score it.
    Never raises: a run that cannot fly comes back with ``ok=False`` and the reason."""
    t0 = time.perf_counter()
    try:
        out = _fly_and_score(job, run, seed, duration_s, settings, slot, Path(out_dir))
    except Exception as e:  # noqa: BLE001 - one bad run must not end the campaign
        out = RunOutcome(job.label, run, False, -1, f"{type(e).__name__}: {e}")
    out.wall_s = time.perf_counter() - t0
    return out


def _fly_and_score(job, run, seed, duration_s, st: SitlSettings, slot, out_dir: Path):
    from aircap.flight.config import AppConfig, DroneConfig, FeedConfig, FlightConfig, SwarmConfig
    from aircap.flight.detector_source import DetectorConfig
    from aircap.sim_sitl.world import SitlWorld, VehicleSpec, WorldConfig, campaign_config
    from aircap.task.person import PersonConfig, heldout_seeds, record_trajectory
    from aircap.task.variants import make_config

    variant, trained_team = _policy_variant(job)
    env_cfg = make_config(variant) if variant else None
    if env_cfg is not None and env_cfg.camera.name != "firefly":
        # The campaign world flies PX4-like multirotors with the Firefly camera; a Tello
        # policy (tello-1, tello-2) needs the Tello emulator and its camera model.
        return RunOutcome(job.label, run, False, -1,
                          f"variant {variant} is for the {env_cfg.camera.name} camera: the SITL "
                          f"campaign flies PX4-like vehicles with the firefly camera")
    k = env_cfg.num_drones if env_cfg is not None else 1
    person_seed = heldout_seeds(run + 1)[run]
    rng = np.random.default_rng([seed, run, 7])
    radius = env_cfg.reset_radius_m if env_cfg is not None else 8.0
    # the held-out trajectory, long enough for take-off + tracking (same prefix as the
    # fast campaign's 120 s recording: same seed, same step)
    total_s = duration_s + 90.0
    # static-person variants (2.1 / 2.2) keep their standing person, as the fast campaign does
    static = bool(env_cfg is not None and env_cfg.person.static)
    truth = record_trajectory(PersonConfig(static=static), total_s, PERSON_DT_S, person_seed)
    spawns = spawn_points(truth.position[0, :2], k, radius, rng)
    base = st.slot_ports(slot)
    host = "127.0.0.1"
    vehicles = tuple(VehicleSpec("px4", p, yaw_rad=y) for p, y in spawns)
    ports = dict(mav_client_base_port=base, mav_local_base_port=base + 20,
                 tello_cmd_port=base + 40, tello_state_port=base + 41,
                 mocap_addr=(host, base + 60), follow_target_addrs=((host, base + 61),),
                 person_seed=person_seed, person_hz=1.0 / PERSON_DT_S, person_static=static,
                 seed=int(seed) * 1000 + run)
    if st.observe == "detector":
        ports["mocap_hz"] = 30.0  # the camera server renders from the mocap feed
    if st.dynamics == "kinematic":
        # The campaign world, ticked at 50 Hz instead of its 10 Hz: a 10 Hz world moves its
        # clock in steps of the policy period, and one late wake-up of the world's loop then
        # costs the app a whole tick (measured: a third of the ticks missed under load).
        wc = campaign_config(vehicles, tick_hz=st.world_tick_hz, **ports)
    else:
        wc = WorldConfig(vehicles=vehicles, dynamics="jsbsim", telemetry="campaign",
                         follow_target_on_vehicle_links=False,
                         **{"mocap_hz": 0.0, **ports})
    world = SitlWorld(wc)
    run_dir = out_dir / f"{_safe(job.label)}-r{run:02d}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    sock_dir = tempfile.mkdtemp(prefix="aircap-ev-")  # unix socket paths must stay short
    runtime = None
    policy_path = job.method
    if job.method in ("orbit", "frontal", "mpc"):
        runtime = BaselineRuntime(job.method, variant)
        policy_path = f"baseline:{job.method}"
    band = env_cfg.altitude_band_m if env_cfg is not None else (5.0, 8.0)
    alt = (env_cfg.reset_altitude_m if env_cfg is not None else 6.0)
    alt = float(min(max(alt, band[0] + 0.5), band[1] - 0.5))
    team = trained_team if (trained_team and job.variant and trained_team != k) else 0
    drones = tuple(DroneConfig(i + 1, "px4", url=f"udpin://{host}:{base + i}",
                               log=str(run_dir / f"drone{i + 1}.parquet")) for i in range(k))
    fl = FlightConfig(policy=policy_path, duration_s=duration_s, clock="sim",
                      log_dir=str(run_dir), altitude_m=alt, end="hold",
                      person_source="follow_target" if st.observe == "mocap" else "detector",
                      control_socket=os.path.join(sock_dir, "p.sock"), policy_team_size=team,
                      takeoff_timeout_s=90.0, person_timeout_s=60.0, connect_timeout_s=60.0,
                      health_timeout_s=60.0, land_timeout_s=20.0)
    safety = (("fence_margin_m", 1.5),) if st.dynamics == "jsbsim" else ()
    det = DetectorConfig()
    if st.observe == "detector":
        det = DetectorConfig(kind="aruco", camera=f"http://{host}:{base + 90}/cam/{{index}}",
                             rate_hz=st.camera_rate_hz, frame_latency_s=0.08)
    cfg = AppConfig(drones=drones, flight=fl,
                    swarm=SwarmConfig(enabled=k > 1, bind=f"{host}:{base + 80}"),
                    mocap=FeedConfig(bind=f"{host}:{base + 62}"),
                    follow_target=FeedConfig(bind=f"{host}:{base + 61}"),
                    detector=det, safety=safety, source=f"aircap eval --sitl ({job.label})")
    _warm_up(runtime, variant or "1.4", k, cfg)
    lines: list[str] = []  # what the app says; stamps: (wall s, simulated s, line)
    stamps: list[tuple[float, float, str]] = []
    w0 = time.perf_counter()

    def say(x: str) -> None:
        lines.append(x)
        stamps.append((time.perf_counter() - w0, float(world.t), x))

    # MAVSDK's C++ core logs every connection event to stderr: into the run's folder, so a
    # campaign of many runs keeps the terminal for the results.
    saved = _redirect_stderr(run_dir / "mavsdk.log")
    try:
        code, stats, app = asyncio.run(_fly(world, cfg, runtime, st, base, run_dir, k,
                                            duration_s, say))
    finally:
        _restore_stderr(saved)
        shutil.rmtree(sock_dir, ignore_errors=True)
    (run_dir / "app.out").write_text("".join(f"[wall {w:7.2f} s, sim {t:7.2f} s] {x}\n"
                                             for w, t, x in stamps))
    extra = {"exit_code": code, "sim_s": round(float(stats.get("sim_s", math.nan)), 2),
             "world_realtime_factor": float(stats.get("realtime_factor", math.nan)),
             "missed_ticks": int(getattr(app, "missed_ticks", 0)),
             "person_seed": person_seed, "run_dir": str(run_dir)}
    if isinstance(runtime, BaselineRuntime):
        extra["runtime"] = dict(runtime.counters)
        if job.method == "mpc":
            extra["mpc_solve"] = runtime.policy.solve_time_summary()
    cs = run_dir / "camera_server.out"
    if cs.exists():  # detector runs: frames rendered, render time
        tail = cs.read_text().strip().splitlines()[-1:]
        extra["camera_server"] = tail[0] if tail else ""
        extra["detector"] = [x for x in lines if "] detector:" in x]
    refused = next((s for s in lines if s.startswith("REFUSED")), "")
    logs = [Path(d.log) for d in drones]
    from aircap.flight.flightlog import read_log

    tables = []
    for p in logs:
        try:
            tables.append(read_log(p).to_pydict())
        except Exception:  # noqa: BLE001 - missing or empty log: the run did not fly
            tables = []
            break
    arrays = score_run(tables, truth, env_cfg, duration_s, seed=int(seed) * 1000 + run) \
        if tables and env_cfg is not None else {}
    if not arrays or not arrays["recorded"].any():
        why = refused or f"no tracking ticks (exit code {code})"
        return RunOutcome(job.label, run, False, code, why, {}, extra)
    extra.update(_log_counts(tables, arrays))
    if not st.keep_logs:
        shutil.rmtree(run_dir, ignore_errors=True)
    return RunOutcome(job.label, run, True, code, refused, arrays, extra)


def _warm_up(runtime, variant: str, k: int, cfg) -> None:
    """Run the loop's per-tick code (observation, policy, safety filter, failsafes) a few
    times on made-up inputs before the flight: the first tick pays ~150 ms of one-time
    imports and the MPC ~130 ms of QP set-up per drone; with the world running at 8x that
    is a second of simulated time in which the app cannot answer (the failsafes then hold
    for the teammate and the person). The policy's state is reset afterwards."""
    from aircap.core.messages import DroneState, PersonEstimate
    from aircap.flight.app import _default_safety
    from aircap.flight.loop import FlightLoop, TickInputs

    rt = runtime if runtime is not None else BaselineRuntime("orbit", variant)
    meta = rt.active.metadata
    filt, fsm, fsi = _default_safety(cfg, default_fence_for_campaign())
    core = FlightLoop(drone_id=1, obs_spec=meta.observation, action_spec=meta.action,
                      policy=rt, safety=filt, failsafe=fsm, failsafe_inputs=fsi,
                      dt_s=cfg.flight.period_s, altitude_band_m=tuple(meta.altitude_band_m))
    mates = [(DroneState(0.0, 2 + j, (-8.0, 3.0 * j, 7.0)), 0.0)
             for j in range(meta.observation.num_neighbours)]
    for i in range(3):
        now = 0.1 * i
        own = DroneState(now, 1, (8.0, 0.0, 7.0), yaw_rad=math.pi)
        person = PersonEstimate(now, (0.0, 0.0, 0.93), (0.5, 0.0, 0.0), 0.0)
        core.tick(TickInputs(now, own, 0.0, mates, person, 1.0))
    if runtime is not None:
        runtime.act(0.0, np.tile(core.observe(own, mates, person), (k, 1)))  # every drone's QP
        reset = getattr(runtime.policy, "reset", None)
        if reset is not None:
            reset()
        runtime.counters = dict.fromkeys(runtime.counters, 0)


def _redirect_stderr(path: Path):
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 2)
        os.close(fd)
        return saved
    except OSError:  # no fd 2 to redirect (an embedded interpreter): leave it
        return None


def _restore_stderr(saved) -> None:
    if saved is None:
        return
    try:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
    except OSError:
        pass


def _safe(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label)


class WorldClock:
    """The flight app's clock interface (``now``, ``sleep_until``, ``is_sim``) on the SITL
    world's own simulated time, read from the world served in this process.

    Why not the app's :class:`aircap.flight.clock.SimClock`: that one estimates simulated
    time from telemetry timestamps and its speed estimate jumps when samples bunch up (a
    loaded machine), which ages the link and the person in the failsafes by a second or
    more; a campaign comparing methods wants the same clock for all of them. ``telemetry``
    in :class:`SitlSettings` keeps the app's own clock for a campaign that tests it.
    """

    is_sim = True

    def __init__(self, world, speed: float, poll_s: float = 0.002):
        self.world = world
        self.speed = speed
        self.poll_s = poll_s

    def now(self) -> float:
        return float(self.world.t)

    async def sleep_until(self, t: float) -> None:
        # Bounded: at most 10 s of wall time per call; always yields at least once. The
        # world's time moves in ticks (0.1 s in the campaign world, the policy period):
        # waking at the tick nearest to t, not the first one after it, keeps a tick that
        # lands a rounding error short of t from counting as a whole period late.
        deadline = time.monotonic() + 10.0
        half_tick = 0.5 * float(getattr(self.world, "dt", 0.0))
        await asyncio.sleep(0)
        while time.monotonic() < deadline:
            left = t - self.world.t
            if not left > half_tick:
                return
            await asyncio.sleep(min(0.05, max(self.poll_s, 0.5 * left / self.speed)))


class _WorldThread:
    """The SITL world served by :func:`aircap.sim_sitl.cmd_sitl.serve` in its own thread and
    event loop: the autopilots keep their pace while the app's loop is busy (a blocking
    MAVSDK call, a policy step), as a separate SITL process would, and stay readable here."""

    def __init__(self, world, speed: float):
        import threading

        self.world = world
        self.speed = speed
        self.bound = threading.Event()
        self.stats: dict = {}
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="sitl-world", daemon=True)

    def _main(self):
        from aircap.sim_sitl.cmd_sitl import serve

        async def go():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.stats = await serve(self.world, speed=self.speed, stop=self._stop,
                                     ready=lambda _eps: self.bound.set())

        try:
            asyncio.run(go())
        except BaseException as e:  # noqa: BLE001 - reported by start() / the run
            self.error = e
        finally:
            self.bound.set()

    def start(self, timeout_s: float = 30.0) -> None:
        self._thread.start()
        if not self.bound.wait(timeout_s) or self.error is not None:
            self.stop()
            raise RuntimeError(f"the SITL did not start: {self.error or 'no bind in 30 s'}")

    def stop(self, timeout_s: float = 20.0) -> dict:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:  # the loop ended already
                pass
        self._thread.join(timeout_s)
        return self.stats


async def _fly(world, cfg, runtime, st: SitlSettings, base, run_dir: Path, k, duration_s, say):
    import subprocess

    from aircap.flight.app import FlightApp

    sim = _WorldThread(world, st.speed)
    try:
        sim.start()
    except RuntimeError as e:
        raise RuntimeError(f"{e} (ports {base}..{base + 99})") from None
    cams = None
    clock = WorldClock(world, st.speed) if st.clock == "world" else None
    app = FlightApp(cfg, clock=clock, runtime=runtime, fence=default_fence_for_campaign(),
                    say=say)
    try:
        if st.observe == "detector":
            cams = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "aircap.sim_sitl.camera_server", "--drones", str(k),
                "--rate", str(st.camera_rate_hz), "--port", str(base + 90),
                "--mocap", f"127.0.0.1:{base + 60}", "--stats",
                stdout=open(run_dir / "camera_server.out", "wb"), stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            code = await asyncio.wait_for(app.run(), st.run_timeout_s(duration_s))
        except TimeoutError:
            say(f"TIMEOUT: the run did not end within {st.run_timeout_s(duration_s):.0f} "
                         f"s of wall time")
            code = -2
    finally:
        if cams is not None and cams.returncode is None:
            cams.terminate()
            try:
                await asyncio.wait_for(cams.wait(), 20)
            except TimeoutError:
                cams.kill()
                await cams.wait()
        stats = await asyncio.get_running_loop().run_in_executor(None, sim.stop)
    return code, stats, app


def default_fence_for_campaign():
    """The demo's built-in fence (50 m square, 0..15 m): the person's arena (goals within
    10 m of the origin) and the 8 m orbit fit inside with room to spare."""
    from aircap.flight.cmd_demo import default_fence

    return default_fence()


# ---------------------------------------------------------------------------- scoring
def score_run(tables: list[dict], truth, env_cfg, duration_s: float, seed: int) -> dict:
    """Per-step metric arrays of one flight, on the true person, task-model definitions.

    Steps are the policy ticks after the first tick at which every drone tracks: step s is
    tick ``tick0 + s`` for s < duration x rate. A step is ``recorded`` when every drone
    logged it while tracking; the others (ticks the loop missed, or after a drone left
    tracking) have NaN / False and are left out of the summaries.
    """
    from aircap.task.mocap import (
        MocapModelConfig,
        joint_error,
        multiview_estimate,
        single_view_estimate,
    )

    cam = env_cfg.camera
    k = len(tables)
    rate = env_cfg.policy_rate_hz
    T = int(round(duration_s * rate))
    track = []
    for d in tables:
        ph = np.asarray(d["phase"]) == "track"
        track.append({c: np.asarray(d[c])[ph] for c in ("tick", "t_s", "pos_e_m", "pos_n_m",
                                                          "pos_u_m", "yaw_rad", "person_e_m",
                                                          "person_n_m", "interventions",
                                                          "failsafe")})
    common = set(track[0]["tick"].tolist())
    for d in track[1:]:
        common &= set(d["tick"].tolist())
    out = {key: np.full(shape, fill) for key, (shape, fill) in _step_layout(T, k).items()}
    if not common:
        return out
    tick0 = min(common)
    ticks = np.array(sorted(t for t in common if t - tick0 < T))
    steps = ticks - tick0
    idx = [np.searchsorted(d["tick"], ticks) for d in track]
    pos = np.stack([np.stack([d["pos_e_m"][i], d["pos_n_m"][i], d["pos_u_m"][i]], -1)
                    for d, i in zip(track, idx)], 1).astype(float)  # (M, K, 3)
    yaw = np.stack([d["yaw_rad"][i] for d, i in zip(track, idx)], 1).astype(float)
    t = track[0]["t_s"][idx[0]].astype(float)
    ti = np.clip(np.floor(t / truth.dt_s + 1e-9).astype(int), 0, truth.t_s.size - 1)
    joints = np.asarray(truth.joints)[ti]  # (M, 14, 3)
    pyaw = np.asarray(truth.yaw)[ti]
    ppos = np.asarray(truth.position)[ti]
    cam_pos, r_wc = cam.pose_world(pos, yaw)
    uv, depth = cam.project(joints[:, None], cam_pos, r_wc)  # (M, K, 14, 2)
    inside = cam.in_image(uv, depth)
    fully, partly = inside.all(-1), inside.any(-1)
    with np.errstate(invalid="ignore"):
        centre = 0.5 * (uv.min(axis=-2) + uv.max(axis=-2))
    d_px = np.hypot(centre[..., 0] - 0.5 * cam.width_px, centre[..., 1] - 0.5 * cam.height_px)
    mcfg = env_cfg.mocap if getattr(env_cfg, "mocap", None) is not None else MocapModelConfig()
    rng = np.random.default_rng(seed)
    if k == 1:
        est, valid = single_view_estimate(mcfg, cam, joints, cam_pos, r_wc, pyaw, rng)
        mpe = joint_error(est[:, 0], valid[:, 0], joints)
    else:
        est, valid = multiview_estimate(mcfg, cam, joints, cam_pos, r_wc, pyaw, rng)
        mpe = joint_error(est, valid, joints)
    if k > 1:
        dd = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        dd[:, np.arange(k), np.arange(k)] = np.inf
        sep = dd.min(axis=(1, 2))
    else:
        sep = np.full(len(ticks), np.inf)
    pdist = np.linalg.norm(joints[:, None, :, :] - pos[:, :, None, :], axis=-1).min(axis=(1, 2))
    est_xy = np.stack([np.asarray(track[0]["person_e_m"][idx[0]], float),
                       np.asarray(track[0]["person_n_m"][idx[0]], float)], -1)
    err = np.hypot(*(est_xy - ppos[:, :2]).T)
    out["cpe_px"][steps] = np.where(partly, d_px, np.nan)
    out["fully_visible"][steps] = fully
    out["partly_visible"][steps] = partly
    out["mpe_m"][steps] = mpe
    out["min_separation_m"][steps] = sep
    out["min_person_distance_m"][steps] = pdist
    out["crash"][steps] = (sep < env_cfg.crash_distance_m) | (pdist < env_cfg.crash_distance_m)
    out["recorded"][steps] = True
    out["t_s"][steps] = t
    out["estimate_error_m"][steps] = err
    out["_interventions"] = sum(int(np.count_nonzero(d["interventions"][i] != ""))
                                for d, i in zip(track, idx))
    out["_failsafe_ticks"] = sum(int(np.count_nonzero(d["failsafe"][i] != "none"))
                                 for d, i in zip(track, idx))
    return out


def _log_counts(tables, arrays) -> dict:
    rec = arrays["recorded"]
    err = arrays["estimate_error_m"][rec]
    fin = err[np.isfinite(err)]
    return {"safety_interventions": int(arrays.pop("_interventions", 0)),
            "failsafe_ticks": int(arrays.pop("_failsafe_ticks", 0)),
            "steps_not_flown": int((~rec).sum()),
            "first_track_t_s": float(np.nanmin(arrays["t_s"])) if rec.any() else math.nan,
            "estimate_error_median_m": float(np.median(fin)) if fin.size else math.nan,
            "estimate_lost_share": float(np.mean(~np.isfinite(err))) if err.size else math.nan}


# ---------------------------------------------------------------------------- campaign
def _step_layout(steps: int, k: int) -> dict:
    """key -> (per-run shape, fill of a step not flown) of :func:`score_run`'s arrays."""
    return {"cpe_px": ((steps, k), np.nan), "fully_visible": ((steps, k), False),
            "partly_visible": ((steps, k), False), "mpe_m": ((steps,), np.nan),
            "min_separation_m": ((steps,), np.inf), "min_person_distance_m": ((steps,), np.nan),
            "crash": ((steps,), False), "recorded": ((steps,), False),
            "t_s": ((steps,), np.nan), "estimate_error_m": ((steps,), np.nan)}


def aggregate(job: Job, outcomes: list[RunOutcome], env_variant: str | None,
              num_drones: int, steps: int) -> JobResult:
    """One method's runs -> the fast campaign's JobResult (arrays (R, T, ...); summaries
    over the recorded steps only; failed runs counted and named)."""
    from aircap.task.metrics import summarize

    ok = [o for o in outcomes if o.ok]
    arrays = {}
    for key, (shape, fill) in _step_layout(steps, num_drones).items():
        rows = [o.arrays[key] if o.ok else np.full(shape, fill) for o in outcomes]
        arrays[key] = np.stack(rows) if rows else np.full((0, *shape), fill)
    rec = arrays["recorded"]
    flat = {k: v[rec][None] for k, v in arrays.items() if k not in ("recorded", "t_s")}
    with warnings.catch_warnings():  # a method with no flown step: NaN figures, no noise
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = summarize(flat)
    if "crash" in arrays:
        summary["runs_with_crash"] = int(arrays["crash"].any(axis=1).sum()) if steps else 0
    sep = flat["min_separation_m"]
    failed = [o for o in outcomes if not o.ok]
    extra = {
        "collisions": int(np.sum(np.isfinite(sep) & (sep < COLLISION_M))),
        "runs_ok": len(ok), "runs": len(outcomes),
        "failed_runs": [{"run": o.run, "exit_code": o.exit_code, "why": o.error} for o in failed],
        "failed": not ok,
        "safety_interventions": sum(o.extra.get("safety_interventions", 0) for o in ok),
        "failsafe_ticks": sum(o.extra.get("failsafe_ticks", 0) for o in ok),
        "steps_not_flown": sum(o.extra.get("steps_not_flown", 0) for o in ok),
        "exit_codes": [o.exit_code for o in outcomes],
        "run_wall_s": [round(o.wall_s, 1) for o in outcomes],
        "first_track_t_s": [o.extra.get("first_track_t_s") for o in ok],
    }
    if any("camera_server" in o.extra for o in outcomes):  # detector runs
        extra["camera_server"] = [o.extra.get("camera_server", "") for o in outcomes]
        extra["detector"] = [o.extra.get("detector", []) for o in outcomes]
    err = arrays["estimate_error_m"][rec]
    err_f = err[np.isfinite(err)]
    extra["estimate_error_median_m"] = float(np.median(err_f)) if err_f.size else None
    extra["estimate_lost_share"] = float(np.mean(~np.isfinite(err))) if err.size else None
    solves = [o.extra["mpc_solve"] for o in ok if "mpc_solve" in o.extra]
    if solves:
        n = sum(s.get("solves", 0) for s in solves)
        extra["mpc_solve"] = {"solves": n, "solve_us_p50": float(np.median(
            [s["solve_us_p50"] for s in solves if "solve_us_p50" in s] or [np.nan])),
            "solve_us_p99": float(np.max([s["solve_us_p99"] for s in solves
                                          if "solve_us_p99" in s] or [np.nan]))}
    label = job.label if ok else f"{job.label} (FAILED)"
    return JobResult(label=label, method=job.method, variant=env_variant or "?",
                     num_drones=num_drones, summary=summary, arrays=arrays,
                     wall_s=float(sum(o.wall_s for o in outcomes)), extra=extra)


def run_sitl_campaign(methods: list[str], out: str | Path, runs: int = 3,
                      duration_s: float = 120.0, seed: int = 0, workers: int = 0,
                      ray_address: str | None = None, settings: SitlSettings | None = None,
                      fast: dict | None = None) -> dict:
    """Fly every method's ``runs`` runs through the SITL and write the campaign outputs into
    ``out`` (report.md, figures 5/6, steps.parquet, summary.json). ``fast``: the fast-model
    campaign's summary over the same methods, runs and duration (``run_campaign``'s return),
    put side by side in the report."""
    import platform

    from aircap.evaluation.campaign import expand_methods, run_tasks, write_outputs
    from aircap.task.variants import make_config

    st = settings or SitlSettings()
    if not (isinstance(runs, int) and runs >= 1):
        raise ValueError(f"runs must be an int >= 1, got {runs!r}")
    if not (math.isfinite(duration_s) and 1.0 <= duration_s <= 3600.0):
        raise ValueError("duration_s must be in [1, 3600] s")
    jobs = expand_methods(methods, tolerate_broken=True)
    if not jobs:
        raise ValueError("no methods to evaluate")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs_dir = out / "runs"
    tasks = [(j, r, seed, duration_s, st, ji * runs + r, str(runs_dir))
             for ji, j in enumerate(jobs) for r in range(runs)]
    workers = workers or max(1, (os.cpu_count() or 1))
    t0 = time.perf_counter()
    outcomes = run_tasks(run_sitl_run, tasks, workers, ray_address)
    wall = time.perf_counter() - t0
    results = []
    for ji, j in enumerate(jobs):
        v, _ = _policy_variant(j)
        k = make_config(v).num_drones if v else 1
        steps = int(round(duration_s * (make_config(v).policy_rate_hz if v else 10.0)))
        results.append(aggregate(j, outcomes[ji * runs:(ji + 1) * runs], v, k, steps))
    sim_flown = sum(float(np.sum(r.arrays["recorded"])) for r in results) / 10.0
    meta = {"runs": runs, "duration_s": duration_s, "seed": seed, "wall_s": wall,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "executor": f"ray ({ray_address})" if ray_address else
            f"process pool ({min(workers, len(tasks))} workers)",
            "sitl": {"observe": st.observe, "dynamics": st.dynamics, "speed": st.speed,
                     "tracked_sim_s": sim_flown},
            "details": _details(st, wall, sim_flown, fast)}
    if fast:
        meta["fast"] = {"wall_s": fast["meta"]["wall_s"], "executor": fast["meta"]["executor"],
                        "results": fast["results"], "claims": fast["claims"]}
    extra_cols = (("runs ok", lambda r: f"{r.extra['runs_ok']}/{r.extra['runs']}"),
                  ("steps not flown", lambda r: str(r.extra["steps_not_flown"])),
                  ("failsafe ticks", lambda r: str(r.extra["failsafe_ticks"])))
    if st.observe == "detector":
        extra_cols += (("estimate err median m",
                        lambda r: _f(r.extra.get("estimate_error_median_m"))),
                       ("no estimate", lambda r: _p(r.extra.get("estimate_lost_share"))))
    notes = [SITL_NOTE]
    failed = [(r.label, f) for r in results for f in r.extra["failed_runs"]]
    if failed:
        notes.append("Failed runs (not scored): " + "; ".join(
            f"{lab} run {f['run']} (exit {f['exit_code']}): {f['why']}" for lab, f in failed[:20]))
    sections = [_side_by_side(results, fast)] if fast else []
    if fast:
        from aircap.evaluation.campaign import check_claims

        sections.append(_claims_side_by_side(
            check_claims([r for r in results if not r.extra.get("failed")]), fast["claims"]))
    summary = write_outputs(results, out, meta, title="# aircap evaluation campaign: SITL",
                            notes=tuple(notes), extra_cols=extra_cols, sections=tuple(sections),
                            figure_prefix=f"SITL ({st.observe}): ")
    return summary


SITL_NOTE = (
    "SITL: each run is one SITL world (PX4-like MAVLink autopilots) and one FlightApp flying "
    "every drone of the method (safety filter and failsafes in charge), scored from the "
    "flight logs against the true person (the held-out trajectory) with the task model's "
    "metric definitions, over the stated duration from the first tracking tick. The drones "
    "take off 8 m from the person, so a run scores a stretch of the same trajectory that "
    "starts some seconds later than the fast model's. Safety interventions: ticks at which "
    "the safety filter changed a command. Steps not flown: ticks the loop missed or spent "
    "out of tracking; they are left out of the figures. Wall s: the method's runs' wall "
    "times added up (runs fly in parallel).")


def _f(x, nd=2):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def _p(x):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.1%}"


def _details(st, wall, sim_flown, fast) -> list[str]:
    d = [f"SITL: {st.dynamics} dynamics, person from "
         f"{'FOLLOW_TARGET (mocap)' if st.observe == 'mocap' else 'the cameras (detector)'}, "
         f"{st.speed:g}x requested; {sim_flown:.0f} s of tracking flown in {wall:.1f} s of "
         f"wall time (SITL campaign wall time)"]
    if fast:
        d.append(f"fast-model campaign over the same methods, runs and duration: "
                 f"{fast['meta']['wall_s']:.1f} s of wall time (its own report: fast/report.md)")
    return d


def _claims_side_by_side(sitl_claims: list[dict], fast_claims: list[dict]) -> list[str]:
    verdict = {True: "holds", False: "does NOT hold", None: "reported"}
    fast_by = {c["claim"]: c for c in fast_claims}
    rows = ["### The paper's claims, fast model vs SITL", "",
            "| claim | fast model | SITL |", "|---|---|---|"]
    for c in sitl_claims:
        f = fast_by.get(c["claim"])
        fv = f"{verdict[f['holds']]} ({f['numbers']})" if f else "n/a"
        rows.append(f"| {c['claim']} | {fv} | {verdict[c['holds']]} ({c['numbers']}) |")
    return rows


def _side_by_side(results: list[JobResult], fast: dict) -> list[str]:
    by = {r["method"]: r for r in fast["results"]}
    rows = ["## Fast model vs SITL, side by side", "",
            "| method | in view fast | in view SITL | MPE median fast m | MPE median SITL m | "
            "CPE median fast px | CPE median SITL px | min sep fast m | min sep SITL m |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        name = r.label.removesuffix(" (FAILED)")
        f = by.get(name, {})
        s = r.summary
        rows.append(f"| {r.label} | {_p(f.get('visible_any'))} | {_p(s['visible_any'])} | "
                    f"{_f(f.get('mpe_median_m'), 3)} | {_f(s['mpe_median_m'], 3)} | "
                    f"{_f(f.get('cpe_median_px'), 0)} | {_f(s['cpe_median_px'], 0)} | "
                    f"{_f(f.get('min_separation_m'))} | {_f(s.get('min_separation_m'))} |")
    return rows
