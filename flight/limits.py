"""The speed limits a flight can honour, for checking a policy's declared action limits.

A policy declares |vx|, |vy| <= max_vxy_m_s, |vz| <= max_vz_m_s and |yaw rate| <=
max_yaw_rate_rad_s (its metadata, :class:`aircap.core.contracts.ActionSpec`). A flight can
honour less than that in two places:

- the vehicle link: a Tello's ``rc`` share 100 is ``tello.max_speed_m_s`` on every axis and
  ``tello.max_yaw_rate_rad_s`` of yaw (:class:`aircap.flight.config.TelloConfig`; SDK 2.0
  ``speed`` is 10..100 cm/s), so a bigger command is cut at share 100;
- the safety layer, on every vehicle: ``[safety] max_speed_xy_m_s``, ``max_speed_z_m_s``,
  ``max_yaw_rate_rad_s`` (:class:`aircap.safety.config.SafetyConfig`) clamp every command.

Either way the policy would fly outside what it was trained on (it expects its 5 m/s to
happen), so pre-flight refuses it. Pure: a config in, the binding limit per field out.
"""

from __future__ import annotations

from dataclasses import dataclass

from aircap.flight.config import AppConfig

FIELDS = ("max_vxy_m_s", "max_vz_m_s", "max_yaw_rate_rad_s")
_UNITS = {"max_vxy_m_s": "m/s", "max_vz_m_s": "m/s", "max_yaw_rate_rad_s": "rad/s"}
_SAFETY_KEYS = {
    "max_vxy_m_s": "max_speed_xy_m_s",
    "max_vz_m_s": "max_speed_z_m_s",
    "max_yaw_rate_rad_s": "max_yaw_rate_rad_s",
}
_TELLO_KEYS = {
    "max_vxy_m_s": "max_speed_m_s",
    "max_vz_m_s": "max_speed_m_s",
    "max_yaw_rate_rad_s": "max_yaw_rate_rad_s",
}


@dataclass(frozen=True)
class ActionLimit:
    """One binding limit: the PolicyExpectations field, its value and the setting it is."""

    field: str  # a PolicyExpectations / ActionSpec field name
    value: float
    setting: str  # the config key that sets it, e.g. "[safety] max_speed_xy_m_s"
    tello: bool  # the limit is a Tello link's (the shipped tello-* policies fit its default)
    meaning: str = ""  # what the setting is, e.g. "the speed of rc share 100"

    def describe(self) -> str:
        s = f"{self.field} {self.value:g} {_UNITS[self.field]} is {self.setting}"
        return f"{s}, {self.meaning}" if self.meaning else s

    def fix(self) -> str:
        hint = (
            "fly a policy trained within it (policies/tello-1.onnx, tello-2.onnx for Tellos)"
            if self.tello
            else "fly a policy trained within it"
        )
        return f"{hint}, or raise {self.setting} if the vehicle really allows more"


def action_limits(cfg: AppConfig) -> dict[str, ActionLimit]:
    """The tightest limit per field over every drone's link and the safety layer.

    On a tie the vehicle's own limit is named (it is the one the policy cannot get past).
    """
    cands: dict[str, list[ActionLimit]] = {f: [] for f in FIELDS}
    for d in cfg.drones:
        if d.vehicle != "tello":
            continue  # MAVSDK / kinematic: only the safety layer limits the command
        for f in FIELDS:
            key = _TELLO_KEYS[f]
            what = "the speed" if f != "max_yaw_rate_rad_s" else "the yaw rate"
            cands[f].append(
                ActionLimit(
                    f,
                    float(getattr(d.tello, key)),
                    f"drone {d.id}'s tello.{key}",
                    True,
                    f"{what} of rc share 100",
                )
            )
    safety = cfg.safety_config()
    for f in FIELDS:
        key = _SAFETY_KEYS[f]
        cands[f].append(
            ActionLimit(
                f,
                float(getattr(safety, key)),
                f"[safety] {key}",
                False,
                "the safety layer's command limit",
            )
        )
    return {f: min(c, key=lambda lim: lim.value) for f, c in cands.items()}


def explain_refusal(problems: list[str], limits: dict[str, ActionLimit]) -> list[str]:
    """Each of the runtime's "action limit X = v exceeds the vehicle's w" problems, with the
    setting that w is and the fix appended; other problems unchanged."""
    out = []
    for p in problems:
        for f, lim in limits.items():
            if p.startswith(f"action limit {f} "):
                p = f"{p} ({lim.describe()}): {lim.fix()}"
                break
        out.append(p)
    return out
