#!/usr/bin/env bash
# The point-cloud rows (README, "DP3: manual crop against the Seeker filter"): DP3 on clouds of
# the training demos' depth, cropped to the authors' workspace cube, with and without the frozen
# Seeker's box as a filter; trained on the same demos, then closed-loop success over EPISODES
# test episodes x SEEDS seed groups (seeds from 100 000), the Seeker running live on the
# agentview for the filtered row.
#
#   SOURCE=data/authors/Stack_train.hdf5 FEATURES=data/authors/Stack_train.features \
#     SEEKER=runs/ablation-full/iters EPISODES=10 SEEDS=3 scripts/dp3_table.sh
#   TASK=NutAssemblySquare SOURCE=data/authors/NutAssemblySquare_train.hdf5 ... scripts/dp3_table.sh
#
# SOURCE is a collected robomimic file (`seeker sim collect`, with its states and seeds); depth
# is added by re-rendering it (`seeker sim rerender --keep-table --depth`), unless it already has
# depth. SEEKER is a frozen Seeker of the task, FEATURES its token cache of SOURCE (else the
# frames are embedded here with WEIGHTS). Every step resumes or is kept once written (delete an
# output to redo it).
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-Stack}
SOURCE=${SOURCE:-data/authors/${TASK}_train.hdf5}
FEATURES=${FEATURES:-}
SEEKER=${SEEKER:-runs/demo}
ROWS=${ROWS:-"dp3_crop dp3_seeker"}
EPISODES=${EPISODES:-50}
SEEDS=${SEEDS:-1}
WORKERS=${WORKERS:-2}
STEPS=${STEPS:-}
W=${WEIGHTS:-weights/efficientnet-lite0.safetensors}
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
S=target/release/seeker
D=data/dp3
P="$D/${TASK}_train"
OUT=runs/dp3/$TASK
mkdir -p "$D" "$OUT"
[ -x "$S" ] || cargo build --release --locked -p seeker-cli

if $S inspect "$SOURCE" | grep -q agentview_depth; then
  [ -e "${P}_depth.hdf5" ] || ln "$SOURCE" "${P}_depth.hdf5"
else
  [ -f "${P}_depth.hdf5" ] || $S sim rerender --dataset "$SOURCE" --out "${P}_depth.hdf5" --keep-table --depth --workers "$WORKERS"
fi
[ -f "$P.points_crop.hdf5" ] || $S pointcloud --dataset "${P}_depth.hdf5" --out "$P.points_crop.hdf5"
case " $ROWS " in *" dp3_seeker "*)
  if [ ! -f "$P.seeker.rois.hdf5" ]; then
    if [ -n "$FEATURES" ]; then
      $S extract --checkpoint "$SEEKER" --dataset "$SOURCE" --features "$FEATURES" --out "$P.seeker.rois.hdf5"
    else
      $S extract --checkpoint "$SEEKER" --dataset "$SOURCE" --weights "$W" --out "$P.seeker.rois.hdf5"
    fi
  fi
  [ -f "$P.points_seeker.hdf5" ] || $S pointcloud --dataset "${P}_depth.hdf5" \
    --rois "$P.seeker.rois.hdf5" --out "$P.points_seeker.hdf5" ;;
esac

RUNS=()
for row in $ROWS; do
  cfg="$OUT/$row.toml"
  sed -e "s|data/dp3/Stack_|$D/${TASK}_|g" -e "s|runs/dp3/Stack/|$OUT/|" "configs/policy/$row.toml" > "$cfg"
  run="$OUT/$row"
  if [ -f "$run/latest" ]; then resume=--resume; else resume=; fi
  $S policy train --config "$cfg" $resume ${STEPS:+--steps "$STEPS"}
  eval_json="$run/eval_$TASK.json"
  if [ ! -f "$eval_json" ]; then
    seeker_arg=(); [ "$row" = dp3_seeker ] && seeker_arg=(--seeker "$SEEKER" --weights "$W")
    $S policy eval --run "$run" --task "$TASK" --episodes "$EPISODES" --seeds "$SEEDS" \
      --workers "$WORKERS" "${seeker_arg[@]}" --out "$eval_json"
  fi
  RUNS+=("$run")
done
$S policy table --runs "${RUNS[@]}" --task "$TASK" | tee "$OUT/table.md"
