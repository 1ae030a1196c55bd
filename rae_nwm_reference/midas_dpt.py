"""PyTorch MiDaS DPT (``DPTDepthModel``, backbone ``vitl16_384``, readout ``project``), by hand.

Written from MiDaS's ``midas/dpt_depth.py``, ``midas/blocks.py``, ``midas/backbones/vit.py`` and
``midas/backbones/utils.py`` and timm's ``VisionTransformer`` as MiDaS drives it, so that nothing
needs timm or the MiDaS repository here. Module and parameter names reproduce the real
``dpt_large_384.pt`` state-dict keys (``pretrained.model.*`` for the timm ViT, including its unused
final ``norm`` and classifier ``head``; ``pretrained.act_postprocess{1..4}.{0,3,4}``;
``scratch.layer{1..4}_rn``, ``scratch.refinenet{1..4}``, ``scratch.output_conv.{0,2,4}``).

Channels-first call ``model(x [B, 3, H, W]) -> depth [B, H, W]``; ``depth_l1`` is the authors'
``evaluate.py`` ``DepthConsistencyMetric.forward`` with the per-image values and the first raw
depth map kept.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DPT_LARGE = dict(width=1024, depth=24, heads=16, mlp_dim=4096, patch_size=16, pos_grid=24, hooks=(5, 11, 17, 23),
                 reassemble=(256, 512, 1024, 1024), features=256, head_features=32, num_classes=1000)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        att = (q @ k.transpose(-2, -1) * (c // self.heads) ** -0.5).softmax(dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, mlp_dim)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)


class VisionTransformer(nn.Module):
    """timm's ViT parameters; ``forward_flex`` is MiDaS's (position table resized bilinearly)."""

    def __init__(self, width, depth, heads, mlp_dim, patch_size, pos_grid, num_classes):
        super().__init__()
        self.patch = patch_size
        self.patch_embed = PatchEmbed(patch_size, width)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, width))
        self.blocks = nn.ModuleList([Block(width, heads, mlp_dim) for _ in range(depth)])
        self.norm = nn.LayerNorm(width, eps=1e-6)  # unused by DPT: the hooks read block outputs
        self.head = nn.Linear(width, num_classes)  # ImageNet classifier, unused by DPT

    def resized_pos_embed(self, gh: int, gw: int):
        tok, grid = self.pos_embed[:, :1], self.pos_embed[0, 1:]
        g = int(round(grid.shape[0] ** 0.5))
        grid = grid.reshape(1, g, g, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(gh, gw), mode="bilinear")
        return torch.cat([tok, grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], dim=1)

    def forward_flex(self, x, hooks):
        b, _, h, w = x.shape
        pos = self.resized_pos_embed(h // self.patch, w // self.patch)
        x = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1) + pos
        out = []
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i in hooks:
                out.append(x)
        return out


class ProjectReadout(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, x):
        readout = x[:, :1].expand_as(x[:, 1:])
        return self.project(torch.cat([x[:, 1:], readout], dim=-1))


class Transpose(nn.Module):
    def forward(self, x):
        return x.transpose(1, 2)


def act_postprocess(stage: int, width: int, out: int, grid: int) -> nn.Sequential:
    layers = [ProjectReadout(width), Transpose(), nn.Unflatten(2, (grid, grid)), nn.Conv2d(width, out, 1)]
    if stage in (0, 1):
        layers.append(nn.ConvTranspose2d(out, out, kernel_size=4 >> stage, stride=4 >> stage))
    elif stage == 3:
        layers.append(nn.Conv2d(out, out, kernel_size=3, stride=2, padding=1))
    return nn.Sequential(*layers)


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x):
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, *xs, size=None):
        out = xs[0]
        if len(xs) == 2:
            out = out + self.resConfUnit1(xs[1])
        out = self.resConfUnit2(out)
        resize = {"scale_factor": 2} if size is None else {"size": size}
        return self.out_conv(F.interpolate(out, **resize, mode="bilinear", align_corners=True))


class Interpolate(nn.Module):
    def forward(self, x):
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class DPTDepth(nn.Module):
    def __init__(self, width, depth, heads, mlp_dim, patch_size, pos_grid, hooks, reassemble, features,
                 head_features, num_classes):
        super().__init__()
        self.hooks = tuple(hooks)
        self.pretrained = nn.Module()
        self.pretrained.model = VisionTransformer(width, depth, heads, mlp_dim, patch_size, pos_grid, num_classes)
        for s in range(4):
            setattr(self.pretrained, f"act_postprocess{s + 1}", act_postprocess(s, width, reassemble[s], pos_grid))
        self.scratch = nn.Module()
        for s in range(4):
            setattr(self.scratch, f"layer{s + 1}_rn", nn.Conv2d(reassemble[s], features, 3, padding=1, bias=False))
        for s in range(4):
            setattr(self.scratch, f"refinenet{s + 1}", FeatureFusionBlock(features))
        self.scratch.output_conv = nn.Sequential(
            nn.Conv2d(features, features // 2, 3, padding=1), Interpolate(),
            nn.Conv2d(features // 2, head_features, 3, padding=1), nn.ReLU(True),
            nn.Conv2d(head_features, 1, 1), nn.ReLU(True), nn.Identity(),
        )

    def forward(self, x):
        b, _, h, w = x.shape
        p = self.pretrained.model.patch
        layers = []
        for s, tokens in enumerate(self.pretrained.model.forward_flex(x, self.hooks)):
            post = getattr(self.pretrained, f"act_postprocess{s + 1}")
            y = post[0:2](tokens).unflatten(2, (h // p, w // p))  # MiDaS re-unflattens at the input's grid
            layers.append(getattr(self.scratch, f"layer{s + 1}_rn")(post[3:](y)))
        sc = self.scratch
        path = sc.refinenet4(layers[3], size=layers[2].shape[2:])
        path = sc.refinenet3(path, layers[2], size=layers[1].shape[2:])
        path = sc.refinenet2(path, layers[1], size=layers[0].shape[2:])
        path = sc.refinenet1(path, layers[0])
        return sc.output_conv(path).squeeze(dim=1)


def randomize_(model: DPTDepth, seed: int = 0) -> DPTDepth:
    """Seeded random weights with every tensor mattering: weights N(0, 1/fan_in) (activations keep
    their scale through the stack), normal tokens, biases and LayerNorm affines, and a positive
    final bias so the non-negative depth is not all zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if name.endswith(("cls_token", "pos_embed")):
                p.copy_(0.5 * noise)
            elif "norm" in name.rsplit(".", 2)[-2]:
                p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.2 * noise)
            elif name.endswith("bias"):
                p.copy_(0.1 * noise)
            else:  # the x4 / x2 ConvTranspose2d (kernel = stride) weights are [in, out, k, k]: fan-in is `in`
                transposed = name.startswith(("pretrained.act_postprocess1.4", "pretrained.act_postprocess2.4"))
                p.copy_(noise / (p.shape[0] if transposed else p[0].numel()) ** 0.5)
        model.scratch.output_conv[4].bias.fill_(0.5)
    return model


def depth_l1(model: DPTDepth, img0, img1, input_size: int = 384):
    """The authors' DepthConsistencyMetric on ``[B, 3, H, W]`` images in [0, 1]:
    ``(scalar, per image [B], img0's depth [B, S, S])``."""
    def prep(x):
        x = F.interpolate(x, size=(input_size, input_size), mode="bicubic", align_corners=False, antialias=True)
        return (x - 0.5) / 0.5

    def norm(d):
        flat = d.flatten(1)
        lo, hi = flat.min(1)[0].view(-1, 1, 1), flat.max(1)[0].view(-1, 1, 1)
        return (d - lo) / (hi - lo + 1e-6)

    with torch.no_grad():
        depth0, depth1 = model(prep(img0)), model(prep(img1))
    diff = torch.abs(norm(depth0) - norm(depth1))
    return diff.mean(), diff.flatten(1).mean(1), depth0
