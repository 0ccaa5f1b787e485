"""aircap's emulated autopilots respond like the real ones: a vehicle of each emulation
(PX4-like and ArduCopter-like, JSBSim and kinematic physics) is sent the very commands the
real autopilot got in its 60 s flight (tests/data/real_commands_*.csv, from
tests/test_autopilots_real.py's flight of policy 1.4), and its response, identified as
`aircap identify` does (aircap.safety.airframe.identify), is the one identified on the real
SITL from that flight (aircap.safety.airframe.MEASURED). Without the shaping
(WorldConfig.response = "none") it is not: the check can fail."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from aircap.safety.airframe import MEASURED, identify
from aircap.sim_sitl import cmd_sitl
from aircap.sim_sitl.world import RESPONSE_SHAPING, SitlWorld, WorldConfig

M = mav2
GCS = ("127.0.0.1", 1)


def _send(w, msg, m):
    w.deliver(("px4", 0), msg.pack(m), GCS)


DATA = Path(__file__).parent / "data"


def _real_commands(autopilot: str) -> np.ndarray:
    return np.loadtxt(DATA / f"real_commands_{autopilot}.csv", delimiter=",", skiprows=3)


def _fly_replay(autopilot: str, dynamics: str, response: str = "real"):
    w = SitlWorld(WorldConfig(vehicles=cmd_sitl.default_vehicles(1, 0), dynamics=dynamics,
                              autopilot=autopilot, ekf_gps_delay_s=0.0, mocap_hz=0.0,
                              response=response))
    m = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    core = w.px4[0]

    def cmd(c, *p):
        p = list(p) + [0.0] * (7 - len(p))
        _send(w, m.command_long_encode(core.system_id, 1, c, 0, *p), m)

    w.step_until(1.0)
    if autopilot == "ardupilot":
        cmd(M.MAV_CMD_DO_SET_MODE, 1, 4)  # GUIDED
        w.step_until(1.2)
        cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        w.step_until(1.5)
        cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 8.0)
    else:
        cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        w.step_until(1.5)
        cmd(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), float(w.origin.alt_m + 8.0))
    w.step_until(20.0)
    assert core.state.position_enu_m[2] > 7.0, (autopilot, dynamics, core.state)
    cols = {k: [] for k in ("t_s", "yaw_rad", "cmd_vx_m_s", "cmd_vy_m_s", "vel_e_m_s",
                            "vel_n_m_s", "cmd_yaw_rate_rad_s")}
    t0 = w.t
    for k, (ue, un, wr) in enumerate(_real_commands(autopilot)):
        st = core.state
        yaw = st.yaw_rad
        c, s = math.cos(yaw), math.sin(yaw)
        cols["t_s"].append(w.t - t0)
        cols["yaw_rad"].append(yaw)
        cols["vel_e_m_s"].append(st.velocity_enu_m_s[0])
        cols["vel_n_m_s"].append(st.velocity_enu_m_s[1])
        cols["cmd_vx_m_s"].append(c * ue + s * un)  # the same command, heading frame
        cols["cmd_vy_m_s"].append(-s * ue + c * un)
        cols["cmd_yaw_rate_rad_s"].append(wr)
        # LOCAL_NED: north, east, down; yaw rate clockwise; position, accel, yaw ignored
        _send(w, m.set_position_target_local_ned_encode(
            int(w.t * 1000), core.system_id, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_0101_1100_0111,
            0, 0, 0, float(un), float(ue), 0.0, 0, 0, 0, 0, -float(wr)), m)
        if k == 15 and autopilot == "px4":
            cmd(M.MAV_CMD_DO_SET_MODE, 1, 6)  # offboard once setpoints stream
        w.step_until(w.t + 0.1)
    return identify(cols, phase="all")


@pytest.mark.parametrize("autopilot,dynamics", sorted(RESPONSE_SHAPING))
def test_the_emulation_responds_as_the_real_autopilot(autopilot, dynamics):
    found = _fly_replay(autopilot, dynamics)
    real = MEASURED[autopilot]
    r = found.response()
    assert r is not None, found
    lag = r.tau_s + r.delay_s
    # ArduCopter's own shaping is jerk-limited: its tracking looks like a 0.91 s lag, yet a
    # 3 m/s step from a hover gets to 63 % in 1.07 s and 90 % in 1.62 s (the parity
    # session). A lag with acceleration and jerk limits meets both within ~20 %, no closer
    # (it is 0.74 s here, and 1.25 s / 1.7-1.8 s on the step); PX4's is a plain lag.
    tol = 0.22 if autopilot == "ardupilot" else 0.1
    assert lag == pytest.approx(real.tau_s + real.delay_s, rel=tol), (autopilot, dynamics, found)
    ratio = r.accel_xy_m_s2 / real.accel_xy_m_s2
    assert 0.85 < ratio < 1.15, (autopilot, dynamics, found)
    real_yaw = real.yaw_tau_s + real.yaw_delay_s
    yaw = found.yaw.tau_s + found.yaw.delay_s
    assert yaw == pytest.approx(real_yaw, abs=0.15), (autopilot, dynamics, found)


def test_without_the_shaping_the_emulation_is_faster_than_the_real_autopilot():
    found = _fly_replay("ardupilot", "kinematic", response="none")
    r = found.response()
    assert r.tau_s + r.delay_s < 0.6 * MEASURED["ardupilot"].stop_lag_s, found


def test_shaping_config_is_validated_and_leaves_other_setpoints_alone():
    from aircap.sim_sitl.vehicle_model import ResponseShaping, Setpoint, SetpointMode, Shaper

    for bad in ({"tau_s": -1.0}, {"accel_m_s2": math.nan}, {"jerk_m_s3": -2.0},
                {"lead_s": 0.3}, {"yaw_delay_s": 9.0}):
        with pytest.raises(ValueError):
            ResponseShaping(**bad)
    assert not ResponseShaping().active
    sh = Shaper(ResponseShaping(0.5, 2.0, 0.2))
    hold = Setpoint(SetpointMode.POSITION, (1.0, 2.0, 3.0), 0.5)
    assert sh.apply(hold, 0.01, None) is hold  # position, land, idle: as sent

    class Still:
        class state:  # noqa: N801 - the VehicleModel protocol's attribute
            velocity_enu_m_s = (0.0, 0.0, 0.0)

    step = Setpoint(SetpointMode.VELOCITY, velocity_enu_m_s=(3.0, 0.0, 0.0),
                    yaw_rate_rad_s=1.0)
    outs = [sh.apply(step, 0.01, Still) for _ in range(300)]
    vx = [o.velocity_enu_m_s[0] for o in outs]
    assert all(b >= a for a, b in zip(vx, vx[1:]))  # no overshoot
    assert max(b - a for a, b in zip(vx, vx[1:])) <= 2.0 * 0.01 + 1e-12  # accel limit
    assert vx[-1] == pytest.approx(3.0, abs=0.05)
    assert outs[19].yaw_rate_rad_s == 0.0 and outs[20].yaw_rate_rad_s == 1.0  # 0.2 s late
