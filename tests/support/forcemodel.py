"""A tiny force model for tests of the network, the repository and the offline metrics."""

from __future__ import annotations

import torch

from common.forcemodel.net import ForceNet, NetConfig


def tiny_net(output_dim: int = 3, seed: int = 0) -> ForceNet:
    """A small trained-looking net: 6 inputs, normalised on random samples, its mixture's
    components made distinct (larger head weights); eval mode."""
    torch.manual_seed(seed)
    net = ForceNet(NetConfig(output_dim=output_dim, hidden=4, layers=1, components=3, window=4))
    g = torch.Generator().manual_seed(seed + 1)
    v = torch.randn(200, 6, generator=g) * torch.tensor([0.1, 0.2, 0.01, 0.5, 0.3, 0.2]) + 0.05
    f = torch.randn(200, output_dim, generator=g) * 4.0 + 10.0  # out_std ≈ 4: correction ≠ 0
    net.set_normalisation(v, f)
    with torch.no_grad():  # larger head weights: components that differ visibly
        net.head.weight.mul_(3.0)
    net.eval()
    return net
