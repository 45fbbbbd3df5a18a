#!/usr/bin/env python3
"""Where does each attention head look, and how much weight does its gate give it?
(docs/decisions.md, "A supervised attention map on the same tokens")

`seeker eval-roi` scores the fused map, after the two lowest-weighted heads are dropped. This
reads the per-head maps `seeker extract` writes (`roi/head_maps`, `roi/head_weights`) and, per
head, prints the peak rate on the oracle box (the head's strongest cell centre inside it), the
peak rate on the stage's target object alone (the picked object while reaching and grasping,
the place target from carrying on, as eval-roi's hit rate counts it), the mean mass inside the
oracle box and the head's mean weight; all stages, then per stage.

    .venv/bin/python scripts/analysis/head_maps.py --dataset data/quality/stack_test.hdf5 --rois R.hdf5
"""
import argparse
import sys

import h5py
import numpy as np

from stages import STAGES, inside, target_boxes


def fail(msg):
    sys.exit(f"head_maps: {msg}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--rois", required=True)
    ap.add_argument("--stride", type=float, default=16.0, help="cell stride in backbone-input pixels")
    ap.add_argument("--offset", type=float, default=7.5, help="receptive-field offset of cell 0 (EfficientNet-Lite0: 7.5)")
    args = ap.parse_args()
    rows = {k: [] for k in ("oracle_peak", "target_peak", "mass", "weight", "stage")}
    try:
        f, r = h5py.File(args.dataset, "r"), h5py.File(args.rois, "r")
    except OSError as e:
        fail(f"cannot open: {e}")
    with f, r:
        for dn in f["data"]:
            grp, obs = f[f"data/{dn}"], f[f"data/{dn}/obs"]
            try:
                roi = r[f"data/{dn}/roi"]
                maps, weights, view = roi["head_maps"][:], roi["head_weights"][:], roi["view"][:]
                stage = obs["stage"][:]
                tbox = target_boxes(obs, grp.attrs["objects"].split(","))
                oracle = obs["oracle_bbox_agentview"][:]
            except KeyError as e:
                fail(f"{args.dataset} / {args.rois}: data/{dn}: missing {e}; expected `seeker sim collect` keys and `seeker extract` output")
            t, _, n = maps.shape
            g = int(round(np.sqrt(n)))
            if g * g != n:
                fail(f"{args.rois}: data/{dn}/roi/head_maps: expected a square grid, found {n} cells")
            # Cell centres in frame pixels through each frame's view crop (top, left, side).
            centre = np.arange(g) * args.stride + args.offset + args.stride / 2
            scale = view[:, 2:3] / 224.0
            cx = view[:, 1:2] + centre[None] * scale  # [T, g]
            cy = view[:, 0:1] + centre[None] * scale
            peak = maps.argmax(-1)  # [T, H]
            px = np.take_along_axis(cx, peak % g, 1)
            py = np.take_along_axis(cy, peak // g, 1)
            rows["oracle_peak"].append(inside(oracle[:, None], px, py))
            rows["target_peak"].append(inside(tbox[:, None], px, py))
            gx = np.repeat(cx[:, None, :], g, 1).reshape(t, n)
            gy = np.repeat(cy[:, :, None], g, 2).reshape(t, n)
            rows["mass"].append((maps * inside(oracle[:, None], gx, gy)[:, None]).sum(-1))
            rows["weight"].append(weights)
            rows["stage"].append(stage)
    a = {k: np.concatenate(v) for k, v in rows.items()}
    heads = a["weight"].shape[1]
    print(f"{len(a['stage'])} frames; per head {' '.join(f'{h:>5d}' for h in range(heads))}")
    for s in [None] + sorted(set(a["stage"].tolist())):
        m = np.ones(len(a["stage"]), bool) if s is None else a["stage"] == s
        print(f"{'all' if s is None else STAGES[s]:8s} {m.sum():5d} frames")
        for k, title in (("oracle_peak", "peak in oracle box %"), ("target_peak", "peak on target %"), ("mass", "mass in oracle box %"), ("weight", "gate weight %")):
            print(f"  {title:22s} {' '.join(f'{100 * v:5.1f}' for v in a[k][m].mean(0))}")


if __name__ == "__main__":
    main()
