"""`aircap sitl --vehicles 0`: the walking person and its feeds alone, to pair with a real
autopilot's SITL (issue 16, point 5). Loopback only, bounded."""

import asyncio

from aircap.flight.follow_target import FollowTargetCore
from aircap.flight.mocap import MocapCore
from aircap.flight.udpfeed import UdpFeed
from aircap.sim_sitl.cmd_sitl import build_world_config, serve
from aircap.sim_sitl.world import SitlWorld, WorldConfig

BASE = 39540  # ports private to this file


class _Clock:
    t = 0.0

    def now(self):
        return self.t


def test_the_person_alone_sends_follow_target_and_mocap():
    wc = WorldConfig(vehicles=(), mocap_addr=("127.0.0.1", BASE),
                     follow_target_addrs=(("127.0.0.1", BASE + 1),), person_seed=5)
    world = SitlWorld(wc)
    assert world.px4 == [] and world.tellos == []
    ft, mc = FollowTargetCore(wc.origin), MocapCore(0)

    async def main():
        clock = _Clock()
        feeds = [UdpFeed(("127.0.0.1", BASE + 1), ft.receive, clock),
                 UdpFeed(("127.0.0.1", BASE), mc.receive, clock)]
        for f in feeds:
            await f.start()
        try:
            return await asyncio.wait_for(serve(world, speed=4.0, duration_s=4.0), 20.0)
        finally:
            await asyncio.sleep(0.05)
            for f in feeds:
                f.close()

    summary = asyncio.run(main())
    assert summary["sim_s"] >= 4.0
    assert ft.updates >= 30 and ft.counters.bad == 0  # 10 Hz of FOLLOW_TARGET
    assert mc.updates >= 150 and set(mc.bodies) == {0}  # 50 Hz of the person's body only
    p, _, _ = world.person_state()
    est = ft.person()
    assert abs(est.position_enu_m[0] - p[0]) < 1.0 and abs(est.position_enu_m[1] - p[1]) < 1.0


def test_the_command_line_takes_zero_vehicles_and_refuses_negative_counts():
    import argparse

    import pytest

    from aircap.sim_sitl.cmd_sitl import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg, _ = build_world_config(p.parse_args(["--vehicles", "0"]))
    assert cfg.vehicles == ()
    with pytest.raises(ValueError, match=">= 0"):
        build_world_config(p.parse_args(["--vehicles", "-1"]))
