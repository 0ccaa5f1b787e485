"""Arguments of a training run: one frozen dataclass whose field docstrings are ``--help``.

CleanRL style (vwxyzjn/cleanrl ``ppo_continuous_action.py``): every knob of a run is a field
here, the defaults are the reference hyper-parameters (AirCapRL code, stable-baselines 2
PPO2 defaults: gamma 0.99, lambda 0.95, 128 steps, 4 minibatches, 4 epochs, lr 2.5e-4,
clip 0.2, entropy 0.01, vf 0.5, max grad norm 0.5), and the ``aircap train`` parser is
generated from the fields, so the help text cannot drift from the code.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import inspect
import json
import math
from dataclasses import MISSING, asdict, dataclass, fields


@dataclass(frozen=True)
class TrainConfig:
    variant: str = "1.4"
    """task variant (aircap.task.env.VARIANTS: 1.1..1.4, 2.1..2.4, tello-1, tello-2)"""
    steps: int = 3_000_000
    """total agent-steps to train for (every drone's step counts: parameter sharing)"""
    seed: int = 1
    """seed of the environment, the network initialisation and the action sampling"""
    out: str = "runs/default"
    """run folder: checkpoints, CSV/TensorBoard logs, learning curve"""
    episode_s: float = 0.0
    """training episode length in seconds (0 = the variant's own, 30 s); evaluation flies
    120 s, so a fine-tune at 120 s shows the policy the late-episode states it meets there"""
    num_scenes: int = 256
    """scenes simulated side by side; agents = scenes x drones. 256 scenes x 128 steps =
    32,768 agent-steps per update (65,536 with two drones): the batched simulator's cost
    per step is mostly fixed Python overhead, so wide batches make it cheap per agent, and
    minibatches of 8,192+ samples keep torch's CPU matmuls efficient"""
    num_steps: int = 128
    """rollout length per agent between updates (reference: 128)"""
    num_minibatches: int = 4
    """minibatches per epoch (reference: 4)"""
    update_epochs: int = 4
    """passes over each rollout (reference: 4)"""
    learning_rate: float = 2.5e-4
    """Adam learning rate (reference: 2.5e-4)"""
    anneal_lr: bool = True
    """linearly anneal the learning rate to 0 over the run"""
    gamma: float = 0.99
    """discount (reference: 0.99)"""
    gae_lambda: float = 0.95
    """GAE lambda (reference: 0.95)"""
    clip_coef: float = 0.2
    """PPO ratio clip (reference: 0.2)"""
    clip_vloss: bool = True
    """clip the value loss around the old values (CleanRL default)"""
    ent_coef: float = 0.01
    """entropy bonus (reference: 0.01)"""
    vf_coef: float = 0.5
    """value-loss weight (reference: 0.5)"""
    max_grad_norm: float = 0.5
    """gradient norm clip (reference: 0.5)"""
    target_kl: float = 0.0
    """stop an update's epochs early when the approximate KL exceeds this (0 = never)"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    norm_obs: bool = True
    """running mean/var normalisation of the actor observation and the privileged state"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (VecNormalize style)"""
    obs_clip: float = 10.0
    """clip normalised observations to +-this (also inside the exported ONNX graph)"""
    reward_clip: float = 10.0
    """clip scaled rewards to +-this"""
    hidden: int = 256
    """units per hidden layer, actor and critic (reference: 256)"""
    layers: int = 2
    """hidden layers, actor and critic (reference: 2)"""
    init_log_std: float = -0.5
    """initial log-std of the Gaussian in normalised action units (std 0.61: a std of 1
    would saturate most actions at the [-1, 1] limits)"""
    bf16: bool = True
    """bfloat16 autocast for the matrix products (about 4x faster on AMX units; same toy
    learning curve to 3 decimals) where the CPU has native bf16 (AMX / AVX512-BF16); on other
    CPUs it is off whatever this says (emulated bf16 is 4-10x slower than float32, see
    ppo.native_bf16); weights, optimiser and the export stay float32. --no-bf16 turns it off
    everywhere (float32 results, comparable across machines)"""
    threads: int = 0
    """torch CPU threads (0 = the cores the load average leaves free, at least 1: two
    threads on a busy 2-core machine ran 10x slower than one)"""
    checkpoint_every: int = 10
    """write checkpoint.pt every this many updates (and at the end)"""
    init_from: str = ""
    """run folder or checkpoint to fine-tune from (e.g. 2.3 from a 1-drone run); observation
    columns both layouts share are copied, new ones start at zero weight"""
    resume: bool = False
    """continue the run in --out from its checkpoint.pt"""
    tensorboard: bool = True
    """write TensorBoard event files to OUT/tb"""
    progress: bool = True
    """show a progress bar with reward and steps/s"""

    def __post_init__(self):
        pos_int = ("steps", "num_scenes", "num_steps", "num_minibatches", "update_epochs",
                   "hidden", "layers", "checkpoint_every")
        for name in pos_int:
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"TrainConfig.{name} must be an int >= 1, got {v!r}")
        if not (isinstance(self.threads, int) and self.threads >= 0):
            raise ValueError("TrainConfig.threads must be an int >= 0 (0 = automatic)")
        pos_float = ("learning_rate", "clip_coef", "max_grad_norm", "obs_clip", "reward_clip")
        for name in pos_float:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TrainConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"TrainConfig.{name} must be in [0, 1], got {v!r}")
        for name in ("ent_coef", "vf_coef", "target_kl"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TrainConfig.{name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.episode_s) and self.episode_s >= 0):
            raise ValueError("TrainConfig.episode_s must be >= 0 (0 = the variant's length)")
        if not math.isfinite(self.init_log_std):
            raise ValueError("TrainConfig.init_log_std must be finite")
        if not self.out:
            raise ValueError("TrainConfig.out must name a folder")

    def to_dict(self) -> dict:
        return asdict(self)

    def sha256(self) -> str:
        """Hash of everything that shapes the learned policy (not paths, logging or threads)."""
        skip = {"out", "threads", "checkpoint_every", "resume", "tensorboard", "progress"}
        d = {k: v for k, v in self.to_dict().items() if k not in skip}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"training config: unknown keys {sorted(unknown)}")
        return cls(**d)


def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string literal after each field) of a dataclass."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for a, b in zip(body, body[1:]):
        if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls=TrainConfig) -> None:
    """One ``--kebab-case`` option per field; help text from the field's docstring."""
    docs = field_docs(cls)
    for f in fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not MISSING else None
        help_ = f"{docs.get(f.name, '')} (default: {default!r})".replace("%", "%%")
        if f.type in ("bool", bool):
            parser.add_argument(flag, dest=f.name, default=default,
                                action=argparse.BooleanOptionalAction, help=help_)
        else:
            typ = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            parser.add_argument(flag, dest=f.name, type=typ, default=default, help=help_)


def config_from_args(args: argparse.Namespace, cls=TrainConfig):
    return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})
