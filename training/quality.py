"""Quality bars of the shipped policies and the evaluation that checks them.

The evaluation is ``aircap.task.evaluate.evaluate`` (the code behind ``aircap eval``): R
held-out person trajectories of 120 s (seeds training never uses), every run a scene of one
batched env, deterministic actions. Bars (issue 3):

- 1.2, 1.3, 1.4 (and tello-1): the person at least partly in view in >= 99 % of steps;
- 2.3 (and tello-2): in view of at least one drone >= 99 %, median MPE <= half of 1.4's,
  no two drones ever closer than 1 m;
- 1.1: worse median MPE than 1.4 (the paper's finding, reported, not a bar to pass).
"""

from __future__ import annotations

import numpy as np

VISIBLE_BAR = 0.99
MIN_SEPARATION_M = 1.0
MPE_RATIO_BAR = 0.5


def torch_policy(actor, obs_mean, obs_std, action_high, obs_clip: float):
    """numpy obs -> numpy action, the deployed (deterministic) policy in torch."""
    import torch

    from aircap.training.networks import DeployedPolicy

    pol = DeployedPolicy(actor, obs_mean, obs_std, action_high, obs_clip).eval()

    def run(obs):
        with torch.no_grad():
            return pol(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy()

    return run


def checkpoint_policy(ck: dict):
    from aircap.training.export import deployed_arrays

    actor, mean, std, high, clip = deployed_arrays(ck)
    return torch_policy(actor, mean, std, high, clip)


def evaluate_variant(policy, variant: str, runs: int = 20, seed: int = 0,
                     duration_s: float | None = None) -> dict:
    """Summary of ``policy`` (callable or 'orbit'/'frontal') on ``variant``, held-out runs."""
    from aircap.task import person as person_mod
    from aircap.task.baselines import BASELINES, make_baseline
    from aircap.task.evaluate import evaluate
    from aircap.task.variants import make_config

    cfg = make_config(variant)
    name = policy if isinstance(policy, str) else "policy"
    if isinstance(policy, str) and policy in BASELINES:
        policy = make_baseline(policy, cfg)
    traj = "heldout"
    if duration_s is not None:
        traj = person_mod.heldout_trajectories(runs, duration_s=duration_s, cfg=cfg.person)
    res = evaluate(policy, cfg, runs=runs, seed=seed, trajectory=traj, method=name)
    return res.summary


def check_bars(variant: str, summary: dict, mpe_ref_1_4: float | None = None) -> dict:
    """{bar name: (measured, target, passed)} for the variant's bars."""
    out = {}
    vis = summary["visible_any"]
    if variant in ("1.2", "1.3", "1.4", "tello-1"):
        out["visible >= 99 %"] = (vis, VISIBLE_BAR, vis >= VISIBLE_BAR)
    if variant in ("2.3", "tello-2"):
        out["visible (any drone) >= 99 %"] = (vis, VISIBLE_BAR, vis >= VISIBLE_BAR)
        sep = summary.get("min_separation_m")
        out["min separation > 1 m"] = (sep, MIN_SEPARATION_M,
                                       sep is not None and sep > MIN_SEPARATION_M)
        if mpe_ref_1_4 is not None and variant == "2.3":
            lim = MPE_RATIO_BAR * mpe_ref_1_4
            m = summary["mpe_median_m"]
            out["median MPE <= half of 1.4's"] = (m, lim, bool(np.isfinite(m) and m <= lim))
    return out


def bars_met(bars: dict) -> bool:
    return all(ok for _, _, ok in bars.values())
