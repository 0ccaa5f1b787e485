"""PPO with parameter sharing and an asymmetric (privileged-state) critic, in torch.

Written here, CleanRL style, rather than taken from stable-baselines3: SB3's PPO feeds the
critic the same observation as the actor and has no way to give it the simulator's
privileged state, which the AirCapRL authors' training used (centralised critic,
decentralised actor). Read top to bottom: set up, then per update: rollout, GAE, PPO epochs,
logs and checkpoint.

* One policy for every drone: agent ``scene * K + drone`` of the batched env is one sample.
* The actor sees only its drone's observation, the critic ``env.privileged()``.
* Observation, privileged state and return scale are running statistics saved in every
  checkpoint; the actor's observation statistics go into the exported ONNX graph.
* Truncation (episode time limit) is bootstrapped: the reward of a truncated step gets
  ``gamma * V(final state)``; with ``info["final_privileged"]`` when the env provides it,
  else with ``V(s_t)`` of the last state before the limit (an approximation whose error is
  one step of value change, tiny for 1,200-step episodes). Termination is not bootstrapped.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from aircap.training.config import TrainConfig
from aircap.training.networks import Actor, Critic, RunningMeanStd, remap_first_layer

CHECKPOINT = "checkpoint.pt"
CSV_LOG = "progress.csv"
CURVE_PNG = "learning_curve.png"
SUMMARY = "summary.json"


def native_bf16() -> bool:
    """Whether this CPU does bfloat16 matrix products natively (AMX or AVX512-BF16).

    Elsewhere torch emulates bf16 and autocast makes a PPO update 4-10x slower (measured on
    an AVX2-only AMD EPYC: 40-70 s per update against 3-17 s in float32), so
    ``TrainConfig.bf16`` only takes effect where this is true. oneDNN's own check is a
    private torch op; /proc/cpuinfo's flags are the fallback.
    """
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:  # noqa: BLE001 - private op missing in this torch build
        try:
            flags = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            return False
        return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_threads(threads: int) -> int:
    """``threads`` or, for 0, the cores the 1-minute load average leaves free (at least 1).

    Measured here (2 cores shared with other jobs, load ~4): 2 torch threads ran PPO at
    2,600 agent-steps/s, 1 thread at 25,000; OpenMP threads that wait on each other at every
    barrier collapse on an oversubscribed machine, so "all cores" is only right when idle.
    """
    if threads > 0:
        return threads
    n = os.cpu_count() or 1
    try:
        free = n - os.getloadavg()[0]
    except OSError:  # no load average on this platform
        free = n
    return max(1, min(n, int(round(free))))


def make_env(variant: str, num_scenes: int, seed: int, **overrides):
    """The batched task simulator (aircap.task.env), imported only when training.

    ``overrides``: EnvConfig fields to replace (``episode_s``); they change the config's
    hash, which the exported metadata then carries.
    """
    from aircap.task.env import BatchedMocapEnv

    try:
        from aircap.task.env import make_config
    except ImportError:  # INTERFACES.md names task.env; task-B keeps it in task.variants
        from aircap.task.variants import make_config

    return BatchedMocapEnv(make_config(variant, **overrides), num_scenes=num_scenes, seed=seed)


def env_meta(env) -> dict:
    """What the exported policy must declare about the env it was trained in (JSON-able)."""
    c = env.cfg
    band = getattr(c, "altitude_band_m", (5.0, 8.0))
    return {
        "variant": str(c.variant),
        "observation": {"num_drones": int(c.observation.num_drones),
                        "include_velocity": bool(c.observation.include_velocity)},
        "action": c.action.to_dict(),
        "action_high": [float(v) for v in c.action.high],
        "policy_rate_hz": float(c.policy_rate_hz),
        "camera": c.camera.to_dict(),
        "num_drones": int(c.num_drones),
        "altitude_band_m": [float(band[0]), float(band[1])],
        "env_config_sha256": str(c.sha256()),
        "obs_dim": int(env.obs_dim),
        "act_dim": int(env.act_dim),
        "priv_dim": int(env.priv_dim),
    }


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no training checkpoint here (expected {CHECKPOINT})")
    return p


def load_checkpoint(path) -> dict:
    # weights_only=False: our own file with numpy arrays and dicts, not an untrusted model.
    return torch.load(resolve_checkpoint(path), map_location="cpu", weights_only=False)


@dataclass
class TrainResult:
    run_dir: Path
    global_step: int
    updates: int
    wall_s: float
    sps: float
    history: list[dict] = field(default_factory=list)
    actor: Actor | None = None
    critic: Critic | None = None


def _copy_overlap(dst: torch.Tensor, src: torch.Tensor) -> None:
    idx = tuple(slice(0, min(a, b)) for a, b in zip(dst.shape, src.shape))
    dst[idx] = src[idx]


def obs_column_map(old_meta: dict, new_meta: dict) -> list[tuple[int, int]]:
    """(new column, old column) pairs of the observation elements both layouts have.

    Matched by field name (``ObservationSpec.fields``), so it also maps layouts that are
    not a prefix of each other (2.2 has no person-velocity block, 2.3 has).
    """
    from aircap.core.contracts import ObservationSpec

    def names(m):
        o = m["observation"]
        return [f["name"] for f in ObservationSpec(int(o["num_drones"]),
                                                   bool(o["include_velocity"])).fields]

    old = {n: i for i, n in enumerate(names(old_meta))}
    return [(j, old[n]) for j, n in enumerate(names(new_meta)) if n in old]


def _init_from(ckpt: dict, actor: Actor, critic: Critic, obs_rms, priv_rms, ret_rms, first_obs,
               new_meta: dict | None = None):
    """Fine-tune start: copy weights and statistics, adapting layer sizes where they differ.

    Actor input columns are matched by observation field name (new ones start at zero
    weight, so the policy first acts as the old one did); output rows by prefix (vx, vy, vz
    [, yaw_rate]); the critic is copied only when its input has the same size.
    """
    notes = []
    old_meta = ckpt["env_meta"]
    pairs = (obs_column_map(old_meta, new_meta) if new_meta is not None
             else [(i, i) for i in range(min(len(ckpt["obs_rms"]["mean"]), len(obs_rms.mean)))])
    new_cols = sorted(set(range(len(obs_rms.mean))) - {j for j, _ in pairs})
    with torch.no_grad():
        src = ckpt["actor"]
        for name, p in actor.state_dict().items():
            s = src[name]
            if name == "mean.0.weight" and (s.shape != p.shape or new_cols
                                            or any(i != j for j, i in pairs)):
                p.copy_(remap_first_layer(s, p.shape[1], pairs))
                notes.append(f"actor input {s.shape[1]} -> {p.shape[1]}: {len(pairs)} columns "
                             f"matched by name, {len(new_cols)} new at zero")
            elif s.shape == p.shape:
                p.copy_(s)
            else:
                _copy_overlap(p, s)
                notes.append(f"actor {name} {tuple(s.shape)} -> {tuple(p.shape)}: overlap copied")
        csrc = ckpt["critic"]
        if all(csrc[k].shape == v.shape for k, v in critic.state_dict().items()):
            critic.load_state_dict(csrc)
            priv_rms.load_state_dict(ckpt["priv_rms"])
        else:
            notes.append("critic input size differs: critic trained from scratch")
    old = ckpt["obs_rms"]
    for j, i in pairs:
        obs_rms.mean[j] = old["mean"][i]
        obs_rms.var[j] = old["var"][i]
    if new_cols:  # new columns: start from the first observed batch
        obs_rms.mean[new_cols] = first_obs[:, new_cols].mean(axis=0)
        obs_rms.var[new_cols] = first_obs[:, new_cols].var(axis=0) + 1e-2
    # Cap the count so the statistics can still follow the new task's distribution.
    obs_rms.count = min(float(old["count"]), 1e6)
    ret_rms.load_state_dict(ckpt["ret_rms"])
    return notes


def _info_means(info: dict, n_agents: int, n_scenes: int) -> dict[str, float]:
    """Scalar diagnostics the env reports per agent or per scene (e.g. visibility, MPE).

    Top-level 1-D arrays and the entries of ``info["metrics"]`` / ``info["reward_terms"]``;
    NaN and infinite entries (no estimate, no teammate) are left out of the mean.
    """
    out = {}
    items = [(k, v) for k, v in info.items() if isinstance(v, np.ndarray)]
    for sub in ("metrics", "reward_terms"):
        d = info.get(sub)
        if isinstance(d, dict):
            pre = "" if sub == "metrics" else "r_"
            items += [(pre + k, v) for k, v in d.items() if isinstance(v, np.ndarray)]
    for k, v in items:
        if k.startswith("final_") or k == "done_scenes" or v.dtype.kind not in "fbiu":
            continue
        if v.shape[0] not in (n_agents, n_scenes) or v.ndim > 2:
            continue
        v = v.astype(np.float64)
        f = v[np.isfinite(v)]
        if f.size:
            out[k] = float(f.mean())
    return out


def compute_gae(rew, val, done, next_v, gamma: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates (Schulman et al. 2016), (T, A) tensors.

    ``done[t]`` marks that the episode ended with step t (terminated or truncated): no value
    flows across it. A truncated step's bootstrap is already in ``rew[t]``.
    """
    T = rew.shape[0]
    adv = torch.zeros_like(rew)
    last = torch.zeros_like(next_v)
    for t in reversed(range(T)):
        nv = next_v if t == T - 1 else val[t + 1]
        nonterm = 1.0 - done[t]
        delta = rew[t] + gamma * nv * nonterm - val[t]
        last = delta + gamma * lam * nonterm * last
        adv[t] = last
    return adv


