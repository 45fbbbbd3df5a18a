#!/usr/bin/env bash
# The background table (issue: "The ROI beyond cropping") for one task, end to end:
#   the task's demos with depth and held-out demos, their feature caches
#     (scripts/ablation_data.sh)
#   -> a single-task Seeker, frozen (the `norm` recipe; scripts/ablation.sh)
#   -> RVT2-Crop's heat-map predictor on the same caches (scripts/baselines.sh)
#   -> the rows Random Overlay (diffpo), MirrorAug, RVT2-guided and Seeker-guided, trained on
#      the original demos and on their 25-texture re-render (TRAIN_SET=tex25), each evaluated
#      on unseen table textures and on the original table (scripts/policy_table.sh)
#
#   TASK=NutAssemblySquare scripts/background_table.sh
#   TASK=Stack SEEKER_STEPS=8000 scripts/background_table.sh
#   TASK=Stack COLUMNS=original scripts/background_table.sh   # the original-demos column only
#   SEEKER=RUN ...    # another frozen Seeker (default: runs/stack/norm or runs/square/norm,
#                     # trained here for SEEKER_STEPS if absent)
#
# Every step resumes or is skipped when its output exists, so the script can be started again
# after an interruption, in another session on the same machine.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-NutAssemblySquare}
case $TASK in Stack|NutAssemblySquare) ;; *)
  echo "background_table.sh: TASK is Stack or NutAssemblySquare, not $TASK" >&2; exit 2 ;; esac
DATA=${DATA:-data/authors}
SEEKER_STEPS=${SEEKER_STEPS:-8000}
COLUMNS=${COLUMNS:-"original tex25"}
for c in $COLUMNS; do case $c in original|tex25) ;; *)
  echo "background_table.sh: COLUMNS holds original and tex25, not $c" >&2; exit 2 ;; esac; done
ROWS=${ROWS:-"diffpo mirroraug rvt2_guided seeker_guided"}
EPISODES=${EPISODES:-10}; SEEDS=${SEEDS:-3}; WORKERS=${WORKERS:-2}
case $TASK in Stack) short=stack ;; NutAssemblySquare) short=square ;; esac
RVT2=runs/$short/baselines/rvt2
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
[ -x target/release/seeker ] || cargo build --release --locked -p seeker-cli

# EPISODES is the evaluation's here; the collection's sizes are passed explicitly.
EPISODES=${TRAIN_EP:-100} TEST_EPISODES=20 TASKS=$TASK DEPTH=1 DATA=$DATA scripts/ablation_data.sh
if [ -z "${SEEKER:-}" ]; then  # a given SEEKER is used as it is
  SEEKER=runs/$short/norm
  # ablation.sh skips what is done, its held-out ROIs included (RVT2's comparison reads them).
  DATA=$DATA TASKS=$TASK STEPS=$SEEKER_STEPS OUT=runs/$short ROWS=norm scripts/ablation.sh
elif [ ! -f "$SEEKER/${TASK}_test.rois.hdf5" ]; then
  echo "background_table.sh: $SEEKER/${TASK}_test.rois.hdf5 is missing: RVT2 is scored against" \
    "the Seeker's held-out ROIs (seeker extract --checkpoint $SEEKER --dataset $DATA/${TASK}_test.hdf5)" >&2
  exit 2
fi
case " $ROWS " in *" rvt2_guided "*|*" rvt2_crop "*)
  DATA=$DATA REF=$SEEKER TASKS=$TASK OUT=$(dirname "$RVT2") RVT2_STEPS=500 RVT2_BATCH=32 \
    PARTS=rvt2 scripts/baselines.sh ;;
esac
for column in $COLUMNS; do
  train_set=(-u TRAIN_SET); [ "$column" = original ] || train_set=(TRAIN_SET=$column)
  for bg in shuffled original; do
    env "${train_set[@]}" TASK=$TASK SEEKER=$SEEKER RVT2=$RVT2 SOURCE=$DATA/${TASK}_train.hdf5 \
      FEATURES=$DATA/${TASK}_train.features ROWS="$ROWS" BACKGROUND=$bg EPISODES=$EPISODES \
      SEEDS=$SEEDS WORKERS=$WORKERS scripts/policy_table.sh
  done
done
