"""Pre-flight refuses a policy that asks for more speed than the vehicle link or the safety
layer allows (flight.limits -> PolicyExpectations), with a message naming the limit and the
fix; the shipped policies pass on the vehicles they are for. In-process kinematic vehicles
(a Tello config flies a kinematic link injected in its place); simulated time 10x."""

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from aircap.core.camera import FIREFLY, TELLO
from aircap.core.contracts import ActionSpec, ObservationSpec
from aircap.core.messages import PersonEstimate
from aircap.flight import exitcodes as X
from aircap.flight.app import FlightApp
from aircap.flight.clock import ScaledClock
from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, SwarmConfig, TelloConfig
from aircap.flight.limits import action_limits
from aircap.flight.links import KinematicLink
from aircap.flight.mocap import MocapCore
from aircap.runtime.onnx_build import build_mlp_policy
from aircap.runtime.policy import load_policy
from aircap.runtime.testing import make_metadata, make_test_policy, save_model
from aircap.runtime.validate import PolicyExpectations
from aircap.safety.fence import Geofence

POLICIES = Path(__file__).resolve().parent.parent / "policies"
SPEED = 10.0
HALL = Geofence(
    inclusion_polygons=(((-12, -12), (12, -12), (12, 12), (-12, 12)),), min_alt_m=0.0, max_alt_m=4.0
)
FIELD = Geofence(inclusion_polygons=(((-20, -20), (20, -20), (20, 20), (-20, 20)),), max_alt_m=15.0)
STARTS = ((3.0, 0.0, 0.0), (-3.0, 0.0, 0.0))


class StaticPerson:
    def __init__(self, clock):
        self.clock = clock

    def person(self):
        return PersonEstimate(self.clock.now(), (0.0, 0.0, 1.0))


def hover_tello_policy(path, action: ActionSpec):
    """A policy for the Tello camera and the hall's altitudes that always outputs zero."""
    spec = ObservationSpec(1)
    meta = make_metadata(spec, action, TELLO, altitude_band_m=(1.0, 2.5))
    model = build_mlp_policy(
        [(np.zeros((action.dim, spec.dim)), np.zeros(action.dim))],
        np.zeros(spec.dim),
        np.ones(spec.dim),
        action.high,
        meta,
    )
    return save_model(model, path)


def tello_cfg(tmp_path, policy, n=1, duration=3.0, safety=(), tello=None):
    tello = tello or {}
    drones = tuple(
        DroneConfig(
            i + 1,
            "tello",
            log=str(tmp_path / f"d{i + 1}.parquet"),
            tello=TelloConfig(address=f"127.0.0.{i + 2}", **tello),
        )
        for i in range(n)
    )
    fl = FlightConfig(
        policy=str(policy),
        duration_s=duration,
        clock="sim",
        log_dir=str(tmp_path),
        altitude_m=1.5,
        pose_source="mocap",
        person_source="mocap",
        require_person=False,
        control_socket=str(tmp_path / "s" / "p.sock"),
    )
    port = 17000 + (hash(str(tmp_path)) % 1000) * 4
    return AppConfig(
        drones=drones,
        flight=fl,
        safety=safety,
        swarm=SwarmConfig(enabled=n > 1, bind=f"127.0.0.1:{port}"),
    )


def kinematic_cfg(tmp_path, policy, safety=()):
    d = DroneConfig(1, "kinematic", start_enu_m=(6.0, 0.0, 0.0), log=str(tmp_path / "d1.parquet"))
    fl = FlightConfig(
        policy=str(policy),
        duration_s=3.0,
        clock="sim",
        log_dir=str(tmp_path),
        person_source="none",
        require_person=False,
        control_socket=str(tmp_path / "s" / "p.sock"),
    )
    return AppConfig(drones=(d,), flight=fl, safety=safety)


