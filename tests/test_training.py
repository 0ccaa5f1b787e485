"""PPO trainer: determinism, learning, resume, fine-tune across team sizes, logs, CLI.

Runs on the stand-in env (aircap.training.toy_env) with the batched env's API, for seconds.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from aircap.training import ppo  # noqa: E402
from aircap.training.config import TrainConfig, field_docs  # noqa: E402
from aircap.training.networks import Actor, RunningMeanStd, widen_first_layer  # noqa: E402
from aircap.training.toy_env import make_toy_env  # noqa: E402

pytestmark = pytest.mark.train


def small(tmp_path, name="run", **kw) -> TrainConfig:
    base = dict(variant="toy-1", steps=2 * 16 * 32, num_scenes=16, num_steps=32, seed=3,
                out=str(tmp_path / name), tensorboard=False, progress=False, threads=1,
                checkpoint_every=1)
    base.update(kw)
    return TrainConfig(**base)


def actor_params(res) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in res.actor.parameters()]


# ------------------------------------------------------------------------- config
@pytest.mark.parametrize("bad", [dict(steps=0), dict(num_minibatches=0), dict(gamma=1.5),
                                 dict(learning_rate=-1.0), dict(ent_coef=float("nan")),
                                 dict(threads=-1), dict(out=""), dict(episode_s=-1.0)])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        TrainConfig(**bad)


def test_reference_defaults_and_help_from_docstrings():
    c = TrainConfig()
    assert (c.gamma, c.gae_lambda, c.num_steps, c.num_minibatches, c.update_epochs) == (
        0.99, 0.95, 128, 4, 4)
    assert (c.learning_rate, c.clip_coef, c.ent_coef, c.vf_coef, c.max_grad_norm) == (
        2.5e-4, 0.2, 0.01, 0.5, 0.5)
    assert (c.hidden, c.layers) == (256, 2)
    docs = field_docs(TrainConfig)
    assert "reference: 0.99" in docs["gamma"]
    assert set(docs) == set(c.to_dict())  # every field documented


def test_config_hash_ignores_paths_but_not_hyperparameters():
    a = TrainConfig(out="runs/a")
    assert a.sha256() == TrainConfig(out="runs/b", threads=1).sha256()
    assert a.sha256() != TrainConfig(out="runs/a", learning_rate=1e-4).sha256()


# ------------------------------------------------------------------------- pieces
@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(10, 40), min_size=1, max_size=5), st.integers(0, 2**31 - 1))
def test_running_mean_std_matches_numpy(sizes, seed):
    rng = np.random.default_rng(seed)
    batches = [rng.normal(3.0, 2.0, (n, 3)) for n in sizes]
    rms = RunningMeanStd(3)
    for b in batches:
        rms.update(b)
    allx = np.concatenate(batches)
    np.testing.assert_allclose(rms.mean, allx.mean(0), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(rms.var, allx.var(0), rtol=1e-3, atol=1e-3)


def test_gae_matches_plain_reference():
    g = torch.Generator().manual_seed(0)
    T, A, gamma, lam = 7, 3, 0.9, 0.8
    rew, val = torch.rand(T, A, generator=g), torch.rand(T, A, generator=g)
    done = (torch.rand(T, A, generator=g) < 0.3).float()
    nv = torch.rand(A, generator=g)
    adv = ppo.compute_gae(rew, val, done, nv, gamma, lam)
    for a in range(A):  # plain scalar loop: sum of discounted TD errors up to episode end
        for t in range(T):
            tot, disc = 0.0, 1.0
            for k in range(t, T):
                nxt = nv[a] if k == T - 1 else val[k + 1, a]
                d = rew[k, a] + gamma * nxt * (1 - done[k, a]) - val[k, a]
                tot += disc * d
                if done[k, a]:
                    break
                disc *= gamma * lam
            assert abs(adv[t, a].item() - float(tot)) < 1e-5


def test_widen_first_layer_keeps_shared_columns_and_zeros_new():
    w = torch.arange(6.0).reshape(2, 3)
    w2 = widen_first_layer(w, 5)
    assert torch.equal(w2[:, :3], w) and torch.all(w2[:, 3:] == 0)


# ------------------------------------------------------------------------- training
def test_same_seed_same_first_updates(tmp_path):
    a = ppo.train(small(tmp_path, "a"), make_toy_env)
    b = ppo.train(small(tmp_path, "b"), make_toy_env)
    c = ppo.train(small(tmp_path, "c", seed=4), make_toy_env)
    for pa, pb in zip(actor_params(a), actor_params(b)):
        np.testing.assert_array_equal(pa, pb)
    keys = ("reward", "policy_loss", "value_loss", "approx_kl")
    assert [[h[k] for k in keys] for h in a.history] == [[h[k] for k in keys] for h in b.history]
    assert any(not np.array_equal(pa, pc) for pa, pc in zip(actor_params(a), actor_params(c)))


def test_learns_toy_task_and_writes_logs(tmp_path):
    # 1 thread: seconds even on a loaded machine (two OpenMP threads on
    # an oversubscribed 2-core box can stall for minutes).
    cfg = small(tmp_path, "learn", steps=45 * 64 * 64, num_scenes=64, num_steps=64,
                checkpoint_every=100, tensorboard=True, threads=1)
    res = ppo.train(cfg, make_toy_env)
    first = np.mean([h["reward"] for h in res.history[:3]])
    last = np.mean([h["reward"] for h in res.history[-3:]])
    assert last > first + 0.1, (first, last)
    assert any(h["bootstrapped"] > 0 for h in res.history)  # truncations were bootstrapped
    run = tmp_path / "learn"
    rows = list(csv.DictReader(open(run / ppo.CSV_LOG)))
    assert len(rows) == res.updates and float(rows[-1]["global_step"]) == res.global_step
    assert (run / ppo.CURVE_PNG).stat().st_size > 1000
    assert any((run / "tb").iterdir())
    summary = json.loads((run / ppo.SUMMARY).read_text())
    assert summary["steps"] == res.global_step and summary["agent_steps_per_s"] > 0
    assert (run / ppo.CHECKPOINT).exists()  # written at the end despite checkpoint_every


def test_resume_continues_from_checkpoint(tmp_path):
    first = ppo.train(small(tmp_path, "r"), make_toy_env)
    ck = ppo.load_checkpoint(tmp_path / "r")
    assert ck["update"] == 2 and ck["global_step"] == first.global_step
    res = ppo.train(small(tmp_path, "r", steps=4 * 16 * 32, resume=True), make_toy_env)
    assert res.updates == 4 and res.global_step == 4 * 16 * 32
    assert [h["update"] for h in res.history] == [1, 2, 3, 4]
    rows = list(csv.DictReader(open(tmp_path / "r" / ppo.CSV_LOG)))
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4]
    ck2 = ppo.load_checkpoint(tmp_path / "r")
    assert ck2["obs_rms"]["count"] > ck["obs_rms"]["count"]  # statistics carried on
    summary = json.loads((tmp_path / "r" / ppo.SUMMARY).read_text())
    assert len(summary["commands"]) == 2  # the first command and the resume
    with pytest.raises(ValueError, match="--init-from"):
        ppo.train(small(tmp_path, "r", variant="toy-2", resume=True), make_toy_env)


def test_init_from_one_drone_run_acts_the_same_on_two_drone_layout(tmp_path):
    ppo.train(small(tmp_path, "one"), make_toy_env)
    ck = ppo.load_checkpoint(tmp_path / "one")
    env2 = make_toy_env("toy-2", 4, 0)
    obs2 = env2.reset(seed=0)
    actor = Actor(env2.obs_dim, env2.act_dim)
    from aircap.training.networks import Critic

    critic = Critic(env2.priv_dim)
    rms = [RunningMeanStd(env2.obs_dim), RunningMeanStd(env2.priv_dim), RunningMeanStd(1)]
    notes = ppo._init_from(ck, actor, critic, *rms, obs2, ppo.env_meta(env2))
    assert any("8 columns matched by name, 5 new at zero" in n for n in notes)
    assert any("critic" in n for n in notes)  # privileged layouts differ: fresh critic
    old = Actor(ck["env_meta"]["obs_dim"], ck["env_meta"]["act_dim"])
    old.load_state_dict(ck["actor"])
    rng = np.random.default_rng(0)
    x2 = torch.as_tensor(rng.normal(size=(50, env2.obs_dim)).astype(np.float32))
    with torch.no_grad():
        torch.testing.assert_close(actor(x2), old(x2[:, :old.mean[0].in_features]))
    np.testing.assert_array_equal(rms[0].mean[:8], ck["obs_rms"]["mean"])
    # and the whole pipeline runs with --init-from
    res = ppo.train(small(tmp_path, "two", variant="toy-2", init_from=str(tmp_path / "one")),
                    make_toy_env)
    assert res.updates == 1 and res.global_step == 16 * 2 * 32  # 32 agents x 32 steps


def test_cli_train_and_bad_arguments(tmp_path, capsys):
    from aircap.cli import main

    out = tmp_path / "cli"
    rc = main(["train", "--toy", "--variant", "toy-1", "--steps", "512", "--num-scenes", "8",
               "--num-steps", "32", "--out", str(out), "--no-tensorboard", "--no-progress",
               "--threads", "1"])
    assert rc == 0 and (out / ppo.CHECKPOINT).exists()
    assert "aircap train" in (out / "command.txt").read_text()
    assert main(["train", "--toy", "--steps", "0", "--out", str(out)]) == 2
    assert "steps" in capsys.readouterr().err


def test_on_update_can_stop_early_with_checkpoint_and_summary(tmp_path):
    cfg = small(tmp_path, "stop", steps=10 * 16 * 32, checkpoint_every=100)
    res = ppo.train(cfg, make_toy_env, on_update=lambda row, actor, rms: row["update"] >= 2)
    assert res.updates == 2 and len(res.history) == 2
    assert ppo.load_checkpoint(tmp_path / "stop")["update"] == 2
    summary = json.loads((tmp_path / "stop" / ppo.SUMMARY).read_text())
    assert summary["stopped_early"] is True and summary["steps"] == res.global_step


def test_obs_column_map_matches_fields_by_name_across_layouts():
    def meta(k, vel):
        return {"observation": {"num_drones": k, "include_velocity": vel}}

    # 2.3-like (13: pos, vel, yaw, neighbour) -> 2.2-like (10: pos, yaw, neighbour)
    pairs = ppo.obs_column_map(meta(2, True), meta(2, False))
    assert pairs == [(0, 0), (1, 1), (2, 2), (3, 6), (4, 7), (5, 8), (6, 9), (7, 10),
                     (8, 11), (9, 12)]
    # 1-drone -> 2-drone: the prefix, neighbour columns new
    assert ppo.obs_column_map(meta(1, True), meta(2, True)) == [(i, i) for i in range(8)]


def test_bf16_only_where_the_cpu_has_it(tmp_path, monkeypatch):
    assert isinstance(ppo.native_bf16(), bool)
    used = []
    real = torch.autocast

    def spy(*a, **kw):
        used.append(bool(kw.get("enabled", True)))
        return real(*a, **kw)

    monkeypatch.setattr(ppo.torch, "autocast", spy)
    for native, want in ((False, "float32"), (True, "bf16")):
        used.clear()
        monkeypatch.setattr(ppo, "native_bf16", lambda n=native: n)
        res = ppo.train(small(tmp_path, f"n{native}", steps=16 * 32), make_toy_env)
        summary = json.loads((res.run_dir / ppo.SUMMARY).read_text())
        assert f"{want} matrix products" in summary["machine"]
        assert used and all(u is native for u in used)
    # --no-bf16 turns it off even where the CPU has it
    used.clear()
    res = ppo.train(small(tmp_path, "off", steps=16 * 32, bf16=False), make_toy_env)
    assert "float32 matrix products" in json.loads((res.run_dir / ppo.SUMMARY).read_text())[
        "machine"]
    assert used and not any(used)
