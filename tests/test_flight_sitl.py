"""SITL scenarios: the flight app flying real MAVLink (MAVSDK 4) and Tello SDK traffic over
loopback against aircap.sim_sitl, the simulator and the app in one event loop, the app
following the simulator's clock. Every run is bounded (asyncio.wait_for); ports are
private to this file (2xxxx) so other test files can run their SITLs at the same time."""

import asyncio
import math
import time

import numpy as np
import pytest

from aircap.core.camera import FIREFLY, TELLO
from aircap.core.contracts import ActionSpec, ObservationSpec
from aircap.flight import exitcodes as X
from aircap.flight.app import FlightApp
from aircap.flight.config import AppConfig, DroneConfig, FeedConfig, FlightConfig, TelloConfig
from aircap.flight.flightlog import read_events, read_log
from aircap.runtime.onnx_build import build_mlp_policy
from aircap.runtime.testing import make_metadata, save_model

pytestmark = pytest.mark.sitl

FENCE = "docs/examples/fence.toml"


def hover_policy(path, spec=None, camera=FIREFLY, action=(0.0, 0.0, 0.0, 0.0)):
    """A constant action whatever the observation (default zero: hover in place)."""
    spec = spec or ObservationSpec(1)
    # a Tello policy must stay within the Tello's rc scale (1 m/s) and the default [safety]
    # yaw rate (1.5 rad/s), or pre-flight refuses it (aircap.flight.limits)
    act = ActionSpec() if camera is FIREFLY else ActionSpec(max_vxy_m_s=1.0,
                                                            max_yaw_rate_rad_s=1.5)
    model = build_mlp_policy([(np.zeros((4, spec.dim)), np.array(action))], np.zeros(spec.dim),
                             np.ones(spec.dim), act.high, make_metadata(spec, act, camera))
    return save_model(model, path)


def world_and_cfg(tmp_path, kind, base, duration=6.0, dynamics="jsbsim", link=None,
                  action=(0.0, 0.0, 0.0, 0.0), safety=(), **fl):
    from aircap.sim_sitl.faults import LinkFaultConfig
    from aircap.sim_sitl.world import SitlWorld, VehicleSpec, WorldConfig

    wkw = {}
    if link is not None:
        wkw["link"] = LinkFaultConfig(drop_windows=link)
    spec = VehicleSpec(kind, (8.0, 0.0, 0.0), yaw_rad=math.pi)
    wc = WorldConfig(vehicles=(spec,), dynamics=dynamics,
                     mav_client_base_port=base, mav_local_base_port=base + 40,
                     tello_cmd_port=base + 1, tello_state_port=base + 2,
                     mocap_addr=("127.0.0.1", base + 60),
                     follow_target_addrs=(("127.0.0.1", base + 61),), **wkw)
    pol = hover_policy(tmp_path / "const.onnx", camera=FIREFLY if kind == "px4" else TELLO,
                       action=action)
    if kind == "px4":
        drone = DroneConfig(1, "px4", url=f"udpin://127.0.0.1:{base}",
                            log=str(tmp_path / "d1.parquet"))
        pose, person = "telemetry", "follow_target"
        alt = 6.0
    else:
        drone = DroneConfig(1, "tello", log=str(tmp_path / "d1.parquet"),
                            tello=TelloConfig(address="127.0.0.2", cmd_port=base + 1,
                                              local_address="127.0.0.1",
                                              state_port=base + 2, command_timeout_s=1.0))
        pose, person = "mocap", "mocap"
        alt = 5.0
    kw = {"policy": str(pol), "fence": FENCE, "duration_s": duration, "clock": "sim",
          "log_dir": str(tmp_path), "altitude_m": alt, "pose_source": pose,
          "person_source": person, "control_socket": str(tmp_path / "s" / "p.sock"),
          "takeoff_timeout_s": 30.0, "land_timeout_s": 30.0, **fl}
    cfg = AppConfig(drones=(drone,), flight=FlightConfig(**kw),
                    mocap=FeedConfig(bind=f"127.0.0.1:{base + 60}"),
                    follow_target=FeedConfig(bind=f"127.0.0.1:{base + 61}"), safety=safety)
    return SitlWorld(wc), cfg


def fly_sitl(world, cfg, speed=4.0, timeout_s=90.0):
    from aircap.sim_sitl.cmd_sitl import serve

    async def main():
        stop = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=speed, stop=stop))
        app = FlightApp(cfg, say=lambda s: None)
        try:
            code = await asyncio.wait_for(app.run(), timeout_s)
        finally:
            stop.set()
            await asyncio.wait_for(sim, 10)
        return code, app

    return asyncio.run(main())


