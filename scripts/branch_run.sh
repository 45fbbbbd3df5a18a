#!/usr/bin/env bash
# Branch a quality run at one of its checkpoints with a changed config:
#   scripts/branch_run.sh SRC_CHECKPOINT_DIR NEW_CONFIG.toml
# The new run folder is NEW_CONFIG's run_dir; the copied checkpoint takes the new config, and
# `seeker train --resume` continues from it (docs/experiments.md, "Branched runs").
set -euo pipefail
src=$1; cfg=$2
run=$(sed -n 's/^run_dir = "\(.*\)"/\1/p' "$cfg")
[ -n "$run" ] && [ ! -e "$run" ] || { echo "run_dir missing in $cfg or $run exists"; exit 1; }
mkdir -p "$run"
name=$(basename "$src")
cp -r "$src" "$run/$name"
cp "$cfg" "$run/config.toml"
cp "$cfg" "$run/$name/config.toml"
printf '%s' "$name" > "$run/latest"
