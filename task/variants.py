"""Named configurations of the task model: the paper's networks 1.1-1.4 and 2.1-2.4, and the
Tello variants.

One frozen :class:`EnvConfig` holds everything that defines the MDP (observation, action,
camera, altitude band, rewards, person, dynamics, MoCap model, episode length). Its
:meth:`EnvConfig.sha256` goes into an exported policy's metadata, so a policy names the exact
environment it was trained in.

Variants (paper section III-C; reward constants from /work/shared/reference/aircaprl.md):

====== ======= ========= ========== =================== ==============================================
name   drones  velocity  yaw        person              reward (sum of terms, weight x term)
====== ======= ========= ========== =================== ==============================================
1.1    1       yes       policy     moving              centering
1.2    1       yes       policy     moving              SPIN
1.3    1       yes       policy     moving              weighted SPIN
1.4    1       yes       policy     moving              centering + weighted SPIN
2.1    2       no        face_person static             0.2 centering + collision + 0.5 triangulation
2.2    2       no        face_person static             centering + collision + 0.5 multi-view
2.3    2       yes       policy     moving              centering + continuous collision + 0.5 mv
2.4    2       yes       policy     moving              centering + 0.5 multi-view; potential field
                                                        avoidance inside the environment
tello-1 1      yes       policy     slow (hall)         as 1.4; Tello camera, limits, 1.0-2.5 m
tello-2 2      yes       policy     slow (hall)         as 2.3; Tello camera, limits, 1.0-2.5 m
====== ======= ========= ========== =================== ==============================================

The 0.5 and 0.2 factors are the authors' code (reference: triangulation reward
``0.5 (1 - tanh e) + 0.2 centering + collision``, multi-view ``0.5 (1 - tanh e) +
collision``); the set of terms is the paper's sum for each network.

Training episode length: 30 s (300 policy steps at 10 Hz). PPO's discount 0.99 looks
about 100 steps (10 s) ahead, so 30 s covers three horizons, including the person's 5 s
standing start and several goal changes (a new goal every ~6 s at the mean walking speed),
while keeping resets frequent enough for diverse starts. Evaluation uses the paper's
120 s trajectory (``episode_s`` is overridden there).

Box: the altitude is clamped to ``altitude_band_m`` and the horizontal position to
``|x|, |y| <= arena_half_m`` (20 m, the MPC's limits) as an autopilot geofence would; the
velocity component into a wall is zeroed. A scene *terminates* only on a crash: two drones
closer than ``crash_distance_m`` (0.5 m, 3-D), or a drone that close to any joint of the
person. No extra penalty: a crash ends an episode whose per-step rewards are mostly
positive, and the collision terms already penalise the approach. Evaluation sets
``crash_terminates=False``: the run flies on and the crash shows in the metrics.

Tello variants: the centering gate is scaled to the indoor hall (full reward at 1.5-5 m
horizontal distance instead of the Firefly's 5-10 m), drones start 3 m from the person at
1.5 m and stay within |x|, |y| <= 12 m. Their actions are the Tello link's limits
(|vx|, |vy|, |vz| <= 1 m/s, yaw rate <= 1.5 rad/s: :data:`TELLO_ACTION`), their dynamics a
small quad's (:data:`TELLO_DYNAMICS`), and the person walks slowly enough for such a drone
to follow in a hall (<= 0.8 m/s, goals in [-8, 8]^2 m: :data:`TELLO_PERSON`); the
held-out evaluation draws its trajectories from the variant's person config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np

from aircap.core.camera import FIREFLY, TELLO, CameraConfig
from aircap.core.contracts import ActionSpec, ObservationSpec
from aircap.task.dynamics import DynamicsConfig
from aircap.task.person import PersonConfig

TERM_NAMES = (
    "centering",  # paper eq. (3): 1 - tanh(c1 d_px), per drone
    "spin",  # eq. (4): 1 - tanh(c2 d_J), single-view MoCap model, per drone
    "wspin",  # eq. (5): 1 - tanh(c2 d_W), weighted, per drone
    "triangulation",  # eq. (7): 1 - tanh(c3 d_triag), DLT of all views, per scene
    "multiview",  # eq. (8): 1 - tanh(c4 d_mhmr), weighted multi-view model, per scene
    "collision",  # eq. (6) as in the code: +0.5 in [3, 15) m horizontal, -1 otherwise
    "continuous_collision",  # eq. (9): -v_pot (<= 1 m), 0.2 (1-20 m), -1 beyond
)
MULTI_DRONE_TERMS = ("triangulation", "multiview", "collision", "continuous_collision")


def _finite_pos(name: str, v) -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


@dataclass(frozen=True)
class PotentialConfig:
    """Potential field of Tallamraju et al. (SSRR 2018, code ``getPotential``).

    z = (pi/2)(d - d_inf)/(d_thr - d_inf), clamped to >= z_min (the field grows without
    bound as d -> d_inf); v = gain (pi/2)/(d_thr - d_inf) (cot z + z - pi/2) for d < d_thr,
    else 0; the result is clamped to ``clamp``.
    """

    gain: float = 50.0
    d_thr_m: float = 3.0
    d_inf_m: float = 1.5
    clamp: float = 12.0
    z_min: float = 0.02

    def __post_init__(self):
        _finite_pos("PotentialConfig.gain", self.gain)
        _finite_pos("PotentialConfig.clamp", self.clamp)
        _finite_pos("PotentialConfig.z_min", self.z_min)
        if not (math.isfinite(self.d_inf_m) and self.d_inf_m >= 0.0):
            raise ValueError("PotentialConfig.d_inf_m must be finite and >= 0")
        if not (math.isfinite(self.d_thr_m) and self.d_thr_m > self.d_inf_m):
            raise ValueError("PotentialConfig.d_thr_m must be finite and > d_inf_m")
        if not self.z_min < math.pi / 2:
            raise ValueError("PotentialConfig.z_min must be < pi/2")


@dataclass(frozen=True)
class RewardConfig:
    """Which reward terms are summed, with what weights, and their constants.

    ``terms``: ((name, weight), ...) with names from :data:`TERM_NAMES`.
    """

    terms: tuple[tuple[str, float], ...] = (("centering", 1.0),)
    c_center: float = 0.01  # c1 (1/px)
    # The code gave full centering reward only at 5-10 m horizontal distance, 10 % elsewhere.
    center_gate_m: tuple[float, float] | None = (5.0, 10.0)
    center_gate_factor: float = 0.1
    c_spin: float = 5.0  # c2 (1/m), SPIN and weighted SPIN
    c_triag: float = 1.0  # c3: the code's 0.5 (1 - tanh(e)) has c = 1
    c_multiview: float = 1.0  # c4: likewise
    collision_band_m: tuple[float, float] = (3.0, 15.0)  # code: [3, 15) m horizontal
    collision_inside: float = 0.5
    collision_outside: float = -1.0
    concol_low_m: float = 1.0  # d_lthresh
    concol_high_m: float = 20.0  # d_hthresh
    concol_mid: float = 0.2
    concol_far: float = -1.0
    # The continuous term's own field: zero at d_lthresh = 1 m, reaching the clamp (1) near
    # 0.35 m. The MPC's neighbour field (d_inf = 1.5 m) would already be clamped everywhere
    # below 1 m and turn the "continuous" term into a step.
    concol_potential: PotentialConfig = field(
        default_factory=lambda: PotentialConfig(gain=1.0, d_thr_m=1.0, d_inf_m=0.0, clamp=1.0)
    )

    def __post_init__(self):
        if not isinstance(self.terms, tuple) or not self.terms:
            raise ValueError("RewardConfig.terms must be a non-empty tuple of (name, weight)")
        seen = set()
        for t in self.terms:
            if not (isinstance(t, tuple) and len(t) == 2):
                raise ValueError(f"RewardConfig.terms: {t!r} is not a (name, weight) pair")
            name, w = t
            if name not in TERM_NAMES:
                raise ValueError(f"RewardConfig.terms: unknown term {name!r}; known: {TERM_NAMES}")
            if name in seen:
                raise ValueError(f"RewardConfig.terms: term {name!r} given twice")
            seen.add(name)
            if not (isinstance(w, int | float) and math.isfinite(w)):
                raise ValueError(f"RewardConfig.terms: weight of {name!r} must be finite")
        for n in ("c_center", "c_spin", "c_triag", "c_multiview"):
            _finite_pos(f"RewardConfig.{n}", getattr(self, n))
        if self.center_gate_m is not None:
            lo, hi = self.center_gate_m
            if not (0 <= lo < hi):
                raise ValueError("RewardConfig.center_gate_m must be (lo, hi) with 0 <= lo < hi")
        lo, hi = self.collision_band_m
        if not (0 <= lo < hi):
            raise ValueError("RewardConfig.collision_band_m must be (lo, hi) with 0 <= lo < hi")
        if not (0 < self.concol_low_m < self.concol_high_m):
            raise ValueError("RewardConfig: need 0 < concol_low_m < concol_high_m")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.terms)

    def weight(self, name: str) -> float:
        return dict(self.terms).get(name, 0.0)


@dataclass(frozen=True)
class EnvConfig:
    """The whole MDP. Angles in radians, SI units, world ENU."""

    variant: str
    num_drones: int
    observation: ObservationSpec
    action: ActionSpec
    camera: CameraConfig = FIREFLY
    altitude_band_m: tuple[float, float] = (5.0, 8.0)
    policy_rate_hz: float = 10.0
    episode_s: float = 30.0
    rewards: RewardConfig = field(default_factory=RewardConfig)
    person: PersonConfig = field(default_factory=PersonConfig)
    potential_field_in_env: bool = False
    potential: PotentialConfig = field(default_factory=PotentialConfig)  # network 2.4
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    mocap: object | None = None  # aircap.task.mocap.MocapModelConfig; None = its defaults
    arena_half_m: float = 20.0
    reset_radius_m: float = 8.0
    reset_altitude_m: float = 8.0
    reset_yaw_jitter_rad: float = 0.5
    face_person_gain: float = 2.0  # 1/s, yaw controller for yaw_mode "face_person"
    crash_distance_m: float = 0.5
    crash_terminates: bool = True  # evaluation flies on through a crash and counts it

    def __post_init__(self):
        if not isinstance(self.variant, str) or not self.variant:
            raise ValueError("EnvConfig.variant must be a non-empty string")
        if not (isinstance(self.num_drones, int) and self.num_drones >= 1):
            raise ValueError("EnvConfig.num_drones must be an int >= 1")
        if not isinstance(self.observation, ObservationSpec):
            raise ValueError("EnvConfig.observation must be an ObservationSpec")
        if self.observation.num_drones != self.num_drones:
            raise ValueError(
                f"EnvConfig: observation is for {self.observation.num_drones} drones but "
                f"num_drones is {self.num_drones}"
            )
        if not isinstance(self.action, ActionSpec):
            raise ValueError("EnvConfig.action must be an ActionSpec")
        if not isinstance(self.camera, CameraConfig):
            raise ValueError("EnvConfig.camera must be a CameraConfig")
        lo, hi = self.altitude_band_m
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError("EnvConfig.altitude_band_m must be (min, max) with 0 < min < max")
        for n in ("policy_rate_hz", "episode_s", "arena_half_m", "reset_radius_m",
                  "face_person_gain", "crash_distance_m"):
            _finite_pos(f"EnvConfig.{n}", getattr(self, n))
        if self.episode_s * self.policy_rate_hz < 1:
            raise ValueError("EnvConfig.episode_s must last at least one policy step")
        if not (lo <= self.reset_altitude_m <= hi):
            raise ValueError("EnvConfig.reset_altitude_m must lie inside altitude_band_m")
        if self.reset_radius_m >= self.arena_half_m:
            raise ValueError("EnvConfig.reset_radius_m must be < arena_half_m")
        if not (math.isfinite(self.reset_yaw_jitter_rad) and self.reset_yaw_jitter_rad >= 0):
            raise ValueError("EnvConfig.reset_yaw_jitter_rad must be finite and >= 0")
        if not isinstance(self.rewards, RewardConfig):
            raise ValueError("EnvConfig.rewards must be a RewardConfig")
        if self.num_drones == 1:
            bad = [n for n in self.rewards.names if n in MULTI_DRONE_TERMS]
            if bad:
                raise ValueError(f"EnvConfig: reward terms {bad} need num_drones >= 2")
            if self.potential_field_in_env:
                raise ValueError("EnvConfig: potential_field_in_env needs num_drones >= 2")

    # -- derived values -----------------------------------------------------------------
    @property
    def dt_s(self) -> float:
        return 1.0 / self.policy_rate_hz

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_s * self.policy_rate_hz))

    def to_dict(self) -> dict:
        """A JSON-able description of every field (nested configs included). ``mocap=None``
        is written as the MoCap model's default config, so the hash follows its constants."""
        d = _jsonable(self)
        if self.mocap is None:
            try:
                from aircap.task.mocap import MocapModelConfig

                d["mocap"] = _jsonable(MocapModelConfig())
            except ImportError:  # pragma: no cover - task.mocap is part of the package
                pass
        return d

    def sha256(self) -> str:
        """Stable hash of the whole configuration (hex); goes into the ONNX metadata."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()


def _jsonable(x):
    if isinstance(x, CameraConfig):
        return x.to_dict()
    if isinstance(x, ObservationSpec | ActionSpec):
        return {"type": type(x).__name__, **x.to_dict()}
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        d = {"type": type(x).__name__}
        for f in dataclasses.fields(x):
            if f.name.startswith("_"):
                continue
            d[f.name] = _jsonable(getattr(x, f.name))
        return d
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float):
        return x if math.isfinite(x) else repr(x)
    if x is None or isinstance(x, bool | int | str):
        return x
    return repr(x)


# --------------------------------------------------------------------------- the variants
def _single(variant, terms, gate=(5.0, 10.0), action=None, **kw) -> EnvConfig:
    return EnvConfig(
        variant=variant,
        num_drones=1,
        observation=ObservationSpec(num_drones=1, include_velocity=True),
        action=action or ActionSpec(yaw_mode="policy"),
        rewards=RewardConfig(terms=terms, center_gate_m=gate),
        **kw,
    )


def _multi(variant, terms, static=False, k=2, gate=(5.0, 10.0), action=None, person=None,
           **kw) -> EnvConfig:
    return EnvConfig(
        variant=variant,
        num_drones=k,
        observation=ObservationSpec(num_drones=k, include_velocity=not static),
        action=action or ActionSpec(yaw_mode="face_person" if static else "policy"),
        rewards=RewardConfig(terms=terms, center_gate_m=gate),
        person=person or (PersonConfig(static=True) if static else PersonConfig()),
        **kw,
    )


# What a Tello flown by aircap allows with the default settings: ``rc`` share 100 is 1.0 m/s
# on every axis (flight.config.TelloConfig; Tello SDK 2.0 ``speed x`` takes 10..100 cm/s and
# says nothing of the ``rc`` scale, so the highest documented speed). Yaw: the rc scale is
# 100 deg/s (1.75 rad/s), but the safety layer's default max_yaw_rate_rad_s (1.5 rad/s,
# 86 deg/s) clamps first, so 1.5 rad/s: a policy that asks for more than either is refused
# at pre-flight (aircap.flight.limits), and this one flies with the default [safety].
TELLO_ACTION = ActionSpec(max_vxy_m_s=1.0, max_vz_m_s=1.0, max_yaw_rate_rad_s=1.5,
                          yaw_mode="policy")
# Ryze/DJI publish no acceleration or response figures for the Tello (80 g, 8 m/s top speed
# in its fast mode); these are assumptions, softer than the Firefly's (0.25 s, 5 and 3
# m/s^2): the velocity loop behind ``rc`` answers in ~0.3 s, about 17 deg of tilt
# (3 m/s^2) horizontally, 2 m/s^2 vertically, and the 1.5 rad/s yaw limit reached in ~0.3 s.
TELLO_DYNAMICS = DynamicsConfig(vel_tau_s=0.3, max_accel_xy_m_s2=3.0, max_accel_z_m_s2=2.0,
                                yaw_tau_s=0.15, max_yaw_accel_rad_s2=6.0)
# A person a 1 m/s drone can follow in a mocap hall: speed |N(0.6, 0.3)| m/s clipped to
# [0.2, 0.8] m/s (a slow, deliberate walk; the reference's 1.15 |N(1.4, 1)| clipped at 3 m/s
# outruns the drone), with goals in [-8, 8]^2 m so that the person stays >= 4 m inside the
# drones' 12 m box and a drone can keep its 1.5-5 m viewing distance on every side. The
# 0.8 m/s cap leaves the drone 0.2 m/s (more on a diagonal: the limit is per axis) to
# close a gap or circle round while the person walks straight away from it.
TELLO_PERSON = PersonConfig(arena_half_m=8.0, speed_scale=1.0, speed_mean_m_s=0.6,
                            speed_std_m_s=0.3, min_speed_m_s=0.2, max_speed_m_s=0.8)
_TELLO_BOX = dict(
    camera=TELLO,
    altitude_band_m=(1.0, 2.5),
    reset_altitude_m=1.5,
    reset_radius_m=3.0,
    arena_half_m=12.0,
    gate=(1.5, 5.0),
    action=TELLO_ACTION,
    person=TELLO_PERSON,
    dynamics=TELLO_DYNAMICS,
)

VARIANTS: dict[str, EnvConfig] = {
    "1.1": _single("1.1", (("centering", 1.0),)),
    "1.2": _single("1.2", (("spin", 1.0),)),
    "1.3": _single("1.3", (("wspin", 1.0),)),
    "1.4": _single("1.4", (("centering", 1.0), ("wspin", 1.0))),
    "2.1": _multi(
        "2.1", (("centering", 0.2), ("collision", 1.0), ("triangulation", 0.5)), static=True
    ),
    "2.2": _multi("2.2", (("centering", 1.0), ("collision", 1.0), ("multiview", 0.5)),
                  static=True),
    "2.3": _multi(
        "2.3", (("centering", 1.0), ("continuous_collision", 1.0), ("multiview", 0.5))
    ),
    "2.4": _multi("2.4", (("centering", 1.0), ("multiview", 0.5)), potential_field_in_env=True),
    "tello-1": _single("tello-1", (("centering", 1.0), ("wspin", 1.0)), **_TELLO_BOX),
    "tello-2": _multi(
        "tello-2",
        (("centering", 1.0), ("continuous_collision", 1.0), ("multiview", 0.5)),
        **_TELLO_BOX,
    ),
}


def make_config(variant: str, **overrides) -> EnvConfig:
    """A named variant with fields replaced, e.g. ``make_config("2.3", num_drones=3)``.

    ``num_drones`` alone also resizes the observation spec (K > 2 teams keep the variant's
    rewards; a team of 1 is refused for multi-drone rewards). Raises ValueError with the
    known names for an unknown variant or field.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
    base = VARIANTS[variant]
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"make_config: unknown fields {sorted(unknown)}; known: {sorted(names)}")
    if "num_drones" in overrides and "observation" not in overrides:
        overrides["observation"] = ObservationSpec(
            num_drones=overrides["num_drones"], include_velocity=base.observation.include_velocity
        )
    return dataclasses.replace(base, **overrides)
