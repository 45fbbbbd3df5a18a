#!/usr/bin/env bash
# Sets up (idempotent) and runs every test: the README's test command, and what CI runs.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export SEEKER_PYTHON="$PWD/.venv/bin/python"
cargo test --workspace --locked
