#!/usr/bin/env python3
"""How much of a demo's next action chunk can be told without looking?  (docs/decisions.md,
"One observation frame does not help the ROI")

Seeker's head is conditioned on the readout's contexts and the proprioception of both
observation frames, s_{t-1} and s_t (Diffusion Policy's two observation steps). The scripted
experts move in straight lines, so the eef velocity s_t - s_{t-1} already points where the arm
is going; if the history tells the action chunk about as well as the target's position does,
the action loss has little reason to look at the target (the paper's Limitations: "actions may
be predictable from proprioception or trajectory regularities").

For the README's quality datasets this fits k-nearest-neighbour regressors on the training
demos and scores them on the held-out demos (R², the share of the action chunk's variance
explained, actions min-max normalised to [-1, 1] as in training), per stage, from:
  s_t                     eef position + gripper opening of the current frame,
  s_{t-1}, s_t            the head's proprioception today,
  s_t + target            plus the stage's target object (what the ROI should find: the
                          object to pick while reaching and grasping, the place target
                          after) as its world offset from the end effector,
  s_{t-1}, s_t + target.

    .venv/bin/python scripts/analysis/action_shortcut.py [--data data/quality]
"""
import argparse

import h5py
import numpy as np

from stages import STAGES, target_object

TASKS = ("stack", "square")
HORIZON = 16


def load(path):
    """Per frame: stage, s_t, s_{t-1}, the stage target's world position, the action chunk."""
    rows = []
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SystemExit(f"{path}: cannot open as HDF5 ({e}); expected a dataset from `seeker sim collect`")
    with f:
        demos = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))
        for name in demos:
            d = f[f"data/{name}"]
            obs = d["obs"]
            objects = str(d.attrs.get("objects", "")).split(",")
            for key in ("stage", "stage_object", "stage_target", "robot0_eef_pos", "robot0_gripper_qpos"):
                if key not in obs:
                    raise SystemExit(f"{path}: data/{name}/obs/{key} is missing (expected a dataset from `seeker sim collect`)")
            s = np.hstack([obs["robot0_eef_pos"][:], obs["robot0_gripper_qpos"][:, :1]])
            stage = obs["stage"][:]
            # The object the ROI should find: the one being picked, then its target.
            pos = np.stack([obs[f"{o}_pos"][:] for o in objects], 1)
            target = pos[np.arange(len(s)), target_object(obs)]
            a = d["actions"][:]
            t = len(a)
            # Diffusion Policy's window: the chunk starts at the current frame, padded with the last action.
            idx = np.minimum(np.arange(t)[:, None] + np.arange(HORIZON)[None], t - 1)
            prev = np.vstack([s[:1], s[:-1]])
            rows.append((stage, s, prev, target, a[idx].reshape(t, -1)))
    return [np.concatenate(c) for c in zip(*rows)]


def knn_r2(x, y, xt, yt, k=10):
    """R² on (xt, yt) of the mean of the k nearest training rows; columns standardised, so
    each input counts alike."""
    mu, sd = x.mean(0), x.std(0) + 1e-8
    x, xt = (x - mu) / sd, (xt - mu) / sd
    pred = np.empty_like(yt)
    for i in range(0, len(xt), 512):
        d = ((xt[i:i + 512, None] - x[None]) ** 2).sum(-1)
        nn = np.argpartition(d, k, axis=1)[:, :k]
        pred[i:i + 512] = y[nn].mean(1)
    return 1 - ((pred - yt) ** 2).sum() / ((yt - yt.mean(0)) ** 2).sum()


def inputs(s, prev, target):
    """The four input sets of the module doc; s_{t-1} enters as the velocity s_t - s_{t-1} and
    the target as its offset from the end effector (the same information, in the form a
    nearest-neighbour regressor can use)."""
    vel, offset = s - prev, target - s[:, :3]
    return {
        "s_t": s,
        "s_{t-1}, s_t": np.hstack([s, vel]),
        "s_t + target": np.hstack([s, offset]),
        "s_{t-1}, s_t + target": np.hstack([s, vel, offset]),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/quality")
    ap.add_argument("--tasks", default=",".join(TASKS))
    args = ap.parse_args()
    for task in args.tasks.split(","):
        stage, s, prev, target, chunk = load(f"{args.data}/{task}_train.hdf5")
        stage_t, s_t, prev_t, target_t, chunk_t = load(f"{args.data}/{task}_test.hdf5")
        # Min-max to [-1, 1] over the training demos, as Seeker's normaliser does.
        lo, hi = chunk.min(0), chunk.max(0)
        scale = np.where(hi > lo, hi - lo, 1.0)
        chunk, chunk_t = 2 * (chunk - lo) / scale - 1, 2 * (chunk_t - lo) / scale - 1
        train, test = inputs(s, prev, target), inputs(s_t, prev_t, target_t)
        print(f"{task}: {len(chunk)} training / {len(chunk_t)} held-out frames; R² of the 16-step action chunk")
        print(f"  {'stage':8s}" + "".join(f"{k:>24s}" for k in train))
        for i, name in enumerate(STAGES):
            m, mt = stage == i, stage_t == i
            if m.sum() < 20 or mt.sum() < 5:
                continue
            r = [knn_r2(train[k][m], chunk[m], test[k][mt], chunk_t[mt]) for k in train]
            print(f"  {name:8s}" + "".join(f"{v:24.3f}" for v in r))


if __name__ == "__main__":
    main()
