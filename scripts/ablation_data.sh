#!/usr/bin/env bash
# The data scripts/ablation.sh trains on: Stack and NutAssemblySquare demos from the scripted
# experts (with actions_abs, the absolute actions the authors train on), held-out demos from
# seed 900 000, and their EfficientNet-Lite0 feature caches. Every step resumes.
#
#   DATA=data/authors EPISODES=100 TEST_EPISODES=20 scripts/ablation_data.sh   # the issue's scale
#   DATA=data/abl EPISODES=24 TEST_EPISODES=6 scripts/ablation_data.sh         # the scaled run
#   TASKS=Stack DEPTH=1 scripts/ablation_data.sh     # one task, with depth (DP3 and the
#                                                    # background table read the same file)
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data/authors}; EPISODES=${EPISODES:-100}; TEST_EPISODES=${TEST_EPISODES:-20}
S=target/release/seeker; W=weights/efficientnet-lite0.safetensors
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
TASKS=${TASKS:-"Stack NutAssemblySquare"}
for t in $TASKS; do case $t in Stack|NutAssemblySquare) ;; *)
  echo "ablation_data.sh: TASKS: unknown task '$t' (expected Stack or NutAssemblySquare)" >&2; exit 2;; esac; done
D=(); [ -z "${DEPTH:-}" ] || D=(--depth)
mkdir -p "$DATA"
for task in $TASKS; do
  $S sim collect --task $task --episodes "$EPISODES" --out "$DATA/${task}_train.hdf5" --workers 2 --seed 0 "${D[@]}"
  $S sim collect --task $task --episodes "$TEST_EPISODES" --out "$DATA/${task}_test.hdf5" --workers 2 --seed 900000
done
for task in $TASKS; do
  $S features --dataset "$DATA/${task}_train.hdf5" --weights $W --out "$DATA/${task}_train.features" --augment 3
  $S features --dataset "$DATA/${task}_test.hdf5" --weights $W --out "$DATA/${task}_test.features" --augment 0
done
