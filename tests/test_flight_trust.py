"""Trusted inputs: signed and allow-listed feeds, the plausibility gate, and the keep-out zone
that a bad feed cannot move (issue "Inputs that can be trusted")."""

import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav2

from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand
from aircap.flight.config import config_from_dict
from aircap.flight.follow_target import FollowTargetCore
from aircap.flight.mavwire import MavCodec, SourceAllowList, odometry_from_state
from aircap.flight.mocap import MocapCore
from aircap.flight.swarm import SwarmCore
from aircap.safety.plausibility import PlausibilityConfig, PlausibilityGate

KEY = bytes(range(32))
ORIGIN = (47.397742, 8.545594, 488.0)
SENDER = ("127.0.0.1", 14651)


def follow_msg(e, n, t_ms=0, ve=0.0, vn=0.0):
    import pymap3d

    lat, lon, alt = pymap3d.enu2geodetic(e, n, 0.0, *ORIGIN)
    return mav2.MAVLink_follow_target_message(
        t_ms, 1 | 2, int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt),
        [vn, ve, 0.0], [0.0] * 3, [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [math.nan] * 3, 0)


def gcs(key=KEY):
    return MavCodec(250, 190, signing_key=key)


# ---------------------------------------------------------------- signing


def test_signed_feed_drops_unsigned_forged_and_replayed_by_kind():
    core = FollowTargetCore(ORIGIN, 250, signing_key=KEY)
    good = gcs().pack(follow_msg(1.0, 2.0), now=1.0)
    core.receive(good, 1.0, SENDER)
    assert core.updates == 1 and core.person().position_enu_m[0] == pytest.approx(1.0, abs=0.01)
    core.receive(good, 1.1, SENDER)  # the same frame again: a replay
    core.receive(MavCodec(250, 190).pack(follow_msg(5.0, 5.0)), 1.2, SENDER)  # unsigned
    core.receive(gcs(bytes(32)).pack(follow_msg(5.0, 5.0), now=2.0), 1.3, SENDER)  # other key
    c = core.counters
    assert (c.replayed, c.unsigned, c.forged) == (1, 1, 1)
    assert c.rejected_signature == 3 and c.bad == 0  # counted once, by kind
    assert core.updates == 1 and core.person().position_enu_m[0] == pytest.approx(1.0, abs=0.01)
    assert core.bad_packets == 3


def test_forged_frame_with_a_huge_timestamp_does_not_block_the_genuine_stream():
    # pymavlink 2.4 stores a stream's timestamp before it checks the signature: one forged
    # frame stamped near 2**48 would make every later genuine frame look replayed.
    core = FollowTargetCore(ORIGIN, 250, signing_key=KEY)
    tx = gcs()
    core.receive(tx.pack(follow_msg(0.0, 0.0), now=1.0), 1.0, SENDER)
    forged = bytearray(tx.pack(follow_msg(0.0, 0.0), now=1.05))
    forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # timestamp bumped, signature stale
    core.receive(bytes(forged), 1.05, SENDER)
    for k in range(5):
        core.receive(tx.pack(follow_msg(0.1 * k, 0.0), now=1.1 + 0.1 * k), 1.1 + 0.1 * k, SENDER)
    assert core.counters.forged == 1 and core.counters.replayed == 0
    assert core.updates == 6


def test_signed_swarm_channel_across_clocks_uses_unix_time():
    # Two machines: different monotonic clocks, the same Unix time. Timestamps are Unix-based,
    # so a stream from the machine with the smaller uptime is not "a minute behind".
    a = SwarmCore(1, KEY, unix_offset_s=1.7e9 - 100.0)  # uptime 100 s at Unix 1.7e9
    b = SwarmCore(2, KEY, unix_offset_s=1.7e9 - 9000.0)  # uptime 9000 s
    st_a = DroneState(0.0, 1, (1.0, 2.0, 3.0))
    assert b.receive(a.encode(st_a, 100.0), 9000.0) == 1
    old = a.encode(st_a, 100.1)
    assert b.receive(old, 9000.2) == 1
    assert b.receive(old, 9000.3) == 0 and b.codec.counters.replayed == 1
    # a captured frame played back to a freshly started receiver, 2 minutes later
    c = SwarmCore(3, KEY, unix_offset_s=1.7e9 - 9000.0)
    assert c.receive(old, 9120.0) == 0 and c.codec.counters.replayed == 1