def fly(cfg, tello_links=False, timeout_s=60.0, fence=HALL, during=None):
    """Run the app (and ``during(app)`` beside it); a Tello config gets kinematic links in
    place of its Tello links."""
    clock = ScaledClock(SPEED, max_gap_s=0.02)
    said: list[str] = []
    links = None
    if tello_links:
        links = {
            d.id: KinematicLink(d.id, clock, STARTS[i], math.pi) for i, d in enumerate(cfg.drones)
        }
    app = FlightApp(
        cfg,
        clock=clock,
        fence=fence,
        links=links,
        mocap=MocapCore(),
        person_source=StaticPerson(clock),
        say=said.append,
    )

    async def main():
        task = asyncio.create_task(app.run())
        if during is not None:
            await asyncio.wait_for(during(app), timeout_s)
        return await asyncio.wait_for(task, timeout_s)

    code = asyncio.run(main())
    return code, app, "\n".join(said)


def test_limits_come_from_the_tello_link_and_the_safety_layer(tmp_path):
    t = action_limits(tello_cfg(tmp_path, "x.onnx"))
    assert (t["max_vxy_m_s"].value, t["max_vz_m_s"].value) == (1.0, 1.0)
    assert "tello.max_speed_m_s" in t["max_vxy_m_s"].setting and t["max_vxy_m_s"].tello
    # yaw: the rc scale's 100 deg/s is above the safety layer's default 1.5 rad/s
    assert t["max_yaw_rate_rad_s"].value == 1.5
    assert t["max_yaw_rate_rad_s"].setting == "[safety] max_yaw_rate_rad_s"
    t = action_limits(tello_cfg(tmp_path, "x.onnx", safety=(("max_yaw_rate_rad_s", 3.0),)))
    assert t["max_yaw_rate_rad_s"].value == pytest.approx(math.radians(100.0))
    assert "tello.max_yaw_rate_rad_s" in t["max_yaw_rate_rad_s"].setting
    # a tighter [safety] limit binds on a Tello too, and is the one named
    t = action_limits(tello_cfg(tmp_path, "x.onnx", safety=(("max_speed_z_m_s", 0.5),)))
    assert t["max_vz_m_s"].value == 0.5 and t["max_vz_m_s"].setting == "[safety] max_speed_z_m_s"
    assert t["max_vxy_m_s"].value == 1.0
    # the slowest of several Tellos binds
    two = tello_cfg(tmp_path, "x.onnx", n=2)
    two = AppConfig(
        drones=(
            two.drones[0],
            DroneConfig(2, "tello", tello=TelloConfig(address="127.0.0.3", max_speed_m_s=0.6)),
        ),
        flight=two.flight,
        swarm=two.swarm,
    )
    lim = action_limits(two)["max_vxy_m_s"]
    assert lim.value == 0.6 and lim.setting.startswith("drone 2's")
    # PX4 / kinematic: the safety layer's defaults (5 m/s, 2 m/s, 1.5 rad/s)
    k = action_limits(kinematic_cfg(tmp_path, "x.onnx"))
    assert [k[f].value for f in ("max_vxy_m_s", "max_vz_m_s", "max_yaw_rate_rad_s")] == [
        5.0,
        2.0,
        1.5,
    ]
    assert not any(v.tello for v in k.values())


def test_fast_policy_refused_on_a_tello_naming_the_limit_and_the_fix(tmp_path):
    pol = make_test_policy(
        tmp_path / "fast.onnx", ObservationSpec(1), ActionSpec(), TELLO, hidden=(8,)
    )  # the task default: 5 m/s, 1 rad/s
    code, app, said = fly(tello_cfg(tmp_path, pol))
    assert code == X.PREFLIGHT_REFUSED
    assert "pre-flight check 'policy' refused" in said
    assert "action limit max_vxy_m_s = 5 exceeds the vehicle's 1" in said
    assert "drone 1's tello.max_speed_m_s" in said and "policies/tello-1.onnx" in said
    assert "max_yaw_rate_rad_s" not in said  # 1 rad/s is within 1.5 rad/s
    assert not app.drones  # refused before any link was opened

    pol = hover_tello_policy(
        tmp_path / "spin.onnx", ActionSpec(max_vxy_m_s=1.0, max_yaw_rate_rad_s=2.0)
    )
    code, _, said = fly(tello_cfg(tmp_path, pol))
    assert code == X.PREFLIGHT_REFUSED
    assert "max_yaw_rate_rad_s = 2 exceeds the vehicle's 1.5" in said
    assert "raise [safety] max_yaw_rate_rad_s" in said
    fast_safety = (("max_yaw_rate_rad_s", 3.0),)
    code, _, said = fly(tello_cfg(tmp_path, pol, safety=fast_safety))
    assert code == X.PREFLIGHT_REFUSED
    assert "exceeds the vehicle's 1.74533" in said and "tello.max_yaw_rate_rad_s" in said
    # the same policy passes on a Tello configured for a faster rc scale
    code, _, said = fly(
        tello_cfg(tmp_path, pol, safety=fast_safety, tello={"max_yaw_rate_rad_s": 2.0}),
        tello_links=True,
    )
    assert code == X.OK, said


