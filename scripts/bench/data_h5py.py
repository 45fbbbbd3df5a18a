#!/usr/bin/env python3
"""Reference for `seeker bench data`: reads the same training windows with h5py + numpy.

    data_h5py.py WINDOWS.json

WINDOWS.json (written by `seeker bench data`) names the file, the keys, the window geometry
and the windows as [demo_name, t, episode_length]. Reads each window the way robomimic's
SequenceDataset does without a cache (one h5py slice per key covering the frames, then numpy
indexing for the padded, repeated edge frames), with dataset handles opened once (the best
case for h5py). Prints one JSON line: seconds, windows/s and a checksum of everything read,
which the Rust side compares with its own.
"""
import json
import sys
import time

import h5py
import numpy as np


def frames(t, length, start_back, count):
    idx = np.arange(count) + (t - start_back)
    return np.clip(idx, 0, length - 1)


def main():
    spec = json.load(open(sys.argv[1]))
    n_obs, horizon = spec["n_obs_steps"], spec["horizon"]
    f = h5py.File(spec["file"], "r")
    handles = {}

    def handle(demo, key):
        h = handles.get((demo, key))
        if h is None:
            h = handles[(demo, key)] = f[f"data/{demo}/{key}"]
        return h

    image_sum = 0
    float_sum = 0.0
    start = time.perf_counter()
    for demo, t, length in spec["windows"]:
        obs_idx = frames(t, length, n_obs - 1, n_obs)
        act_idx = frames(t, length, n_obs - 1, horizon)
        for key in spec["image_keys"]:
            lo, hi = obs_idx.min(), obs_idx.max()
            block = handle(demo, "obs/" + key)[lo : hi + 1]
            image_sum += int(block[obs_idx - lo].sum(dtype=np.uint64))
        for key in spec["lowdim_keys"]:
            lo, hi = obs_idx.min(), obs_idx.max()
            block = handle(demo, "obs/" + key)[lo : hi + 1]
            float_sum += float(block[obs_idx - lo].astype(np.float32).sum(dtype=np.float64))
        lo, hi = act_idx.min(), act_idx.max()
        block = handle(demo, "actions")[lo : hi + 1]
        float_sum += float(block[act_idx - lo].astype(np.float32).sum(dtype=np.float64))
    seconds = time.perf_counter() - start
    n = len(spec["windows"])
    print(json.dumps({
        "seconds": seconds,
        "windows_per_s": n / seconds,
        "image_sum": image_sum,
        "float_sum": float_sum,
        "h5py": h5py.__version__,
        "hdf5": h5py.version.hdf5_version,
        "numpy": np.__version__,
    }))


if __name__ == "__main__":
    main()
