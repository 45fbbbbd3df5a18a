#!/usr/bin/env bash
# The main job, end to end, on an embedded default:
#   set up -> collect a small multi-task dataset in the simulator (Stack and NutAssemblySquare,
#   scripted experts, 240x240, ground-truth boxes) -> cache EfficientNet-Lite0 tokens with
#   Random Overlay views -> train one multi-task Seeker through the action loss alone ->
#   extract the ROI of every frame of held-out demos -> evaluate them against the oracle boxes
#   -> train a Seeker-crop policy (box FiLM) and a DiffPo policy on the Stack demos and run a few
#   closed-loop episodes of each -> write an HTML report with the pictures, success rates and
#   videos (runs/demo/report/index.html; nothing is opened).
#
#   scripts/demo.sh          small run (minutes on 2 cores once set up and built; 1 500 steps)
#   scripts/demo.sh --full   the README's reported quality run (configs/quality-long.toml): 100
#                            training + 20 held-out demos per task, 8 000 steps with trimming
#                            from 6 000 (about 2.5 hours on 2 cores, half of it collection),
#                            then the policy table (scripts/policy_table.sh, many hours;
#                            resumable: rerun to continue)
set -euo pipefail
cd "$(dirname "$0")/.."
FULL=0
[ "${1:-}" = "--full" ] && FULL=1
scripts/setup.sh
cargo build --release --locked -p seeker-cli
export SEEKER_PYTHON="$PWD/.venv/bin/python"
S=target/release/seeker
W=weights/efficientnet-lite0.safetensors
if [ $FULL = 1 ]; then
  D=data/full; RUN=runs/full; TRAIN_EP=100; TEST_EP=20; STEPS=8000; AUG=3
  TRIM="tau_steps = 3000
weight = 0.2
ramp_steps = 500
min_box_cells = 4
stop_below_cells = 16"
else
  D=data/demo; RUN=runs/demo; TRAIN_EP=8; TEST_EP=2; STEPS=1500; AUG=2
  POLICY_STEPS=${POLICY_STEPS:-800}; POLICY_EPISODES=${POLICY_EPISODES:-3}
  # Trimming stays off in the small run: 16 demos and 1 500 steps are too few for the fine
  # branch to localise before 2τ (docs/decisions.md).
  TRIM="tau_steps = 0"
fi
mkdir -p "$D" "$RUN"
for task in Stack NutAssemblySquare; do
  $S sim collect --task $task --episodes $TRAIN_EP --out "$D/${task}_train.hdf5" --workers 2 --seed 0
  $S sim collect --task $task --episodes $TEST_EP --out "$D/${task}_test.hdf5" --workers 2 --seed 900000
  $S features --dataset "$D/${task}_train.hdf5" --camera agentview --backbone efficientnet-lite0 \
    --weights $W --out "$D/${task}_train.features" --augment $AUG
  $S features --dataset "$D/${task}_test.hdf5" --camera agentview --backbone efficientnet-lite0 \
    --weights $W --out "$D/${task}_test.features" --augment 0
done
$S inspect "$D/Stack_train.hdf5"
# The experiment: the paper's readout; a small U-Net head and a higher learning rate so that
# attention emerges within the step budget of a CPU (see README, "ROI quality").
cat > "$RUN/experiment.toml" <<EOF
run_dir = "$RUN"
[[datasets]]
path = "$D/Stack_train.hdf5"
features = "$D/Stack_train.features"
task = "stack the red cube on the green cube"
[[datasets]]
path = "$D/NutAssemblySquare_train.hdf5"
features = "$D/NutAssemblySquare_train.features"
task = "put the square nut on the square peg"
[model]
down_dims = [64, 128]
[optim]
lr = 3e-4
warmup_steps = 300
[schedule]
steps = $STEPS
checkpoint_every = 250
[trim]
$TRIM
EOF
RESUME=""; [ -f "$RUN/latest" ] && RESUME="--resume"
$S train --config "$RUN/experiment.toml" $RESUME
mkdir -p "$RUN/report"
for task in Stack NutAssemblySquare; do
  $S extract --checkpoint "$RUN" --dataset "$D/${task}_test.hdf5" --features "$D/${task}_test.features" \
    --out "$RUN/${task}_test.rois.hdf5" --overwrite
  $S eval-roi --dataset "$D/${task}_test.hdf5" --rois "$RUN/${task}_test.rois.hdf5" | tee "$RUN/report/${task}_eval.txt"
  $S eval-roi --dataset "$D/${task}_test.hdf5" --rois "$RUN/${task}_test.rois.hdf5" --json > "$RUN/report/${task}_eval.json"
  $S viz --dataset "$D/${task}_test.hdf5" --rois "$RUN/${task}_test.rois.hdf5" --demo 0 \
    --out "$RUN/report/$task" --eval-json "$RUN/report/${task}_eval.json" --title "Seeker ROIs: $task (held out)"
