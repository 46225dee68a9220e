#!/usr/bin/env python3
"""Parity fixtures for loading Depth-Anything-V2's encoder (a DINOv2 ViT).

Builds the DINOv2 ViT that Depth-Anything-V2 wraps (patch conv, class
token, learned positions, pre-norm blocks with fused qkv and LayerScale,
final LayerNorm, eps 1e-6, exact GELU) in plain PyTorch with random
weights, under Depth-Anything-V2's key names (`pretrained.blocks.N.attn.qkv.weight`,
...; a `pretrained.mask_token` and a `depth_head.*` tensor ride along, as in
the real file), and writes

    OUT.pth            the state dict, torch.save
    OUT.safetensors    the same tensors as safetensors
    OUT.json           fixed inputs and the encoder's features on them:
                       norm(tokens) without the class token, [n, P, D];
                       under "resized", the same at other input sizes, the
                       position embeddings resampled as DINOv2's
                       interpolate_pos_encoding does (bicubic, scale
                       (G + 0.1) / M, no antialias)

    python scripts/dinov2_fixture.py model/tests/data/dinov2-tiny      # the small fixture model/tests/dinov2.rs reads (also at 42, 56)
    python scripts/dinov2_fixture.py DIR/vits --full                   # ViT-S/14 at 518 x 518 (Depth-Anything-V2 vits; also at 224)

Needs torch and safetensors.
"""

import argparse
import json
import math

import torch
from torch import nn
import torch.nn.functional as F
from safetensors.torch import save_file


class Attention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x):
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        a = torch.softmax(q @ k.transpose(-2, -1) * (d // self.heads) ** -0.5, -1)
        return self.proj((a @ v).transpose(1, 2).reshape(b, n, d))


class LayerScale(nn.Module):
    def __init__(self, d, init):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((d,), init))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, d, hidden):
        super().__init__()
        self.fc1 = nn.Linear(d, hidden)
        self.fc2 = nn.Linear(hidden, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, d, heads, mlp_ratio):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = Attention(d, heads)
        self.ls1 = LayerScale(d, 1e-5)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = Mlp(d, d * mlp_ratio)
        self.ls2 = LayerScale(d, 1e-5)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, c, d, p):
        super().__init__()
        self.proj = nn.Conv2d(c, d, p, p)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    def __init__(self, image, patch, d, layers, heads, mlp_ratio=4):
        super().__init__()
        grid = image // patch
        self.patch_embed = PatchEmbed(3, d, patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList(Block(d, heads, mlp_ratio) for _ in range(layers))
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def positions(self, h, w, patch):
        """The position embeddings for an h x w input: DINOv2's grid resampled when it differs."""
        n = self.pos_embed.shape[1] - 1
        m = int(math.sqrt(n))
        gh, gw = h // patch, w // patch
        if gh == m and gw == m:
            return self.pos_embed
        d = self.pos_embed.shape[-1]
        grid = self.pos_embed[:, 1:].reshape(1, m, m, d).permute(0, 3, 1, 2)
        # DINOv2 (and Depth-Anything-V2's copy): offset 0.1 on the target grid, the scale factor given, no antialias.
        grid = F.interpolate(grid, scale_factor=((gh + 0.1) / m, (gw + 0.1) / m), mode="bicubic", antialias=False)
        assert grid.shape[-2:] == (gh, gw)
        return torch.cat([self.pos_embed[:, :1], grid.permute(0, 2, 3, 1).reshape(1, gh * gw, d)], 1)

    def forward(self, x):
        h, w = x.shape[-2:]
        patch = self.patch_embed.proj.kernel_size[0]
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1) + self.positions(h, w, patch)
        for b in self.blocks:
            x = b(x)
        return self.norm(x)[:, 1:]


class DepthAnythingShell(nn.Module):
    """Depth-Anything-V2's top level: the encoder as `pretrained`, the DPT head as `depth_head`."""

    def __init__(self, vit):
        super().__init__()
        self.pretrained = vit
        self.depth_head = nn.Linear(4, 4)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="path prefix: OUT.pth, OUT.safetensors, OUT.json")
    ap.add_argument("--full", action="store_true", help="ViT-S/14 at 518 (D 384, 12 blocks, 6 heads) instead of the tiny fixture")
    ap.add_argument("--inputs", type=int, default=2)
    ap.add_argument("--sizes", default=None, help="other input sizes, comma separated (default: 42,56; with --full 224)")
    a = ap.parse_args()
    torch.manual_seed(0)
    cfg = dict(image=518, patch=14, d=384, layers=12, heads=6) if a.full else dict(image=28, patch=14, d=24, layers=2, heads=2)
    vit = DinoV2(**cfg)
    with torch.no_grad():
        for name, p in vit.named_parameters():
            # Random weights with real scales; LayerScale and the norms away from their init so a mix-up shows.
            if name.endswith("gamma"):
                p.copy_(torch.rand_like(p) * 0.5 + 0.1)
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn_like(p))
            else:
                p.copy_(torch.randn_like(p) * 0.05)
    model = DepthAnythingShell(vit).eval()
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    torch.save(sd, a.out + ".pth")
    save_file(sd, a.out + ".safetensors")
    x = torch.rand(a.inputs, 3, cfg["image"], cfg["image"])
    with torch.no_grad():
        feats = vit(x)
    resized = []
    for s in [int(v) for v in (a.sizes or ("224" if a.full else "42,56")).split(",") if v]:
        xs = torch.rand(a.inputs, 3, s, s)
        with torch.no_grad():
            fs = vit(xs)
        resized.append({"image": s, "input_shape": list(xs.shape), "input": xs.flatten().tolist(), "features_shape": list(fs.shape), "features": fs.flatten().tolist()})
    with open(a.out + ".json", "w") as f:
        json.dump({"config": cfg, "input_shape": list(x.shape), "input": x.flatten().tolist(),
                   "features_shape": list(feats.shape), "features": feats.flatten().tolist(), "resized": resized}, f)
    print(f"{a.out}.pth / .safetensors / .json: {sum(v.numel() for v in sd.values())} scalars, features {list(feats.shape)}")


if __name__ == "__main__":
    main()
