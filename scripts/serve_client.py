#!/usr/bin/env python3
"""A minimal client of `seeker serve`: a frame of a robomimic HDF5 file sent to POST /roi (or
two frames with both cameras to POST /act), and the JSON reply printed.

    python scripts/serve_client.py --url http://127.0.0.1:8765 --dataset F.hdf5 \
        [--demo demo_0] [--frame 5] [--task "stack the red cube on the green cube"] [--act]

Needs numpy, h5py and safetensors (scripts/requirements-dev.txt). The request is one
safetensors file whose tensors carry the robomimic observation keys without `obs/`.
"""
import argparse
import sys
import urllib.error
import urllib.request

import h5py
import numpy as np
from safetensors.numpy import save

PROPRIO = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]


def request_body(path, demo, frame, cameras, history, task):
    frames = [max(frame - h, 0) for h in reversed(range(history))]
    tensors = {}
    with h5py.File(path, "r") as f:
        obs = f[f"data/{demo}/obs"]
        keys = [f"{c}_image" for c in cameras] + [k for k in PROPRIO if k in obs]
        for k in keys:
            x = np.stack([obs[k][t] for t in frames])
            if k in PROPRIO:
                x = x.astype(np.float32)
            tensors[k] = x[0] if history == 1 else x
    return save(tensors, metadata={"task": task} if task else None)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="http://127.0.0.1:8765")
    p.add_argument("--dataset", required=True)
    p.add_argument("--demo", default="demo_0")
    p.add_argument("--frame", type=int, default=0)
    p.add_argument("--camera", default="agentview", help="the Seeker's camera (/roi)")
    p.add_argument("--task", default=None)
    p.add_argument("--act", action="store_true", help="ask the policy (/act) with two frames")
    p.add_argument("--timeout", type=float, default=60.0)
    a = p.parse_args()
    if a.act:
        body = request_body(a.dataset, a.demo, a.frame, ["agentview", "robot0_eye_in_hand"], 2, a.task)
    else:
        body = request_body(a.dataset, a.demo, a.frame, [a.camera], 1, a.task)
    url = a.url.rstrip("/") + ("/act" if a.act else "/roi")
    req = urllib.request.Request(
        url, data=body, method="POST", headers={"content-type": "application/octet-stream"}
    )
    try:
        with urllib.request.urlopen(req, timeout=a.timeout) as r:
            print(r.read().decode())
    except urllib.error.HTTPError as e:
        print(e.read().decode())
        sys.exit(1)


if __name__ == "__main__":
    main()
