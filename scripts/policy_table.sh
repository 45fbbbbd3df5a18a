#!/usr/bin/env bash
# The policy table (README, "Policy success"): the rows of the paper's Table 1 on our simulator.
#   collect TRAIN_EP Stack demos -> Seeker ROIs of every frame (a frozen Seeker, $SEEKER) and the
#   oracle's -> policy caches of every view the rows need -> train each row -> closed-loop
#   success over EPISODES test episodes x SEEDS seed groups (seeds from 100 000) -> the table.
#
#   scripts/policy_table.sh                     every row, the README's sizes
#   ROWS="diffpo seeker" EPISODES=10 scripts/policy_table.sh
#   ROWS="diffpo mirroraug" scripts/policy_table.sh   # MirrorAug: flipped caches, absolute actions
#   RVT2=runs/rvt2 ROWS="rvt2_crop" scripts/policy_table.sh   # RVT2-Crop: boxes of `seeker rvt2`
#   ROWS="seeker_guided rvt2_guided" BACKGROUND=shuffled scripts/policy_table.sh
#       # the guided-overlay rows, evaluated on unseen table textures (eval_Stack_shuffled.json)
#   SEEKER=runs/full SOURCE=data/full/Stack_train.hdf5 scripts/policy_table.sh
#   SOURCE=data/authors/Stack_train.hdf5 FEATURES=data/authors/Stack_train.features \
#     RVT2=runs/baselines/rvt2 ROWS="rvt2_crop mirroraug" scripts/policy_table.sh
#   TRAIN_SET=tex25 ROWS="diffpo mirroraug rvt2_guided seeker_guided" BACKGROUND=shuffled \
#     scripts/policy_table.sh
#       # the background table's second column: every row trained on the demos re-rendered with
#       # 25 table textures (4 demos each; `seeker sim rerender`), runs in runs/policy_tex25/
#   TASK=NutAssemblySquare SEEKER=runs/square/norm SOURCE=data/authors/NutAssemblySquare_train.hdf5 \
#     scripts/policy_table.sh    # another task: its configs and runs in runs/policy/NutAssemblySquare/
#
# Every step resumes: collection adds missing demos, caches extend, training continues from
# its latest checkpoint, an evaluation already written is kept (delete its JSON to redo it).
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-Stack}             # configs/policy/*.toml name Stack's files; another task's are
                                # rewritten into its runs folder (runs/policy/NutAssemblySquare/)
case $TASK in Stack|NutAssemblySquare) ;; *)
  echo "policy_table.sh: TASK is Stack or NutAssemblySquare, not $TASK" >&2; exit 2 ;; esac
TRAIN_EP=${TRAIN_EP:-100}
EPISODES=${EPISODES:-50}
SEEDS=${SEEDS:-1}
VIEWS=${VIEWS:-2}               # training draws per frame in the policy caches
SEEKER=${SEEKER:-runs/demo}     # the frozen Seeker whose boxes the Seeker rows use
RVT2=${RVT2:-runs/rvt2}         # the RVT2 run whose boxes the RVT2-Crop row uses
FEATURES=${FEATURES:-}          # an existing Seeker cache of the training demos for RVT2 to read
ROWS=${ROWS:-"diffpo seeker oracle film_only lowres_crop"}
BACKGROUND=${BACKGROUND:-original}  # original | shuffled: the table under evaluation
WORKERS=${WORKERS:-2}
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
S=target/release/seeker
W=weights/efficientnet-lite0.safetensors
D=data/policy
P="$D/${TASK}_train"
TRAIN_SET=${TRAIN_SET:-}       # tex25: train on the texture re-render of the demos
RUNS=runs/policy${TRAIN_SET:+_$TRAIN_SET}
[ "$TASK" = Stack ] || RUNS="$RUNS/$TASK"
mkdir -p "$D" "$RUNS"
[ -x "$S" ] || cargo build --release --locked -p seeker-cli
NEEDS_SEEKER=""; for r in $ROWS; do case $r in seeker|seeker_guided|film_only|lowres_crop) NEEDS_SEEKER=1 ;; esac; done
if [ -n "$NEEDS_SEEKER" ] && [ ! -f "$SEEKER/latest" ] && [ ! -f "$SEEKER/meta.json" ]; then
  echo "no Seeker checkpoint at $SEEKER: run scripts/demo.sh first, or set SEEKER=RUN" >&2
  exit 2
fi

# A collection made elsewhere with the same seeds (scripts/demo.sh --full) is linked, not redone.
if [ -n "${SOURCE:-}" ] && [ -f "$SOURCE" ] && [ ! -e "$P.hdf5" ]; then ln "$SOURCE" "$P.hdf5"; fi
# A linked collection made with depth (DP3's, `sim collect --depth`) is extended with depth too.
DEPTH=(); [ -f "$P.hdf5" ] && $S inspect "$P.hdf5" | grep "obs/agentview_depth " >/dev/null && DEPTH=(--depth)
$S sim collect --task $TASK --episodes "$TRAIN_EP" --out "$P.hdf5" --workers "$WORKERS" --seed 0 "${DEPTH[@]}"
if [ -n "$TRAIN_SET" ]; then
  case $TRAIN_SET in tex25) ;; *) echo "TRAIN_SET is tex25 or empty, not $TRAIN_SET" >&2; exit 2 ;; esac
  [ -f "${P}_$TRAIN_SET.hdf5" ] || $S sim rerender --dataset "$P.hdf5" --out "${P}_$TRAIN_SET.hdf5" \
    --table-texture-every 4 --workers "$WORKERS"
  P="${P}_$TRAIN_SET"; FEATURES=""   # the re-render's own ROIs, caches and tokens