def train(cfg: TrainConfig, env_factory=make_env, argv: list[str] | None = None,
          on_update=None) -> TrainResult:
    """Run PPO as ``cfg`` says; returns the final networks and the per-update history.

    ``on_update(row, actor, obs_rms)`` is called after every update with its log row; a true
    return value ends training there (after a checkpoint), e.g. once a quality bar is met.
    """
    torch.set_num_threads(resolve_threads(cfg.threads))
    use_bf16 = cfg.bf16 and native_bf16()  # emulated bf16 is slower than float32
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)

    # ---- environment and networks ---------------------------------------------------
    overrides = {"episode_s": cfg.episode_s} if cfg.episode_s > 0 else {}
    env = env_factory(cfg.variant, cfg.num_scenes, cfg.seed, **overrides)
    meta = env_meta(env)
    A, D, P, U = env.num_agents, env.obs_dim, env.priv_dim, env.act_dim
    high = np.asarray(meta["action_high"], dtype=np.float32)
    T = cfg.num_steps
    batch = T * A
    minibatch = max(1, batch // cfg.num_minibatches)
    num_updates = max(1, -(-cfg.steps // batch))  # ceil: train at least --steps

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    actor = Actor(D, U, cfg.hidden, cfg.layers, cfg.init_log_std)
    critic = Critic(P, cfg.hidden, cfg.layers)
    params = list(actor.parameters()) + list(critic.parameters())
    optim = torch.optim.Adam(params, lr=cfg.learning_rate, eps=1e-5)
    obs_rms, priv_rms, ret_rms = RunningMeanStd(D), RunningMeanStd(P), RunningMeanStd(1)

    start_update, global_step, wall_before = 0, 0, 0.0
    history: list[dict] = []
    notes: list[str] = []
    obs = env.reset(seed=cfg.seed)
    if cfg.resume:
        ck = load_checkpoint(run_dir)
        old_meta = ck["env_meta"]
        if (old_meta["variant"], old_meta["obs_dim"], old_meta["act_dim"]) != (
                meta["variant"], D, U):
            raise ValueError(f"{run_dir}: --resume of a {old_meta['variant']!r} run with "
                             f"--variant {cfg.variant!r}; use --init-from to change variants")
        actor.load_state_dict(ck["actor"])
        critic.load_state_dict(ck["critic"])
        optim.load_state_dict(ck["optim"])
        obs_rms.load_state_dict(ck["obs_rms"])
        priv_rms.load_state_dict(ck["priv_rms"])
        ret_rms.load_state_dict(ck["ret_rms"])
        gen.set_state(ck["torch_gen"])
        start_update, global_step = ck["update"], ck["global_step"]
        wall_before = ck.get("wall_s", 0.0)
        history = list(ck.get("history", []))
        notes.append(f"resumed at update {start_update}, step {global_step}")
        # The simulator's state is not checkpointed: start fresh episodes on a new seed.
        obs = env.reset(seed=cfg.seed + 1_000_003 * start_update)
        num_updates = max(num_updates, start_update)
    elif cfg.init_from:
        ck = load_checkpoint(cfg.init_from)
        notes += _init_from(ck, actor, critic, obs_rms, priv_rms, ret_rms, obs, meta)
        notes.append(f"initialised from {cfg.init_from}")
    priv = env.privileged()

    # Appended on resume, so the file lists every command that shaped this run.
    with open(run_dir / "command.txt", "a" if cfg.resume else "w") as f:
        f.write(" ".join(argv or sys.argv) + "\n")
    (run_dir / "config.json").write_text(json.dumps(
        {"train": cfg.to_dict(), "train_sha256": cfg.sha256(), "env": meta}, indent=2))
    writer = None
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))
    csv_path = run_dir / CSV_LOG
    csv_file = open(csv_path, "a" if cfg.resume and csv_path.exists() else "w", newline="")
    csv_writer = None
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=num_updates * batch, initial=global_step, unit="step",
                   unit_scale=True, dynamic_ncols=True, desc=f"{cfg.variant}")
    for n in notes:
        print(f"[train] {n}", file=sys.stderr)

    # ---- rollout storage ----------------------------------------------------------
    obs_buf = torch.zeros(T, A, D)
    priv_buf = torch.zeros(T, A, P)
    act_buf = torch.zeros(T, A, U)
    logp_buf = torch.zeros(T, A)
    rew_buf = torch.zeros(T, A)
    done_buf = torch.zeros(T, A)
    val_buf = torch.zeros(T, A)
    ret_acc = np.zeros(A)  # discounted return, for reward scaling
    ep_ret, ep_len = np.zeros(A), np.zeros(A, dtype=np.int64)
    recent_ret: deque[float] = deque(maxlen=200)
    recent_len: deque[int] = deque(maxlen=200)
    log_std_clip = (-5.0, 1.0)

    def norm_obs(x):
        return obs_rms.normalize(x, cfg.obs_clip) if cfg.norm_obs else x.astype(np.float32)

    def norm_priv(x):
        return priv_rms.normalize(x, cfg.obs_clip) if cfg.norm_obs else x.astype(np.float32)

    # SIGTERM / Ctrl-C: finish the current update, checkpoint, write the summary, return.
    stop_signal = {"hit": False}

    def _on_signal(signum, frame):
        stop_signal["hit"] = True

    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, _on_signal)

    t_start = time.monotonic()
    update = start_update
    for update in range(start_update + 1, num_updates + 1):
        t_upd = time.monotonic()
        if cfg.anneal_lr:
            optim.param_groups[0]["lr"] = cfg.learning_rate * (1.0 - (update - 1) / num_updates)
        raw_rew_sum = 0.0
        info_sums: dict[str, float] = {}
        info_counts: dict[str, int] = {}
        bootstrapped = 0
        # ---- rollout ----------------------------------------------------------------
        t_env = 0.0
        for t in range(T):
            if cfg.norm_obs:
                obs_rms.update(obs)
                priv_rms.update(priv)
            o = torch.from_numpy(norm_obs(obs))
            p = torch.from_numpy(norm_priv(priv))
            with torch.no_grad():
                # bf16 here too: at 256+ rows the two forward passes are most of the
                # rollout's own cost (2 ms of 3 per step in float32 on this machine).
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
                    mu = actor(o)
                    v = critic(p)
                mu, v = mu.float(), v.float()
                std = actor.log_std.clamp(*log_std_clip).exp()
                a = mu + std * torch.randn(mu.shape, generator=gen)
                logp = torch.distributions.Normal(mu, std).log_prob(a).sum(-1)
            env_act = np.clip(a.numpy(), -1.0, 1.0) * high
            t0 = time.monotonic()
            obs, r, term, trunc, info = env.step(env_act.astype(np.float32))
            t_env += time.monotonic() - t0
            r = np.asarray(r, dtype=np.float64)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool) & ~term
            done = term | trunc
            raw_rew_sum += float(r.mean())
            for k, val in _info_means(info, A, env.num_scenes).items():
                info_sums[k] = info_sums.get(k, 0.0) + val
                info_counts[k] = info_counts.get(k, 0) + 1
            ep_ret += r
            ep_len += 1
            if done.any():
                recent_ret.extend(ep_ret[done].tolist())
                recent_len.extend(ep_len[done].tolist())
                ep_ret[done] = 0.0
                ep_len[done] = 0
            if cfg.norm_reward:
                ret_acc = ret_acc * cfg.gamma + r
                ret_rms.update(ret_acc)
                r = np.clip(r / np.sqrt(ret_rms.var[0] + 1e-8), -cfg.reward_clip, cfg.reward_clip)
                ret_acc[done] = 0.0
            r_t = torch.from_numpy(r.astype(np.float32))
            if trunc.any():
                idx = np.flatnonzero(trunc)
                bootstrapped += idx.size
                fp = info.get("final_privileged")
                if fp is not None:
                    with torch.no_grad():
                        fv = critic(torch.from_numpy(norm_priv(np.asarray(fp)[idx])))
                else:
                    fv = v[idx]
                r_t[idx] += cfg.gamma * fv
            obs_buf[t], priv_buf[t], act_buf[t] = o, p, a
            logp_buf[t], val_buf[t], rew_buf[t] = logp, v, r_t
            done_buf[t] = torch.from_numpy(done.astype(np.float32))
            t0 = time.monotonic()
            priv = env.privileged()
            t_env += time.monotonic() - t0
        global_step += batch

        # ---- GAE --------------------------------------------------------------------
        with torch.no_grad():
            next_v = critic(torch.from_numpy(norm_priv(priv)))
            adv = compute_gae(rew_buf, val_buf, done_buf, next_v, cfg.gamma, cfg.gae_lambda)
            returns = adv + val_buf

        # ---- PPO epochs -------------------------------------------------------------
        b_obs, b_priv = obs_buf.reshape(batch, D), priv_buf.reshape(batch, P)
        b_act, b_logp = act_buf.reshape(batch, U), logp_buf.reshape(batch)
        b_adv, b_ret, b_val = adv.reshape(batch), returns.reshape(batch), val_buf.reshape(batch)
        clipfracs, approx_kl = [], torch.tensor(0.0)
        pg_loss = v_loss = entropy = torch.tensor(0.0)
        t_learn = time.monotonic()
        # bf16 autocast: the GEMMs run on the CPU's bf16 units (AMX here: ~4x faster than
        # float32 on this machine); weights, Adam state and the exported policy stay float32.
        amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16)
        # The rollout's log-probs came from the same bf16 arithmetic, so the first ratio is 1
        # up to kernel rounding.
        for _epoch in range(cfg.update_epochs):
            perm = torch.randperm(batch, generator=gen)
            for s in range(0, batch, minibatch):
                mb = perm[s:s + minibatch]
                with amp:
                    mu = actor(b_obs[mb])
                mu = mu.float()
                std = actor.log_std.clamp(*log_std_clip).exp().expand_as(mu)
                dist = torch.distributions.Normal(mu, std)
                new_logp = dist.log_prob(b_act[mb]).sum(-1)
                entropy = dist.entropy().sum(-1).mean()
                logratio = new_logp - b_logp[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean().item())
                mb_adv = b_adv[mb]
                if cfg.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(
                    -mb_adv * ratio,
                    -mb_adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef),
                ).mean()
                with amp:
                    new_v = critic(b_priv[mb])
                new_v = new_v.float()
                if cfg.clip_vloss:
                    v_unclipped = (new_v - b_ret[mb]) ** 2
                    v_clipped = b_val[mb] + torch.clamp(new_v - b_val[mb], -cfg.clip_coef,
                                                        cfg.clip_coef)
                    v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_ret[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((new_v - b_ret[mb]) ** 2).mean()
                loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
                optim.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                optim.step()
            if cfg.target_kl > 0 and approx_kl.item() > cfg.target_kl:
                break
        t_now = time.monotonic()

        # ---- logs -------------------------------------------------------------------
        var_y = b_ret.var().item()
        explained = float("nan") if var_y == 0 else 1 - (b_ret - b_val).var().item() / var_y
        wall = wall_before + (t_now - t_start)
        row = {
            "update": update,
            "global_step": global_step,
            "wall_s": round(wall, 3),
            "sps": round(batch / max(t_now - t_upd, 1e-9), 1),
            "env_s": round(t_env, 3),
            "learn_s": round(t_now - t_learn, 3),
            "reward": raw_rew_sum / T,
            "ep_return": float(np.mean(recent_ret)) if recent_ret else float("nan"),
            "ep_len": float(np.mean(recent_len)) if recent_len else float("nan"),
            "policy_loss": pg_loss.item(),
            "value_loss": v_loss.item(),
            "entropy": entropy.item(),
            "approx_kl": approx_kl.item(),
            "clipfrac": float(np.mean(clipfracs)) if clipfracs else 0.0,
            "explained_var": explained,
            "std": float(actor.log_std.detach().clamp(*log_std_clip).exp().mean()),
            "lr": optim.param_groups[0]["lr"],
            "bootstrapped": bootstrapped,
        }
        row.update({f"env_{k}": s / info_counts[k] for k, s in sorted(info_sums.items())})
        history.append(row)
        if csv_writer is None:
            csv_writer = csv.DictWriter(csv_file, fieldnames=list(row), extrasaction="ignore")
            if csv_file.tell() == 0:
                csv_writer.writeheader()
        csv_writer.writerow(row)
        csv_file.flush()
        if writer is not None:
            for k, val in row.items():
                if k not in ("update", "global_step"):
                    writer.add_scalar(f"train/{k}", val, global_step)
        if bar is not None:
            bar.update(batch)
            bar.set_postfix(reward=f"{row['reward']:.3f}", sps=f"{row['sps']:.0f}")
        stop = bool(on_update(row, actor, obs_rms)) if on_update is not None else False
        stop = stop or stop_signal["hit"]
        if update % cfg.checkpoint_every == 0 or update == num_updates or stop:
            _save(run_dir, cfg, meta, actor, critic, optim, obs_rms, priv_rms, ret_rms, gen,
                  update, global_step, wall, history)
        if stop:
            break

    for sig, h in old_handlers.items():
        signal.signal(sig, h)
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    csv_file.close()
    wall = wall_before + (time.monotonic() - t_start)
    if update == start_update:  # nothing to do (resumed a finished run)
        _save(run_dir, cfg, meta, actor, critic, optim, obs_rms, priv_rms, ret_rms, gen,
              update, global_step, wall, history)
    trained = global_step - (history[0]["global_step"] - batch if history else 0)
    sps = trained / max(wall, 1e-9)
    summary = {
        "variant": cfg.variant, "steps": global_step, "updates": update,
        "wall_s": round(wall, 1), "agent_steps_per_s": round(sps, 1),
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                   f"{os.cpu_count()} CPU cores, torch threads {torch.get_num_threads()}, "
                   f"{'bf16' if use_bf16 else 'float32'} matrix products",
        "command": " ".join(argv or sys.argv),
        "commands": (run_dir / "command.txt").read_text().splitlines(),
        "train_sha256": cfg.sha256(), "env_config_sha256": meta["env_config_sha256"],
        "stopped_early": bool(stop_signal["hit"]) or update < num_updates,
        "final": history[-1] if history else {},
    }
    (run_dir / SUMMARY).write_text(json.dumps(summary, indent=2))
    plot_learning_curve(history, run_dir / CURVE_PNG, title=f"aircap {cfg.variant}")
    return TrainResult(run_dir, global_step, update, wall, sps, history, actor, critic)


def _save(run_dir, cfg, meta, actor, critic, optim, obs_rms, priv_rms, ret_rms, gen, update,
          global_step, wall, history):
    ck = {
        "format": 1,
        "train_config": cfg.to_dict(),
        "train_sha256": cfg.sha256(),
        "env_meta": meta,
        "actor": actor.state_dict(),
        "critic": critic.state_dict(),
        "optim": optim.state_dict(),
        "obs_rms": obs_rms.state_dict(),
        "priv_rms": priv_rms.state_dict(),
        "ret_rms": ret_rms.state_dict(),
        "torch_gen": gen.get_state(),
        "update": update,
        "global_step": global_step,
        "wall_s": wall,
        "history": history,
    }
    tmp = run_dir / (CHECKPOINT + ".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, run_dir / CHECKPOINT)  # atomic: a crash never leaves half a checkpoint


def plot_learning_curve(history: list[dict], path, title: str = "") -> None:
    """Reward, visibility and MoCap error (when the env reports them) against agent-steps."""
    if not history:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([h["global_step"] for h in history])
    panels = [("reward", ["reward"])]
    vis = [k for k in ("env_partly_visible", "env_fully_visible") if k in history[-1]]
    if vis:
        panels.append(("share of steps", vis))
    if "env_mpe_m" in history[-1]:
        panels.append(("MPE (m)", ["env_mpe_m"]))
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.6 * len(panels)), squeeze=False,
                             sharex=True)
    for ax, (ylabel, keys) in zip(axes[:, 0], panels):
        for k in keys:
            ax.plot(steps, [h.get(k, np.nan) for h in history],
                    label=k.replace("env_", "").replace("_", " "))
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("agent-steps (stochastic training policy)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
