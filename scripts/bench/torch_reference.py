#!/usr/bin/env python3
"""PyTorch (CPU) twin of `navthinker bench model`'s reference net.

Same net, same step, same timing rule as `ref_train_ms_b256` /
`ref_infer_ms_b256` (median of --iters after 2 warm-up repetitions):

  depth 1x64x64 -> conv3x3/s2/p1 1->32 -> 32->64 -> 64->64 (ReLU each)
  -> flatten 64*8*8 -> Linear 512 + ReLU -> GRUCell 512 (hidden zeros)
  -> actor Linear 4, critic Linear 1
  PPO step at batch 256: clipped surrogate (0.2) + 0.5 * value MSE
  - 0.01 * entropy, backward, clip_grad_norm_ 0.5, Adam(lr 2.5e-4, eps 1e-5)

Usage:  python3 scripts/bench/torch_reference.py [--threads 2] [--iters 10] [--batch 256] [--layers]
        --layers adds the per-layer forward/backward medians that
        `cargo run --release -p navthinker-model --example profile_reference` prints.
Needs:  pip install torch   (the CUDA wheel from PyPI runs on the CPU too)
Prints one JSON object.
"""
import argparse
import json
import time

import torch
import torch.nn as nn

WARMUP = 2


class ReferenceNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(1, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(64 * 8 * 8, 512), nn.ReLU())
        self.gru = nn.GRUCell(512, 512)
        self.actor = nn.Linear(512, 4)
        self.critic = nn.Linear(512, 1)

    def forward(self, depth, h):
        h = self.gru(self.cnn(depth), h)
        return self.actor(h), self.critic(h).squeeze(-1)


def median_ms(f, iters):
    for _ in range(WARMUP):
        f()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    n = len(ts)
    return ts[n // 2] if n % 2 else 0.5 * (ts[n // 2 - 1] + ts[n // 2])


def layer_profile(n):
    """Per-layer forward / backward medians (ms), as the Rust profile example."""
    def run(name, make_input, layer):
        x = make_input()

        def fwd():
            with torch.no_grad():
                layer(x).sum()

        def bwd_only():
            loss = layer(x).sum()
            t0 = time.perf_counter()
            loss.backward()
            return (time.perf_counter() - t0) * 1e3

        f = median_ms(fwd, 7)
        bwd_only()
        b = sorted(bwd_only() for _ in range(7))[3]
        return {"layer": name, "forward_ms": round(f, 1), "backward_ms": round(b, 1)}

    rows = []
    for cin, cout, s in [(1, 32, 64), (32, 64, 32), (64, 64, 16)]:
        conv = nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.ReLU())
        rows.append(run("conv %d->%d 3x3/2 on %dx%d + ReLU" % (cin, cout, s, s),
                        lambda: torch.rand(n, cin, s, s, requires_grad=True), conv))
    fc = nn.Sequential(nn.Linear(4096, 512), nn.ReLU())
    rows.append(run("linear 4096->512 + ReLU", lambda: torch.rand(n, 4096, requires_grad=True), fc))
    gru = nn.GRUCell(512, 512)
    h = torch.zeros(n, 512)
    rows.append(run("GRU cell 512 (hidden zeros)", lambda: torch.rand(n, 512, requires_grad=True),
                    lambda x: gru(x, h)))
    for m, k, nn_ in [(512, 128, 384), (2048, 128, 384), (1024, 1024, 1024)]:
        a, b = torch.randn(m, k), torch.randn(k, nn_)
        t = median_ms(lambda: a @ b, 7)
        rows.append({"matmul": "%dx%d . %dx%d" % (m, k, k, nn_), "ms": round(t, 3),
                     "gflops": round(2 * m * k * nn_ / t / 1e6, 1)})
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--layers", action="store_true", help="also time each layer alone")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    n = a.batch
    net = ReferenceNet()
    opt = torch.optim.Adam(net.parameters(), lr=2.5e-4, eps=1e-5)
    depth = torch.rand(n, 1, 64, 64)
    h0 = torch.zeros(n, 512)
    act = torch.tensor([(i * 7 + 3) % 4 for i in range(n)])
    adv = torch.randn(n)
    ret = torch.randn(n)
    old_logp = torch.full((n,), -1.386)

    def step():
        logits, v = net(depth, h0)
        logp_all = torch.log_softmax(logits, 1)
        logp = logp_all.gather(1, act[:, None]).squeeze(1)
        entropy = -(logp_all.exp() * logp_all).sum(1).mean()
        ratio = torch.exp(logp - old_logp)
        pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
        loss = pg + 0.5 * (v - ret).pow(2).mean() - 0.01 * entropy
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 0.5)
        opt.step()

    train = median_ms(step, a.iters)
    with torch.no_grad():
        infer = median_ms(lambda: net(depth, h0), a.iters)
    out = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "iters": a.iters,
        "params": sum(p.numel() for p in net.parameters()),
        "torch_ref_train_ms_b%d" % n: round(train, 2),
        "torch_ref_infer_ms_b%d" % n: round(infer, 2),
    }
    if a.layers:
        out["layers"] = layer_profile(n)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
