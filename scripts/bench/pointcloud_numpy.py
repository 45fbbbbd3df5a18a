#!/usr/bin/env python3
"""Reference for `seeker bench pointcloud`: the same frames' point clouds in numpy.

    pointcloud_numpy.py FRAMES.json

FRAMES.json (written by `seeker bench pointcloud`) names the file, the cameras, the workspace
bounds, the point count and the frames as [demo_name, t, box or null], the box in the agentview
depth image's pixels. Depth, intrinsics (scaled to the depth size) and poses are read with h5py
before timing. Each frame is timed from depth in memory: vectorised unprojection of every
measured pixel at its centre, the workspace crop, the projection into agentview against the
box, and the usual numpy farthest-point loop (start at point 0, distances updated with the
newest choice, argmax). Prints one JSON line: ms per frame and the per-frame counts after the
crop and the filter, which the Rust side compares with its own.
"""
import json
import sys
import time

import h5py
import numpy as np


def load(f, demo, cam):
    g = f["data"][demo]["obs"]
    depth = g[f"{cam}_depth"][()]
    img_h, img_w = g[f"{cam}_image"].shape[1:3]
    k = g[f"{cam}_intrinsics"][()].reshape(-1, 3, 3).astype(np.float64)
    h, w = depth.shape[1:3]
    k[:, 0, :] *= w / img_w
    k[:, 1, :] *= h / img_h
    pose = g[f"{cam}_world_from_camera"][()].reshape(-1, 4, 4).astype(np.float64)
    return depth, k, pose


def unproject(depth_mm, k, pose):
    h, w = depth_mm.shape[:2]
    d = depth_mm.reshape(h, w).astype(np.float64) / 1000.0
    valid = (depth_mm.reshape(h, w) > 0) & (depth_mm.reshape(h, w) < 65535)
    rows, cols = np.nonzero(valid)
    z = d[rows, cols]
    y = (rows + 0.5 - k[1, 2]) / k[1, 1]
    x = (cols + 0.5 - k[0, 2] - k[0, 1] * y) / k[0, 0]
    cam = np.stack([x * z, y * z, z], axis=1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def fps(points, n):
    count = len(points)
    if count <= n:
        return np.arange(count)
    chosen = np.zeros(n, dtype=np.int64)
    nearest = np.full(count, np.inf, dtype=np.float32)
    last = 0
    for i in range(1, n):
        d = np.sum((points - points[last]) ** 2, axis=1)
        np.minimum(nearest, d, out=nearest)
        last = int(np.argmax(nearest))
        chosen[i] = last
    return chosen


def main():
    spec = json.load(open(sys.argv[1]))
    lo = np.array(spec["workspace_min"], dtype=np.float32)
    hi = np.array(spec["workspace_max"], dtype=np.float32)
    n = spec["points"]
    f = h5py.File(spec["file"], "r")
    cache = {}
    for demo, _, _ in spec["frames"]:
        if demo not in cache:
            cache[demo] = {cam: load(f, demo, cam) for cam in spec["cameras"]}
    times, counts = [], []
    for demo, t, box in spec["frames"]:
        data = cache[demo]
        start = time.perf_counter()
        cloud = np.concatenate([unproject(d[t], k[t], p[t]) for d, k, p in data.values()]).astype(np.float32)
        inside = np.all((cloud >= lo) & (cloud <= hi), axis=1)
        cloud = cloud[inside]
        cropped = len(cloud)
        if box is not None:
            _, k, pose = data["agentview"]
            r, tr = pose[t][:3, :3], pose[t][:3, 3]
            c = (cloud.astype(np.float64) - tr) @ r
            front = c[:, 2] > 1e-6
            zs = np.where(front, c[:, 2], 1.0)
            u = (k[t][0, 0] * c[:, 0] + k[t][0, 1] * c[:, 1]) / zs + k[t][0, 2]
            v = k[t][1, 1] * c[:, 1] / zs + k[t][1, 2]
            u, v = u.astype(np.float32), v.astype(np.float32)
            keep = front & (u >= box[0]) & (u < box[2]) & (v >= box[1]) & (v < box[3])
            cloud = cloud[keep]
        filtered = len(cloud)
        idx = fps(cloud, n)
        out = np.zeros((n, 3), dtype=np.float32)
        out[: len(idx)] = cloud[idx]
        times.append((time.perf_counter() - start) * 1e3)
        counts.append([cropped, filtered])
    times = np.array(times)
    print(json.dumps({
        "numpy": np.__version__,
        "ms_mean": float(times.mean()),
        "ms_p50": float(np.median(times)),
        "counts": counts,
    }))


if __name__ == "__main__":
    main()
