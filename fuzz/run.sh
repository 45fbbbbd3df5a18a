#!/usr/bin/env bash
# Coverage-guided fuzzing of every reader of outside data, with libFuzzer (cargo-fuzz):
# seeds each target's corpus from real files of its format, then runs each target for
# SECONDS (default 60) under a 2 GiB memory limit (an unbounded allocation is a failure) and
# a 30 s per-input clock (a hang is a failure). Crashes land in fuzz/artifacts/<target>/.
#
#   fuzz/run.sh [SECONDS] [TARGET ...]       # all targets by default
#
# Needs the nightly toolchain (rustup toolchain install nightly), cargo-fuzz (installed here
# if missing), the release `seeker` binary and .venv (scripts/setup.sh) for the seeds.
# The bounded run CI makes is crates/seeker-cli/tests/hostile_input.rs, not this.
set -euo pipefail
cd "$(dirname "$0")/.."
SECS=${1:-60}
shift || true
TARGETS=("$@")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=(hdf5_dataset roi_file lerobot safetensors npz pth config)
PY=.venv/bin/python
S=target/release/seeker
[ -x "$S" ] || cargo build --release -p seeker-cli
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --version =0.13.2 --locked
C=fuzz/corpus
T=fuzz/seeds
mkdir -p "$T"
for t in "${TARGETS[@]}"; do mkdir -p "$C/$t"; done

# Seeds: small real files of each format.
if [ ! -f "$T/.done" ]; then
  $PY scripts/fixtures/make_robomimic.py "$T/robomimic" >/dev/null
  mkdir -p "$C/hdf5_dataset" "$C/roi_file" "$C/lerobot" "$C/safetensors" "$C/npz" "$C/pth" "$C/config"
  cp "$T"/robomimic/valid_*.hdf5 "$C/hdf5_dataset/"
  $S roi fixed --rule whole --dataset "$T/robomimic/valid_gzip_auto.hdf5" --camera agentview \
    --out "$C/roi_file/whole.rois.hdf5" >/dev/null
  $S roi fixed --rule centre --side 8 --dataset "$T/robomimic/valid_lzf.hdf5" --camera agentview \
    --out "$C/roi_file/centre.rois.hdf5" >/dev/null
  cp crates/seeker-model/tests/fixtures/authors/*.pth "$C/pth/"
  cp configs/*.toml configs/policy/*.toml configs/keys/*.toml "$C/config/" 2>/dev/null || true
  $PY - "$C" "$T" <<'PY'
import json, struct, sys, h5py, numpy as np
corpus, seeds = sys.argv[1], sys.argv[2]
# safetensors: a JSON header, then little-endian f32 data.
head = {"conv.weight": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, 24]},
        "conv.bias": {"dtype": "F32", "shape": [2], "data_offsets": [24, 32]},
        "__metadata__": {"format": "pt"}}
h = json.dumps(head).encode()
with open(f"{corpus}/safetensors/small.safetensors", "wb") as f:
    f.write(struct.pack("<Q", len(h)) + h + np.arange(8, dtype=np.float32).tobytes())
np.savez(f"{corpus}/npz/tasks.npz", **{"lift the cube": np.ones(4, np.float32), "stack": np.zeros(4, np.float32)})
# The LeRobot template's source: 64-pixel frames (SVT-AV1's smallest).
with h5py.File(f"{seeds}/for_lerobot.hdf5", "w") as f:
    d = f.create_group("data"); d.attrs["env_args"] = json.dumps({"env_name": "Lift"})
    rng = np.random.default_rng(0)
    for i, n in enumerate([5, 4]):
        g = d.create_group(f"demo_{i}")
        g["obs/agentview_image"] = rng.integers(0, 255, (n, 64, 64, 3), dtype=np.uint8)
        g["obs/robot0_eef_pos"] = rng.random((n, 3)); g["actions"] = rng.random((n, 7))
PY
  $PY scripts/fixtures/make_lerobot.py "$T/for_lerobot.hdf5" "$T/lerobot" --episodes-per-file 1
  i=0
  for rel in meta/info.json meta/tasks.parquet meta/episodes/chunk-000/file-000.parquet \
             data/chunk-000/file-000.parquet videos/observation.images.agentview/chunk-000/file-000.mp4; do
    { printf "\\x$(printf %02x $i)"; cat "$T/lerobot/$rel"; } > "$C/lerobot/seed_$i"
    i=$((i + 1))
  done
  touch "$T/.done"
fi
export SEEKER_FUZZ_LEROBOT=$PWD/$T/lerobot

# -fork with -ignore_*: a fault inside libhdf5 1.10 (which the fuzzer finds within seconds,
# see docs/decisions.md) ends that child, not the run; every input that faulted is triaged
# below the way a user meets it.
cd fuzz
mkdir -p logs
for t in "${TARGETS[@]}"; do
  echo "fuzz: $t for $SECS s"
  cargo +nightly fuzz run "$t" "corpus/$t" -- -max_total_time="$SECS" -rss_limit_mb=2048 \
    -malloc_limit_mb=2048 -timeout=30 -fork=1 -ignore_crashes=1 -ignore_ooms=1 \
    -ignore_timeouts=1 > "logs/$t.log" 2>&1 || true
  grep -E "^#[0-9]+: cov" "logs/$t.log" | tail -1 || true
  echo "  inputs that faulted in-process: $(ls "artifacts/$t" 2>/dev/null | wc -l)"
done
cd ..

# Triage: each input that faulted in-process, read by `seeker check` in its own process under
# the 2 GiB limit, as hostile_input.rs runs its cases. `ok` or `error: …` (one line) is how a
# user meets it; anything else is a defect of ours to fix.
rels=(meta/info.json meta/tasks.parquet meta/episodes/chunk-000/file-000.parquet
      data/chunk-000/file-000.parquet videos/observation.images.agentview/chunk-000/file-000.mp4)
bad=0
for f in fuzz/artifacts/*/*; do
  [ -f "$f" ] || continue
  t=$(basename "$(dirname "$f")")
  case $t in
    hdf5_dataset|lerobot) kind=dataset ;;
    roi_file) kind=rois ;;
    config) kind=config ;;
    *) kind=$t ;;
  esac
  input=$f
  if [ "$t" = lerobot ]; then
    input=fuzz/seeds/case
    rm -rf "$input"; cp -r "$T/lerobot" "$input"
    i=$(head -c1 "$f" | od -An -tu1 | tr -d ' ')
    tail -c +2 "$f" > "$input/${rels[$(( ${i:-0} % 5 ))]}"
  elif [ "$t" = config ]; then
    input=fuzz/seeds/case.toml; cp "$f" "$input"
  fi
  out=$(timeout 60 prlimit --as=$((2 << 30)) "$S" check --as "$kind" "$input" 2>&1 >/dev/null) && rc=0 || rc=$?
  lines=$(printf '%s' "$out" | grep -c . || true)
  if [ "$rc" = 0 ] || { [ "$rc" = 1 ] && [ "$lines" = 1 ]; }; then
    verdict=${out:-ok}
  else
    verdict="DEFECT (exit $rc): $out"; bad=$((bad + 1))
  fi
  echo "triage: $f -> ${verdict:0:200}"
done
echo "fuzz: $bad inputs did not end in ok or a one-line error"
[ "$bad" = 0 ]
