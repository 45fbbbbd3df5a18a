#!/usr/bin/env python3
"""PyTorch reference for `seeker bench readout`: the same readout and conditional U-Net
(same shapes, same widths), one training step (forward, backward, AdamW) at the same batch
and thread count. Prints one JSON line.

usage: readout_torch.py SPEC.json
SPEC: {"batch": 64, "token_dim": 112, "down_dims": [256, 512, 1024], "steps": 5, "threads": 2,
       "attention": "softmax" | "entmax"}
With "entmax" the attention is the `entmax` package's entmax_bisect (alpha 1.3) over the
unscaled scores, as the authors' Seeker has it.
"""
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Film(nn.Module):
    def __init__(self, cin, hidden, dim):
        super().__init__()
        self.hidden, self.out = nn.Linear(cin, hidden), nn.Linear(hidden, 2 * dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, cond, x):
        g, b = self.out(F.mish(self.hidden(cond))).chunk(2, -1)
        return (1 + g) * x + b


class Readout(nn.Module):
    def __init__(self, token_dim, state_dim, task_dim, dim=384, heads=6, steps=2, hidden=256, grid=14,
                 attention="softmax"):
        super().__init__()
        self.attention = attention
        dh = dim // heads
        self.k, self.v = nn.Linear(token_dim, dim), nn.Linear(token_dim, dim)
        self.task, self.q = nn.Linear(task_dim, dim), nn.Linear(dim, dim)
        self.gate, self.o = nn.Linear(dh, dh), nn.Linear(dh, dim)
        self.film_s, self.film_c = Film(state_dim, hidden, dim), Film(dim, hidden, dim)
        self.heads, self.steps = heads, steps
        quarter = dim // 4
        omega = 1.0 / 10000 ** (torch.arange(quarter) / quarter)
        r, c = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
        r, c = r.flatten()[:, None] * omega, c.flatten()[:, None] * omega
        self.register_buffer("pos", torch.cat([r.sin(), r.cos(), c.sin(), c.cos()], -1))

    def forward(self, x, task, state):
        b, n, _ = x.shape
        h = self.heads
        k = (self.k(x) + self.pos).view(b, n, h, -1).transpose(1, 2)
        v = (self.v(x) + self.pos).view(b, n, h, -1).transpose(1, 2)
        dh = k.shape[-1]
        q = self.film_s(state, self.task(task))
        for _ in range(self.steps):
            qs = self.q(q).view(b, h, 1, dh)
            if self.attention == "entmax":
                from entmax import entmax_bisect
                a = entmax_bisect(qs @ k.transpose(2, 3), alpha=1.3, dim=-1)
            else:
                a = torch.softmax(qs @ k.transpose(2, 3) / math.sqrt(dh), -1)
            ctx = (a @ v).view(b, h, dh)
            w = torch.softmax((ctx * self.gate(qs.view(b, h, dh).mean(1))[:, None]).sum(-1), -1)
            context = self.o((ctx * w[..., None]).sum(1))
            fused = (a.view(b, h, n) * w[..., None]).sum(1)
            q = self.film_c(context, q)
        return context, fused, a.view(b, h, n), w


class Block(nn.Sequential):
    def __init__(self, cin, cout, k=5, g=8):
        super().__init__(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(g, cout), nn.Mish())


class Res(nn.Module):
    def __init__(self, cin, cout, cond):
        super().__init__()
        self.b1, self.b2 = Block(cin, cout), Block(cout, cout)
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * cout))
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, c):
        s, b = self.cond(c).unsqueeze(-1).chunk(2, 1)
        return self.b2(s * self.b1(x) + b) + self.res(x)


class Unet(nn.Module):
    def __init__(self, a, cond, dims, dsed=256):
        super().__init__()
        self.dsed = dsed
        self.step = nn.Sequential(nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed))
        cd = dsed + cond
        d = [a] + list(dims)
        self.down = nn.ModuleList(
            nn.ModuleList([Res(d[i], d[i + 1], cd), Res(d[i + 1], d[i + 1], cd),
                           nn.Conv1d(d[i + 1], d[i + 1], 3, 2, 1) if i + 1 < len(dims) else nn.Identity()])
            for i in range(len(dims)))
        self.mid = nn.ModuleList([Res(d[-1], d[-1], cd), Res(d[-1], d[-1], cd)])
        self.up = nn.ModuleList(
            nn.ModuleList([Res(d[i + 1] * 2, d[i], cd), Res(d[i], d[i], cd), nn.ConvTranspose1d(d[i], d[i], 4, 2, 1)])
            for i in reversed(range(1, len(dims))))
        self.final = nn.Sequential(Block(d[1], d[1]), nn.Conv1d(d[1], a, 1))

    def forward(self, x, t, cond):
        half = self.dsed // 2
        f = torch.exp(-torch.arange(half) * math.log(10000) / (half - 1))
        e = t[:, None].float() * f[None]
        g = torch.cat([self.step(torch.cat([e.sin(), e.cos()], -1)), cond], -1)
        x, skips = x.transpose(1, 2), []
        for r1, r2, down in self.down:
            x = r2(r1(x, g), g)
            skips.append(x)
            x = down(x)
        for r in self.mid:
            x = r(x, g)
        for r1, r2, up in self.up:
            x = up(r2(r1(torch.cat([x, skips.pop()], 1), g), g))
        return self.final(x).transpose(1, 2)


def main():
    spec = json.load(open(sys.argv[1]))
    torch.set_num_threads(spec["threads"])
    torch.manual_seed(0)
    b, td, dims = spec["batch"], spec["token_dim"], spec["down_dims"]
    readout = Readout(td, 5, 384, attention=spec.get("attention", "softmax"))
    task_proj = nn.Linear(384, 64)
    head = Unet(7, 2 * (384 + 5) + 64, dims)
    params = list(readout.parameters()) + list(task_proj.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    tokens, task = torch.randn(b, 2, 196, td), torch.randn(b, 384)
    state, actions = torch.randn(b, 2, 5), torch.rand(b, 16, 7) * 2 - 1
    ac = torch.cos((torch.arange(101) / 100 + 0.008) / 1.008 * math.pi / 2) ** 2

    def step():
        ctx, _, _, _ = readout(tokens.view(b * 2, 196, td), task.repeat_interleave(2, 0), state.view(b * 2, 5))
        cond = torch.cat([ctx.view(b, -1), state.view(b, -1), task_proj(task)], -1)
        t = torch.randint(0, 100, (b,))
        a = (ac[t + 1] / ac[0]).view(b, 1, 1)
        noise = torch.randn_like(actions)
        loss = F.mse_loss(head(a.sqrt() * actions + (1 - a).sqrt() * noise, t, cond), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(spec["steps"]):
        step()
    train_ms = 1e3 * (time.perf_counter() - t0) / spec["steps"]
    with torch.no_grad():
        t0 = time.perf_counter()
        readout(tokens.view(b * 2, 196, td), task.repeat_interleave(2, 0), state.view(b * 2, 5))
        fwd_ms = 1e3 * (time.perf_counter() - t0)
    print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(), "train_step_ms": train_ms,
                      "readout_forward_ms": fwd_ms, "params": sum(p.numel() for p in params)}))


if __name__ == "__main__":
    main()
