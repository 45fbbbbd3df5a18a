#!/usr/bin/env bash
# The ROI-side baselines of the comparison (issue: "The baselines that make the comparison
# fair"), on the data scripts/ablation_data.sh makes and the Seeker rows scripts/ablation.sh
# trains:
#   joints      obs/robot0_joint_vel for the keyframe rule (`seeker sim annotate`, for data
#               collected before `sim collect` recorded it)
#   keyframes   the keyframe score of the reference Seeker row against PerAct's heuristic
#               keyframes and the stage changes (`seeker roi keyframes`), per task
#   rvt2        RVT2-Crop's heat-map predictor on the same cached tokens (`seeker rvt2
#               train`), its held-out ROIs scored beside Seeker's (`seeker eval-roi`)
#   objectives  the reference row retrained with direct regression, flow matching and IMLE;
#               their box IoU with the diffusion-trained ROIs (`eval-roi --compare`) and with
#               the oracle
#
#   DATA=data/abl REF=runs/ablation/iters RVT2_STEPS=500 RVT2_BATCH=32 scripts/baselines.sh
#   DATA=data/authors REF=runs/ablation-full/iters scripts/baselines.sh     # the issue's scale
#   DATA=data/authors REF=runs/square/norm TASKS=NutAssemblySquare OUT=runs/square/baselines \
#     RVT2_STEPS=500 RVT2_BATCH=32 PARTS=rvt2 scripts/baselines.sh   # one task's RVT2 run
#
# The objective rows train the reference row's experiment ($REF/experiment.toml, its length
# included) with only model.objective changed.
#
# PARTS picks parts; every step resumes or is skipped when its output exists.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data/abl}; REF=${REF:-runs/ablation/iters}
OUT=${OUT:-runs/baselines}; RVT2_STEPS=${RVT2_STEPS:-2000}
RVT2_BATCH=${RVT2_BATCH:-128}   # the authors' 128; a 2-core CPU takes ~10 s a step at 128
PARTS=${PARTS:-"joints keyframes rvt2 objectives"}
S=target/release/seeker
export SEEKER_PYTHON="${SEEKER_PYTHON:-$PWD/.venv/bin/python}"
TASKS=${TASKS:-"Stack NutAssemblySquare"}   # one task: TASKS=NutAssemblySquare
for task in $TASKS; do case $task in Stack|NutAssemblySquare) ;; *)
  echo "baselines.sh: TASKS holds Stack and NutAssemblySquare, not $task" >&2; exit 2 ;; esac; done
mkdir -p "$OUT"
has() { case " $PARTS " in *" $1 "*) return 0;; esac; return 1; }

if has joints; then
  for task in $TASKS; do
    for split in train test; do
      f="$DATA/${task}_${split}.hdf5"
      if ! $S inspect "$f" | grep -q robot0_joint_vel; then
        $S sim annotate --dataset "$f"
      fi
    done
  done
fi

if has keyframes; then
  for task in $TASKS; do
    out="$OUT/keyframes_${task}.json"
    [ -f "$out" ] && continue
    $S roi keyframes --dataset "$DATA/${task}_test.hdf5" --rois "$REF/${task}_test.rois.hdf5" \
      --json > "$out.part" && mv "$out.part" "$out"
  done
fi

if has rvt2; then
  run="$OUT/rvt2"
  mkdir -p "$run"
  cat > "$run/experiment.toml" <<EOF
run_dir = "$run"
text_encoder = "weights/all-MiniLM-L6-v2"
$(for task in $TASKS; do
  case $task in Stack) text="stack the red cube on the green cube" ;;
    NutAssemblySquare) text="put the square nut on the square peg" ;; esac
  printf '[[datasets]]\npath = "%s"\nfeatures = "%s"\ntask = "%s"\n' \
    "$DATA/${task}_train.hdf5" "$DATA/${task}_train.features" "$text"