fi
[ -z "$NEEDS_SEEKER" ] || [ -f "$P.seeker.rois.hdf5" ] || $S extract --checkpoint "$SEEKER" --dataset "$P.hdf5" --weights $W \
  --out "$P.seeker.rois.hdf5"
[ -f "$P.oracle.rois.hdf5" ] || $S roi oracle --dataset "$P.hdf5" --out "$P.oracle.rois.hdf5"
$S roi stages --dataset "$P.hdf5"
case " $ROWS " in *" rvt2_crop "*|*" rvt2_guided "*)
  # RVT2 reads a Seeker cache (the centre view is enough) and the joint velocities.
  $S inspect "$P.hdf5" | grep -q robot0_joint_vel || $S sim annotate --dataset "$P.hdf5"
  if [ -z "$FEATURES" ]; then FEATURES="$P.features"
    $S features --dataset "$P.hdf5" --augment 0 --weights $W --out "$FEATURES"; fi
  [ -f "$P.rvt2.rois.hdf5" ] || $S rvt2 extract --run "$RVT2" --dataset "$P.hdf5" \
    --features "$FEATURES" --out "$P.rvt2.rois.hdf5" ;;
esac

cache() { # out camera view [rois | --flip] [guiding rois]
  local extra=(); case "${4:-}" in "") ;; --flip) extra=(--flip) ;; *) extra=(--rois "$4") ;; esac
  [ -z "${5:-}" ] || extra+=(--guided-rois "$5")
  $S features --dataset "$P.hdf5" --camera "$2" --view "$3" "${extra[@]}" --augment "$VIEWS" \
    --weights $W --out "$1"
}
cache "$P.eye_in_hand" robot0_eye_in_hand whole
for row in $ROWS; do
  case $row in
    diffpo|film_only) cache "$P.agentview_whole" agentview whole ;;
    seeker) cache "$P.agentview_seeker" agentview crop "$P.seeker.rois.hdf5" ;;
    lowres_crop) cache "$P.agentview_lowres" agentview low-res-crop "$P.seeker.rois.hdf5" ;;
    oracle) cache "$P.agentview_oracle" agentview crop "$P.oracle.rois.hdf5" ;;
    rvt2_crop) cache "$P.agentview_rvt2" agentview crop "$P.rvt2.rois.hdf5" ;;
    seeker_guided) cache "$P.agentview_seeker_guided" agentview crop "$P.seeker.rois.hdf5" \
      "$P.seeker.rois.hdf5" ;;
    rvt2_guided) cache "$P.agentview_rvt2_guided" agentview crop "$P.rvt2.rois.hdf5" \
      "$P.rvt2.rois.hdf5" ;;
    mirroraug) cache "$P.agentview_whole" agentview whole
      cache "$P.agentview_whole_flip" agentview whole --flip
      cache "$P.eye_in_hand_flip" robot0_eye_in_hand whole --flip ;;
    *) echo "unknown row $row" >&2; exit 2 ;;
  esac
done

for row in $ROWS; do
  RUN=$RUNS/$row
  CFG=configs/policy/$row.toml
  if [ -n "$TRAIN_SET" ] || [ "$TASK" != Stack ]; then  # the shipped row on this task's files
    CFG="$RUNS/$row.toml"
    sed -e "s|data/policy/Stack_train\.|$P.|g" -e "s|runs/policy/|$RUNS/|" "configs/policy/$row.toml" > "$CFG"
  fi
  RESUME=""; [ -f "$RUN/latest" ] && RESUME="--resume"
  $S policy train --config "$CFG" $RESUME --quiet
  OUT="$RUN/eval_${TASK}.json"; [ "$BACKGROUND" = original ] || OUT="$RUN/eval_${TASK}_$BACKGROUND.json"
  SEEKER_ARG=(); case $row in seeker|seeker_guided|film_only|lowres_crop) SEEKER_ARG=(--seeker "$SEEKER") ;;
    rvt2_crop|rvt2_guided) SEEKER_ARG=(--rvt2 "$RVT2") ;; esac
  [ -f "$OUT" ] || $S policy eval --run "$RUN" --task $TASK --episodes "$EPISODES" --seeds "$SEEDS" \
    --workers "$WORKERS" "${SEEKER_ARG[@]}" --background "$BACKGROUND" --out "$OUT"
done
$S policy table --runs $(for r in $ROWS; do echo -n "$RUNS/$r "; done) --task $TASK \
  --background "$BACKGROUND"
