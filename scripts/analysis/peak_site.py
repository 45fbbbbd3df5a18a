#!/usr/bin/env python3
"""Where a ROI file's strongest patch lies (docs/experiments.md, "The `norm` row's box rule,
rescored").

For every frame: the centre of the fused map's strongest cell in the stored frame's pixels
(EfficientNet-Lite0's 14 x 14 grid, stride 16, offset 7.5, 224 input, through `roi/view`),
and whether it lies in the oracle box (`obs/oracle_bbox_agentview`), within 24 px of the end
effector (`obs/robot0_eef_pos` projected through the stored agentview calibration), in each
object's box (`obs/agentview_bbox_<object>`), or none of these. The classes overlap. Prints
the share of frames of each, over all frames and by stage (`obs/stage`: reach, grasp, carry,
place, release), and the most frequent peak cell of each.

  scripts/analysis/peak_site.py DATASET ROI_FILE
"""
import collections
import sys

import h5py
import numpy as np

from grid import G, OFFSET, STRIDE, to_frame

NEAR_PX = 24.0


def project(p, intrinsics, world_from_camera, width):
    """World point -> pixel of robosuite's stored frame (OpenGL camera, image flipped in x)."""
    cw = np.linalg.inv(world_from_camera)
    q = cw[:3, :3] @ p + cw[:3, 3]
    u = intrinsics[0, 0] * q[0] / -q[2] + intrinsics[0, 2]
    v = -intrinsics[1, 1] * q[1] / -q[2] + intrinsics[1, 2]
    return width - u, v


STAGES = ["reach", "grasp", "carry", "place", "release"]


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    data, rois = h5py.File(sys.argv[1], "r"), h5py.File(sys.argv[2], "r")
    first = data["data"][next(iter(rois["data"]))]["obs"]
    objects = sorted(
        k for k in first if k.startswith("agentview_bbox_") and not k.endswith("_visible")
    )
    names = ["oracle box", "near the eef"] + [o.removeprefix("agentview_bbox_") for o in objects]
    counts = collections.defaultdict(collections.Counter)
    cells = collections.defaultdict(collections.Counter)
    for demo in rois["data"]:
        fused, view = rois["data"][demo]["roi/fused"][:], rois["data"][demo]["roi/view"][:]
        obs = data["data"][demo]["obs"]
        width = obs["agentview_image"].shape[2]
        intr = obs["agentview_intrinsics"][:].reshape(-1, 3, 3)
        pose = obs["agentview_world_from_camera"][:].reshape(-1, 4, 4)
        eef, oracle, stage = obs["robot0_eef_pos"][:], obs["oracle_bbox_agentview"][:], obs["stage"][:]
        boxes = [obs[k][:] for k in objects]
        for t in range(fused.shape[0]):
            r, c = divmod(int(np.argmax(fused[t])), G)
            px, py = to_frame(view[t], c * STRIDE + OFFSET + STRIDE / 2, r * STRIDE + OFFSET + STRIDE / 2)
            inside = lambda b: b[0] <= px <= b[2] and b[1] <= py <= b[3]
            u, v = project(eef[t], intr[t], pose[t], width)
            sites = [inside(oracle[t]), np.hypot(px - u, py - v) < NEAR_PX]
            sites += [inside(b[t]) for b in boxes]
            for group in ("all", STAGES[int(stage[t])] if 0 <= stage[t] < len(STAGES) else str(stage[t])):
                counts[group]["frames"] += 1
                for k, hit in zip(names, sites):
                    counts[group][k] += hit
                counts[group]["none of these"] += not any(sites)
                cells[group][(r, c)] += 1
    print(f"{sys.argv[2]}: share of frames whose peak lies in each place (%)")
    cols = names + ["none of these"]
    print(f"  {'stage':8s} {'frames':>6s} " + " ".join(f"{k:>13s}" for k in cols) + "   most frequent cell")
    for group in ["all"] + [g for g in STAGES if g in counts]:
        n = counts[group]["frames"]
        cell, m = cells[group].most_common(1)[0]
        row = " ".join(f"{100 * counts[group][k] / n:13.1f}" for k in cols)
        print(f"  {group:8s} {n:6d} {row}   {cell} {100 * m / n:.1f}")


if __name__ == "__main__":
    main()
