"""The take-off altitude on the MAVSDK link (issue 19, point 4), with a fake ``action`` plugin.

PX4 climbs to MIS_TAKEOFF_ALT, which ``set_takeoff_altitude`` writes: a failure there refuses
the take-off (LinkError, the app's "takeoff refused" path lands). ArduPilot gets the altitude
in MAV_CMD_NAV_TAKEOFF itself: a failure is logged and the take-off goes on. No SITL needed.
"""

import asyncio
import logging
from dataclasses import replace

import pytest

from aircap.flight import exitcodes as X
from aircap.flight.config import AppConfig, DroneConfig, FlightConfig, SwarmConfig
from aircap.flight.links import KinematicLink, LinkError

pytest.importorskip("mavsdk")
from aircap.flight.mavsdk_link import MavsdkLink  # noqa: E402


class FakeActionError(Exception):
    """Stands for MAVSDK's ActionError (its str names the result)."""


class FakeAction:
    """The two calls ``takeoff`` makes, recorded; ``set_takeoff_altitude`` fails on demand."""

    def __init__(self, fail: bool, on_takeoff=None):
        self.fail = fail
        self.on_takeoff = on_takeoff
        self.calls: list[tuple] = []

    async def set_takeoff_altitude(self, alt_m):
        self.calls.append(("set_takeoff_altitude", alt_m))
        if self.fail:
            raise FakeActionError("COMMAND_DENIED: 'Command Denied'; origin: set_takeoff_altitude()")

    async def takeoff(self):
        self.calls.append(("takeoff",))
        if self.on_takeoff is not None:
            await self.on_takeoff()


class Clock:
    is_sim = False

    def now(self):
        return 0.0


def make_link(vehicle: str, action: FakeAction) -> MavsdkLink:
    link = MavsdkLink(DroneConfig(3, vehicle, url="udpin://127.0.0.1:1"), FlightConfig(), Clock())
    link.action = action
    return link


@pytest.mark.parametrize("vehicle", ["px4", "ardupilot"])
def test_takeoff_sets_the_altitude_then_takes_off(vehicle):
    action = FakeAction(fail=False)
    link = make_link(vehicle, action)
    asyncio.run(link.takeoff(7.5))
    assert action.calls == [("set_takeoff_altitude", 7.5), ("takeoff",)]
    assert link.takeoff_altitude_error == ""


def test_px4_refuses_takeoff_when_the_altitude_cannot_be_set():
    action = FakeAction(fail=True)
    link = make_link("px4", action)
    with pytest.raises(LinkError) as ei:
        asyncio.run(link.takeoff(7.5))
    msg = str(ei.value)
    assert "drone 3" in msg and "7.5 m" in msg and "COMMAND_DENIED" in msg
    assert ("takeoff",) not in action.calls  # never climbs to its own default altitude


def test_ardupilot_logs_the_failure_and_takes_off(caplog):
    action = FakeAction(fail=True)
    link = make_link("ardupilot", action)
    with caplog.at_level(logging.WARNING, logger="aircap.flight.mavsdk_link"):
        asyncio.run(link.takeoff(7.5))
    assert action.calls == [("set_takeoff_altitude", 7.5), ("takeoff",)]
    assert "COMMAND_DENIED" in link.takeoff_altitude_error
    said = [r.getMessage() for r in caplog.records if r.name == "aircap.flight.mavsdk_link"]
    assert len(said) == 1
    assert "drone 3" in said[0] and "7.5 m" in said[0] and "COMMAND_DENIED" in said[0]


class StaticPerson:
    def __init__(self, clock):
        self.clock = clock

    def person(self):
        from aircap.core.messages import PersonEstimate

        return PersonEstimate(self.clock.now(), (0.0, 0.0, 1.0))


class MavsdkTakeoffKinematic(KinematicLink):
    """An in-process vehicle whose take-off goes through MavsdkLink.takeoff and a fake plugin
    (the rest of the link is the kinematic one), so the app's refusal path can be flown."""

    def __init__(self, vehicle: str, fail: bool, **kw):
        super().__init__(**kw)
        self.kind = vehicle
        self.alt_asked = None
        self.action = FakeAction(fail, on_takeoff=lambda: KinematicLink.takeoff(self, self.alt_asked))

    async def takeoff(self, altitude_m: float) -> None:
        self.alt_asked = altitude_m
        await MavsdkLink.takeoff(self, altitude_m)


