#!/usr/bin/env python3
"""What ROI could an attention map over these tokens give, if it were told where to look?
(docs/decisions.md, "A supervised attention map on the same tokens")

Seeker learns its map from the action loss alone. This probe asks the question underneath the
README's quality target: on the cached backbone tokens of the quality benchmark, how good is
the best attention map of the readout's form when it is *supervised* with the oracle box? Per
(task, stage), the logits over the 14 x 14 cells are

    l_i = x_i . w + b_i - a * |c_i - e - m|^2 / 224^2

(x_i the cell's token, c_i its centre, e the projected end-effector, b a per-cell prior, a, m a
learnt pull towards an offset from the gripper: what the readout's query can get from
proprioception through the position embedding). It is fitted on the training demos' centre
views by cross-entropy against the oracle box's cell coverage, and the held-out demos are scored
as `seeker eval-roi` scores Seeker: top-p 0.8 of softmax(l), tight box, hit rate on the stage's
target object, IoU with the oracle box, area, peak rate. Rows: the full probe, the probe without
tokens (priors only), and the probe with tokens but no gripper term. The stage is given, which
the readout has to infer from the gripper state.

    .venv/bin/python scripts/analysis/attention_ceiling.py [--data data/quality] [--iters 300]
"""
import argparse
import sys

import h5py
import numpy as np

from feature_cache import read_meta, read_tokens
from stages import STAGES, inside, target_boxes


def fail(msg):
    sys.exit(f"attention_ceiling: {msg}")


def project(eef, k, world_from_camera):
    """Pixel (u, v) of world points [T, 3] (seeker_sim::camera::Camera::project)."""
    m = world_from_camera.reshape(-1, 4, 4)
    d = eef - m[:, :3, 3]
    c = np.einsum("tji,tj->ti", m[:, :3, :3], d)
    k = k.reshape(-1, 3, 3)
    uvw = np.einsum("tij,tj->ti", k, c)
    return uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-6)


def load(root, name):
    meta = read_meta(f"{root}/{name}.features")
    g, stride = meta["grid"][0], meta["stride_px"]
    off = (meta["frame_px"][0] - 224) // 2
    out = {k: [] for k in ("tok", "oracle", "target", "stage", "eef")}
    path = f"{root}/{name}.hdf5"
    try:
        f = h5py.File(path, "r")
    except OSError:
        fail(f"{path}: cannot open; expected a robomimic HDF5 made by `seeker sim collect`")
    with f:
        for demo in meta["demos"]:
            dn = demo["name"]
            out["tok"].append(read_tokens(f"{root}/{name}.features", meta, demo)[:, 0])
            grp = f[f"data/{dn}"]
            obs = grp["obs"]
            try:
                stage = obs["stage"][:]
                target = target_boxes(obs, grp.attrs["objects"].split(","))
                oracle = obs["oracle_bbox_agentview"][:]
                eef = project(obs["robot0_eef_pos"][:], obs["agentview_intrinsics"][:], obs["agentview_world_from_camera"][:])
            except KeyError as e:
                fail(f"{path}: data/{dn}: missing {e}; expected the keys `seeker sim collect` writes")
            out["target"].append(target)
            out["oracle"].append(oracle)
            out["stage"].append(stage)
            out["eef"].append(eef)
    data = {k: np.concatenate(v) for k, v in out.items()}
    # Cell boxes in frame pixels: the receptive-field centre offset of `CellGeometry`.
    lo = np.arange(g) * stride + 7.5
    x0 = np.clip(lo, 0, 224) + off
    x1 = np.clip(lo + stride, 0, 224) + off
    cells = np.stack(np.meshgrid(np.arange(g), np.arange(g)), -1).reshape(-1, 2)  # (col, row)
    data["cell_box"] = np.stack([x0[cells[:, 0]], x0[cells[:, 1]], x1[cells[:, 0]], x1[cells[:, 1]]], 1)
    data["centre"] = (data["cell_box"][:, :2] + data["cell_box"][:, 2:]) / 2
    return data


