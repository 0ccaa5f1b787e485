"""Arming and the fence upload on the MAVSDK link (issue 16, point 2), with fakes; the SITL
flights of tests/test_flight_sitl.py check the same against aircap's emulated PX4.

PX4 1.14 answers TEMPORARILY_REJECTED for ~7.5 s after boot (its estimator and GPS settle):
the link retries, as it does for ArduPilot, until the app's arm_timeout_s, whose error then
names the autopilot's last refusal.
"""

import asyncio

import pytest

pytest.importorskip("mavsdk")
from aircap.flight.config import DroneConfig, FlightConfig  # noqa: E402
from aircap.flight.mavsdk_link import MavsdkLink, geofence_data  # noqa: E402


class FakeActionError(Exception):
    """Stands for MAVSDK's ActionError (its str names the result)."""


class RefusingAction:
    def __init__(self, refusals: int):
        self.refusals = refusals
        self.calls = 0

    async def arm(self):
        self.calls += 1
        if self.calls <= self.refusals:
            raise FakeActionError("BUSY: 'Busy'; origin: arm()")


class Clock:
    is_sim = False

    def now(self):
        return 0.0


def make_link(refusals: int) -> MavsdkLink:
    link = MavsdkLink(DroneConfig(2, "px4", url="udpin://127.0.0.1:1"), FlightConfig(), Clock())
    link.action = RefusingAction(refusals)
    link.arm_retry_s = 0.001
    return link


def test_px4_arm_is_retried_until_accepted():
    link = make_link(refusals=5)
    asyncio.run(asyncio.wait_for(link.arm(), 5.0))
    assert link.action.calls == 6 and link.arm_refusals == 5
    assert "BUSY" in link.last_refusal


def test_px4_arm_that_never_succeeds_is_bounded_and_names_the_refusal():
    from aircap.flight.app import FlightApp
    from aircap.flight.config import AppConfig
    from aircap.flight.links import LinkError

    link = make_link(refusals=10**9)
    cfg = AppConfig(drones=(DroneConfig(2, "px4", url="udpin://127.0.0.1:1"),),
                    flight=FlightConfig())
    app = FlightApp(cfg, links={2: link})

    class Dr:  # the app's drone record, as _call reads it
        class cfg:  # noqa: N801
            id = 2

    Dr.link = link
    with pytest.raises(LinkError) as ei:
        asyncio.run(app._call(Dr, "arm", link.arm(), 0.2))
    msg = str(ei.value)
    assert "arm timed out after 0.2 s" in msg and "last: arm refused: BUSY" in msg
    assert link.arm_refusals > 5


def test_geofence_upload_carries_every_zone_circles_included():
    from mavsdk.plugins.geofence import FenceType

    from aircap.safety.fence import Geofence
    from aircap.safety.fence_io import load_fence

    origin = (47.397742, 8.545594, 488.0)
    data = geofence_data(load_fence("docs/examples/fence.toml"), origin)
    assert [p.fence_type for p in data.polygons] == [FenceType.INCLUSION, FenceType.EXCLUSION]
    (c,) = data.circles
    assert c.fence_type == FenceType.EXCLUSION and c.radius == 4.0
    import pymap3d

    e, n, _ = pymap3d.geodetic2enu(c.point.latitude_deg, c.point.longitude_deg, origin[2],
                                   *origin)
    assert (e, n) == (pytest.approx(12.0, abs=1e-3), pytest.approx(10.0, abs=1e-3))
    only_circle = Geofence(inclusion_circles=((0.0, 0.0, 25.0),))
    d2 = geofence_data(only_circle, origin)
    assert d2.polygons == [] and d2.circles[0].fence_type == FenceType.INCLUSION
    assert geofence_data(Geofence(), origin) is None


def test_a_position_of_0_0_before_the_fix_is_no_position():
    """Real ArduCopter sends GLOBAL_POSITION_INT 0, 0 until its EKF uses GPS; taken as a
    pose the drone was 4,700 km off and the pre-flight fence check refused the flight."""
    from types import SimpleNamespace as P

    link = make_link(0)
    link._on_position(P(latitude_deg=0.0, longitude_deg=0.0, absolute_altitude_m=0.0))
    assert link._pos is None and link.position_unknown == 1
    link._on_position(P(latitude_deg=91.0, longitude_deg=8.5, absolute_altitude_m=488.0))
    assert link._pos is None and link.telemetry_drops == 1
    lat, lon, alt = link.origin
    link._on_position(P(latitude_deg=lat, longitude_deg=lon, absolute_altitude_m=alt + 2.0))
    assert link._pos == pytest.approx((0.0, 0.0, 2.0), abs=1e-6)