def test_allow_list():
    al = SourceAllowList(["10.0.0.0/24", "127.0.0.1:14651", "::1"])
    assert al.allows(("10.0.0.77", 1)) and al.allows(("127.0.0.1", 14651))
    assert al.allows(("::1", 5, 0, 0))
    assert not al.allows(("127.0.0.1", 14652)) and not al.allows(("10.0.1.1", 1))
    assert not al.allows(None) and not al.allows(("not an ip", 1))
    assert SourceAllowList().allows(("8.8.8.8", 1))  # empty: any
    for bad in ("10.0.0.300", "host.example", "127.0.0.1:0", "1.2.3.4:x"):
        with pytest.raises(ValueError, match="allow"):
            SourceAllowList([bad])
    core = MocapCore(0, allow=SourceAllowList(["127.0.0.1:14651"]))
    data = MavCodec(0).pack(odometry_from_state(DroneState(0.0, 0, (1.0, 1.0, 1.0)), 1))
    core.receive(data, 1.0, ("127.0.0.9", 14651))
    core.receive(data, 1.0, None)
    assert core.counters.wrong_source == 2 and core.person() is None
    core.receive(data, 1.0, SENDER)
    assert core.person() is not None


# ---------------------------------------------------------------- plausibility gate


def est(t, x, y=0.0, vx=0.0, vy=0.0, std=math.nan):
    return PersonEstimate(t, (x, y, 0.0), (vx, vy, 0.0), 0.0, position_std_m=std)


def test_gate_drops_a_jump_and_the_trusted_estimate_ages():
    g = PlausibilityGate(PlausibilityConfig().person_limits())
    assert g.offer(est(0.0, 0.0)) and g.offer(est(0.1, 0.1, vx=1.0))
    assert not g.offer(est(0.15, 30.0))  # 30 m in 50 ms
    assert g.suspect and g.gated == 1 and "jump" in g.last_reason
    assert g.trusted.t_s == 0.1  # the last trusted one, with its own (aging) time stamp
    assert not g.offer(est(0.2, 0.2, vx=25.0))  # a person at 25 m/s
    assert not g.offer(est(0.2, 0.2, vx=-4.0))  # 5 m/s of change in 0.1 s
    assert g.offer(est(0.2, 0.2, vx=1.1)) and not g.suspect  # the real person again
    assert not g.offer(est(0.1, 0.0))  # older than the trusted one


def test_gate_reach_grows_with_age_and_sigma():
    lim = PlausibilityConfig().person_limits()
    g = PlausibilityGate(lim)
    g.offer(est(0.0, 0.0))
    assert not g.offer(est(1.0, 5.0))  # 5 m in 1 s > 3 m/s + 0.5 m
    assert g.offer(est(2.0, 5.0))  # ... but reachable in 2 s
    g2 = PlausibilityGate(lim)
    g2.offer(est(0.0, 0.0, std=1.0))
    assert g2.offer(est(0.1, 4.0, std=0.1))  # within 3 sigma of a poor estimate


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.01, 0.5), st.floats(-math.pi, math.pi),
                          st.floats(0.0, 2.9)), min_size=2, max_size=40))
def test_gate_never_drops_a_person_walking_within_the_limits(steps):
    # Any path at <= 2.9 m/s with bounded acceleration is accepted all along.
    g = PlausibilityGate(PlausibilityConfig().person_limits())
    t, x, y, vx, vy = 0.0, 0.0, 0.0, 0.0, 0.0
    assert g.offer(est(t, x, y))
    for dt, heading, speed in steps:
        nvx, nvy = speed * math.cos(heading), speed * math.sin(heading)
        # the acceleration limit: at most 6 m/s^2 x dt + 1 m/s of change
        dv = math.hypot(nvx - vx, nvy - vy)
        cap = 6.0 * dt + 1.0
        if dv > cap:
            nvx, nvy = vx + (nvx - vx) * cap / dv * 0.99, vy + (nvy - vy) * cap / dv * 0.99
        t += dt
        x += nvx * dt
        y += nvy * dt
        vx, vy = nvx, nvy
        assert g.offer(est(t, x, y, vx, vy)), g.last_reason
    assert g.gated == 0


