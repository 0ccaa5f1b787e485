"""The batched task-model environment: N scenes x K drones filming one walking person each.

Agent index a = scene * K + drone. Per policy step (10 Hz by default):

1. actions (A, act_dim) in physical units (paper eq. 2; ``ActionSpec``): non-finite rows
   are replaced by zeros (hover) and counted in ``bad_actions``; the rest are clipped to
   the declared limits. Yaw mode "face_person" (networks 2.1/2.2): a proportional yaw
   controller turns each drone towards the person instead of a policy yaw rate.
2. The paper's waypoint x_w = x + R(yaw) v dt is tracked by the drone's controller, which
   at the policy rate is velocity tracking: the commanded world velocity is R(yaw) v
   (``core.contracts.action_to_waypoint`` defines the same waypoint). Network 2.4 adds
   the potential field's repulsion from teammates here (``rewards.potential_field_velocity``)
   and re-applies the limits.
3. Dynamics: ``aircap.task.dynamics`` (first-order velocity and yaw-rate tracking with
   acceleration limits, sub-stepped); then the box: altitude clamped to the band,
   |x|, |y| <= arena_half_m, velocity into a wall zeroed (see ``variants``).
4. The person walks (``aircap.task.person.PersonBatch``, or a recorded trajectory replayed
   for evaluation).
5. Rewards and metrics from the new state: the 14 joints projected into every camera
   (``CameraConfig``), the centering error, and the MoCap model (``aircap.task.mocap``:
   2-D detector, single-view, multi-view and DLT triangulation) where a term or a metric
   needs it.
6. A scene *terminates* on a crash (two drones, or a drone and a joint of the person,
   closer than ``crash_distance_m``) and is *truncated* after ``episode_s``; either way it
   is reset inside ``step``; ``info["final_obs"]`` holds the last observation of every
   agent before the reset (rows of other agents equal the returned ones) and
   ``info["final_privileged"]`` the privileged vector of the ended scenes' agents before
   the reset (rows of other agents NaN: ``privileged()`` gives theirs); in a step that
   reset no scene, ``final_obs`` is the returned array itself and ``final_privileged``
   None.

The policy's observation comes from ``aircap.core.contracts.build_observation`` (the one
implementation shared with the flight runtime). The critic's privileged vector is kept
apart (:meth:`BatchedMocapEnv.privileged`), layout in :func:`privileged_fields`.

Randomness: one ``numpy.random.SeedSequence(seed)`` spawns the person's, the resets' and
the MoCap noise's Generators (the last on SFC64: the fused MoCap pass takes one key a step
from it, see ``aircap.task.mocap.scene_errors``); same seed and actions, same rollout, bit
for bit.
"""

from __future__ import annotations

import numpy as np

from aircap.core.contracts import build_observation
from aircap.core.frames import heading_to_world, world_to_heading
from aircap.task import dynamics as dyn
from aircap.task import kernels as kern
from aircap.task import rewards as rw
from aircap.task.person import NUM_JOINTS, PersonBatch, PersonTrajectory
from aircap.task.variants import VARIANTS, EnvConfig, make_config

# EnvConfig, VARIANTS and make_config live in aircap.task.variants; INTERFACES.md names them
# here too.
__all__ = ["VARIANTS", "BatchedMocapEnv", "EnvConfig", "TrajectoryPerson", "make_config",
           "privileged_fields"]

MOCAP_TERMS = ("spin", "wspin", "triangulation", "multiview")


def privileged_fields(num_drones: int) -> list[str]:
    """Names of the privileged vector's elements, in order.

    - ``joint{j}_{x,y,z}``: true joint j minus the agent's drone position, in the agent's
      heading frame (14 x 3);
    - ``drone{i}_{x,y,z}``: drone positions minus the person's pelvis point, world ENU, the
      agent's own drone first, then its teammates in index order (3 K);
    - ``drone{i}_yaw_{cos,sin}``: their yaws, same order (2 K);
    - ``person_vel_{x,y,z}`` (world ENU), ``person_yaw_{cos,sin}``;
    - ``time_frac``: elapsed share of the episode (lets the critic see the time limit).
    """
    f = [f"joint{j}_{a}" for j in range(NUM_JOINTS) for a in "xyz"]
    f += [f"drone{i}_{a}" for i in range(num_drones) for a in "xyz"]
    f += [f"drone{i}_yaw_{t}" for i in range(num_drones) for t in ("cos", "sin")]
    f += [f"person_vel_{a}" for a in "xyz"] + ["person_yaw_cos", "person_yaw_sin", "time_frac"]
    return f


