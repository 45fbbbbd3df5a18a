#!/usr/bin/env bash
# The authors' recipe on ROI quality, item by item (issue: "Seeker as its authors built it").
# Each row adds one change to the one before, starting from the README's reported run (run 7,
# configs/quality-long.toml):
#   base      run 7: softmax, T = 2, dot gating, tight box, the paper's trimming, deltas
#   entmax    + α-entmax (α = 1.3) over the unscaled scores
#   absolute  + absolute actions (actions_abs as position, 6-D rotation, gripper)
#   iters     + 3 refinement iterations and cosine head gating
#   trim      + square box and the authors' trimming (s = steps/6, ramp s/2, weight 1, their
#               target box and loss, the action losses averaged)
#   all       + the rest of their model: query composer, head-sized context, their head
#               condition and proprioception, one observation frame, proprioception noise,
#               no EMA, task-balanced sampling. Not theirs here: the position embedding stays
#               on (CNN tokens carry no position; their ViT tokens do), lr 3e-4, batch 64 and
#               the 64/128 U-Net (the CPU budget), and the cached crop/overlay views.
#   norm      + every token LayerNormed over its channels (`token_norm`): the scale of the
#               authors' DINOv3 x_norm_patchtokens, which EfficientNet-Lite0's tokens lack
#               (‖x‖ ≈ 60). Not one of the issue's rows; it turned the worst row into the
#               best on NutAssemblySquare's IoU (docs/experiments.md).
#   ROW-norm  any row above with `token_norm` on as its one change (base-norm: run 7's recipe).
# Every row trains on the same cached tokens, then its held-out ROIs are extracted and scored
# (seeker eval-roi); the table is printed at the end and written to $OUT/table.md.
#
#   DATA=data/authors STEPS=8000 scripts/ablation.sh    # the issue's scale (100 + 100 demos)
#   DATA=data/abl STEPS=2000 scripts/ablation.sh        # the scaled run in docs/experiments.md
#
# DATA holds {Stack,NutAssemblySquare}_{train,test}.hdf5 and their .features caches, as
# scripts/ablation_data.sh makes them (`seeker sim collect` records the actions_abs the
# absolute rows need). ROWS picks rows; TASKS trains and scores a Seeker of fewer tasks
# (TASKS=NutAssemblySquare: a single-task Seeker, as the DP3 rows of that task use); every
# step resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data/authors}; STEPS=${STEPS:-8000}; OUT=${OUT:-runs/ablation}
ROWS=${ROWS:-"base entmax absolute iters trim all norm"}
TASKS=${TASKS:-"Stack NutAssemblySquare"}
for t in $TASKS; do case $t in Stack|NutAssemblySquare) ;; *)
  echo "ablation.sh: TASKS: unknown task '$t' (expected Stack or NutAssemblySquare)" >&2; exit 2;; esac; done
S=target/release/seeker
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
mkdir -p "$OUT"
# run 7's schedule scaled to STEPS: trimming from 3/8 of the run, ramp 1/16.
TAU=$((STEPS * 3 / 8)); RAMP=$((STEPS / 16)); S6=$((STEPS / 6))

datasets() {  # one [[datasets]] table per task of TASKS, with the task string it is trained on
  local t phrase
  for t in $TASKS; do
    case $t in
      Stack) phrase="stack the red cube on the green cube";;
      NutAssemblySquare) phrase="put the square nut on the square peg";;
    esac
    printf '[[datasets]]\npath = "%s"\nfeatures = "%s"\ntask = "%s"\n' \
      "$DATA/${t}_train.hdf5" "$DATA/${t}_train.features" "$phrase"
  done
}

recipe() {  # the row whose recipe row $1 takes: norm is all-norm
  case $1 in norm) echo all;; *-norm) echo "${1%-norm}";; *) echo "$1";; esac
}

model_keys() {  # the [model] keys of row $1
  local r k="down_dims = [64, 128]"
  r=$(recipe "$1")
  case $r in base) ;; *) k="$k
attention = \"entmax\"";; esac
  case $r in base|entmax) ;; *) k="$k
actions = \"absolute\"";; esac
  case $r in base|entmax|absolute) ;; *) k="$k
steps = 3
gating = \"cosine\"";; esac
  case $r in all) k="$k
