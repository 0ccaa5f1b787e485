"""``aircap bench env``: task-model simulator throughput (agent-steps per second).

For N in {1, 64, 1024, 4096} scenes and K in {1, 2} drones, steps a BatchedMocapEnv with
random actions and the *full* reward of the team size: K = 1 is network 1.4 (centering +
weighted SPIN, i.e. the single-view MoCap model on every drone); K = 2 is network 2.3
(centering + continuous collision + multi-view MoCap model) with the DLT triangulation
term of network 2.1 added, so the 2-D detector model and the triangulation run too.
Each cell runs for about ``--seconds`` after a warm-up step (numba kernels are compiled
once and cached). Auto-resets are included.

Actions (``--actions``): ``random`` (default) draws uniform random actions before timing;
``orbit`` flies the orbit baseline (aircap.task.baselines), which keeps the person in
view, with only ``env.step`` timed (the policy runs between the timed calls). The MoCap
model draws noise only for views whose detector sees the person (aircap.task.mocap,
_seed_view), so its cost depends on how many do: random actions lose the person after a
few seconds, a trained policy (and the orbit) keeps it in view. Each row therefore
reports ``partly_visible_share``, the share of drone-steps with the person at least
partly in the image over the timed steps; quote it with the figure.

    aircap bench env [--json] [--seconds 1.0] [--scenes 1,64,1024,4096] [--drones 1,2]
                     [--reward full|geometry] [--actions random|orbit]

Before timing, a two-scene batch runs every kernel once, the reset path's too (numba
loads a kernel from its cache at its first call in a process). The host's speed drifts
(up to ~1.7x within seconds on the development VM): each row's ``reference_ms`` times a
fixed kernel just before the cell, so that runs can be compared.

``--json`` prints ``{"results": [{"scenes": N, "drones": K, "agent_steps_per_s": X,
"reference_ms": R, ...}], ...}``;
``agent_steps_per_cpu_s`` divides by this process's CPU time instead of wall time, the
figure to compare on a shared machine (wall time counts the waits for a core).
"""

from __future__ import annotations

import json
import time


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per cell")
    parser.add_argument("--scenes", default="1,64,1024,4096", help="comma-separated N values")
    parser.add_argument("--drones", default="1,2", help="comma-separated K values")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reward", choices=("full", "geometry"), default="full",
                        help="full (default): the MoCap model included; geometry: centering "
                             "and collision terms only (the environment without the MoCap "
                             "model, for a breakdown)")
    parser.add_argument("--actions", choices=("random", "orbit"), default="random",
                        help="random (default): uniform random actions; orbit: the orbit "
                             "baseline, which keeps the person in view (only env.step is "
                             "timed)")


def bench_config(k: int, reward: str = "full"):
    """The full-reward configuration benchmarked for a team of k drones."""
    from aircap.task.variants import RewardConfig, make_config

    if reward == "geometry":
        if k == 1:
            return make_config("1.1")
        return make_config("2.3", num_drones=k, rewards=RewardConfig(
            terms=(("centering", 1.0), ("continuous_collision", 1.0), ("collision", 1.0))))
    if k == 1:
        return make_config("1.4")
    base = make_config("2.3", num_drones=k)
    terms = base.rewards.terms + (("triangulation", 0.5),)
    return make_config("2.3", num_drones=k,
                       rewards=RewardConfig(terms=terms, concol_potential=base.rewards.concol_potential))


