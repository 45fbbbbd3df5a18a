#!/usr/bin/env python3
"""How local is the information in cached backbone tokens?  (docs/decisions.md, "Where the
action loss finds the cubes")

For the Stack datasets of the README's quality benchmark, a ridge probe is fitted on the
training demos' centre-view tokens and scored on the held-out demos: it predicts the pixel
centre of the other cube from (a) the single token under the held cube (carry, place) or under
the target cube (reach), (b) the mean of all tokens, (c) the corner token, (d) the token under
the predicted cube itself. If the token under the gripper already knew where the other cube
is, attention would not need to move there.

Then the same question under Random Overlay: on the training cache's augmented views (random
crops, about half of them overlaid), fitted on demos 0-79 and scored on demos 80-99, the mean of
all tokens and the token under cube B predict cube B's centre in the crop, on clean and on
overlaid views apart (docs/decisions.md, "A supervised attention map on the same tokens").

    .venv/bin/python scripts/analysis/token_locality.py [--data data/quality]
"""
import argparse

import h5py
import numpy as np

from feature_cache import read_meta, read_tokens, read_views


def load(root, split):
    cache = f"{root}/stack_{split}.features"
    meta = read_meta(cache)
    g = meta["grid"][0]
    rows = []
    with h5py.File(f"{root}/stack_{split}.hdf5", "r") as f:
        for demo in meta["demos"]:
            name = demo["name"]
            tok = read_tokens(cache, meta, demo)[:, 0].astype(np.float32)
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
    overlay_probe(args.data)


def augmented_views(root, lo, hi):
    """Carry + place frames of training demos lo..hi, every augmented view: mean token, token
    under cube B and cube B's centre in the crop, keyed by clean / overlaid."""
    cache = f"{root}/stack_train.features"
    meta = read_meta(cache)
    g, views = meta["grid"][0], meta["views"]
    out = {k: ([], [], []) for k in ("clean", "overlaid")}
    with h5py.File(f"{root}/stack_train.hdf5", "r") as f:
        for demo in meta["demos"][lo:hi]:
            name = demo["name"]
            tok = read_tokens(cache, meta, demo)
            crops = read_views(cache, demo)
            obs = f[f"data/{name}/obs"]
            stage, b = obs["stage"][:], obs["agentview_bbox_cubeB"][:]
            for i in np.nonzero(np.isin(stage, [2, 3]))[0]:
                for v in range(1, views):
                    crop = crops[i][v]
                    cx = (b[i, 0] + b[i, 2]) / 2 - crop["left"]
                    cy = (b[i, 1] + b[i, 3]) / 2 - crop["top"]
                    c = int(np.clip(cy // meta["stride_px"], 0, g - 1) * g + np.clip(cx // meta["stride_px"], 0, g - 1))
                    x = tok[i, v].astype(np.float32)
                    m, under, y = out["clean" if crop["overlay"] is None else "overlaid"]
                    m.append(x.mean(0))
                    under.append(x[c])
                    y.append([cx, cy])
    return {k: tuple(np.array(a) for a in v) for k, v in out.items()}


def overlay_probe(root):
    fit, score = augmented_views(root, 0, 80), augmented_views(root, 80, 100)
    print("carry + place, augmented views: cube B's centre in the crop")
    for k in ("clean", "overlaid"):
        (m, under, y), (mt, undert, yt) = fit[k], score[k]
        if len(y) == 0 or len(yt) == 0:
            print(f"  {k}: no such views in the cache")
            continue
        base = np.linalg.norm(yt - y.mean(0), axis=1).mean()
        print(f"  {k} ({len(y)} / {len(yt)} views; training mean {base:.1f} px)")
        for title, a, at in (("mean of all tokens", m, mt), ("token under cube B", under, undert)):
            print(f"    {title:30s} {np.linalg.norm(yt - ridge(a, y, at), axis=1).mean():5.1f} px")


if __name__ == "__main__":
    main()