def coverage(oracle, cell_box):
    """Fraction of each cell inside the oracle box, normalised over cells: [T, Np]."""
    ix = np.clip(np.minimum(oracle[:, None, 2], cell_box[None, :, 2]) - np.maximum(oracle[:, None, 0], cell_box[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(oracle[:, None, 3], cell_box[None, :, 3]) - np.maximum(oracle[:, None, 1], cell_box[None, :, 1]), 0, None)
    q = ix * iy
    s = q.sum(1, keepdims=True)
    return q / np.where(s > 0, s, 1), s[:, 0] > 0


class Probe:
    """logits [T, Np] = x w + b - a |c - e - m|^2; fitted with Adam on cross-entropy."""

    def __init__(self, dim, n, tokens, gripper):
        self.p = {"w": np.zeros(dim, np.float32), "b": np.zeros(n, np.float32), "a": np.zeros(1, np.float32), "m": np.zeros(2, np.float32)}
        self.tokens, self.gripper = tokens, gripper

    def logits(self, x, e, centre):
        l = np.broadcast_to(self.p["b"], x.shape[:2]).astype(np.float32)
        if self.tokens:
            l = l + x @ self.p["w"]
        if self.gripper:
            diff = (centre[None] - e[:, None, :] - self.p["m"] * 224) / 224
            l = l - self.p["a"][0] * (diff**2).sum(-1)
        return l

    def fit(self, x, e, centre, q, iters, lr=0.05):
        m = {k: np.zeros_like(v) for k, v in self.p.items()}
        v = {k: np.zeros_like(v) for k, v in self.p.items()}
        for it in range(1, iters + 1):
            l = self.logits(x, e, centre)
            p = np.exp(l - l.max(1, keepdims=True))
            p /= p.sum(1, keepdims=True)
            r = (p - q) / len(q)  # dCE/dl
            grad = {"b": r.sum(0), "w": np.zeros_like(self.p["w"]), "a": np.zeros(1, np.float32), "m": np.zeros(2, np.float32)}
            if self.tokens:
                grad["w"] = np.einsum("tn,tnd->d", r, x) + 1e-3 * self.p["w"]
            if self.gripper:
                diff = (centre[None] - e[:, None, :] - self.p["m"] * 224) / 224
                grad["a"] = np.array([-(r * (diff**2).sum(-1)).sum()], np.float32)
                grad["m"] = (2 * self.p["a"][0] * (r[..., None] * diff).sum((0, 1))).astype(np.float32)
            for k in self.p:
                m[k] = 0.9 * m[k] + 0.1 * grad[k]
                v[k] = 0.999 * v[k] + 0.001 * grad[k] ** 2
                self.p[k] -= lr * (m[k] / (1 - 0.9**it)) / (np.sqrt(v[k] / (1 - 0.999**it)) + 1e-8)
        return self


def roi_box(p, cell_box, top_p=0.8):
    """Tight box around the smallest cell set holding top_p of each row's mass (roi.rs)."""
    order = np.argsort(-p, axis=1, kind="stable")
    cum = np.cumsum(np.take_along_axis(p, order, 1), 1)
    n = (cum < top_p * cum[:, -1:]).sum(1) + 1
    keep = np.arange(p.shape[1])[None] < n[:, None]
    b = np.where(keep[..., None], cell_box[order], np.nan)
    return np.stack([np.nanmin(b[..., 0], 1), np.nanmin(b[..., 1], 1), np.nanmax(b[..., 2], 1), np.nanmax(b[..., 3], 1)], 1)


def iou(a, b):
    ix = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = ix * iy
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/quality")
    ap.add_argument("--iters", type=int, default=300)
    args = ap.parse_args()
    variants = (("tokens + gripper", True, True), ("gripper prior only", False, True), ("tokens, no gripper", True, False))
    for task in ("stack", "square"):
        train, test = load(args.data, f"{task}_train"), load(args.data, f"{task}_test")
        mu = train["tok"].reshape(-1, train["tok"].shape[-1]).mean(0, dtype=np.float64).astype(np.float32)
        sd = train["tok"].reshape(-1, train["tok"].shape[-1]).std(0, dtype=np.float64).astype(np.float32) + 1e-6
        print(f"{task}: {len(train['stage'])} training / {len(test['stage'])} held-out frames (hit / IoU / area % / peak %, all stages)")
        for title, tokens, gripper in variants:
            box = np.zeros((len(test["stage"]), 4), np.float32)
            peak = np.zeros(len(test["stage"]), bool)
            for s in np.unique(train["stage"]):
                tr = np.nonzero(train["stage"] == s)[0]
                te = np.nonzero(test["stage"] == s)[0]
                q, ok = coverage(train["oracle"][tr], train["cell_box"])
                tr = tr[ok]
                x = ((train["tok"][tr].astype(np.float32) - mu) / sd) if tokens else np.zeros((len(tr), q.shape[1], 1), np.float32)
                probe = Probe(x.shape[-1], q.shape[1], tokens, gripper)
                probe.fit(x, train["eef"][tr], train["centre"], q[ok], args.iters)
                if len(te) == 0:
                    continue
                xt = ((test["tok"][te].astype(np.float32) - mu) / sd) if tokens else np.zeros((len(te), q.shape[1], 1), np.float32)
                lt = probe.logits(xt, test["eef"][te], test["centre"])
                pt = np.exp(lt - lt.max(1, keepdims=True))
                pt /= pt.sum(1, keepdims=True)
                box[te] = roi_box(pt, test["cell_box"])
                peak[te] = inside(test["oracle"][te], *test["centre"][pt.argmax(1)].T)
            tc = (test["target"][:, :2] + test["target"][:, 2:]) / 2
            hit = inside(box, *tc.T)
            ious = iou(box, test["oracle"])
            area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]) / 240**2
            print(f"  {title:20s} {100 * hit.mean():5.1f} / {ious.mean():.3f} / {100 * area.mean():4.1f} / {100 * peak.mean():5.1f}")
            for s in np.unique(test["stage"]):
                m = test["stage"] == s
                print(f"    {STAGES[s]:8s} {m.sum():5d}  {100 * hit[m].mean():5.1f} / {ious[m].mean():.3f} / {100 * area[m].mean():4.1f} / {100 * peak[m].mean():5.1f}")


if __name__ == "__main__":
    main()