def kinds(path):
    return read_events(path).column("kind").to_pylist()


def test_px4_sitl_takeoff_track_land(tmp_path):
    # The policy always says "down 0.5 m/s": the vehicle must follow every setpoint down to
    # the bottom of the policy's altitude band (5 m), where the flight core stops it.
    world, cfg = world_and_cfg(tmp_path, "px4", 24540, duration=8.0,
                               action=(0.0, 0.0, -1.0, 0.0))
    t0 = time.monotonic()
    code, app = fly_sitl(world, cfg)
    wall = time.monotonic() - t0
    assert code == X.OK
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    assert len(t["t_s"]) >= 30  # 60 ticks scheduled in 6 s; a loaded machine misses some
    z = np.array(t["pos_u_m"])
    assert z[0] > 5.5 and z.min() > 4.6 and abs(z[-1] - 5.0) < 0.3  # descended to the band
    assert min(t["vel_u_m_s"]) < -0.3  # it did follow the setpoints down
    dt = np.diff(t["t_s"])
    assert np.median(dt) == pytest.approx(0.1, abs=0.02)  # 10 Hz in simulated time
    k = kinds(tmp_path / "d1.parquet")
    assert {"fence_uploaded", "arm", "takeoff", "tracking", "land", "landed"} <= set(k)
    v = world.px4[0]
    assert not v.armed and v.stats.get("rx.MISSION_ITEM_INT", 0) > 0  # fence reached PX4
    # every zone of docs/examples/fence.toml, the exclusion circle (the tree) included
    polys = [z for z in v.fence if z.polygon_en_m]
    circles = [z for z in v.fence if not z.polygon_en_m]
    assert len(polys) == 2 and [z.inclusion for z in polys] == [True, False]
    (tree,) = circles
    assert not tree.inclusion and tree.radius_m == pytest.approx(4.0)
    assert tree.center_en_m == pytest.approx((12.0, 10.0), abs=0.05)
    assert world.t > wall  # faster than real time


def test_tello_sitl_takeoff_track_land(tmp_path):
    world, cfg = world_and_cfg(tmp_path, "tello", 25540)
    code, app = fly_sitl(world, cfg)
    assert code == X.OK
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    assert len(t["t_s"]) >= 30  # 60 ticks scheduled in 6 s; a loaded machine misses some
    assert min(t["pos_u_m"]) > 3.5  # climbed from the Tello's 0.8 m to ~5 m with rc
    assert all(a < 1.0 for a in t["person_age_s"])  # mocap person
    k = kinds(tmp_path / "d1.parquet")
    assert k.index("tracking") < k.index("land") < k.index("landed")
    assert app.drones[0].link.client.counters.sent > 40  # rc at the loop rate


def test_px4_sitl_link_loss_holds(tmp_path):
    # every link (vehicle, mocap, FOLLOW_TARGET) drops from 14 s simulated on
    world, cfg = world_and_cfg(tmp_path, "px4", 26540, duration=30.0, dynamics="kinematic",
                               link=((14.0, 1000.0),))
    code, app = fly_sitl(world, cfg)
    assert code == X.LINK_LOST
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    ages = np.array(t["link_age_s"])
    fs = np.array(t["failsafe"])
    assert ages.max() > 2.0
    assert (fs[ages > 0.6] != "none").all()  # held from the first stale tick on
    assert "link_lost" in kinds(tmp_path / "d1.parquet")


def test_px4_sitl_adversarial_policy_pushed_back_by_fence(tmp_path):
    # Full speed east, whatever it sees: the safety filter must keep the JSBSim vehicle
    # inside the fence (docs/examples/fence.toml: the field is x, y in [-30, 30] m). The
    # filter's default 0.5 m margin assumes the task model's vehicle (tau 0.25 s); the
    # JSBSim airframe overshoots it by ~0.6 m at 5 m/s, so this flight declares 1.5 m.
    world, cfg = world_and_cfg(tmp_path, "px4", 27540, duration=16.0,
                               action=(5.0, 0.0, 0.0, 0.0),
                               safety=(("fence_margin_m", 1.5),))
    code, app = fly_sitl(world, cfg)
    assert code in (X.OK, X.FAILSAFE_LANDING)
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    assert max(t["proposed_vx_m_s"]) > 3.0  # it did push
    assert min(t["fence_distance_m"]) > 0.0  # and never got out
    e, n = np.array(t["pos_e_m"]), np.array(t["pos_n_m"])
    assert np.abs(e).max() < 30.0 and np.abs(n).max() < 30.0
    assert any(s for s in t["interventions"])


