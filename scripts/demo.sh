#!/usr/bin/env bash
# The main job, end to end, on an embedded default. Until the simulator and Seeker itself land,
# that job is the data layer: make a small robomimic dataset (synthetic scenes, 240x240, two
# cameras), inspect it, and benchmark random training-window reads against h5py.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked -p seeker-cli
mkdir -p data
[ -f data/demo_small.hdf5 ] || .venv/bin/python scripts/make_bench_dataset.py data/demo_small.hdf5 --demos 6 --frames 60
target/release/seeker inspect data/demo_small.hdf5
SEEKER_PYTHON=.venv/bin/python target/release/seeker bench data data/demo_small.hdf5 --windows 300