composer = \"authors\"
context = \"head\"
condition = \"authors\"
proprio = \"authors\"
proprio_noise = 0.005
n_obs = 1
task_proj_dim = 16";; esac
  case $1 in norm|*-norm) k="$k
token_norm = true";; esac
  echo "$k"
}

trim_keys() {
  case $(recipe "$1") in
    base|entmax|absolute|iters) echo "tau_steps = $TAU
weight = 0.2
ramp_steps = $RAMP
min_box_cells = 4
stop_below_cells = 16";;
    *) echo "tau_steps = $S6
weight = 1.0
ramp_steps = $((S6 / 2))
target = \"authors\"
average_branches = true";;
  esac
}

for row in $ROWS; do
  run="$OUT/$row"
  mkdir -p "$run"
  shape=tight; case $(recipe "$row") in trim|all) shape=square;; esac
  cat > "$run/experiment.toml" <<EOF
run_dir = "$run"
$(datasets)
[model]
$(model_keys $row)
[optim]
lr = 3e-4
warmup_steps = 300
$(case $(recipe "$row") in all) echo "ema_max_decay = 0.0";; esac)
[schedule]
steps = $STEPS
$(case $(recipe "$row") in all) echo "task_balanced = true";; esac)
log_every = 25
checkpoint_every = 250
[trim]
$(trim_keys $row)
[roi]
shape = "$shape"
EOF
  if [ ! -f "$run/done" ]; then
    start=$(date +%s)
    RESUME=""; [ -f "$run/latest" ] && RESUME="--resume"
    $S train --config "$run/experiment.toml" $RESUME --quiet
    echo $(( $(date +%s) - start )) >> "$run/train_seconds"
    touch "$run/done"
  fi
  for task in $TASKS; do
    [ -f "$run/${task}_eval.json" ] && continue
    $S extract --checkpoint "$run" --dataset "$DATA/${task}_test.hdf5" \
      --features "$DATA/${task}_test.features" --out "$run/${task}_test.rois.hdf5" --overwrite
    $S eval-roi --dataset "$DATA/${task}_test.hdf5" --rois "$run/${task}_test.rois.hdf5" \
      --json > "$run/${task}_eval.json.part" && mv "$run/${task}_eval.json.part" "$run/${task}_eval.json"
  done
done

"$SEEKER_PYTHON" - "$OUT" $ROWS <<'EOF' | tee "$OUT/table.md"
import json, sys, os
out, rows = sys.argv[1], sys.argv[2:]
print("| row | Stack hit | IoU | area | peak | Square hit | IoU | area | peak | steps | train min |")
print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
for r in rows:
    cells = []
    for task in ["Stack", "NutAssemblySquare"]:
        p = os.path.join(out, r, f"{task}_eval.json")
        if not os.path.exists(p):
            cells += ["-"] * 4
            continue
        rep = json.load(open(p))
        row = next(x for x in rep["rows"] if x["stage"] == "all" and x["task"] != "all") \
            if any(x["task"] != "all" for x in rep["rows"]) else rep["rows"][0]
        s = row["seeker"]
        peak = s.get("peak_rate")
        cells += [f"{100*s['hit_rate']:.0f} %", f"{s['mean_iou']:.3f}", f"{100*s['mean_area']:.1f} %",
                  "-" if peak is None else f"{100*peak:.0f} %"]
    # Training time from the run's own log: the sum over its sessions of the last elapsed_s
    # before each restart (a resumed run starts its clock again), so a session killed midway
    # still counts; train_seconds (finished calls only) when the log has no clock.
    secs = os.path.join(out, r, "train_seconds")
    mins = sum(int(l) for l in open(secs)) / 60 if os.path.exists(secs) else float("nan")
    steps = "-"
    m = os.path.join(out, r, "metrics.jsonl")
    if os.path.exists(m):
        logged = [json.loads(l) for l in open(m) if l.strip()]
        steps = logged[-1]["step"] + 1 if logged else "-"
        clock = [x["elapsed_s"] for x in logged if "elapsed_s" in x]
        if clock:
            total = sum(a for a, b in zip(clock, clock[1:]) if b < a) + clock[-1]
            mins = total / 60
    print(f"| {r} | " + " | ".join(cells) + f" | {steps} | {mins:.0f} |")
EOF
