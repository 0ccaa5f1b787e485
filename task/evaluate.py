"""Evaluation of a policy on the task model (paper section IV-A).

:func:`evaluate` flies a policy (any callable ``obs (B, obs_dim) float32 -> actions``: an
ONNX policy through :class:`OnnxPolicy`, or a baseline from ``aircap.task.baselines``) for
R runs over recorded person trajectories, all runs batched as the scenes of one
environment, and returns the per-step metric arrays (R, T, ...) and their summary
(``aircap.task.metrics``). By default every run replays the paper-style 120 s evaluation
trajectory (``person.evaluation_trajectory``) with its own drone start and MoCap noise;
``trajectory="heldout"`` gives run r the r-th held-out trajectory instead (seeds training
never uses). Static-person variants (2.1/2.2) keep their standing person, for the same
duration.

:func:`resolve_method` turns a method name (``orbit``, ``frontal``, or a policy file) into
(policy, EnvConfig), so a campaign over several methods is a loop over it.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np

from aircap.task import person as person_mod
from aircap.task.baselines import BASELINES, make_baseline
from aircap.task.env import BatchedMocapEnv
from aircap.task.metrics import MetricsRecorder, summarize
from aircap.task.variants import EnvConfig, make_config


@dataclass
class EvalResult:
    method: str
    variant: str
    runs: int
    seed: int
    arrays: dict  # name -> (R, T, ...) arrays, see aircap.task.metrics
    summary: dict

    def to_json(self) -> dict:
        d = {"method": self.method, "variant": self.variant, "runs": self.runs,
             "seed": self.seed}
        d.update({k: _clean(v) for k, v in self.summary.items()})
        return d


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


def _trajectories(trajectory, runs: int, person=None):
    if trajectory is None or trajectory == "eval-120s" or isinstance(trajectory, str) and \
            trajectory in person_mod.EVALUATION_TRAJECTORIES:
        return person_mod.evaluation_trajectory(trajectory or "eval-120s")
    if trajectory == "heldout":
        # drawn from the variant's person (the Tello variants' walks slower than the
        # reference; every other moving-person variant uses the reference config)
        return person_mod.heldout_trajectories(runs, cfg=person)
    if isinstance(trajectory, person_mod.PersonTrajectory):
        return trajectory
    if isinstance(trajectory, list | tuple):
        return list(trajectory)
    raise ValueError(f"unknown trajectory {trajectory!r}: use 'eval-120s', 'heldout' or "
                     "PersonTrajectory object(s)")


def evaluate(policy, cfg: EnvConfig, runs: int = 20, seed: int = 0, trajectory=None,
             method: str | None = None, max_steps: int | None = None) -> EvalResult:
    """Run ``policy`` for ``runs`` runs; see the module docstring."""
    if not isinstance(cfg, EnvConfig):
        raise ValueError("evaluate needs an EnvConfig")
    if not (isinstance(runs, int) and runs >= 1):
        raise ValueError(f"runs must be an int >= 1, got {runs!r}")
    trajs = _trajectories(trajectory, runs, cfg.person)
    t0 = trajs if isinstance(trajs, person_mod.PersonTrajectory) else trajs[0]
    duration = t0.duration_s
    cfg = dataclasses.replace(cfg, episode_s=duration, crash_terminates=False)
    if cfg.person.static:
        env = BatchedMocapEnv(cfg, runs, seed, metrics=True)
    else:
        env = BatchedMocapEnv(cfg, runs, seed, person_trajectory=trajs, metrics=True)
    steps = env.episode_steps if max_steps is None else min(env.episode_steps, int(max_steps))
    rec = MetricsRecorder(runs, steps, cfg.num_drones)
    obs = env.reset()
    for _ in range(steps):
        act = np.asarray(policy(obs), dtype=np.float32)
        obs, _, _, _, info = env.step(act)
        rec.record(info["metrics"])
    arrays = rec.result()
    name = method or getattr(policy, "name", type(policy).__name__)
    summary = summarize(arrays)
    summary["bad_actions"] = int(env.bad_actions)
    return EvalResult(method=name, variant=cfg.variant, runs=runs, seed=seed, arrays=arrays,
                      summary=summary)


class OnnxPolicy:
    """An exported policy file: ONNX model + ``aircap.*`` metadata (PolicyMetadata).

    Deterministic actions (the mean); one intra-op thread, as on the drone.
    """

    def __init__(self, path: str):
        import onnx
        import onnxruntime as ort

        from aircap.core.contracts import ACTION_OUTPUT_NAME, OBS_INPUT_NAME, PolicyMetadata

        if not os.path.isfile(path):
            raise ValueError(f"policy file {path!r} does not exist")
        try:
            model = onnx.load(path, load_external_data=False)
        except Exception as e:
            raise ValueError(f"policy file {path!r} is not an ONNX model: {e}") from None
        props = {p.key: p.value for p in model.metadata_props}
        try:
            self.metadata = PolicyMetadata.from_props(props)
        except ValueError as e:
            raise ValueError(f"policy file {path!r}: {e}") from None
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(path, sess_options=so,
                                            providers=["CPUExecutionProvider"])
        self._in = OBS_INPUT_NAME
        self._out = ACTION_OUTPUT_NAME
        names = [i.name for i in self.session.get_inputs()]
        if self._in not in names:
            raise ValueError(f"policy file {path!r}: no input named {self._in!r} (has {names})")
        self.path = path
        self.name = os.path.basename(path)

    def __call__(self, obs):
        return self.session.run([self._out], {self._in: np.asarray(obs, dtype=np.float32)})[0]


def resolve_method(method: str, variant: str | None = None):
    """(policy, EnvConfig) for ``orbit`` / ``frontal`` (variant default 1.4) or a policy file
    (its metadata names the variant; ``variant`` overrides it, e.g. a larger team)."""
    if method in BASELINES:
        cfg = make_config(variant or "1.4")
        return make_baseline(method, cfg), cfg
    pol = OnnxPolicy(method)
    meta = pol.metadata
    v = variant or meta.variant
    cfg = make_config(v)
    if cfg.observation.dim != meta.observation.dim or cfg.action.dim != meta.action.dim:
        raise ValueError(
            f"policy file {method!r} was trained for variant {meta.variant!r} "
            f"(obs {meta.observation.dim}, act {meta.action.dim}); variant {v!r} has obs "
            f"{cfg.observation.dim}, act {cfg.action.dim}"
        )
    if meta.config_sha256 != cfg.sha256() and variant is None:
        # Same layout, different constants: evaluate anyway but say so in the result.
        pol.name += " (config differs)"
    return pol, cfg