def measure(n: int, k: int, seconds: float = 1.0, seed: int = 0, max_steps: int = 100_000,
            reward: str = "full", actions: str = "random") -> dict:
    """Time env.step for n scenes x k drones; returns one result row."""
    import numpy as np

    from aircap.task.env import BatchedMocapEnv

    cfg = bench_config(k, reward)
    env = BatchedMocapEnv(cfg, n, seed)
    policy = None
    if actions == "orbit":
        from aircap.task.baselines import make_baseline

        policy = make_baseline("orbit", cfg)
    elif actions != "random":
        raise ValueError(f"actions must be 'random' or 'orbit', not {actions!r}")
    rng = np.random.default_rng(seed)
    pool = [rng.uniform(-1.0, 1.0, (env.num_agents, env.act_dim)) * cfg.action.high
            for _ in range(8)]
    _warm_up(cfg, seed)
    ref = reference_ms()  # the host's speed just before this cell
    obs = env.reset()
    act = pool[0] if policy is None else policy(obs)
    env.step(act)  # warm-up of this batch
    steps = 0
    visible = 0.0
    dt = 0.0
    cpu = 0.0
    deadline = time.perf_counter() + seconds
    while steps < max_steps:
        act = pool[steps % len(pool)] if policy is None else policy(obs)
        c0 = time.process_time()
        t0 = time.perf_counter()
        obs, _, _, _, info = env.step(act)
        t1 = time.perf_counter()
        cpu += time.process_time() - c0
        dt += t1 - t0
        visible += float(info["metrics"]["partly_visible"].mean())
        steps += 1
        if steps >= 3 and t1 >= deadline:
            break
    cpu = max(cpu, 1e-9)
    return {
        "scenes": n,
        "drones": k,
        "agent_steps_per_s": env.num_agents * steps / dt,
        # CPU time of this process: the figure to compare on a shared, loaded machine.
        "agent_steps_per_cpu_s": env.num_agents * steps / cpu,
        "step_ms": 1e3 * dt / steps,
        "steps": steps,
        "partly_visible_share": visible / steps,
        "reference_ms": ref,
        "actions": actions,
        "reward_terms": list(cfg.rewards.names),
    }


def _warm_up(cfg, seed: int) -> None:
    """Every kernel of a step, the reset path's too, run once on a two-scene batch: numba
    compiles a kernel, or loads it from its cache, at its first call in a process, ~10-50
    ms each; without this, the first reset inside the timed window paid for those."""
    import numpy as np

    from aircap.task.env import BatchedMocapEnv

    env = BatchedMocapEnv(cfg, 2, seed)
    env.reset()
    a = np.zeros((env.num_agents, env.act_dim))
    env.step(a)
    env.steps[0] = env.episode_steps - 1  # scene 0 ends: the reset path, final vectors
    env.step(a)


def reference_ms(reps: int = 5) -> float:
    """This host's speed now: the best of ``reps`` timings of a fixed kernel (2^20
    standard normals from the MoCap model's generator, ~2 ms on an idle core here). The
    host's speed drifts (up to ~1.8x within minutes on the development VM): compare
    agent-steps/s between runs only together with this figure."""
    import numpy as np

    from aircap.task import mocap

    rng = np.random.Generator(np.random.SFC64(0))
    mocap._std_normal(rng, (1024,))  # (compiled or loaded from the cache: untimed)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        mocap._std_normal(rng, (1 << 20,))
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def run_bench(scenes=(1, 64, 1024, 4096), drones=(1, 2), seconds=1.0, seed=0,
              reward="full", actions="random") -> dict:
    results = [measure(n, k, seconds, seed, reward=reward, actions=actions)
               for k in drones for n in scenes]
    return {"results": results, "reward": reward, "actions": actions}


def run(args) -> int:
    scenes = [int(x) for x in args.scenes.split(",") if x]
    drones = [int(x) for x in args.drones.split(",") if x]
    if not scenes or not drones or min(scenes) < 1 or min(drones) < 1 or args.seconds <= 0:
        print("aircap bench env: scenes and drones must be >= 1, --seconds > 0")
        return 2
    t0 = time.perf_counter()
    out = run_bench(scenes, drones, args.seconds, args.seed, args.reward, args.actions)
    out["wall_s"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{'scenes':>7} {'drones':>6} {'agent-steps/s':>14} {'per CPU-s':>12} "
          f"{'step ms':>9} {'in view':>8} {'ref ms':>7}  reward")
    for r in out["results"]:
        print(f"{r['scenes']:>7} {r['drones']:>6} {r['agent_steps_per_s']:>14,.0f} "
              f"{r['agent_steps_per_cpu_s']:>12,.0f} {r['step_ms']:>9.3f} "
              f"{r['partly_visible_share']:>8.0%} {r['reference_ms']:>7.2f}  "
              f"{' + '.join(r['reward_terms'])}")
    print(f"(one process, numba kernels on one core; {out['actions']} actions; in view: "
          f"drone-steps with the person at least partly in the image; wall "
          f"{out['wall_s']:.1f} s)")
    print("(ref ms: this host's speed just before the cell, the best of 5 timings of a fixed "
          "kernel; ~2.2 ms on an idle core of the development VM, up to ~3.6 ms in its slow "
          "phases: compare runs with it)")
    return 0
