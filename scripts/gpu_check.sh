#!/usr/bin/env bash
# The GPU check (issue "Speed where the compute is", item 3): one short script for a machine
# with an NVIDIA GPU and no network. It builds with `cuda`, runs the backend parity suite on
# the GPU against `flex`, times the parts of Seeker that a GPU build moves there, and writes
# one JSON of the figures ($OUT/gpu_check.json). About 5 minutes once built.
#
#   scripts/gpu_check.sh                # OUT=runs/gpu_check, FEATURE=cuda
#   FEATURE=wgpu scripts/gpu_check.sh   # the same on Vulkan (Mesa's lavapipe runs it on a CPU)
#   SEEKER_BIN=target/release/seeker FEATURE=flex ROI_BATCHES=1,2 READOUT_BATCH=4 \
#     scripts/gpu_check.sh              # the script itself, small, on the CPU
#
# With no network, cargo builds only from what is already there: run `cargo fetch --locked` on
# a machine with network first and bring `$CARGO_HOME/registry` along (or a `cargo vendor`
# folder), or set SEEKER_BIN to a binary built with the feature elsewhere (the parity suite is
# then skipped, and says so). Timings use seeded random weights (speed does not depend on the
# values; DINOv3 weights are the user's own).
#
# What is timed:
#   backbone  ROI extraction's front: DINOv3 ViT-S/16 from pixels on the GPU (burn's tensor ops,
#             seeker_model::backbone_device), ms per frame at batch 1 and 16, and its tokens'
#             largest difference from the CPU kernels. Target < 3 ms per frame (the paper ≈ 12).
#   readout   a Seeker training step (readout + U-Net, forward, backward, AdamW) at batch
#             READOUT_BATCH (128) on ViT-S tokens (D = 384, 14 × 14), the paper's head
#             [256, 512, 1024].
#   pixels    the same step from pixels: the backbone at twice the batch (two observation
#             frames) plus the readout step (the sum of the two measured figures).
#   policy    with POLICY_RUN and DATASET set: `seeker bench policy`'s control step.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/gpu_check}
FEATURE=${FEATURE:-cuda}
ROI_BATCHES=${ROI_BATCHES:-1,16}
READOUT_BATCH=${READOUT_BATCH:-128}
PIXEL_BATCH=$((2 * READOUT_BATCH))
mkdir -p "$OUT"
log() { echo "gpu_check: $*" >&2; }
export SEEKER_DEVICE=$FEATURE

parity=skipped
if [ -n "${SEEKER_BIN:-}" ]; then
  S=$SEEKER_BIN
  log "SEEKER_BIN=$S: not building; the parity suite needs the sources built with --features $FEATURE, skipped"
else
  log "building with --features $FEATURE (offline)"
  cargo build --release --locked --offline -p seeker-cli --features "$FEATURE"
  S=target/release/seeker
  log "parity suite: the $FEATURE backend against flex, and the GPU-build pixel tests"
  if cargo test --release --locked --offline -p seeker-model --features "$FEATURE" \
      --test backend_parity --test pixels > "$OUT/parity.log" 2>&1; then
    parity=passed
  else
    parity=failed
    log "parity FAILED: $OUT/parity.log"
  fi
fi
"$S" --version >/dev/null

log "backbone: dinov3-vits16 on the device, batches $ROI_BATCHES,$PIXEL_BATCH"
"$S" bench backbone --backbone dinov3-vits16 --batch "$ROI_BATCHES,$PIXEL_BATCH" --on-device \
  --no-reference --iters 3 --min-seconds 1 --json > "$OUT/backbone.json"
log "readout: a training step at batch $READOUT_BATCH on ViT-S tokens"
"$S" bench readout --batch "$READOUT_BATCH" --token-dim 384 --down-dims 256,512,1024 --steps 5 \
  --no-reference --json > "$OUT/readout.json"
policy=null
if [ -n "${POLICY_RUN:-}" ] && [ -n "${DATASET:-}" ]; then
  log "policy: control steps of $POLICY_RUN"
  "$S" bench policy --run "$POLICY_RUN" --dataset "$DATASET" --no-reference --json > "$OUT/policy.json"
  policy="$(cat "$OUT/policy.json")"
else
  log "policy: set POLICY_RUN and DATASET to time a control step (skipped)"
fi

python3 - "$OUT" "$parity" "$FEATURE" "$policy" "$ROI_BATCHES" "$READOUT_BATCH" <<'PY'
import json, sys
out, parity, feature, policy, roi_batches, readout_batch = sys.argv[1:7]
roi_batches = [int(b) for b in roi_batches.split(",")]
readout_batch = int(readout_batch)
bb = json.load(open(f"{out}/backbone.json"))
rd = json.load(open(f"{out}/readout.json"))
per = {r["batch"]: r for r in bb["batches"]}
step_ms = rd.get("train_step_ms")
figures = {
    "backend": feature,
    "device": bb.get("device"),
    "parity": parity,
    # The backbone from pixels, plus the readout and ROI from its tokens.
    "roi_ms_per_frame": {
        str(b): per[b]["device_ms_per_image"] + rd["roi_extraction_ms_per_frame"]
        for b in roi_batches
    },
    "roi_target_ms": 3.0,
    "tokens_max_abs_diff_from_kernels": max(r["device_max_abs_diff"] for r in bb["batches"]),
    "readout_batch": readout_batch,
    "readout_step_ms": step_ms,
    "pixels_step_ms": per[2 * readout_batch]["device_ms_per_image"] * 2 * readout_batch + step_ms,
    "policy": json.loads(policy) if policy != "null" else None,
}
json.dump(figures, open(f"{out}/gpu_check.json", "w"), indent=2)
print(json.dumps(figures, indent=2))
PY
log "wrote $OUT/gpu_check.json"