done)
[optim]
batch_size = $RVT2_BATCH
[schedule]
steps = $RVT2_STEPS
checkpoint_every = 100
log_every = 10
EOF
  if [ ! -f "$run/done" ]; then
    start=$(date +%s)
    RESUME=""; [ -f "$run/latest" ] && RESUME="--resume"
    $S rvt2 train --config "$run/experiment.toml" $RESUME --quiet
    echo $(( $(date +%s) - start )) >> "$run/train_seconds"
    touch "$run/done"
  fi
  for task in $TASKS; do
    [ -f "$run/${task}_eval.json" ] && continue
    $S rvt2 extract --run "$run" --dataset "$DATA/${task}_test.hdf5" \
      --features "$DATA/${task}_test.features" --out "$run/${task}_test.rois.hdf5" --overwrite
    $S eval-roi --dataset "$DATA/${task}_test.hdf5" --rois "$run/${task}_test.rois.hdf5" \
      --compare "$REF/${task}_test.rois.hdf5" --json > "$run/${task}_eval.json.part"
    mv "$run/${task}_eval.json.part" "$run/${task}_eval.json"
  done
fi

if has objectives; then
  for obj in regression flow_matching imle; do
    run="$OUT/objective-$obj"
    mkdir -p "$run"
    # The reference row's experiment with only the run folder and the objective changed (its
    # schedule is the comparison's length; [model] steps are the readout's iterations).
    sed -e "s|^run_dir = .*|run_dir = \"$run\"|" -e "s|^\[model\]$|[model]\nobjective = \"$obj\"|" \
      "$REF/experiment.toml" > "$run/experiment.toml"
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
        --compare "$REF/${task}_test.rois.hdf5" --json > "$run/${task}_eval.json.part"
      mv "$run/${task}_eval.json.part" "$run/${task}_eval.json"
    done
  done
fi

"$SEEKER_PYTHON" - "$OUT" "$REF" <<'EOF' | tee "$OUT/tables.md"
import json, os, sys
out, ref = sys.argv[1], sys.argv[2]
tasks = ["Stack", "NutAssemblySquare"]
def row_of(p):
    rep = json.load(open(p))
    rows = [x for x in rep["rows"] if x["stage"] == "all"]
    return rep, rows[0]
def fmt(s):
    peak = s.get("peak_rate")
    return [f"{100*s['hit_rate']:.0f} %", f"{s['mean_iou']:.3f}", f"{100*s['mean_area']:.1f} %",
            "-" if peak is None else f"{100*peak:.0f} %"]
print("ROI quality on the held-out demos (hit, IoU with the oracle, area, peak rate; per task):\n")
print("| ROI | " + " | ".join(f"{t} hit | IoU | area | peak" for t in tasks) + " | box IoU with the Seeker row (Stack / Square) |")
print("| --- |" + " ---: | ---: | ---: | ---: |" * len(tasks) + " ---: |")
entries = [("Seeker (" + os.path.basename(ref) + ")", ref), ("RVT2-Crop", os.path.join(out, "rvt2"))]
entries += [(f"Seeker, {o}", os.path.join(out, f"objective-{o}")) for o in ["regression", "flow_matching", "imle"]]
for name, d in entries:
    cells, cmp = [], []
    for t in tasks:
        p = os.path.join(d, f"{t}_eval.json")
        if not os.path.exists(p):
            cells += ["-"] * 4; cmp.append("-"); continue
        rep, r = row_of(p)
        cells += fmt(r["seeker"])
        c = rep.get("compare_iou")
        cmp.append("-" if c is None else f"{c:.3f}")
    print(f"| {name} | " + " | ".join(cells) + f" | {' / '.join(cmp)} |")
print("\nKeyframes (the Seeker row's context peaks; within ±tolerance frames):\n")
print("| task | demos | heuristic / demo | stage changes / demo | peaks / demo | peaks vs heuristic P / R | peaks vs stages P / R | top-k vs heuristic P / R | heuristic vs stages P / R | chance P (heuristic / stages) |")
print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
for t in tasks:
    p = os.path.join(out, f"keyframes_{t}.json")
    if not os.path.exists(p):
        continue
    k = json.load(open(p))
    pr = lambda m: f"{m['found_near']/max(m['found'],1):.2f} / {m['reference_near']/max(m['reference'],1):.2f}"
    print(f"| {t} | {k['demos']} | {k['heuristic_per_demo']:.1f} | {k['stage_changes_per_demo']:.1f} | {k['peaks_per_demo']:.1f} | "
          f"{pr(k['peaks_vs_heuristic'])} | {pr(k['peaks_vs_stages'])} | {pr(k['top_k_vs_heuristic'])} | {pr(k['heuristic_vs_stages'])} | "
          f"{k['chance_heuristic']:.2f} / {k['chance_stages']:.2f} |")
EOF
