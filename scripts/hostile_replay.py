#!/usr/bin/env python3
"""Replays seeded bit flips of an h5py-written robomimic file, or of its oracle ROI file,
through `seeker check` under a 2 GiB address-space limit, outside the test suite.

    hostile_replay.py SEEKER dataset|rois SEED CASES [WORK_DIR]

Each case flips 1 to 16 random bits of the seed file. A case passes when `seeker check`
exits 0, or 1 with one line starting `error: `. Failing files are kept in WORK_DIR as
fail-<kind>-<seed>-<case>.hdf5; prints one line per failure and a summary.
"""
import json
import os
import random
import subprocess
import sys
import tempfile

import h5py
import numpy as np


def make_dataset(path):
    """Two demos (5 and 4 frames) of 16-pixel images, actions, eef positions, oracle boxes."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift"})
        for i, n in enumerate([5, 4]):
            d = data.create_group(f"demo_{i}")
            d.attrs["num_samples"] = n
            px = (np.arange(n * 16 * 16 * 3) * 7 % 251).astype(np.uint8).reshape(n, 16, 16, 3)
            a = (np.arange(n * 7) / 10.0).reshape(n, 7)
            d.create_dataset("actions", data=a, compression="gzip", compression_opts=4)
            obs = d.create_group("obs")
            obs.create_dataset("agentview_image", data=px, compression="gzip", compression_opts=4)
            obs.create_dataset("robot0_eef_pos", data=a[:, :3])
            boxes = np.array([[t, 1, 8 + t, 9] for t in range(n)], dtype=np.float32)
            obs.create_dataset("oracle_bbox_agentview", data=boxes)


def main():
    seeker, kind, seed, cases = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    work = sys.argv[5] if len(sys.argv) > 5 else tempfile.mkdtemp(prefix="hostile-replay-")
    os.makedirs(work, exist_ok=True)
    src = os.path.join(work, "seed.hdf5")
    make_dataset(src)
    if kind == "rois":
        rois = os.path.join(work, "seed.rois.hdf5")
        subprocess.run([seeker, "roi", "oracle", "--dataset", src, "--out", rois], check=True,
                       stdout=subprocess.DEVNULL)
        src = rois
    elif kind != "dataset":
        sys.exit(f"kind must be dataset or rois, not {kind}")
    original = open(src, "rb").read()
    rng = random.Random(seed)
    failures = 0
    for case in range(cases):
        b = bytearray(original)
        for _ in range(rng.randint(1, 16)):
            at = rng.randrange(len(b))
            b[at] ^= 1 << rng.randrange(8)
        path = os.path.join(work, f"case-{kind}.hdf5")
        with open(path, "wb") as f:
            f.write(b)
        p = subprocess.run(["prlimit", f"--as={2 << 30}", seeker, "check", "--as", kind, path],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=90)
        err = p.stderr.decode(errors="replace").strip().splitlines()
        if not (p.returncode == 0 or (p.returncode == 1 and len(err) == 1
                                      and err[0].startswith("error: "))):
            failures += 1
            keep = os.path.join(work, f"fail-{kind}-{seed}-{case}.hdf5")
            os.rename(path, keep)
            print(f"case {case}: exit {p.returncode}: {err[:2]} ({keep})", flush=True)
    print(f"{kind} seed {seed}: {cases} cases, {failures} failures ({work})")


if __name__ == "__main__":
    main()
