"""PyTorch LPIPS v0.1 (AlexNet) with torchvision's and lpips's module and parameter names, written
by hand (torchvision and lpips do not import here). ``AlexNet().state_dict()`` has the keys of
``alexnet-owt-7be5be79.pth``; ``LPIPS.lin_state_dict()`` those of lpips's ``weights/v0.1/alex.pth``
(``lin{k}.model.1.weight``; index 0 of each ``model`` is the Dropout). Forward as
``lpips.LPIPS.forward(in0, in1, normalize=True)``.
"""

from __future__ import annotations

import torch
from torch import nn


class AlexNet(nn.Module):
    """torchvision ``AlexNet``; ``hidden`` (4096 in the real file) only sizes the unused classifier."""

    def __init__(self, num_classes: int = 1000, hidden: int = 4096):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
        )
        self.avgpool = nn.AdaptiveAvgPool2d((6, 6))
        self.classifier = nn.Sequential(
            nn.Dropout(), nn.Linear(256 * 6 * 6, hidden), nn.ReLU(inplace=True),
            nn.Dropout(), nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, num_classes),
        )


class NetLinLayer(nn.Module):
    def __init__(self, cin):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(cin, 1, 1, stride=1, padding=0, bias=False))


class LPIPS(nn.Module):
    """lpips ``LPIPS(net="alex", version="0.1")``: slices of AlexNet ``features`` at the 5 ReLUs."""

    def __init__(self, alexnet: AlexNet):
        super().__init__()
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188])[None, :, None, None])
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450])[None, :, None, None])
        f = alexnet.features
        self.slices = nn.ModuleList([nn.Sequential(*[f[i] for i in range(a, b)])
                                     for a, b in ((0, 2), (2, 5), (5, 8), (8, 10), (10, 12))])
        self.lins = nn.ModuleList([NetLinLayer(c) for c in (64, 192, 384, 256, 256)])

    def lin_state_dict(self) -> dict[str, torch.Tensor]:
        return {f"lin{k}.model.1.weight": lin.model[1].weight.detach().clone() for k, lin in enumerate(self.lins)}

    @staticmethod
    def normalize_tensor(x, eps=1e-10):
        return x / (torch.sqrt(torch.sum(x ** 2, dim=1, keepdim=True)) + eps)

    def forward(self, in0, in1):
        """``[N, 3, H, W]`` in [0, 1] each -> ``[N, 1, 1, 1]``."""
        h0, h1 = (((2 * x - 1) - self.shift) / self.scale for x in (in0, in1))
        val = 0
        for sl, lin in zip(self.slices, self.lins):
            h0, h1 = sl(h0), sl(h1)
            d = (self.normalize_tensor(h0) - self.normalize_tensor(h1)) ** 2
            val = val + lin.model(d).mean([2, 3], keepdim=True)
        return val


def random_lpips(seed: int = 0, hidden: int = 4096) -> tuple[AlexNet, LPIPS]:
    """Random AlexNet (default torch init, biases randomized) and random non-negative lin weights
    (trained LPIPS heads are clamped >= 0)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    alexnet = AlexNet(hidden=hidden)
    model = LPIPS(alexnet)
    with torch.no_grad():
        for m in alexnet.features:
            if isinstance(m, nn.Conv2d):
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.05)
        for lin in model.lins:
            lin.model[1].weight.copy_(torch.rand(lin.model[1].weight.shape, generator=g))
    return alexnet.eval(), model.eval()