def test_px4_sitl_hot_swap_and_corrupt_policy(tmp_path):
    from aircap.runtime.testing import make_broken_policy

    world, cfg = world_and_cfg(tmp_path, "px4", 28540, duration=6.0, dynamics="kinematic")
    b = hover_policy(tmp_path / "b.onnx", action=(0.0, 0.0, 0.0, 0.2))  # slow turn
    bad = make_broken_policy(tmp_path / "bad.onnx", "nan_output", ObservationSpec(1))
    from aircap.sim_sitl.cmd_sitl import serve

    async def main():
        stop = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=2.0, stop=stop))  # no hiccup = 1 tick
        app = FlightApp(cfg, say=lambda s: None)
        task = asyncio.create_task(app.run())
        t0 = time.monotonic()
        while not (app.drones and app.drones[0].phase == "track"):
            assert time.monotonic() - t0 < 60 and not task.done()
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)
        await asyncio.wrap_future(app.runtime.request_swap(str(b)))
        await asyncio.sleep(0.5)
        with pytest.raises(Exception):  # noqa: B017 - PolicyError
            await asyncio.wrap_future(app.runtime.request_swap(str(bad)))
        code = await asyncio.wait_for(task, 90)
        stop.set()
        await asyncio.wait_for(sim, 10)
        return code, app

    code, app = asyncio.run(main())
    assert code == X.OK
    t = read_log(tmp_path / "d1.parquet").to_pydict()
    h = t["policy_sha256"]
    k = next(i for i in range(len(h)) if h[i] != h[0])
    ticks = t["tick"][k - 3:k + 3]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # no missed tick at the swap
    assert all(t["policy_ok"][k:])  # the NaN policy was refused; b kept flying
    assert t["action_yaw_rate_rad_s"][-1] > 0.1
    ev = read_events(tmp_path / "d1.parquet").to_pydict()
    assert "policy_swap_rejected" in ev["kind"]


def test_px4_sitl_silent_teammate(tmp_path):
    from aircap.flight.config import SwarmConfig
    from aircap.sim_sitl.world import SitlWorld, VehicleSpec, WorldConfig

    base = 29540
    world = SitlWorld(WorldConfig(
        vehicles=(VehicleSpec("px4", (8.0, 0.0, 0.0), yaw_rad=math.pi),
                  VehicleSpec("px4", (-8.0, 0.0, 0.0), yaw_rad=0.0)),
        dynamics="kinematic", mav_client_base_port=base, mav_local_base_port=base + 40,
        mocap_addr=("127.0.0.1", base + 60), follow_target_addrs=(("127.0.0.1", base + 61),),
        follow_target_on_vehicle_links=False))
    pol = hover_policy(tmp_path / "team.onnx", spec=ObservationSpec(2))
    drones = tuple(DroneConfig(i + 1, "px4", url=f"udpin://127.0.0.1:{base + i}",
                               log=str(tmp_path / f"d{i + 1}.parquet")) for i in range(2))
    cfg = AppConfig(drones=drones, flight=FlightConfig(
        policy=str(pol), fence=FENCE, duration_s=10.0, clock="sim", log_dir=str(tmp_path),
        control_socket=str(tmp_path / "s" / "p.sock"), takeoff_timeout_s=30.0),
        follow_target=FeedConfig(bind=f"127.0.0.1:{base + 61}"),
        swarm=SwarmConfig(enabled=True, bind=f"127.0.0.1:{base + 70}"))
    from aircap.sim_sitl.cmd_sitl import serve

    async def main():
        stop = asyncio.Event()
        sim = asyncio.create_task(serve(world, speed=4.0, stop=stop))
        app = FlightApp(cfg, say=lambda s: None)
        task = asyncio.create_task(app.run())
        t0 = time.monotonic()
        while not (app.drones and all(d.phase == "track" for d in app.drones)):
            assert time.monotonic() - t0 < 60 and not task.done()
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        app.drones[1].swarm.muted = True  # drone 2 goes silent on the swarm channel
        code = await asyncio.wait_for(task, 90)
        stop.set()
        await asyncio.wait_for(sim, 10)
        return code

    asyncio.run(main())
    t1 = read_log(tmp_path / "d1.parquet").to_pydict()
    ages = np.array(t1["teammate_max_age_s"])
    fs = np.array(t1["failsafe"])
    assert ages.max() > 3.0
    assert (fs[ages > 1.5] != "none").all()  # drone 1 holds (then returns) once it ages out
    assert any("teammate" in r for r in t1["reasons"])