done
# The policy half, small: a Seeker-crop policy (box FiLM, boxes from the Seeker just trained)
# and a DiffPo policy (whole image) on the Stack demos, then a few closed-loop episodes each.
# --full runs scripts/policy_table.sh instead (100 demos, every row, 50 episodes).
if [ $FULL = 1 ]; then
  SEEKER="$RUN" SOURCE="$D/Stack_train.hdf5" scripts/policy_table.sh | tee "$RUN/report/policy_table.md"
else
  P="$D/Stack_train"
  [ -f "$P.seeker.rois.hdf5" ] || $S extract --checkpoint "$RUN" --dataset "$P.hdf5" --weights $W --out "$P.seeker.rois.hdf5"
  $S features --dataset "$P.hdf5" --camera robot0_eye_in_hand --view whole --augment 2 --weights $W --out "$P.eye_in_hand"
  $S features --dataset "$P.hdf5" --camera agentview --view whole --augment 2 --weights $W --out "$P.agentview_whole"
  $S features --dataset "$P.hdf5" --camera agentview --view crop --rois "$P.seeker.rois.hdf5" --augment 2 --weights $W --out "$P.agentview_seeker"
  for row in diffpo seeker; do
    sed -e "s#runs/policy/$row#$RUN/policy_$row#" -e "s#data/policy/Stack_train#$P#g" \
      -e "s#^steps = .*#steps = $POLICY_STEPS#" configs/policy/$row.toml > "$RUN/policy_$row.toml"
    RESUME=""; [ -f "$RUN/policy_$row/latest" ] && RESUME="--resume"
    $S policy train --config "$RUN/policy_$row.toml" $RESUME --quiet
    SEEKER_ARG=(); [ $row = seeker ] && SEEKER_ARG=(--seeker "$RUN")
    [ -f "$RUN/policy_$row/eval_Stack.json" ] || $S policy eval --run "$RUN/policy_$row" --task Stack \
      --episodes $POLICY_EPISODES --workers 2 "${SEEKER_ARG[@]}" --video "$RUN/report/policy_$row" \
      --out "$RUN/policy_$row/eval_Stack.json"
  done
  $S policy table --runs "$RUN/policy_diffpo" "$RUN/policy_seeker" --task Stack | tee "$RUN/report/policy_table.md"
fi
{
  echo '<!doctype html><html><head><meta charset="utf-8"><title>Seeker report</title></head><body style="font-family:sans-serif;margin:2em">'
  echo "<h1>Seeker report</h1><p>Run <code>$RUN</code>, $(cat "$RUN/latest"), trained on $TRAIN_EP demos per task; ROIs of held-out demos.</p>"
  for task in Stack NutAssemblySquare; do
    echo "<h2><a href=\"$task/index.html\">$task</a></h2><pre>$(cat "$RUN/report/${task}_eval.txt")</pre><img src=\"$task/strip.png\" style=\"max-width:100%\">"
  done
  echo "<h2>Policy success (closed loop, Stack)</h2><pre>$(cat "$RUN/report/policy_table.md")</pre>"
  for row in diffpo seeker; do
    for g in "$RUN/report/policy_$row"/*.gif; do
      [ -f "$g" ] && echo "<figure style=\"display:inline-block\"><img src=\"policy_$row/$(basename "$g")\" width=240><figcaption>$row $(basename "$g" .gif)</figcaption></figure>"
    done
  done
  echo '</body></html>'
} > "$RUN/report/index.html.tmp" && mv "$RUN/report/index.html.tmp" "$RUN/report/index.html"
echo "report: $RUN/report/index.html"