def test_swap_to_a_too_fast_policy_is_refused_mid_flight(tmp_path):
    ok = hover_tello_policy(
        tmp_path / "ok.onnx", ActionSpec(max_vxy_m_s=1.0, max_yaw_rate_rad_s=1.5)
    )
    fast = hover_tello_policy(
        tmp_path / "fast.onnx", ActionSpec(max_vxy_m_s=2.0, max_yaw_rate_rad_s=1.5)
    )
    seen = {}

    async def swap(app):
        for _ in range(2000):  # until the runtime is up and the drone tracks (bounded)
            if app.drones and app.drones[0].phase == "track":
                break
            await asyncio.sleep(0.005)
        fut = app.runtime.request_swap(str(fast))
        try:
            await asyncio.wrap_future(fut)
        except Exception as e:  # noqa: BLE001 - PolicyError, whatever its base
            seen["error"] = str(e)

    code, app, said = fly(tello_cfg(tmp_path, ok, duration=3.0), tello_links=True, during=swap)
    assert code == X.OK, said
    assert "max_vxy_m_s = 2 exceeds the vehicle's 1" in seen.get("error", "")
    assert app.runtime.active.path.endswith("ok.onnx")


def test_policy_over_the_safety_limits_refused_on_px4_class_vehicles(tmp_path):
    pol = make_test_policy(
        tmp_path / "p.onnx", ObservationSpec(1), ActionSpec(), FIREFLY, hidden=(8,)
    )
    code, _, said = fly(
        kinematic_cfg(tmp_path, pol, safety=(("max_speed_xy_m_s", 3.0),)), fence=FIELD
    )
    assert code == X.PREFLIGHT_REFUSED
    assert "max_vxy_m_s = 5 exceeds the vehicle's 3" in said
    assert "[safety] max_speed_xy_m_s" in said and "tello-1" not in said
    code, _, said = fly(kinematic_cfg(tmp_path, pol), fence=FIELD)  # default limits: flies
    assert code == X.OK, said


def _shipped(pattern):
    files = sorted(POLICIES.glob(pattern))
    if not files:
        pytest.skip(f"no policies/{pattern} in this checkout")
    return files


@pytest.mark.parametrize("n", [1, 2])
def test_shipped_tello_policies_fly_within_the_tello_limits(tmp_path, n):
    pol = _shipped(f"tello-{n}.onnx")[0]
    meta = load_policy(pol, PolicyExpectations(latency_budget_us=None)).metadata
    assert meta.action.max_vxy_m_s <= 1.0 and meta.action.max_vz_m_s <= 1.0
    assert meta.action.max_yaw_rate_rad_s <= 1.5  # the default [safety] yaw limit
    code, app, said = fly(tello_cfg(tmp_path, pol, n=n), tello_links=True)
    assert code == X.OK, said
    assert "REFUSED" not in said and all(d.ticks > 5 for d in app.drones)


def test_shipped_firefly_policies_pass_the_default_px4_limits(tmp_path):
    files = [p for p in _shipped("[12].*.onnx")]
    px4 = AppConfig(drones=(DroneConfig(1, "px4"),))
    lim = {f: v.value for f, v in action_limits(px4).items()}
    for p in files:
        load_policy(p, PolicyExpectations(camera=FIREFLY, latency_budget_us=None, **lim))
