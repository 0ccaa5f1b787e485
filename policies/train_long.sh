#!/usr/bin/env bash
# 120 s-episode fine-tune of a two-drone policy (see train_stage2.sh for why), generalised:
#   bash policies/train_long.sh tello-2 runs/tello-2
#   bash policies/train_long.sh tello-2 runs/tello-2-long 1500000 runs/tello-2-long2 3
# (args: variant, run to start from, steps, output run folder, seed.)
# --no-bf16: float32 PPO update (no AMX/AVX512-BF16 on the machine that made tello-2).
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
v="$1"; base="$2"; steps="${3:-1500000}"; out="${4:-runs/$v-long}"; seed="${5:-2}"
if [ ! -f "$out/summary.json" ]; then
  aircap train --variant "$v" --episode-s 120 --num-scenes 64 --steps "$steps" --seed "$seed" \
    --init-from "$base" --out "$out" --no-progress --threads 1 --no-bf16
fi
aircap export "$out" --out "policies/$v.onnx" --card --notes "${NOTES:-}"
