#!/usr/bin/env python3
"""Writes a robomimic-sized synthetic dataset for `seeker bench data`.

    make_bench_dataset.py OUT.hdf5 [--demos 100] [--frames 150] [--size 240] [--seed 0]
                                   [--layout robomimic|seeker]

Two cameras (agentview_image, robot0_eye_in_hand_image) as uint8 [T, S, S, 3], actions
float64 [T, 7] and the usual low-dim keys, stored the way robomimic's
dataset_states_to_obs.py --compress stores them (layout `robomimic`: gzip level 4 with h5py's
automatic chunks) or the way `seeker sim collect` does (layout `seeker`: gzip 4, one frame per
chunk). The images are rendered scenes (a wall gradient, a textured table, moving shaded cubes,
an arm), not noise, so that they compress like simulator renders do. Written to a temporary
name and renamed when complete.
"""
import argparse
import json
import os

import h5py
import numpy as np


def scene(rng, size, frames):
    """[frames, size, size, 3] uint8: a static backdrop with cubes and an arm that move."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    wall = np.stack([0.55 + 0.2 * yy, 0.6 + 0.15 * yy, 0.7 + 0.1 * yy], -1)
    grain = (np.sin(xx * 90 + np.sin(yy * 13) * 3) * 0.04)[..., None]
    table = np.stack([0.55 + 0 * xx, 0.42 + 0 * xx, 0.3 + 0 * xx], -1) + grain
    back = np.where((yy > 0.45)[..., None], table, wall)
    cubes = rng.uniform(0.2, 0.8, size=(3, 2))
    colors = rng.uniform(0.1, 0.9, size=(3, 3))
    goal = rng.uniform(0.25, 0.75, size=2)
    out = np.empty((frames, size, size, 3), np.uint8)
    for t in range(frames):
        img = back.copy()
        phase = t / max(frames - 1, 1)
        arm = goal * phase + np.array([0.5, 0.1]) * (1 - phase)
        for k in range(3):
            c = cubes[k] + (arm - cubes[k]) * (phase if k == 0 else 0.0) * 0.5
            half = 0.05
            inside = (np.abs(xx - c[0]) < half) & (np.abs(yy - c[1] - 0.1) < half)
            shade = 1.0 - 2.0 * (yy - c[1] - 0.1 + half)
            img[inside] = (colors[k] * np.clip(shade, 0.6, 1.0)[..., None])[inside]
        # The arm: a thick grey segment from the top edge to the gripper.
        d = np.abs((xx - 0.5) * (arm[1] - 0.0) - (yy - 0.0) * (arm[0] - 0.5))
        d /= np.hypot(arm[0] - 0.5, arm[1]) + 1e-6
        on_arm = (d < 0.025) & (yy < arm[1] + 0.1)
        img[on_arm] = 0.35
        out[t] = np.clip(img * 255 + rng.integers(0, 3, size=img.shape), 0, 255).astype(np.uint8)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--size", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", choices=["robomimic", "seeker"], default="robomimic")
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)
    tmp = os.path.join(os.path.dirname(os.path.abspath(a.out)), "." + os.path.basename(a.out) + ".partial")

    def image_opts(shape):
        if a.layout == "robomimic":
            return {"compression": "gzip"}
        return {"compression": "gzip", "compression_opts": 4, "chunks": (1,) + shape[1:]}

    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        total = 0
        for i in range(a.demos):
            t = a.frames + int(rng.integers(-a.frames // 5, a.frames // 5 + 1))
            g = data.create_group(f"demo_{i}")
            for cam in ["agentview_image", "robot0_eye_in_hand_image"]:
                imgs = scene(rng, a.size, t)
                g.create_dataset(f"obs/{cam}", data=imgs, **image_opts(imgs.shape))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (t, 7)))
            g.create_dataset("states", data=rng.normal(size=(t, 45)))
            g.create_dataset("obs/robot0_eef_pos", data=rng.normal(size=(t, 3)))
            g.create_dataset("obs/robot0_eef_quat", data=rng.normal(size=(t, 4)))
            g.create_dataset("obs/robot0_gripper_qpos", data=rng.normal(size=(t, 2)))
            g.attrs["num_samples"] = t
            total += t
            print(f"\rdemo {i + 1}/{a.demos}", end="", flush=True)
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "Synthetic", "type": 1, "env_kwargs": {}})
    os.replace(tmp, a.out)
    print(f"\n{a.out}: {a.demos} demos, {total} frames, {os.path.getsize(a.out) / 1e9:.2f} GB")


if __name__ == "__main__":
    main()
