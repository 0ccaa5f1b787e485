"""One scripted MAVLink session, to run against real ArduCopter SITL and against aircap's
emulation of it and compare what a client sees (issue 16's parity test,
tests/test_autopilots_real.py::test_emulation_parity_with_real_arducopter).

The session (pymavlink, as a ground station: system 245) asks for the streams, waits for a
position, switches to GUIDED and arms (retrying each second, refusals counted), takes off
to 6 m, holds, flies a 3 m/s east velocity step for 5 s, stops, turns at 1 rad/s for 3 s,
stops, and lands in LAND until disarmed. Every time is the vehicle's own (time_boot_ms), so
a speed-up does not change the figures. What it reports:

- ``zero_before_fix``: GLOBAL_POSITION_INT was 0, 0 before the EKF had a position;
- ``fix_s``, ``home_s``, ``armed_s``, ``arm_refusals``: boot to position, HOME_POSITION, arm;
- ``takeoff_s``: NAV_TAKEOFF accepted to 95 % of 6 m; ``land_s``: LAND to disarmed;
- ``step_t63_s`` / ``step_t90_s``: from the first 3 m/s setpoint to 63 % / 90 % of it;
  ``step_lag_s``: the step's lag, the integral of (1 - v / 3 m/s) over its 5 s (delay + tau
  for a first-order vehicle, model-free otherwise);
- ``yaw_t50_s``: from the first 1 rad/s yaw-rate setpoint to half of it (ATTITUDE yawspeed);
- ``follow_target_seen``: a FOLLOW_TARGET arrived on this link.

``python -m aircap.sim_sitl.parity URL`` prints the report as one JSON line.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

GUIDED, LAND = 4, 9
ALT_M = 6.0
STEP_M_S = 3.0
YAW_RATE = 1.0


class _Session:
    def __init__(self, url: str, wall_limit_s: float):
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.mu = mavutil
        self.M = mavutil.mavlink
        self.c = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        self.deadline = time.monotonic() + wall_limit_s
        self.t = math.nan  # vehicle time (s)
        self.armed = False
        self.mode = None
        self.rel_alt = math.nan
        self.vel_e = math.nan
        self.yawspeed = math.nan
        self.r: dict = {"zero_before_fix": False, "follow_target_seen": False,
                        "arm_refusals": 0, "statustext": []}
        self.acks: list = []
        self.trace: list | None = None  # (vehicle time, "ve" / "yawspeed", value) while set

    def pump(self, seconds: float = 0.0) -> None:
        """Read what arrives for ``seconds`` of wall time (at least one read)."""
        end = time.monotonic() + seconds
        while True:
            if time.monotonic() > self.deadline:
                raise TimeoutError(f"session ran past its wall limit (report so far: {self.r})")
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is not None:
                self._on(m)
            if time.monotonic() >= end:
                return

    def _on(self, m) -> None:
        k = m.get_type()
        if k == "HEARTBEAT":
            if m.get_srcSystem() == self.c.target_system and m.type != 6:
                self.armed = bool(m.base_mode & self.M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = m.custom_mode
        elif k == "GLOBAL_POSITION_INT":
            self.t = m.time_boot_ms * 1e-3
            if m.lat == 0 and m.lon == 0:
                if "fix_s" not in self.r:
                    self.r["zero_before_fix"] = True
                return
            self.r.setdefault("fix_s", self.t)
            self.rel_alt = m.relative_alt * 1e-3
            self.vel_e = m.vy * 1e-2  # NED: vy is east
            if self.trace is not None:
                self.trace.append((self.t, "ve", self.vel_e))
        elif k == "ATTITUDE":
            self.t = m.time_boot_ms * 1e-3
            self.yawspeed = -m.yawspeed  # FRD yaw rate (clockwise) -> FLU (counter-clockwise)
            if self.trace is not None:
                self.trace.append((self.t, "yawspeed", self.yawspeed))
        elif k == "HOME_POSITION":
            self.r.setdefault("home_s", self.t)
        elif k == "FOLLOW_TARGET":
            self.r["follow_target_seen"] = True
        elif k == "COMMAND_ACK":
            self.acks.append((m.command, m.result))
        elif k == "STATUSTEXT" and len(self.r["statustext"]) < 20:
            self.r["statustext"].append(m.text)

    def command(self, cmd: int, *p: float) -> None:
        args = list(p) + [0.0] * (7 - len(p))
        self.c.mav.command_long_send(self.c.target_system, self.c.target_component, cmd, 0,
                                     *args)

    def ack(self, cmd: int, wait_s: float = 1.0):
        self.acks = [a for a in self.acks if a[0] != cmd]
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            self.pump(0.05)
            for c, res in self.acks:
                if c == cmd:
                    return res
        return None

    def velocity(self, ve: float, yaw_rate: float = 0.0) -> None:
        # LOCAL_NED velocity (north, east, down) and yaw rate; position, acceleration, yaw
        # ignored (type_mask 0b0000_0101_1100_0111)
        self.c.mav.set_position_target_local_ned_send(
            0, self.c.target_system, self.c.target_component, self.M.MAV_FRAME_LOCAL_NED,
            0b0000010111000111, 0, 0, 0, 0.0, ve, 0.0, 0, 0, 0, 0, -yaw_rate)

    def hold_for(self, sim_s: float, ve: float = 0.0, yaw_rate: float = 0.0) -> float:
        """Send this setpoint until ``sim_s`` of vehicle time have passed; returns the
        vehicle time of the first one."""
        t0 = self.t
        while not (self.t - t0 >= sim_s):
            self.velocity(ve, yaw_rate)
            self.pump(0.05)
        return t0

    def lag(self, key: str, level: float, t0: float, t1: float) -> float:
        """The step's lag: the integral of (1 - value / level) from t0 to t1 (trapezoids on
        the messages' time stamps) = how much later than an instant response the vehicle
        covers the same distance; for a stop, v0 x this is the travel after the command."""
        pts = [(t0, 0.0)] + [(t, v) for t, k, v in (self.trace or ()) if k == key
                             and t0 < t <= t1]
        return sum(0.5 * ((1 - va / level) + (1 - vb / level)) * (tb - ta)
                   for (ta, va), (tb, vb) in zip(pts, pts[1:]))

    def crossing(self, key: str, level: float, t0: float) -> float:
        """Vehicle time after ``t0`` at which ``key`` first reaches ``level`` (linear
        interpolation between the messages' time stamps), NaN if never."""
        pts = [(t, v) for t, k, v in (self.trace or ()) if k == key and t >= t0]
        for (ta, va), (tb, vb) in zip(pts, pts[1:]):
            if vb >= level > va:
                return ta + (level - va) / (vb - va) * (tb - ta) - t0
        return math.nan


def scripted_session(url: str = "udpin:127.0.0.1:14550", wall_limit_s: float = 150.0) -> dict:
    s = _Session(url, wall_limit_s)
    M, r = s.M, s.r
    hb = s.c.wait_heartbeat(timeout=30)
    if hb is None:
        raise TimeoutError("no heartbeat")
    for msg_id, us in ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000),
                       (M.MAVLINK_MSG_ID_ATTITUDE, 50_000),
                       (M.MAVLINK_MSG_ID_HOME_POSITION, 1_000_000)):
        s.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)
        s.pump(0.05)
    while "fix_s" not in r:
        s.pump(0.2)
    # GUIDED, then arm; both retried each second (ArduCopter refuses until its EKF is ready)
    while not s.armed:
        if s.mode != GUIDED:
            s.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            s.ack(M.MAV_CMD_DO_SET_MODE, 0.3)
        s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        res = s.ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.5)
        if res not in (None, M.MAV_RESULT_ACCEPTED):
            r["arm_refusals"] += 1
        s.pump(0.5)
    r["armed_s"] = s.t
    while True:
        s.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, ALT_M)
        if s.ack(M.MAV_CMD_NAV_TAKEOFF, 1.0) == M.MAV_RESULT_ACCEPTED:
            break
    t0 = s.t
    while not s.rel_alt >= 0.95 * ALT_M:
        s.pump(0.05)
    r["takeoff_s"] = s.t - t0
    s.hold_for(3.0)
    s.trace = []
    t_step = s.hold_for(5.0, STEP_M_S)
    r["step_t63_s"] = s.crossing("ve", 0.63 * STEP_M_S, t_step)
    r["step_t90_s"] = s.crossing("ve", 0.90 * STEP_M_S, t_step)
    r["step_lag_s"] = s.lag("ve", STEP_M_S, t_step, t_step + 5.0)
    s.hold_for(4.0)
    t_yaw = s.hold_for(3.0, 0.0, YAW_RATE)
    r["yaw_t50_s"] = s.crossing("yawspeed", 0.5 * YAW_RATE, t_yaw)
    s.trace = None
    s.hold_for(2.0)
    s.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND)
    t_land = s.t
    while s.armed:
        s.pump(0.1)
        if s.mode != LAND and s.t - t_land > 2.0:  # the switch got lost: again
            s.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND)
    r["land_s"] = s.t - t_land
    s.c.close()
    return r


if __name__ == "__main__":
    try:
        out = scripted_session(sys.argv[1] if len(sys.argv) > 1 else "udpin:127.0.0.1:14550")
    except (TimeoutError, OSError) as e:
        out = {"error": repr(e)}
    print(json.dumps(out), flush=True)