def test_follow_target_spoof_is_gated_and_does_not_move_the_clock():
    core = FollowTargetCore(ORIGIN, 250, gate=PlausibilityGate(
        PlausibilityConfig().person_limits()))
    seen = []
    core.time_sink = seen.append
    tx = MavCodec(250, 190)
    for k in range(10):
        core.receive(tx.pack(follow_msg(0.1 * k, 0.0, t_ms=100 * k, ve=1.0)), 0.1 * k, SENDER)
        spoof = tx.pack(follow_msg(30.0, 0.0, t_ms=10**9))  # same system id, 30 m away
        core.receive(spoof, 0.1 * k + 0.05, SENDER)
    assert core.updates == 10 and core.gated == 10 and core.suspect
    assert core.person().position_enu_m[0] == pytest.approx(0.9, abs=0.02)
    assert max(seen) < 1.0  # the spoof's far-future time stamp never reached the sim clock
    core.receive(tx.pack(follow_msg(1.0, 0.0, t_ms=1000, ve=1.0)), 1.0, SENDER)
    assert not core.suspect


def test_swarm_teammate_jump_is_gated_and_ages():
    b = SwarmCore(2, gate_limits=PlausibilityConfig().teammate_limits())
    a = SwarmCore(1)
    assert b.receive(a.encode(DroneState(0.0, 1, (0.0, 0.0, 5.0)), 0.0), 0.0) == 1
    assert b.receive(a.encode(DroneState(0.0, 1, (40.0, 0.0, 5.0)), 0.1), 0.1) == 0
    assert b.counters.gated == 1 and b.suspect_teammates == (1,)
    (mate, age), = b.teammates(0.6)
    assert mate.position_enu_m == (0.0, 0.0, 5.0) and age == pytest.approx(0.6)
    b.ingest(DroneState(0.0, 1, (90.0, 0.0, 5.0)), 0.7)  # the in-process path is gated too
    assert b.counters.gated == 2


def test_mocap_drone_pose_jump_is_gated_ages_and_does_not_move_the_clock():
    lim = PlausibilityConfig()
    core = MocapCore(0, gate=PlausibilityGate(lim.person_limits()),
                     body_gate=lambda: PlausibilityGate(lim.teammate_limits()))
    seen = []
    core.time_sink = seen.append
    for k in range(10):
        t = 0.1 * k
        for bid, pos in ((0, (t, 0.0, 0.0)), (1, (5.0 + t, 0.0, 6.0))):
            msg = odometry_from_state(DroneState(t, bid, pos, (1.0, 0.0, 0.0)), int(t * 1e6))
            core.receive(MavCodec(bid).pack(msg), t, SENDER)
        # a forged pose of drone 1, 40 m away with a far-future time stamp
        fake = odometry_from_state(DroneState(t, 1, (45.0, 0.0, 6.0)), 10**12)
        core.receive(MavCodec(1).pack(fake), t + 0.05, SENDER)
    assert core.bodies_gated == 10 and core.gated == 0
    assert core.body(1).position_enu_m[0] == pytest.approx(5.9)  # the last plausible pose
    assert max(seen) < 1.0  # the forged time stamp never reached the sim clock
    assert core.updates == 20
    # without body gates (plausibility off) the pose is taken as it comes
    open_core = MocapCore(0)
    open_core.receive(MavCodec(1).pack(fake), 0.0, SENDER)
    assert open_core.body(1).position_enu_m[0] == 45.0