class TrajectoryPerson:
    """Recorded trajectories replayed, one per scene (same interface as PersonBatch).

    ``trajs``: one trajectory for every scene, or a list of ``num_scenes`` of equal length.
    """

    def __init__(self, trajs, num_scenes: int, dt_s: float):
        if isinstance(trajs, PersonTrajectory):
            trajs = [trajs] * num_scenes
        trajs = list(trajs)
        if len(trajs) != num_scenes:
            raise ValueError(f"need 1 or {num_scenes} trajectories, got {len(trajs)}")
        t0 = trajs[0]
        for t in trajs:
            if t.t_s.size != t0.t_s.size or t.dt_s != t0.dt_s:
                raise ValueError(f"trajectory {t.name!r}: all trajectories need the same length and dt")
        ratio = dt_s / t0.dt_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"trajectory {t0.name!r}: its dt {t0.dt_s} s must divide the policy step {dt_s} s"
            )
        self.stride = int(round(ratio))
        self.num_scenes = num_scenes
        self._length = t0.t_s.size
        if all(t is t0 for t in trajs):
            self._pos = np.broadcast_to(t0.position, (num_scenes,) + t0.position.shape)
            self._vel = np.broadcast_to(t0.velocity, (num_scenes,) + t0.velocity.shape)
            self._yaw = np.broadcast_to(t0.yaw, (num_scenes,) + t0.yaw.shape)
            self._jts = np.broadcast_to(t0.joints, (num_scenes,) + t0.joints.shape)
        else:
            self._pos = np.stack([t.position for t in trajs])
            self._vel = np.stack([t.velocity for t in trajs])
            self._yaw = np.stack([t.yaw for t in trajs])
            self._jts = np.stack([t.joints for t in trajs])
        self.index = np.zeros(num_scenes, dtype=np.int64)
        self._update()

    @property
    def num_steps(self) -> int:
        """Policy steps the trajectories last."""
        return (self._length - 1) // self.stride

    def _update(self):
        i = np.minimum(self.index * self.stride, self._length - 1)
        s = np.arange(self.num_scenes)
        self.position = self._pos[s, i].copy()
        self.velocity = self._vel[s, i].copy()
        self.yaw = self._yaw[s, i].copy()
        self._joints = self._jts[s, i].copy()

    def reset(self, mask=None):
        if mask is None:
            self.index[:] = 0
        else:
            self.index[np.asarray(mask, dtype=bool)] = 0
        self._update()

    def step(self, dt):
        self.index += 1
        self._update()

    def joints(self):
        return self._joints