def fly_one(tmp_path, vehicle: str, fail: bool):
    from aircap.core.contracts import ObservationSpec
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import ScaledClock
    from aircap.flight.flightlog import read_events
    from aircap.runtime.testing import make_test_policy
    from aircap.safety.fence import Geofence

    pol = make_test_policy(tmp_path / "p.onnx", ObservationSpec(1), hidden=(16, 16))
    log = tmp_path / "d1.parquet"
    cfg = AppConfig(
        drones=(DroneConfig(1, "kinematic", start_enu_m=(6.0, 0.0, 0.0), log=str(log)),),
        flight=FlightConfig(policy=str(pol), duration_s=1.0, clock="sim", log_dir=str(tmp_path),
                            person_source="none", require_person=False,
                            control_socket=str(tmp_path / "s" / "p.sock")),
        swarm=SwarmConfig(enabled=False))
    clock = ScaledClock(10.0, max_gap_s=0.02)
    link = MavsdkTakeoffKinematic(vehicle, fail, drone_id=1, clock=clock, start_enu_m=(6.0, 0.0, 0.0))
    fence = Geofence(inclusion_polygons=(((-20, -20), (20, -20), (20, 20), (-20, 20)),),
                     max_alt_m=15.0)
    app = FlightApp(cfg, clock=clock, fence=fence, links={1: link}, person_source=StaticPerson(clock),
                    say=lambda s: None)
    code = asyncio.run(asyncio.wait_for(app.run(), 60.0))
    return code, link, read_events(log).to_pylist()


def test_app_lands_when_px4_cannot_set_the_takeoff_altitude(tmp_path):
    code, link, events = fly_one(tmp_path, "px4", fail=True)
    assert code == X.PREFLIGHT_REFUSED
    assert ("takeoff",) not in link.action.calls
    refused = [e for e in events if e["kind"] == "takeoff_refused"]
    assert refused and "set_takeoff_altitude" in refused[0]["detail"]
    assert any(e["kind"] == "land" for e in events)


def test_app_flies_on_ardupilot_when_the_altitude_call_fails(tmp_path):
    code, link, events = fly_one(tmp_path, "ardupilot", fail=True)
    assert code == X.OK
    assert link.action.calls[-1] == ("takeoff",)
    assert any(e["kind"] == "tracking" for e in events)
    assert not any(e["kind"] == "takeoff_refused" for e in events)


class LowReadingKinematic(KinematicLink):
    """A vehicle whose altitude reads 1.5 m low (real PX4's estimate drifts by tenths of a
    metre after boot; a field below the declared origin reads the same): it takes off to
    altitude_m above where it stands, as PX4 and ArduPilot do, so it reports z = 4.5 m."""

    OFFSET = -1.5

    def state(self):
        s = super().state()
        if s is None:
            return None
        x, y, z = s.position_enu_m
        return replace(s, position_enu_m=(x, y, z + self.OFFSET))


def test_the_climb_is_measured_from_the_take_off_point(tmp_path):
    """A vehicle reading 1.5 m low on the ground climbs its 6 m and reads z = 4.5 m: the app
    must take that as done, not refuse it as "did not reach 5.4 m"."""
    from aircap.core.contracts import ObservationSpec
    from aircap.flight.app import FlightApp
    from aircap.flight.clock import ScaledClock
    from aircap.flight.flightlog import read_events
    from aircap.runtime.testing import make_test_policy
    from aircap.safety.fence import Geofence

    pol = make_test_policy(tmp_path / "p.onnx", ObservationSpec(1), hidden=(16, 16))
    log = tmp_path / "d1.parquet"
    start = (6.0, 0.0, 0.0)
    cfg = AppConfig(
        drones=(DroneConfig(1, "kinematic", start_enu_m=start, log=str(log)),),
        flight=FlightConfig(policy=str(pol), duration_s=1.0, clock="sim", log_dir=str(tmp_path),
                            person_source="none", require_person=False, altitude_m=6.0,
                            takeoff_timeout_s=5.0,
                            control_socket=str(tmp_path / "s" / "p.sock")),
        swarm=SwarmConfig(enabled=False))
    clock = ScaledClock(10.0, max_gap_s=0.02)
    link = LowReadingKinematic(drone_id=1, clock=clock, start_enu_m=start)
    fence = Geofence(inclusion_polygons=(((-20, -20), (20, -20), (20, 20), (-20, 20)),),
                     min_alt_m=-5.0, max_alt_m=15.0)
    app = FlightApp(cfg, clock=clock, fence=fence, links={1: link},
                    person_source=StaticPerson(clock), say=lambda s: None)
    code = asyncio.run(asyncio.wait_for(app.run(), 60.0))
    kinds = [e["kind"] for e in read_events(log).to_pylist()]
    assert code == X.OK, kinds
    assert "tracking" in kinds and "takeoff_refused" not in kinds
