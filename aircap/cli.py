"""The ``aircap`` command.

Each subcommand lives in the package that owns it, as a module with
``add_arguments(parser)`` and ``run(args) -> int``. Only the chosen command's module is
imported, so ``aircap fly`` never pays for (or depends on) torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("aircap.flight.cmd_demo", "SITL + two drones flying the shipped 2.3 policy, then a summary"),
    "fly": ("aircap.flight.cmd_fly", "fly one drone (or a swarm config) with an ONNX policy"),
    "plot": ("aircap.flight.cmd_plot", "draw flight logs as PNG"),
    "identify": ("aircap.flight.cmd_identify", "a vehicle's velocity response from flight logs"),
    "sitl": ("aircap.sim_sitl.cmd_sitl", "simulated PX4-like and Tello-like vehicles on loopback"),
    "policy": ("aircap.runtime.cmd_policy", "check, swap, shadow or promote ONNX policies"),
    "train": ("aircap.training.cmd_train", "train a policy with PPO (needs the train extra)"),
    "export": ("aircap.training.cmd_export", "export a training run to one ONNX file"),
    "eval": ("aircap.evaluation.cmd_eval", "evaluate methods on held-out trajectories"),
}

# aircap bench NAME -> module
BENCHES: dict[str, tuple[str, str]] = {
    "env": ("aircap.task.bench", "task-model simulator throughput"),
    "mocap": ("aircap.task.mocap", "MoCap model cost per call"),
    "safety": ("aircap.safety.bench", "adversarial closed-loop safety episodes and filter cost"),
    "runtime": ("aircap.runtime.bench", "policy inference, tick cost and swap storm"),
    "sitl": ("aircap.sim_sitl.bench", "SITL real-time factor"),
    "fly": ("aircap.flight.bench", "flight loop jitter and CPU per drone"),
    "detect": ("aircap.detectors.bench", "detector and estimator latency"),
    "train": ("aircap.training.bench", "end-to-end PPO throughput"),
}


def _usage(table: dict[str, tuple[str, str]], prog: str) -> str:
    width = max(len(k) for k in table)
    lines = [f"usage: {prog} COMMAND [options]", "", "commands:"]
    lines += [f"  {k.ljust(width)}  {h}" for k, (_, h) in table.items()]
    return "\n".join(lines)


def _dispatch(table, argv, prog) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(table, prog))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in table:
        print(f"{prog}: unknown command {name!r}\n\n{_usage(table, prog)}", file=sys.stderr)
        return 2
    modname, help_ = table[name]
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        print(f"{prog} {name}: not available ({e}); {help_}", file=sys.stderr)
        return 3
    parser = argparse.ArgumentParser(prog=f"{prog} {name}", description=help_)
    mod.add_arguments(parser)
    args = parser.parse_args(rest)
    return int(mod.run(args) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        return _dispatch(BENCHES, argv[1:], "aircap bench")
    if argv and argv[0] == "--version":
        from aircap import __version__

        print(__version__)
        return 0
    table = dict(COMMANDS)
    table["bench"] = ("", "benchmarks: " + ", ".join(BENCHES))
    if argv and argv[0] == "bench":  # pragma: no cover - handled above
        return 2
    if argv and argv[0] not in COMMANDS and argv[0] not in ("-h", "--help"):
        print(f"aircap: unknown command {argv[0]!r}\n\n{_usage(table, 'aircap')}", file=sys.stderr)
        return 2
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(table, "aircap"))
        return 0 if argv else 2
    return _dispatch(COMMANDS, argv, "aircap")
