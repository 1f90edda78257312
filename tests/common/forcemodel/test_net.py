"""The Bi-GRU + MDN network: its config and its mixture's log-likelihood (forcemodel/net.py)."""

from __future__ import annotations

import math

import pytest
import torch

from common.errors import ModelError
from common.forcemodel.net import NetConfig
from tests.support.forcemodel import tiny_net


@pytest.mark.parametrize(
    ("key", "value"),
    [("hidden", 0), ("layers", 9), ("components", "5"), ("window", 1), ("input_dim", True)],
)
def test_net_config_rejects_bad_values_naming_the_key_and_range(key, value):
    with pytest.raises(ModelError, match=rf"architecture\.{key} = .*expected an int in \["):
        NetConfig(**{key: value})


def test_log_prob_equals_a_direct_mixture_computation_in_physical_units():
    net = tiny_net()
    c = net.config
    g = torch.Generator().manual_seed(7)
    v = torch.randn(5, c.window, 6, generator=g) * 0.1
    f = torch.randn(5, c.window, 3, generator=g) * 3.0 + 10.0
    with torch.no_grad():
        h, _ = net.gru((v - net.in_mean) / net.in_std)
        out = net.head(h)  # (B, L, K(1 + 2D))
        k, d = c.components, c.output_dim
        logits = out[..., :k]
        mu = out[..., k : k + k * d].reshape(5, c.window, k, d)
        sigma = (
            out[..., k + k * d :]
            .reshape(5, c.window, k, d)
            .clamp(math.log(1e-3), math.log(1e2))
            .exp()
        )
        f_n = (f - net.out_mean) / net.out_std
        per_comp = torch.distributions.Normal(mu, sigma).log_prob(f_n[..., None, :]).sum(-1)
        direct = torch.logsumexp(torch.log_softmax(logits, -1) + per_comp, -1)
        direct = direct - torch.log(net.out_std).sum()  # density of f, not of f_n
        got = net.log_prob(v, f)
    assert got.shape == (5, c.window)
    assert torch.log(net.out_std).sum() > 1.0  # the correction is not negligible here
    torch.testing.assert_close(got, direct, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net.window_score(v, f), direct.sum(-1), rtol=1e-5, atol=1e-4)


def test_log_prob_integrates_to_one_over_the_physical_force():
    """exp(log_prob) is a density in N⁻¹ (1-D output): its integral over f is 1."""
    net = tiny_net(output_dim=1)
    v = torch.randn(1, net.config.window, 6, generator=torch.Generator().manual_seed(3)) * 0.1
    grid = torch.linspace(-60.0, 80.0, 40001)  # f [N]; out_std ≈ 4 N, mixture well inside
    with torch.no_grad():
        lp = net.log_prob(v.expand(grid.numel(), -1, -1), grid[:, None, None].expand(-1, 4, 1))
    integral = torch.trapezoid(lp.exp().double(), grid.double(), dim=0)  # (L,)
    torch.testing.assert_close(integral, torch.ones_like(integral), rtol=0, atol=1e-4)
