"""A tiny stand-in for ``aircap.task.env.BatchedMocapEnv`` with the same API.

Used by the training tests (seconds, not minutes) and by the training benchmark to time PPO
itself. K drones per scene chase a target that drifts on the plane; the observation is the
real per-drone layout (aircap.core.contracts.build_observation), the reward is
``1 - tanh(0.3 d)`` of the horizontal distance to a stand-off point 3 m from the target,
episodes truncate after ``episode_steps`` steps and terminate when a drone strays beyond
30 m. Not a model of the task: only of its interface.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

from aircap.core.camera import FIREFLY
from aircap.core.contracts import ActionSpec, ObservationSpec, build_observation


@dataclass(frozen=True)
class ToyConfig:
    variant: str = "toy-1"
    num_drones: int = 1
    episode_steps: int = 64
    policy_rate_hz: float = 10.0
    altitude_band_m: tuple[float, float] = (5.0, 8.0)
    observation: ObservationSpec = field(default=None)  # type: ignore[assignment]
    action: ActionSpec = field(default_factory=ActionSpec)
    camera: object = FIREFLY

    def __post_init__(self):
        if not (isinstance(self.num_drones, int) and self.num_drones >= 1):
            raise ValueError("ToyConfig.num_drones must be an int >= 1")
        if self.episode_steps < 1:
            raise ValueError("ToyConfig.episode_steps must be >= 1")
        if self.observation is None:
            object.__setattr__(self, "observation", ObservationSpec(self.num_drones))

    def sha256(self) -> str:
        d = {"variant": self.variant, "num_drones": self.num_drones,
             "episode_steps": self.episode_steps, "action": asdict(self.action)}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def make_toy_env(variant: str, num_scenes: int, seed: int) -> ToyEnv:
    """Env factory with ``ppo.make_env``'s signature; 'toy-K' gives K drones."""
    k = int(variant.split("-")[1]) if variant.startswith("toy-") else 1
    return ToyEnv(ToyConfig(variant=f"toy-{k}", num_drones=k), num_scenes, seed)


class ToyEnv:
    def __init__(self, cfg: ToyConfig, num_scenes: int, seed: int):
        self.cfg = cfg
        self.num_scenes, self.num_drones = int(num_scenes), cfg.num_drones
        self.num_agents = self.num_scenes * self.num_drones
        self.obs_dim = cfg.observation.dim
        self.act_dim = cfg.action.dim
        self.priv_dim = 3 + 2 + 4 * self.num_drones + self.num_drones
        self._rng = np.random.default_rng(seed)
        self._dt = 1.0 / cfg.policy_rate_hz
        n, k = self.num_scenes, self.num_drones
        self.pos = np.zeros((n, k, 3))
        self.yaw = np.zeros((n, k))
        self.tpos = np.zeros((n, 3))
        self.tvel = np.zeros((n, 3))
        self.tyaw = np.zeros(n)
        self.t = np.zeros(n, dtype=np.int64)

    def _reset_scenes(self, m: np.ndarray) -> None:
        c = int(m.sum())
        k = self.num_drones
        ang = self._rng.uniform(-np.pi, np.pi, (c, k))
        self.pos[m] = np.stack([8 * np.cos(ang), 8 * np.sin(ang), np.full((c, k), 6.0)], -1)
        self.yaw[m] = self._rng.uniform(-np.pi, np.pi, (c, k))
        self.tpos[m] = 0.0
        v = self._rng.normal(0.0, 1.0, (c, 2))
        self.tvel[m] = np.concatenate([v, np.zeros((c, 1))], axis=1)
        self.tyaw[m] = np.arctan2(v[:, 1], v[:, 0])
        self.t[m] = 0

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._reset_scenes(np.ones(self.num_scenes, dtype=bool))
        return self._obs()

    def _obs(self) -> np.ndarray:
        n, k = self.num_scenes, self.num_drones
        pos = self.pos.reshape(n * k, 3)
        yaw = self.yaw.reshape(n * k)
        rep = np.repeat(np.arange(n), k)
        nbr_pos = nbr_yaw = None
        if k > 1:
            others = np.array([[j for j in range(k) if j != i] for i in range(k)])
            nbr_pos = self.pos[:, others].reshape(n * k, k - 1, 3)
            nbr_yaw = self.yaw[:, others].reshape(n * k, k - 1)
        o = build_observation(self.cfg.observation, pos, yaw, self.tpos[rep], self.tvel[rep],
                              self.tyaw[rep], nbr_pos, nbr_yaw)
        return o.astype(np.float32)

    def privileged(self) -> np.ndarray:
        n, k = self.num_scenes, self.num_drones
        scene = np.concatenate([
            self.tpos, np.stack([np.cos(self.tyaw), np.sin(self.tyaw)], -1),
            self.pos.reshape(n, 3 * k), self.yaw.reshape(n, k),
        ], axis=1)
        p = np.repeat(scene, k, axis=0)
        onehot = np.tile(np.eye(k), (n, 1))
        return np.concatenate([p, onehot], axis=1).astype(np.float32)

    def step(self, actions: np.ndarray):
        a = np.asarray(actions, dtype=float).reshape(self.num_scenes, self.num_drones, -1)
        a = np.clip(a, -self.cfg.action.high, self.cfg.action.high)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        vx = c * a[..., 0] - s * a[..., 1]
        vy = s * a[..., 0] + c * a[..., 1]
        self.pos += np.stack([vx, vy, a[..., 2]], -1) * self._dt
        if a.shape[-1] > 3:
            self.yaw = (self.yaw + a[..., 3] * self._dt + np.pi) % (2 * np.pi) - np.pi
        self.tpos += self.tvel * self._dt
        self.t += 1
        d = np.hypot(*(self.pos[..., :2] - self.tpos[:, None, :2]).transpose(2, 0, 1))
        reward = (1.0 - np.tanh(0.3 * np.abs(d - 3.0))).reshape(-1)
        term_s = (d > 30.0).any(axis=1)
        trunc_s = (self.t >= self.cfg.episode_steps) & ~term_s
        done_s = term_s | trunc_s
        info: dict = {"distance_m": d.reshape(-1).astype(np.float32)}
        if done_s.any():
            info["final_obs"] = self._obs()
            # the ended scenes' agents' rows (others NaN), as BatchedMocapEnv gives them
            fp = self.privileged()
            fp[~np.repeat(done_s, self.num_drones)] = np.nan
            info["final_privileged"] = fp
            self._reset_scenes(done_s)
        k = self.num_drones
        return (self._obs(), reward.astype(np.float32), np.repeat(term_s, k),
                np.repeat(trunc_s, k), info)
