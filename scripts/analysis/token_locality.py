#!/usr/bin/env python3
"""How local is the information in cached backbone tokens?  (docs/decisions.md, "Where the
action loss finds the cubes")

For the Stack datasets of the README's quality benchmark, a ridge probe is fitted on the
training demos' centre-view tokens and scored on the held-out demos: it predicts the pixel
centre of the other cube from (a) the single token under the held cube (carry, place) or under
the target cube (reach), (b) the mean of all tokens, (c) the corner token, (d) the token under
the predicted cube itself. If the token under the gripper already knew where the other cube
is, attention would not need to move there.

    .venv/bin/python scripts/analysis/token_locality.py [--data data/quality]
"""
import argparse
import json

import h5py
import numpy as np


def load(root, split):
    meta = json.load(open(f"{root}/stack_{split}.features/meta.json"))
    g, d, views = meta["grid"][0], meta["dim"], meta["views"]
    rows = []
    with h5py.File(f"{root}/stack_{split}.hdf5", "r") as f:
        for demo in meta["demos"]:
            name, t = demo["name"], demo["frames"]
            raw = np.fromfile(f"{root}/stack_{split}.features/{name}.tokens.f16", dtype=np.float16)
            if raw.size != t * views * g * g * d:
                raise SystemExit(f"{name}.tokens.f16: expected {t}x{views}x{g * g}x{d} halves, found {raw.size}")
            tok = raw.reshape(t, views, g * g, d)[:, 0].astype(np.float32)
            obs = f[f"data/{name}/obs"]
            rows.append((tok, obs["stage"][:], obs["agentview_bbox_cubeA"][:], obs["agentview_bbox_cubeB"][:]))
    return rows, g, meta["stride_px"], (meta["frame_px"][0] - 224) // 2


def cell(box, g, stride, off):
    cx = (box[:, 0] + box[:, 2]) / 2 - off
    cy = (box[:, 1] + box[:, 3]) / 2 - off
    idx = np.clip((cy // stride).astype(int), 0, g - 1) * g + np.clip((cx // stride).astype(int), 0, g - 1)
    return idx, np.stack([cx, cy], 1)


def probe_inputs(rows, stages, src, tgt, g, stride, off):
    x = {k: [] for k in ("token under the source cube", "mean of all tokens", "corner token", "token under the predicted cube")}
    y = []
    for tok, stage, a, b in rows:
        m = np.isin(stage, stages)
        if not m.any():
            continue
        boxes = {"A": a[m], "B": b[m]}
        cs, _ = cell(boxes[src], g, stride, off)
        ct, yt = cell(boxes[tgt], g, stride, off)
        t = tok[m]
        i = np.arange(len(t))
        for k, v in zip(x, (t[i, cs], t.mean(1), t[:, 0], t[i, ct])):
            x[k].append(v)
        y.append(yt)
    return {k: np.concatenate(v) for k, v in x.items()}, np.concatenate(y)


def ridge(x, y, xt, lam=10.0):
    mu, sd = x.mean(0), x.std(0) + 1e-6
    x, xt = (x - mu) / sd, (xt - mu) / sd
    x = np.hstack([x, np.ones((len(x), 1))])
    xt = np.hstack([xt, np.ones((len(xt), 1))])
    w = np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ y)
    return xt @ w


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/quality")
    args = ap.parse_args()
    train, g, stride, off = load(args.data, "train")
    test, _, _, _ = load(args.data, "test")
    for title, stages, src, tgt in (
        ("carry + place: cube B's centre, source = the held cube A", [2, 3], "A", "B"),
        ("reach: cube A's centre, source = cube B", [0], "B", "A"),
    ):
        x, y = probe_inputs(train, stages, src, tgt, g, stride, off)
        xt, yt = probe_inputs(test, stages, src, tgt, g, stride, off)
        base = np.linalg.norm(yt - y.mean(0), axis=1).mean()
        print(f"{title}: {len(y)} training / {len(yt)} held-out frames; the training mean misses by {base:.1f} px")
        for k in x:
            err = np.linalg.norm(yt - ridge(x[k], y, xt[k]), axis=1).mean()
            print(f"  {k:32s} {err:5.1f} px")


if __name__ == "__main__":
    main()
