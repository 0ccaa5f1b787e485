#!/usr/bin/env bash
# The recorded commands that produced the shipped policies, in shipping priority order.
# Each trains with `aircap train`, then exports with `aircap export --card`, which evaluates
# the exported file on 20 held-out 120 s trajectories beside the orbit and frontal
# baselines and writes policies/NAME.md (+ .png learning curve, .eval.json figures).
#
#   nohup bash policies/train_all.sh > runs/train_all.log 2>&1 &
#   bash policies/train_all.sh 2.3 tello-1     # only these
#
# 1.4 is trained first (it seeds 2.3, 2.4 with --init-from); tello-2 starts from tello-1.
# Then (what the shipped files are): train_stage2.sh (2.3 fine-tuned on 120 s episodes),
# train_long.sh tello-2 runs/tello-2 (likewise; then twice more from the previous stage:
# train_long.sh tello-2 runs/tello-2-long 1500000 runs/tello-2-long2 3, and
# train_long.sh tello-2 runs/tello-2-long2 1500000 runs/tello-2-long3 4 with
# NOTES="$TELLO2_NOTE" below), train_static.sh 2.2 2.1 (from 2.3). These
# runs used the float32 PPO update; from 2.2/2.1's fine-tunes on, bf16 autocast (default).
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate

# Step budgets are set by today's CPU (2 cores shared with 7 other jobs), not by
# convergence: see each model card for where the curve stood.
declare -A ARGS=(
  [1.4]="--steps 3000000"
  [2.3]="--steps 1500000 --init-from runs/1.4"
  [tello-1]="--steps 1000000 --no-bf16"
  [tello-2]="--steps 1500000 --init-from runs/tello-1 --no-bf16"
  [1.1]="--steps 500000"
  [1.2]="--steps 500000"
  [1.3]="--steps 500000"
  [2.4]="--steps 700000 --init-from runs/1.4"
  [2.2]="--steps 500000"
  [2.1]="--steps 500000"
)
TELLO_NOTE="Trained for the Tello as aircap flies it (task/variants.py TELLO_ACTION, TELLO_DYNAMICS, TELLO_PERSON): |vx|, |vy|, |vz| <= 1 m/s (rc share 100 = tello.max_speed_m_s; SDK 2.0 speed is 10-100 cm/s) and yaw rate <= 1.5 rad/s (the rc scale is 100 deg/s, the default [safety] max_yaw_rate_rad_s of 1.5 rad/s binds first), so the flight app's pre-flight limit check accepts it on a default Tello; dynamics tau 0.3 s, 3 m/s^2 horizontal, 2 m/s^2 vertical (assumed: Ryze publishes none); the person walks |N(0.6, 0.3)| m/s clipped to 0.2-0.8 m/s to goals in +-8 m (the reference person, up to 3 m/s, outruns a 1 m/s drone), and the held-out evaluation trajectories are drawn from that person, so the figures are not comparable with the earlier 5 m/s Tello policies."
TELLO2_NOTE="Four stages. (1) \`bash policies/train_all.sh tello-2\` (1.5 M steps from tello-1 on the variant's 30 s episodes): in view 100 %, but its drones met late in the 120 s evaluation (min separation 0.02 m, 5 of 20 runs inside the 0.5 m crash distance), states the 30 s episodes never showed it. (2) \`bash policies/train_long.sh tello-2 runs/tello-2\` (120 s episodes, seed 2): one run of 20 still met (0.17 m). (3) \`bash policies/train_long.sh tello-2 runs/tello-2-long 1500000 runs/tello-2-long2 3\`: 0.97 m. (4) the command above, from stage 3. --episode-s 120 changes the env config hash in the metadata; the task is the same. $TELLO_NOTE"
declare -A NOTES=(
  [tello-1]="$TELLO_NOTE"
  [1.4]="Trained by \`aircap train --variant 1.4 --steps 3000000 --seed 1 --out runs/v1.4-a --no-progress\` (runs/1.4 links to runs/v1.4-a). It was stopped at update 60 (1,966,080 agent-steps, two thirds of its 3 M learning-rate schedule) to leave CPU time for the other variants; the visibility bar was already met in training at about 0.4 M steps. The command above (a --resume with --steps equal to the checkpoint) only wrote the run summary: it trained nothing more."
)
ORDER=(1.4 2.3 tello-1 tello-2 1.1 1.2 1.3 2.4 2.2 2.1)
[ $# -gt 0 ] && ORDER=("$@")

for v in "${ORDER[@]}"; do
  if [ ! -f "runs/$v/summary.json" ]; then
    # shellcheck disable=SC2086
    # --threads 1: the 2 cores are oversubscribed today; two OpenMP threads then stall on
    # each other at every barrier.
    aircap train --variant "$v" --seed 1 --out "runs/$v" --no-progress --threads 1 ${ARGS[$v]}
  fi
  aircap export "runs/$v" --out "policies/$v.onnx" --card --notes "${NOTES[$v]:-}"
done
