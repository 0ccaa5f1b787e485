"""The per-tick flight core: observation -> policy -> waypoint -> safety filter -> setpoint.

Pure: no sockets, no asyncio, no clock. The app calls :meth:`FlightLoop.tick` once per
period with a :class:`TickInputs` snapshot (the latest own state, teammates with their ages,
the person, the link age) and gets back the command to send and the failsafe action to carry
out. The policy, the safety filter and the failsafe machine are injected (the real ones come
from aircap.runtime and aircap.safety; tests pass fakes).

Nothing here raises into the caller: a NaN state, a failed policy, a failing filter all make
the tick fail safe (zero velocity, i.e. hold) and are counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from aircap.core.contracts import ActionSpec, ObservationSpec, action_to_waypoint, build_observation
from aircap.core.frames import wrap_angle
from aircap.core.messages import DroneState, PersonEstimate, VelocityCommand

# Failsafe actions by value (aircap.safety.FailsafeAction is an IntEnum with this order;
# the more severe wins). Kept here as plain ints so this core works with fakes.
NONE, HOLD, RETURN, LAND, TERMINATE = 0, 1, 2, 3, 4
ACTION_NAMES = {NONE: "none", HOLD: "hold", RETURN: "return", LAND: "land", TERMINATE: "terminate"}


class Policy(Protocol):
    def act(self, now: float, obs: np.ndarray) -> tuple[np.ndarray, bool]: ...


class Filter(Protocol):
    def filter(self, now, own, cmd, teammates, person) -> tuple[VelocityCommand, list]: ...


class Failsafe(Protocol):
    def update(self, now: float, inputs: Any) -> tuple[Any, list[str]]: ...


@dataclass(frozen=True)
class TickInputs:
    """Everything the core needs for one tick (time base: the app's clock)."""

    now: float
    own: DroneState | None
    link_age_s: float
    teammates: tuple[tuple[DroneState, float], ...] = ()  # (state, age_s), latest known
    person: PersonEstimate | None = None
    battery_remaining: float = math.nan  # 0..1, NaN unknown


@dataclass
class TickOutput:
    command: VelocityCommand  # what goes to the vehicle (zero = hold still)
    failsafe: int  # NONE..TERMINATE
    reasons: list[str]
    interventions: list
    row: dict  # one flight-log row


@dataclass
class LoopCounters:
    ticks: int = 0
    bad_state: int = 0
    bad_obs: int = 0
    policy_fail: int = 0
    filter_fail: int = 0
    failsafe_fail: int = 0
    interventions: int = 0
    altitude_band: int = 0


def _zero(now: float) -> VelocityCommand:
    return VelocityCommand(now, (0.0, 0.0, 0.0), 0.0)


@dataclass
class FlightLoop:
    """One drone's control core. ``dt_s`` is the policy period (waypoint horizon)."""

    drone_id: int
    obs_spec: ObservationSpec
    action_spec: ActionSpec
    policy: Policy
    safety: Filter | None
    failsafe: Failsafe | None
    failsafe_inputs: Callable[..., Any] | None  # aircap.safety.FailsafeInputs (or a fake)
    dt_s: float = 0.1
    policy_hash: Callable[[], str] = lambda: ""
    fence_distance: Callable[[tuple[float, float, float]], float] | None = None  # > 0 inside
    face_person_gain: float = 1.5
    # The policy's trained altitude band (metadata altitude_band_m). The task model clamps
    # the drone into it during training, so a policy has never had to come back from
    # outside it: the core does that here (vz bounded by band_gain x the distance to the
    # band's edges), before the safety filter.
    altitude_band_m: tuple[float, float] | None = None
    band_gain_1_s: float = 1.0
    # Optional callable(now) -> (x, y) world ENU or None: where a camera person source
    # predicts the lost person (its track's last prediction). The hold-and-search then turns
    # the camera to that bearing (face_person_gain, bounded by the search rate) instead of
    # turning on the spot; None (or no hint) keeps the plain on-the-spot search.
    search_hint: Callable[[float], Any] | None = None
    counters: LoopCounters = field(default_factory=LoopCounters)
    _obs: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self._obs = np.zeros((1, self.obs_spec.dim))

    # ---------------------------------------------------------------- observation
    def _obs_parts(self, own: DroneState, person: PersonEstimate,
                   finite_mates: Sequence[DroneState]) -> tuple | None:
        """The observation's inputs for :func:`aircap.core.contracts.build_observation` (one
        row), or None when teammates are missing."""
        k = self.obs_spec.num_neighbours
        nbr = [s for s in finite_mates if s.drone_id != own.drone_id]
        if len(nbr) < k:
            return None
        if len(nbr) > k:  # the k nearest (horizontally), as the observation layout sorts
            ox, oy = own.position_enu_m[0], own.position_enu_m[1]
            nbr.sort(key=lambda s: (s.position_enu_m[0] - ox) ** 2 + (s.position_enu_m[1] - oy) ** 2)
            nbr = nbr[:k]
        return (own.position_enu_m, own.yaw_rad, person.position_enu_m, person.velocity_enu_m_s,
                person.yaw_rad, [s.position_enu_m for s in nbr], [s.yaw_rad for s in nbr])

    def observe(self, own: DroneState, teammates: Sequence[tuple[DroneState, float]],
                person: PersonEstimate, finite_mates: list[DroneState] | None = None
                ) -> np.ndarray | None:
        if finite_mates is None:
            finite_mates = [s for s, _ in teammates if s.is_finite()]
        parts = self._obs_parts(own, person, finite_mates)
        if parts is None:
            return None
        return _build(self.obs_spec, [parts], self._obs)

    # ---------------------------------------------------------------- tick
    def tick(self, inp: TickInputs) -> TickOutput:
        """One tick with its own policy call (see :meth:`begin` / :meth:`complete` for the
        batched form the app uses with several drones)."""
        obs, reasons = self.begin(inp)
        result = None
        if obs is not None:
            try:
                result = self.policy.act(inp.now, obs)
            except Exception as e:  # a policy must never take the loop down
                result = e
        return self.complete(inp, obs, reasons, result)

    def note_person_seen(self, t_s: float) -> None:
        """Count the person's age from ``t_s`` at the latest (e.g. the start of tracking for
        a camera source that can only see the person once airborne)."""
        if math.isfinite(t_s):
            self._last_person_t = max(getattr(self, "_last_person_t", -math.inf), float(t_s))

    def begin(self, inp: TickInputs) -> tuple[np.ndarray | None, list[str]]:
        """First half of a tick: the observation (1, D) to give the policy, or None."""
        return begin_batch([self], [inp])[0]

    def _prepare(self, inp: TickInputs) -> tuple[tuple | None, list[str]]:
        self.counters.ticks += 1
        reasons: list[str] = []
        own, person = inp.own, inp.person
        parts = None
        # Each state's finiteness is checked once per tick (it was ~20 checks per drone).
        mates = [s for s, _ in inp.teammates if s.is_finite()]
        self._tick_cache = (inp, own is not None and own.is_finite(), mates)
        if not self._tick_cache[1]:
            self.counters.bad_state += 1
            reasons.append("no valid own state")
        elif person is None or not person.is_finite():
            reasons.append("no person")
        else:
            parts = self._obs_parts(own, person, mates)
            if parts is None:
                self._bad_obs(reasons)
        return parts, reasons

    def _bad_obs(self, reasons: list[str]) -> None:
        self.counters.bad_obs += 1
        reasons.append("observation incomplete (teammate missing)")

    def _finite(self, inp: TickInputs) -> tuple[bool, list[DroneState]]:
        """(own state finite, finite teammates) of this tick, from :meth:`begin`."""
        cache = getattr(self, "_tick_cache", None)
        if cache is not None and cache[0] is inp:
            return cache[1], cache[2]
        own = inp.own
        return (own is not None and own.is_finite(),
                [s for s, _ in inp.teammates if s.is_finite()])

    def complete(self, inp: TickInputs, obs, reasons: list[str], result) -> TickOutput:
        """Second half: ``result`` is the policy's (actions, ok) for this drone's row, an
        exception it raised, or None when there was no observation."""
        now = inp.now
        c = self.counters
        interventions: list = []
        own, person = inp.own, inp.person
        own_ok, mates = self._finite(inp)
        action = np.full(4, math.nan)
        cmd = _zero(now)
        policy_ok = False
        if obs is not None:
            if isinstance(result, BaseException) or result is None:
                ok, a = False, np.zeros(0)
                reasons.append(f"policy raised {type(result).__name__}")
            else:
                try:
                    out, ok = result
                    a = np.asarray(out, dtype=float).reshape(-1)
                    ok = (bool(np.all(ok)) and a.size >= self.action_spec.dim
                          and bool(np.all(np.isfinite(a))))
                except Exception as e:  # a malformed result: fail safe
                    ok, a = False, np.zeros(0)
                    reasons.append(f"policy result unusable ({type(e).__name__})")
            if ok:
                policy_ok = True
                sp = self.action_spec
                hi = np.array([sp.max_vxy_m_s, sp.max_vxy_m_s, sp.max_vz_m_s,
                               sp.max_yaw_rate_rad_s])
                n = min(a.size, 4)
                action[:n] = np.clip(a[:n], -hi[:n], hi[:n])
                if n < 4:  # "face_person" policy: yaw by a P-law that keeps the person ahead
                    dx = person.position_enu_m[0] - own.position_enu_m[0]
                    dy = person.position_enu_m[1] - own.position_enu_m[1]
                    err = float(wrap_angle(math.atan2(dy, dx) - own.yaw_rad))
                    lim = sp.max_yaw_rate_rad_s
                    action[3] = min(max(self.face_person_gain * err, -lim), lim)
                vz = float(action[2])
                if self.altitude_band_m is not None:
                    lo, hi = self.altitude_band_m
                    z = own.position_enu_m[2]
                    g = self.band_gain_1_s
                    vz_b = min(max(vz, g * (lo - z)), g * (hi - z))
                    vz_b = min(max(vz_b, -sp.max_vz_m_s), sp.max_vz_m_s)
                    if vz_b != vz:
                        c.altitude_band += 1
                    vz = vz_b
                cmd = VelocityCommand(now, (float(action[0]), float(action[1]), vz),
                                      float(action[3]))
            else:
                c.policy_fail += 1
                reasons.append("policy output invalid")
        # The safety layer has the last word on every command, including a zero one.
        filtered = cmd
        if self.safety is not None and own_ok:
            try:
                filtered, interventions = self.safety.filter(now, own, cmd, list(inp.teammates),
                                                             person)
                if not filtered.is_finite():
                    raise ValueError("non-finite command")
            except Exception as e:
                c.filter_fail += 1
                reasons.append(f"safety filter failed ({type(e).__name__}): hold")
                filtered, interventions = _zero(now), []
        c.interventions += len(interventions)
        fence_d = math.nan
        if self.fence_distance is not None and own_ok:
            try:
                fence_d = float(self.fence_distance(own.position_enu_m))
            except Exception:
                fence_d = math.nan
        fs = NONE
        # Age of the newest person observation this loop has seen: a source that answers
        # None while the person is lost (the detector path) still ages from the last sighting.
        if person is not None:
            self.note_person_seen(person.t_s)
        last = getattr(self, "_last_person_t", -math.inf)
        person_age = max(0.0, now - last) if math.isfinite(last) else math.inf
        if self.failsafe is not None and self.failsafe_inputs is not None:
            try:
                fi = self.failsafe_inputs(
                    link_age_s=float(inp.link_age_s),
                    person_age_s=float(person_age),
                    teammate_ages_s=tuple(float(a) for _, a in inp.teammates),
                    # Not asked (no person / no observation) is not a policy fault: the
                    # person-age input covers that case.
                    policy_ok=policy_ok or obs is None,
                    battery_remaining=float(inp.battery_remaining),
                    fence_breached=bool(math.isfinite(fence_d) and fence_d < 0.0),
                )
                act, why = self.failsafe.update(now, fi)
                fs = int(act)
                reasons.extend(why)
            except Exception as e:
                c.failsafe_fail += 1
                fs = HOLD
                reasons.append(f"failsafe machine failed ({type(e).__name__}): hold")
        elif not policy_ok:
            fs = HOLD
        if fs != NONE:
            # A failsafe replaces the policy's command by a hold (or, while the person is lost,
            # hold-and-search: stay put and turn), and the hold goes through the safety filter
            # too, so the drone still backs away from a teammate or a person closing in.
            # RETURN/LAND/TERMINATE are carried out on the vehicle by the app.
            hold = _zero(now)
            if fs == HOLD and getattr(self.failsafe, "searching", False):
                rate = getattr(getattr(self.failsafe, "cfg", None), "search_yaw_rate_rad_s", 0.0)
                if isinstance(rate, int | float) and math.isfinite(rate):
                    w, why = float(rate), "person lost: hold and search"
                    aim = self._search_bearing_error(now, own)
                    if aim is not None:
                        r = abs(float(rate))
                        w = max(-r, min(r, self.face_person_gain * aim))
                        why = "person lost: hold and turn to its predicted bearing"
                    hold = VelocityCommand(now, (0.0, 0.0, 0.0), w)
                    reasons.append(why)
            filtered = hold
            if self.safety is not None and own_ok:
                try:
                    f2, iv2 = self.safety.filter(now, own, hold, list(inp.teammates), person)
                    if f2.is_finite():
                        filtered = f2
                        interventions = list(interventions) + list(iv2)
                except Exception as e:
                    c.filter_fail += 1
                    reasons.append(f"safety filter failed on hold ({type(e).__name__})")
        row = self._row(inp, obs, action, cmd, filtered, policy_ok, fs, reasons, interventions,
                        person_age, fence_d, own_ok, mates)
        return TickOutput(filtered, fs, reasons, interventions, row)

    def _search_bearing_error(self, now: float, own) -> float | None:
        """Yaw error (rad, CCW) from the drone's heading to the search hint, or None."""
        if self.search_hint is None or own is None or not own.is_finite():
            return None
        try:
            hint = self.search_hint(now)
            if hint is None:
                return None
            dx, dy = float(hint[0]) - own.position_enu_m[0], float(hint[1]) - own.position_enu_m[1]
        except Exception:  # noqa: BLE001 - a hint is advice: never a failed tick
            return None
        if not (math.isfinite(dx) and math.isfinite(dy)) or math.hypot(dx, dy) < 0.5:
            return None
        return (math.atan2(dy, dx) - own.yaw_rad + math.pi) % (2 * math.pi) - math.pi

    # ---------------------------------------------------------------- log row
    def _row(self, inp, obs, action, cmd, filtered, policy_ok, fs, reasons, interventions,
             person_age, fence_d, own_ok, mates) -> dict:
        nan3 = (math.nan, math.nan, math.nan)
        own, person = inp.own, inp.person
        p = own.position_enu_m if own is not None else nan3
        v = own.velocity_enu_m_s if own is not None else nan3
        q = person.position_enu_m if person is not None else nan3
        qv = person.velocity_enu_m_s if person is not None else nan3
        if own_ok and policy_ok:
            wp, wyaw = action_to_waypoint(action[None, :], np.array([p]), np.array([own.yaw_rad]),
                                          self.dt_s)
            wp, wyaw = wp[0], float(wyaw[0])
        else:
            wp, wyaw = nan3, math.nan
        if own_ok and mates:
            sep = min(math.dist(p, s.position_enu_m) for s in mates)
        else:
            sep = math.nan
        ages = [a for _, a in inp.teammates]
        return {
            "t_s": inp.now,
            "drone_id": self.drone_id,
            "pos_e_m": p[0], "pos_n_m": p[1], "pos_u_m": p[2],
            "vel_e_m_s": v[0], "vel_n_m_s": v[1], "vel_u_m_s": v[2],
            "yaw_rad": own.yaw_rad if own is not None else math.nan,
            "person_e_m": q[0], "person_n_m": q[1], "person_u_m": q[2],
            "person_vel_e_m_s": qv[0], "person_vel_n_m_s": qv[1], "person_vel_u_m_s": qv[2],
            "person_yaw_rad": person.yaw_rad if person is not None else math.nan,
            "person_age_s": person_age,
            "link_age_s": inp.link_age_s,
            "battery_remaining": inp.battery_remaining,
            "teammates_n": len(inp.teammates),
            "teammate_max_age_s": max(ages) if ages else math.nan,
            "min_teammate_dist_m": sep,
            "fence_distance_m": fence_d,
            "obs": obs[0].tolist() if obs is not None else [],
            "action_vx_m_s": action[0], "action_vy_m_s": action[1], "action_vz_m_s": action[2],
            "action_yaw_rate_rad_s": action[3],
            "waypoint_e_m": wp[0], "waypoint_n_m": wp[1], "waypoint_u_m": wp[2],
            "waypoint_yaw_rad": wyaw,
            "cmd_vx_m_s": filtered.velocity_heading_m_s[0],
            "cmd_vy_m_s": filtered.velocity_heading_m_s[1],
            "cmd_vz_m_s": filtered.velocity_heading_m_s[2],
            "cmd_yaw_rate_rad_s": filtered.yaw_rate_rad_s,
            "proposed_vx_m_s": cmd.velocity_heading_m_s[0],
            "proposed_vy_m_s": cmd.velocity_heading_m_s[1],
            "proposed_vz_m_s": cmd.velocity_heading_m_s[2],
            "policy_ok": policy_ok,
            "policy_sha256": self.policy_hash(),
            "failsafe": ACTION_NAMES.get(fs, str(fs)),
            "reasons": "; ".join(reasons),
            "interventions": "; ".join(
                f"{getattr(i, 'kind', '?')}:{getattr(i, 'amount', math.nan):.3g}"
                for i in interventions),
        }


def _build(spec: ObservationSpec, parts: list[tuple], out: np.ndarray | None = None) -> np.ndarray:
    """One build_observation call for the rows ``parts`` (see FlightLoop._obs_parts)."""
    k = spec.num_neighbours
    kw = {}
    if k:
        kw = {"nbr_pos": np.array([p[5] for p in parts]), "nbr_yaw": np.array([p[6] for p in parts])}
    return build_observation(spec, np.array([p[0] for p in parts]), np.array([p[1] for p in parts]),
                             np.array([p[2] for p in parts]), np.array([p[3] for p in parts]),
                             np.array([p[4] for p in parts]), out=out, **kw)


def begin_batch(cores: Sequence[FlightLoop], inps: Sequence[TickInputs]
                ) -> list[tuple[np.ndarray | None, list[str]]]:
    """:meth:`FlightLoop.begin` for several drones with one vectorised observation build
    (numpy's per-call overhead, not the arithmetic, is what an observation costs: one call
    for ten drones costs about what one drone's did). Rows are (1, D) views, or None."""
    prepared = [c._prepare(inp) for c, inp in zip(cores, inps)]
    out: list[tuple[np.ndarray | None, list[str]]] = [(None, r) for _, r in prepared]
    groups: dict[int, list[int]] = {}
    for i, (parts, _) in enumerate(prepared):
        if parts is not None:
            groups.setdefault(id(cores[i].obs_spec), []).append(i)
    for idx in groups.values():
        spec = cores[idx[0]].obs_spec
        try:
            obs = _build(spec, [prepared[i][0] for i in idx],
                         cores[idx[0]]._obs if len(idx) == 1 else None)
        except Exception:  # noqa: BLE001 - malformed inputs: every drone of the group holds
            obs = None
        for j, i in enumerate(idx):
            row = obs[j:j + 1] if obs is not None else None
            if row is None or not np.all(np.isfinite(row)):
                cores[i]._bad_obs(out[i][1])
                row = None
            out[i] = (row, out[i][1])
    return out