class BatchedMocapEnv:
    """N scenes x K drones (see module docstring). API pinned in docs/dev/INTERFACES.md.

    ``person_trajectory``: a recorded ``PersonTrajectory`` (or one per scene) replayed
    instead of the random walker (evaluation); the episode then ends with the trajectory.
    ``metrics``: also compute the MoCap error (MPE) for the metrics when no reward term
    needs it (evaluation does; training need not pay for it). Otherwise ``mpe_m`` may be NaN.
    ``use_kernels``: the fused numba kernels (``aircap.task.kernels``); False runs the plain
    numpy reference path (same results to rounding; the differential tests compare them).
    """

    def __init__(
        self,
        cfg: EnvConfig,
        num_scenes: int,
        seed: int,
        person_trajectory=None,
        metrics: bool = False,
        use_kernels: bool = True,
    ):
        if not isinstance(cfg, EnvConfig):
            raise ValueError("BatchedMocapEnv needs an EnvConfig (see aircap.task.variants)")
        if not (isinstance(num_scenes, int | np.integer) and num_scenes >= 1):
            raise ValueError(f"num_scenes must be an int >= 1, got {num_scenes!r}")
        if not (isinstance(seed, int | np.integer) and seed >= 0):
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        self.cfg = cfg
        self.num_scenes = n = int(num_scenes)
        self.num_drones = k = cfg.num_drones
        self.num_agents = n * k
        self.obs_dim = cfg.observation.dim
        self.act_dim = cfg.action.dim
        self.priv_dim = len(privileged_fields(k))
        self.dt = cfg.dt_s
        self.episode_steps = cfg.episode_steps
        self.metrics_enabled = bool(metrics)
        self.use_kernels = bool(use_kernels)
        self._trajectory = person_trajectory
        if person_trajectory is not None:
            tp = TrajectoryPerson(person_trajectory, n, self.dt)
            self.episode_steps = min(self.episode_steps, tp.num_steps)
        self._act_low = cfg.action.low
        self._act_high = cfg.action.high
        # Teammate indices of each drone, in index order: (K, K-1).
        self._nbr_idx = np.array([[j for j in range(k) if j != i] for i in range(k)],
                                 dtype=np.int64).reshape(k, k - 1)
        self._mocap = None
        self._mocap_cfg = None
        self._noise = None  # mocap.SceneNoise arrays of the numpy path, made on first use
        self._err = None  # mocap.scene_errors output arrays, reused
        self._eval_joints = None  # the person's joints of the last _evaluate_state
        # (cos, sin, yaw) of each drone's yaw from kern.view; the kernels use an entry only
        # while the yaw is the same float (so writes to self.yaw from outside are safe)
        self._cs = np.full((n, self.num_drones, 3), np.nan)
        need = [t for t in cfg.rewards.names if t in MOCAP_TERMS]
        try:
            from aircap.task import mocap as _mocap

            self._mocap = _mocap
            self._mocap_cfg = cfg.mocap if cfg.mocap is not None else _mocap.MocapModelConfig()
            self._weights = np.ascontiguousarray(_mocap.JOINT_WEIGHTS, dtype=np.float64)
        except ImportError as e:  # task.mocap is written in parallel; only needed by some terms
            if need:
                raise ValueError(
                    f"variant {cfg.variant!r}: reward terms {need} need aircap.task.mocap ({e})"
                ) from None
        self.bad_actions = 0
        self.pos = np.zeros((n, k, 3))
        self.vel = np.zeros((n, k, 3))
        self.yaw = np.zeros((n, k))
        self.yaw_rate = np.zeros((n, k))
        self.steps = np.zeros(n, dtype=np.int64)
        # Preallocated work arrays of the kernels.
        a_n = n * k
        self._high_ext = np.append(cfg.action.high, cfg.action.max_yaw_rate_rad_s)
        self._cmd = np.zeros((a_n, 3))
        self._yaw_cmd = np.zeros(a_n)
        self._box_lo = np.array([-cfg.arena_half_m, -cfg.arena_half_m, cfg.altitude_band_m[0]])
        self._box_hi = np.array([cfg.arena_half_m, cfg.arena_half_m, cfg.altitude_band_m[1]])
        self._cam_pos = np.zeros((n, k, 3))
        self._r_wc = np.zeros((n, k, 3, 3))
        self._d_px = np.zeros((n, k))
        self._fully = np.zeros((n, k), dtype=bool)
        self._partly = np.zeros((n, k), dtype=bool)
        self._horiz = np.zeros((n, k))
        self._pdist = np.zeros(n)
        self._d_h = np.zeros((n, k, k))
        self._d_3 = np.zeros((n, k, k))
        self._r_bc = np.ascontiguousarray(cfg.camera.r_body_cam, dtype=np.float64)
        self._offset = np.array(cfg.camera.offset_flu_m, dtype=np.float64)
        self._geom_prm = kern.geometry_term_params(cfg.rewards)
        self.last_metrics: dict[str, np.ndarray] = {}
        self.last_terms: dict[str, np.ndarray] = {}
        self._seed(int(seed))
        self.reset()

    # -- seeding and reset ------------------------------------------------------------
    def _seed(self, seed: int) -> None:
        ss = np.random.SeedSequence(seed)
        s_person, s_reset, s_noise = ss.spawn(3)
        self._rng_reset = np.random.Generator(np.random.PCG64(s_reset))
        # The MoCap noise: the fused pass (mocap.scene_errors) takes one key a step from it
        # and each detected view draws from its own stream; the separate MoCap functions
        # draw from this SFC64 inline (mocap._DrawSource), the same numbers as numpy's.
        self._rng_noise = np.random.Generator(np.random.SFC64(s_noise))
        if self._trajectory is not None:
            self.person = TrajectoryPerson(self._trajectory, self.num_scenes, self.dt)
        else:
            self.person = PersonBatch(
                self.cfg.person, self.num_scenes, np.random.Generator(np.random.PCG64(s_person)),
                use_kernel=self.use_kernels,
            )

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every scene (re-seeding first if ``seed`` is given); (A, obs_dim) float32."""
        if seed is not None:
            if not (isinstance(seed, int | np.integer) and seed >= 0):
                raise ValueError(f"seed must be an int >= 0, got {seed!r}")
            self._seed(int(seed))
        self._reset_scenes(np.ones(self.num_scenes, dtype=bool))
        self._evaluate_state()
        return self._observe()

    def _reset_scenes(self, mask: np.ndarray) -> None:
        idx = np.flatnonzero(mask)
        m = idx.size
        if m == 0:
            return
        cfg, k, rng = self.cfg, self.num_drones, self._rng_reset
        self._eval_joints = None
        self.person.reset(mask)
        # Drones on a circle around the person (reference: radius 8 m, altitude 8 m), spread
        # evenly with a random base angle and a little jitter so they do not start stacked.
        base = rng.uniform(-np.pi, np.pi, size=(m, 1))
        jitter = rng.uniform(-0.2, 0.2, size=(m, k)) if k > 1 else np.zeros((m, k))
        ang = base + 2.0 * np.pi * np.arange(k)[None, :] / k + jitter
        yaw_noise = rng.uniform(-cfg.reset_yaw_jitter_rad, cfg.reset_yaw_jitter_rad, size=(m, k))
        pp = self.person.position[idx]
        self.pos[idx, :, 0] = pp[:, None, 0] + cfg.reset_radius_m * np.cos(ang)
        self.pos[idx, :, 1] = pp[:, None, 1] + cfg.reset_radius_m * np.sin(ang)
        self.pos[idx, :, 2] = cfg.reset_altitude_m
        self.yaw[idx] = _wrap(ang + np.pi + yaw_noise)
        self.vel[idx] = 0.0
        self.yaw_rate[idx] = 0.0
        self.steps[idx] = 0

    # -- step ---------------------------------------------------------------------------
    def step(self, actions):
        k = self.num_drones
        a = np.array(actions, dtype=np.float64, copy=True)
        if a.shape != (self.num_agents, self.act_dim):
            raise ValueError(
                f"actions must have shape ({self.num_agents}, {self.act_dim}), got {a.shape}"
            )
        self._eval_joints = None  # the state moves on
        if self.use_kernels:
            self._advance_kernels(a)
        else:
            self._advance_numpy(a)
        self.person.step(self.dt)
        self.steps += 1

        reward, crash = self._evaluate_state()
        terminated_s = crash if self.cfg.crash_terminates else np.zeros_like(crash)
        truncated_s = (self.steps >= self.episode_steps) & ~terminated_s
        obs = self._observe()
        done_s = terminated_s | truncated_s
        info = {
            "metrics": self.last_metrics,
            "reward_terms": self.last_terms,
            "done_scenes": done_s,
        }
        if done_s.any():
            info["final_obs"] = obs.copy()
            # the ended scenes' rows only (a PPO bootstraps from those alone; the full
            # vector is ~0.6 ms at 4096 x 2, in most steps of a crash-heavy batch)
            done_idx = np.flatnonzero(done_s)
            fp = np.full((self.num_agents, self.priv_dim), np.nan, dtype=np.float32)
            fp[_per_agent_rows(done_idx, k)] = self.privileged(done_idx)
            info["final_privileged"] = fp
            self._reset_scenes(done_s)
            agents = _per_agent(done_s, k)
            obs[agents] = self._observe(np.flatnonzero(done_s))
        else:
            # nothing was reset: the last observation is the returned one (the same array,
            # not a copy: 1 MB a step at 4096 x 2)
            info["final_obs"] = obs
            info["final_privileged"] = None
        terminated = _per_agent(terminated_s, k)
        truncated = _per_agent(truncated_s, k)
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _advance_kernels(self, a):
        cfg, n, k = self.cfg, self.num_scenes, self.num_drones
        pos = self.pos.reshape(-1, 3)
        yaw = self.yaw.reshape(-1)
        args = (a, yaw, pos, self.person.position, k, cfg.action.yaw_mode == "face_person",
                cfg.face_person_gain, self._high_ext, self._cmd, self._yaw_cmd)
        self.bad_actions += kern.commands(*args, self._cs.reshape(-1, 3))
        cmd = self._cmd
        if cfg.potential_field_in_env:
            c = cmd.reshape(n, k, 3) + rw.potential_field_velocity(
                self.pos, cfg.potential, cfg.action.max_vxy_m_s)
            cmd = _limit_velocity(c, cfg.action.max_vxy_m_s, cfg.action.max_vz_m_s).reshape(-1, 3)
        d = cfg.dynamics
        kern.integrate(pos, self.vel.reshape(-1, 3), yaw, self.yaw_rate.reshape(-1), cmd,
                       self._yaw_cmd, self.dt, d.substeps, d.vel_tau_s, d.max_accel_xy_m_s2,
                       d.max_accel_z_m_s2, d.yaw_tau_s, d.max_yaw_accel_rad_s2, self._box_lo,
                       self._box_hi)

    def _advance_numpy(self, a):
        """Plain numpy reference of _advance_kernels (reference dynamics module)."""
        cfg, n, k = self.cfg, self.num_scenes, self.num_drones
        bad = ~np.isfinite(a).all(axis=1)
        nbad = int(bad.sum())
        if nbad:
            a[bad] = 0.0
            self.bad_actions += nbad
        np.clip(a, self._act_low, self._act_high, out=a)
        a = a.reshape(n, k, self.act_dim)
        if cfg.action.yaw_mode == "face_person":
            yaw_cmd = self._face_person_rate()
        else:
            yaw_cmd = a[..., 3]
        cmd = heading_to_world(a[..., :3], self.yaw)
        if cfg.potential_field_in_env:
            cmd = cmd + rw.potential_field_velocity(self.pos, cfg.potential, cfg.action.max_vxy_m_s)
            cmd = _limit_velocity(cmd, cfg.action.max_vxy_m_s, cfg.action.max_vz_m_s)
        p, v, y, yr = dyn.step(
            self.pos.reshape(-1, 3), self.vel.reshape(-1, 3), self.yaw.reshape(-1),
            self.yaw_rate.reshape(-1), cmd.reshape(-1, 3), yaw_cmd.reshape(-1), self.dt,
            cfg.dynamics,
        )
        self.pos[:] = p.reshape(n, k, 3)
        self.vel[:] = v.reshape(n, k, 3)
        self.yaw[:] = y.reshape(n, k)
        self.yaw_rate[:] = yr.reshape(n, k)
        self._apply_box()

    def _face_person_rate(self):
        d = self.person.position[:, None, :2] - self.pos[..., :2]
        bearing = np.arctan2(d[..., 1], d[..., 0])
        err = _wrap(bearing - self.yaw)
        lim = self.cfg.action.max_yaw_rate_rad_s
        return np.clip(self.cfg.face_person_gain * err, -lim, lim)

    def _apply_box(self):
        lo, hi = self.cfg.altitude_band_m
        a = self.cfg.arena_half_m
        for axis, (mn, mx) in ((0, (-a, a)), (1, (-a, a)), (2, (lo, hi))):
            x = self.pos[..., axis]
            below, above = x < mn, x > mx
            if below.any() or above.any():
                vv = self.vel[..., axis]
                vv[below & (vv < 0)] = 0.0
                vv[above & (vv > 0)] = 0.0
                np.clip(x, mn, mx, out=x)

    # -- rewards and metrics ------------------------------------------------------------
    def _evaluate_state(self):
        """Rewards (A,) and crash flags (N,) for the current state; fills last_metrics."""
        cfg, n, k = self.cfg, self.num_scenes, self.num_drones
        rc = cfg.rewards
        cam = cfg.camera
        joints = np.ascontiguousarray(self.person.joints())  # (N, 14, 3)
        # privileged() of this state reuses them (PPO calls it after every step)
        self._eval_joints = joints
        names = rc.names
        mo = self._mocap
        need_single = need_tri = need_mv = fused = False
        if mo is not None:
            mcfg = self._mocap_cfg
            need_single = ("spin" in names or "wspin" in names
                           or (self.metrics_enabled and k == 1))
            need_tri = "triangulation" in names
            need_mv = k > 1 and ("multiview" in names or self.metrics_enabled)
            fused = mcfg.multiview_mode == "fusion" or not need_mv
        # The fused MoCap pass projects the joints anyway: it then fills the centering
        # quantities too, and kern.view skips its own projection.
        view_in_mocap = self.use_kernels and fused and (need_single or need_tri or need_mv)
        if self.use_kernels:
            kern.view(joints, self.pos, self.yaw, self.person.position, self._r_bc,
                      self._offset, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px,
                      float(cam.width_px), float(cam.height_px), self._cam_pos, self._r_wc,
                      self._d_px, self._fully, self._partly, self._horiz, self._pdist,
                      self._d_h, self._d_3, not view_in_mocap, self._cs)
            if view_in_mocap:
                # before the terms below read them (the MoCap pass needs only the poses)
                self._err = mo.scene_errors(
                    mcfg, cam, joints, self._cam_pos, self._r_wc, self.person.yaw,
                    need_single, need_tri, need_mv, rng=self._rng_noise,
                    weights=self._weights, out=self._err,
                    view=(self._d_px, self._fully, self._partly))
            cam_pos, r_wc, d_px, horiz = self._cam_pos, self._r_wc, self._d_px, self._horiz
            fully, partly, person_dist = self._fully.copy(), self._partly.copy(), self._pdist.copy()
            dh, d3 = self._d_h, self._d_3
            d_px = d_px.copy()
        else:
            cam_pos, r_wc = cam.pose_world(self.pos, self.yaw)  # (N, K, 3), (N, K, 3, 3)
            uv, depth = cam.project(joints[:, None], cam_pos, r_wc)  # (N, K, 14, 2), (N, K, 14)
            inside = cam.in_image(uv, depth)
            fully = inside.all(axis=-1)
            partly = inside.any(axis=-1)
            centre = 0.5 * (uv.min(axis=-2) + uv.max(axis=-2))  # NaN if a joint is behind
            d_px = np.hypot(centre[..., 0] - 0.5 * cam.width_px,
                            centre[..., 1] - 0.5 * cam.height_px)
            rel = self.person.position[:, None, :] - self.pos
            horiz = np.hypot(rel[..., 0], rel[..., 1])
            dj = np.linalg.norm(joints[:, None, :, :] - self.pos[:, :, None, :], axis=-1)
            person_dist = dj.min(axis=(1, 2))
            diff = self.pos[:, :, None, :] - self.pos[:, None, :, :]
            d3 = np.linalg.norm(diff, axis=-1)
            dh = np.hypot(diff[..., 0], diff[..., 1])

        terms: dict[str, np.ndarray] = {}
        total = np.zeros((n, k))
        do_c, do_col = "centering" in names, "collision" in names and k > 1
        do_cc = "continuous_collision" in names and k > 1
        if self.use_kernels and (do_c or do_col or do_cc):
            # the same terms as the rewards functions below, in one pass
            t_c, t_col, t_cc = np.empty((n, k)), np.empty((n, k)), np.empty((n, k))
            kern.geometry_terms(d_px, horiz, dh, d3, self._geom_prm, do_c, do_col, do_cc,
                                t_c, t_col, t_cc)
            for on, name, t in ((do_c, "centering", t_c), (do_col, "collision", t_col),
                                (do_cc, "continuous_collision", t_cc)):
                if on:
                    terms[name] = t
        else:
            if do_c:
                terms["centering"] = rw.centering_reward(d_px, horiz, rc)
            if do_col:
                terms["collision"] = rw.pairwise_mean(lambda d: rw.collision_reward(d, rc), dh, k)
            if do_cc:
                terms["continuous_collision"] = rw.pairwise_mean(
                    lambda d: rw.continuous_collision_reward(d, rc), d3, k
                )
        if k == 2:
            sep = d3[:, 0, 1].copy()  # (what the general form gives, without its gather)
        elif k > 1:
            off = ~np.eye(k, dtype=bool)
            sep = d3[:, off].min(axis=1)
        else:
            sep = np.full(n, np.inf)

        mpe = np.full(n, np.nan)
        if mo is not None:
            rng = self._rng_noise
            pyaw = self.person.yaw
            if fused and (need_single or need_tri or need_mv):
                # One pass over the views (mocap.scene_errors, noise drawn view by view,
                # run above); the numpy path draws the same numbers into arrays and replays
                # them through the separate reference functions.
                if self.use_kernels:
                    e = self._err
                else:
                    if self._noise is None:
                        self._noise = mo.SceneNoise(n, k)
                    self._noise.draw(rng, need_single, need_tri, need_mv)
                    e = mo.scene_errors_reference(mcfg, cam, joints, cam_pos, r_wc, pyaw,
                                                  self._noise, need_single, need_tri, need_mv,
                                                  self._weights)
                score = self._score
                if need_single:
                    if "spin" in names:
                        terms["spin"] = score(e["sv_dj"], rc.c_spin)
                    if "wspin" in names:
                        terms["wspin"] = score(e["sv_dw"], rc.c_spin)
                    if k == 1:
                        mpe = e["sv_dj"][:, 0].copy()
                if need_tri:
                    terms["triangulation"] = score(e["tri_dj"][:, None], rc.c_triag)
                if need_mv:
                    if "multiview" in names:
                        terms["multiview"] = score(e["mv_dw"][:, None], rc.c_multiview)
                    mpe = e["mv_dj"].copy()
            elif need_single:
                est, valid = mo.single_view_estimate(mcfg, cam, joints, cam_pos, r_wc, pyaw, rng)
                d_j, d_w = self._joint_errors(est, valid, joints)
                if "spin" in names:
                    terms["spin"] = self._score(d_j, rc.c_spin)
                if "wspin" in names:
                    terms["wspin"] = self._score(d_w, rc.c_spin)
                if k == 1:
                    mpe = d_j[:, 0]
            if need_tri and not fused:
                uv2, vis2 = mo.detect_2d(mcfg, cam, joints, cam_pos, r_wc, pyaw, rng)
                est, valid = mo.triangulate(cam, uv2, vis2, cam_pos, r_wc)
                d_t, _ = self._joint_errors(est[:, None], valid[:, None], joints)
                terms["triangulation"] = self._score(d_t, rc.c_triag)
            if need_mv and not fused:
                est, valid = mo.multiview_estimate(mcfg, cam, joints, cam_pos, r_wc, pyaw, rng)
                d_j, d_w = self._joint_errors(est[:, None], valid[:, None], joints)
                if "multiview" in names:
                    terms["multiview"] = self._score(d_w, rc.c_multiview)
                mpe = d_j[:, 0]

        for name, w in rc.terms:
            total += w * terms[name]
        self.last_terms = {t: v.reshape(-1) for t, v in terms.items()}
        self.last_metrics = {
            "cpe_px": np.where(partly, d_px, np.nan),  # (N, K)
            "fully_visible": fully,  # (N, K)
            "partly_visible": partly,  # (N, K)
            "mpe_m": mpe,  # (N,)
            "min_separation_m": sep,  # (N,) 3-D, inf for K = 1
            "min_person_distance_m": person_dist,  # (N,) drone to nearest joint, 3-D
        }
        crash = (sep < cfg.crash_distance_m) | (person_dist < cfg.crash_distance_m)
        self.last_metrics["crash"] = crash  # (N,)
        return total.reshape(-1), crash

    def _score(self, err, c):
        """``rewards.tanh_score`` of err (N, K) or (N, 1) as (N, K): a scene's error is
        every drone's term."""
        out = np.empty((self.num_scenes, self.num_drones))
        if self.use_kernels:
            kern.tanh_scores(np.ascontiguousarray(err, dtype=np.float64), float(c), out)
        else:
            out[:] = rw.tanh_score(err, c)
        return out

    def _joint_errors(self, est, valid, truth):
        """(d_J, d_W) (N, K') of estimates (N, K', 14, 3) against truth (N, 14, 3)."""
        mo = self._mocap
        if self.use_kernels:
            shape = est.shape[:2]
            d_j, d_w = np.empty(shape), np.empty(shape)
            kern.joint_errors_mean(np.ascontiguousarray(est), np.ascontiguousarray(valid), truth,
                                   self._weights, mo.MISSING_JOINT_ERROR_M, d_j, d_w)
            return d_j, d_w
        return (mo.joint_error(est, valid, truth),
                mo.joint_error(est, valid, truth, mo.JOINT_WEIGHTS))

    # -- observation and privileged state -----------------------------------------------
    def _observe(self, scenes: np.ndarray | None = None) -> np.ndarray:
        """Observations (A, D) of every agent, or only of the agents of ``scenes`` (indices;
        each scene's rows depend on that scene alone: the same numbers)."""
        k = self.num_drones
        pos, yaw = self.pos, self.yaw
        p_pos, p_vel, p_yaw = self.person.position, self.person.velocity, self.person.yaw
        if scenes is not None:
            pos, yaw = pos[scenes], yaw[scenes]
            p_pos, p_vel, p_yaw = p_pos[scenes], p_vel[scenes], p_yaw[scenes]
        n = pos.shape[0]
        if self.use_kernels:
            out = np.empty((n * k, self.obs_dim), dtype=np.float32)
            cs = self._cs if scenes is None else self._cs[scenes]
            kern.observe(pos, yaw, p_pos, p_vel, p_yaw, self.cfg.observation.include_velocity,
                         out, cs)
            return out
        own_pos = pos.reshape(-1, 3)
        own_yaw = yaw.reshape(-1)
        pp = np.repeat(p_pos, k, axis=0)
        pv = np.repeat(p_vel, k, axis=0)
        py = np.repeat(p_yaw, k)
        if k > 1:
            nbr_pos = pos[:, self._nbr_idx].reshape(n * k, k - 1, 3)
            nbr_yaw = yaw[:, self._nbr_idx].reshape(n * k, k - 1)
        else:
            nbr_pos = nbr_yaw = None
        obs = build_observation(self.cfg.observation, own_pos, own_yaw, pp, pv, py,
                                nbr_pos, nbr_yaw)
        return obs.astype(np.float32)

    def privileged(self, scenes: np.ndarray | None = None) -> np.ndarray:
        """(A, priv_dim) float32 critic input; layout in :func:`privileged_fields`. With
        ``scenes`` (indices), only the rows of those scenes' agents, in that order (each
        scene's rows depend on that scene alone: the same numbers)."""
        k = self.num_drones
        # the joints of the last evaluation while the state has not moved since
        joints = self._eval_joints
        if joints is None:
            joints = np.ascontiguousarray(self.person.joints())
        pos, yaw, steps = self.pos, self.yaw, self.steps
        p_pos, p_vel, p_yaw = self.person.position, self.person.velocity, self.person.yaw
        cs = self._cs
        if scenes is not None:
            joints, pos, yaw, steps = joints[scenes], pos[scenes], yaw[scenes], steps[scenes]
            p_pos, p_vel, p_yaw = p_pos[scenes], p_vel[scenes], p_yaw[scenes]
            cs = cs[scenes]
        n = pos.shape[0]
        if self.use_kernels:
            out = np.empty((n * k, self.priv_dim), dtype=np.float32)
            args = (joints, pos, yaw, p_pos, p_vel, p_yaw, steps, float(self.episode_steps),
                    out)
            kern.privileged(*args, cs)
            return out
        rel = joints[:, None, :, :] - pos[:, :, None, :]  # (N, K, 14, 3)
        rel_h = world_to_heading(rel, yaw[:, :, None]).reshape(n, k, -1)
        order = np.array([[i] + [j for j in range(k) if j != i] for i in range(k)])
        dp = (pos - p_pos[:, None, :])[:, order]  # (N, K, K, 3)
        yy = yaw[:, order]  # (N, K, K)
        cs = np.stack([np.cos(yy), np.sin(yy)], axis=-1)  # (N, K, K, 2)
        pv = np.broadcast_to(p_vel[:, None, :], (n, k, 3))
        pyaw = np.broadcast_to(
            np.stack([np.cos(p_yaw), np.sin(p_yaw)], -1)[:, None], (n, k, 2)
        )
        tf = np.broadcast_to((steps / self.episode_steps)[:, None, None], (n, k, 1))
        out = np.concatenate(
            [rel_h, dp.reshape(n, k, -1), cs.reshape(n, k, -1), pv, pyaw, tf], axis=-1
        )
        return out.reshape(n * k, -1).astype(np.float32)


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _per_agent(x, k):
    """np.repeat(x, k) of a per-scene (N,) array: each scene's value for its K agents (a
    copy per column: ~2x faster than np.repeat for small k, ~8x than a broadcast)."""
    out = np.empty((x.shape[0], k), dtype=x.dtype)
    for j in range(k):
        out[:, j] = x
    return out.reshape(-1)


def _per_agent_rows(scenes, k):
    """The agent indices of ``scenes`` (indices), each scene's K agents in order."""
    return (scenes[:, None] * k + np.arange(k)).reshape(-1)


def _limit_velocity(cmd, max_xy, max_z):
    h = np.hypot(cmd[..., 0], cmd[..., 1])
    s = np.minimum(1.0, max_xy / np.maximum(h, 1e-12))
    out = cmd.copy()
    out[..., 0] *= s
    out[..., 1] *= s
    np.clip(out[..., 2], -max_z, max_z, out=out[..., 2])
    return out
