#!/usr/bin/env python3
"""PyTorch reference for `seeker bench policy`: the same policy modules and shapes (per view a
token MLP, spatial-softmax keypoints and a projection; box FiLM on the agentview feature; the
fusion layer; Diffusion Policy's conditional U-Net from readout_torch.py), one training step
(forward, backward, AdamW) at the same batch and thread count. Prints one JSON line.

usage: policy_torch.py SPEC.json
"""
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

from readout_torch import Unet


class Pool(nn.Module):
    def __init__(self, n, d, hidden, k, out):
        super().__init__()
        self.token, self.logits, self.out = nn.Linear(d, hidden), nn.Linear(hidden, k), nn.Linear(2 * k, out)
        side = int(math.isqrt(n))
        r, c = torch.meshgrid(torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij")
        self.register_buffer("xy", torch.stack([c.flatten(), r.flatten()], -1))

    def forward(self, x):
        a = torch.softmax(self.logits(F.relu(self.token(x))), 1).transpose(1, 2)
        return self.out((a @ self.xy).flatten(1))


def main():
    s = json.load(open(sys.argv[1]))
    torch.set_num_threads(s["threads"])
    torch.manual_seed(0)
    b, n, d, to = s["batch"], s["tokens"], s["token_dim"], s["n_obs"]
    f = s["feature_dim"]
    agent = Pool(n, d, s["token_hidden"], s["keypoints"], f)
    eye = Pool(n, d, s["token_hidden"], s["keypoints"], f)
    film = nn.Linear(3, 2 * f)
    fuse = nn.Linear(s["state_dim"] + 2 * f, s["fused_dim"])
    head = Unet(s["action_dim"], to * s["fused_dim"], s["down_dims"])
    mods = [agent, eye, fuse, head] + ([film] if s["film"] else [])
    params = [p for m in mods for p in m.parameters()]
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    ta, te = torch.randn(b * to, n, d), torch.randn(b * to, n, d)
    box, state = torch.rand(b * to, 3) * 2 - 1, torch.randn(b * to, s["state_dim"])
    actions = torch.rand(b, s["horizon"], s["action_dim"]) * 2 - 1
    ac = torch.cos((torch.arange(101) / 100 + 0.008) / 1.008 * math.pi / 2) ** 2

    def step():
        fa = agent(ta)
        if s["film"]:
            g, bt = film(box).chunk(2, -1)
            fa = fa * (1 + g) + bt
        cond = fuse(torch.cat([state, fa, eye(te)], -1)).view(b, -1)
        t = torch.randint(0, 100, (b,))
        a = (ac[t + 1] / ac[0]).view(b, 1, 1)
        noise = torch.randn_like(actions)
        loss = F.mse_loss(head(a.sqrt() * actions + (1 - a).sqrt() * noise, t, cond), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(s["steps"]):
        step()
    ms = 1e3 * (time.perf_counter() - t0) / s["steps"]
    print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(), "train_step_ms": ms,
                      "params": sum(p.numel() for p in params)}))


if __name__ == "__main__":
    main()
