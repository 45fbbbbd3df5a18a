#!/usr/bin/env python3
"""Rescore a ROI file's maps under another box rule (docs/experiments.md, "The `norm` row's
box rule, rescored").

Copies ROI_FILE to OUT with every `roi/box` redrawn from its `roi/fused` map and `roi/view`
crop: the top-p nucleus of the fused map (ties by index, as `seeker_model::roi`), optionally
only its 8-connected part of largest mass, and the tight box of its cells or the square around
it (the larger side, centred, inside the grid). EfficientNet-Lite0's 14 x 14 grid (stride 16,
offset 7.5, 224 input). With RULE=square and TOP_P=0.8 it reproduces `seeker extract`'s
authors' boxes exactly. Score OUT with `seeker eval-roi --dataset D --rois OUT`.

  scripts/analysis/rebox.py ROI_FILE OUT RULE TOP_P     # RULE: tight, square, cc-tight, cc-square
"""
import shutil
import sys

import h5py
import numpy as np

from grid import G, INPUT, OFFSET, STRIDE, to_frame


def largest_part(mask, fused):
    """The 8-connected part of `mask` [G, G] with the most mass of `fused` [G, G]."""
    seen = np.zeros_like(mask)
    best, best_mass = mask, -1.0
    for r0, c0 in zip(*np.nonzero(mask)):
        if seen[r0, c0]:
            continue
        part, stack = np.zeros_like(mask), [(r0, c0)]
        seen[r0, c0] = True
        while stack:
            r, c = stack.pop()
            part[r, c] = True
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if 0 <= rr < G and 0 <= cc < G and mask[rr, cc] and not seen[rr, cc]:
                        seen[rr, cc] = True
                        stack.append((rr, cc))
        mass = fused[part].sum()
        if mass > best_mass:
            best, best_mass = part, mass
    return best


def main():
    if len(sys.argv) != 5 or sys.argv[3] not in ("tight", "square", "cc-tight", "cc-square"):
        sys.exit(__doc__)
    src, out, rule, top_p = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    shutil.copy(src, out)
    clip = lambda v: min(max(v, 0.0), INPUT)
    with h5py.File(out, "r+") as f:
        for demo in f["data"]:
            g = f["data"][demo]["roi"]
            fused, view, boxes = g["fused"][:].astype(np.float64), g["view"][:], g["box"][:]
            for t in range(fused.shape[0]):
                m = fused[t]
                order = np.argsort(-m, kind="stable")
                k = int(np.searchsorted(np.cumsum(m[order]), top_p * m.sum()) + 1)
                mask = np.zeros(G * G, bool)
                mask[order[:k]] = True
                mask = mask.reshape(G, G)
                if rule.startswith("cc"):
                    mask = largest_part(mask, m.reshape(G, G))
                rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
                r0, r1, c0, c1 = rows[0], rows[-1], cols[0], cols[-1]
                if rule.endswith("square"):
                    side = min(max(r1 - r0 + 1, c1 - c0 + 1), G)
                    start = lambda lo, hi: min(max((lo + hi + 1 - side) // 2, 0), G - side)
                    r0, c0 = start(r0, r1), start(c0, c1)
                    r1, c1 = r0 + side - 1, c0 + side - 1
                x0, y0 = clip(c0 * STRIDE + OFFSET), clip(r0 * STRIDE + OFFSET)
                x1, y1 = clip((c1 + 1) * STRIDE + OFFSET), clip((r1 + 1) * STRIDE + OFFSET)
                boxes[t] = [*to_frame(view[t], x0, y0), *to_frame(view[t], x1, y1)]
            g["box"][...] = boxes


if __name__ == "__main__":
    main()