def test_keepout_stays_around_the_last_trusted_estimate_during_a_spoof():
    """The drone is 4 m from the real person and flies at them. The spoofed estimate (30 m
    away) would let it: the gated one keeps the keep-out around the real person, grown by
    the person's maximum speed x the estimate's age."""
    from aircap.safety.config import SafetyConfig
    from aircap.safety.filter import SafetyFilter

    filt = SafetyFilter(SafetyConfig(tick_s=0.1), None)
    g = PlausibilityGate(PlausibilityConfig().person_limits())
    real = PersonEstimate(10.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, position_std_m=0.1)
    assert g.offer(real)
    own = DroneState(10.0, 1, (4.0, 0.0, 2.0), (0.0, 0.0, 0.0), math.pi)  # facing the person
    cmd = VelocityCommand(10.0, (3.0, 0.0, 0.0), 0.0)  # forward = towards the person
    closing = []
    for k in range(1, 6):
        now = 10.0 + 0.1 * k
        spoof = PersonEstimate(now, (34.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, position_std_m=0.1)
        assert not g.offer(spoof)
        out, ivs = filt.filter(now, own, cmd, [], g.trusted)
        closing.append(out.velocity_heading_m_s[0])
        assert any(i.kind == "person_keepout" for i in ivs)
    # with the spoofed estimate the command would have gone through untouched
    out_spoofed, _ = filt.filter(10.5, own, cmd, [], spoof)
    assert out_spoofed.velocity_heading_m_s[0] == pytest.approx(
        filt.filter(10.5, own, cmd, [], None)[0].velocity_heading_m_s[0])
    assert max(closing) < out_spoofed.velocity_heading_m_s[0]
    # the zone grows with the age: the allowed closing speed never increases
    assert all(b <= a + 1e-9 for a, b in zip(closing, closing[1:]))


# ---------------------------------------------------------------- config and --check


def base_cfg(**tables):
    d = {"drone": {}, "flight": {"allow_no_fence": True}}
    d.update(tables)
    return config_from_dict(d, "t.toml")


def test_config_errors_name_the_field():
    for tables, field in (
        ({"follow_target": {"signing_key_hex": "zz"}}, "signing_key_hex"),
        ({"mocap": {"signing_key_hex": "ab" * 31}}, "32 bytes"),
        ({"swarm": {"allow_sources": "10.0.0.1"}}, "allow_sources"),
        ({"follow_target": {"allow_sources": ["10.0.0.300"]}}, "allow_sources"),
        ({"plausibility": {"person_max_speed_m_s": math.nan}}, "person_max_speed_m_s"),
        ({"plausibility": {"typo": 1.0}}, "typo"),
        ({"plausibility": {"person_max_speed_m_s": 5.0}}, "safety.person_max_speed_m_s"),
    ):
        with pytest.raises(ValueError, match=field):
            base_cfg(**tables)
    cfg = base_cfg(follow_target={"signing_key_hex": "ab" * 32, "allow_sources": ["::1"]},
                   plausibility={"person_max_speed_m_s": 2, "enabled": True})
    assert cfg.follow_target.signing_key == bytes([0xAB]) * 32
    assert cfg.plausibility_config().person_max_speed_m_s == 2.0
    assert cfg.feed_signing() == {"follow_target": True}


def _check(tmp_path, text):
    p = tmp_path / "fly.toml"
    p.write_text(text)
    return subprocess.run([sys.executable, "-m", "aircap", "fly", "--config", str(p), "--check"],
                          capture_output=True, text=True, timeout=60)


def test_fly_check_reports_signed_feeds_and_refuses_unsigned_when_required(tmp_path):
    key = "ab" * 32
    r = _check(tmp_path, f'[drone]\n[flight]\nallow_no_fence = true\n'
                         f'[swarm]\nenabled = true\nsigning_key_hex = "{key}"\n')
    assert r.returncode == 0, r.stderr
    assert "feed follow_target: UNSIGNED" in r.stdout and "feed swarm: signed" in r.stdout
    assert "warning: unsigned feed(s) follow_target" in r.stdout
    r = _check(tmp_path, '[drone]\n[flight]\nallow_no_fence = true\n'
                         'require_signed_feeds = true\n')
    assert r.returncode == 3 and "require_signed_feeds" in r.stderr
    r = _check(tmp_path, f'[drone]\n[flight]\nallow_no_fence = true\nrequire_signed_feeds = true\n'
                         f'[follow_target]\nsigning_key_hex = "{key}"\n'
                         f'[integrity]\npinned_sha256 = ["{"0" * 64}"]\n')
    assert r.returncode == 0 and "feed follow_target: signed" in r.stdout, r.stderr


def test_each_datagram_is_parsed_on_its_own():
    # A frame split over two datagrams is two bad datagrams, never one good frame: a sender
    # cannot complete a frame with another's bytes.
    core = FollowTargetCore(ORIGIN, 250)
    frame = MavCodec(250, 190).pack(follow_msg(1.0, 1.0))
    core.receive(frame[:20], 1.0, SENDER)
    core.receive(frame[20:], 1.0, SENDER)
    assert core.updates == 0 and core.counters.bad >= 2
    core.receive(frame, 1.1, SENDER)
    assert core.updates == 1
