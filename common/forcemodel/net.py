"""Bi-GRU + mixture density network over a window of tool-frame velocities.

For a window of L samples of the tool-frame twist v (L, 6) the network outputs, at every step of
the window, a K-component Gaussian mixture with diagonal covariance over the tool-frame force
f (L, 3) (paper, eq. "NLL"). Inputs and outputs are normalised inside the model with constants
fitted on the training data and stored with the weights, so callers always pass and receive
physical units [m/s, rad/s, N].

The log-density is reported in physical units: log p(f) = log p_n((f − μ_f)/σ_f) − Σ log σ_f.
That makes scores of models with different normalisations comparable, which the sum rule needs.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from common.errors import ModelError

_LOG_SIGMA_MIN = math.log(1e-3)  # in normalised units: σ ≥ 0.1 % of the training spread
_LOG_SIGMA_MAX = math.log(1e2)


@dataclass(frozen=True)
class NetConfig:
    """Architecture of one force model.

    input_dim: features per sample (default 6: the tool-frame twist vx, vy, vz, wx, wy, wz).
    output_dim: predicted features per sample (default 3: the tool-frame force fx, fy, fz).
    hidden: GRU hidden units per direction.
    layers: stacked GRU layers.
    components: K, Gaussians in the mixture.
    window: L, samples per window (paper: 20).
    sigma_floor_n: least standard deviation of every predicted force component [N] (0 = none).
        A simulated F/T signal averaged over a sample period is nearly noise-free (σ ≈ 0.01 N
        on flat), and a model that believes it assigns any small, harmless deviation — a
        surface it was not trained on — a hopeless likelihood; no real F/T sensor and force
        loop repeats to better than a few tenths of a newton. Stored in the manifest.
    sigma_floor_share: a floor proportional to the commanded force as well: every σ of a
        sample is at least ``sigma_floor_share · |f_target_n|`` of that sample (0 = none), so
        that what is one tolerance at 10 N is the same share of it at 30 N (the friction and
        the force ripple grow with the force). Such a model's log-likelihood is that of the
        force measured in units of its floor, s = max(floor_n, share·|f_target|) / floor_n per
        sample (:meth:`ForceNet.scale_correction`): a prediction at its floor scores the same
        at every force, so one reference serves every force of the envelope.
    target_input: the input column holding ``f_target_n`` (−1: none; needed by
        ``sigma_floor_share``).
    """

    input_dim: int = 6
    output_dim: int = 3
    hidden: int = 64
    layers: int = 2
    components: int = 5
    window: int = 20
    sigma_floor_n: float = 0.0
    sigma_floor_share: float = 0.0
    target_input: int = -1

    def __post_init__(self) -> None:
        limits = {
            "input_dim": (1, 64),
            "output_dim": (1, 16),
            "hidden": (1, 1024),
            "layers": (1, 8),
            "components": (1, 64),
            "window": (2, 1000),
        }
        for name, (lo, hi) in limits.items():
            v = getattr(self, name)
            if type(v) is not int or not lo <= v <= hi:
                raise ModelError(f"architecture.{name} = {v!r}: expected an int in [{lo}, {hi}]")
        f = self.sigma_floor_n
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0 <= f <= 100:
            raise ModelError(f"architecture.sigma_floor_n = {f!r}: expected a number in [0, 100] N")
        a = self.sigma_floor_share
        if isinstance(a, bool) or not isinstance(a, int | float) or not 0 <= a <= 1:
            raise ModelError(f"architecture.sigma_floor_share = {a!r}: expected a number in [0, 1]")
        t = self.target_input
        if type(t) is not int or not -1 <= t < self.input_dim:
            raise ModelError(
                f"architecture.target_input = {t!r}: expected -1 or an input column "
                f"(0 to {self.input_dim - 1})"
            )
        if a > 0 and t < 0:
            raise ModelError(
                "architecture.sigma_floor_share needs the commanded force among the inputs "
                "(target_input)"
            )

    def as_dict(self) -> dict:
        """Plain values for the manifest."""
        return asdict(self)


class ForceNet(nn.Module):
    """The network. Call :meth:`log_prob`, :meth:`window_score` or :meth:`predict`.

    Buffers ``in_mean``, ``in_std`` (input_dim,) and ``out_mean``, ``out_std`` (output_dim,) hold
    the normalisation; they travel in the safetensors file with the weights.
    """

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.gru = nn.GRU(
            c.input_dim, c.hidden, num_layers=c.layers, batch_first=True, bidirectional=True
        )
        # Per step and component: a mixture logit, D means and D log-sigmas.
        self.head = nn.Linear(2 * c.hidden, c.components * (1 + 2 * c.output_dim))
        self.register_buffer("in_mean", torch.zeros(c.input_dim))
        self.register_buffer("in_std", torch.ones(c.input_dim))
        self.register_buffer("out_mean", torch.zeros(c.output_dim))
        self.register_buffer("out_std", torch.ones(c.output_dim))

    def set_normalisation(self, v: torch.Tensor, f: torch.Tensor) -> None:
        """Fit the normalisation on training samples v (N, input_dim) and f (N, output_dim).

        A feature that never varies gets std 1 (it carries no information, and dividing by a
        tiny spread would turn noise into huge inputs)."""
        with torch.no_grad():
            for x, mean, std in ((v, self.in_mean, self.in_std), (f, self.out_mean, self.out_std)):
                m, s = x.mean(dim=0), x.std(dim=0)
                mean.copy_(m)
                std.copy_(torch.where(s > 1e-6, s, torch.ones_like(s)))

    def mixture(self, v: torch.Tensor) -> MixtureSameFamily:
        """Mixture over the *normalised* force at each step; v (B, L, input_dim) physical."""
        c = self.config
        h, _ = self.gru((v - self.in_mean) / self.in_std)  # (B, L, 2H)
        out = self.head(h)  # (B, L, K·(1 + 2D))
        k, d = c.components, c.output_dim
        logits = out[..., :k]
        mu = out[..., k : k + k * d].reshape(*out.shape[:-1], k, d)
        log_sigma = out[..., k + k * d :].reshape(*out.shape[:-1], k, d)
        log_sigma = log_sigma.clamp(_LOG_SIGMA_MIN, _LOG_SIGMA_MAX)
        if c.sigma_floor_share > 0:
            # The floor of each sample: max(floor_n, share · |f_target|) [N], (B, L, 1).
            target = v[..., c.target_input : c.target_input + 1].abs() * c.sigma_floor_share
            floor_n = torch.maximum(target, torch.full_like(target, c.sigma_floor_n))
            floor = torch.log(floor_n / self.out_std)  # (B, L, D)
            log_sigma = torch.maximum(log_sigma, floor.unsqueeze(-2))
        elif c.sigma_floor_n > 0:
            # σ_phys = out_std · exp(log σ) ≥ floor  ⇔  log σ ≥ log(floor / out_std)
            floor = torch.log(c.sigma_floor_n / self.out_std)  # (D,)
            log_sigma = torch.maximum(log_sigma, floor)
        comp = Independent(Normal(mu, log_sigma.exp()), 1)
        return MixtureSameFamily(Categorical(logits=logits), comp)

    def scale_correction(self, v: torch.Tensor) -> torch.Tensor | float:
        """What :meth:`log_prob` adds to the physical log-density per step (B, L): D·log s,
        s = max(floor_n, share·|f_target|) / floor_n (``NetConfig.sigma_floor_share``); 0.0
        for a model without a floor share."""
        c = self.config
        if c.sigma_floor_share <= 0:
            return 0.0
        # In float64, as the served graph's closed form (onnxnet) computes it.
        share = v[..., c.target_input].double().abs() * c.sigma_floor_share
        floor_n = max(c.sigma_floor_n, 1e-6)
        return c.output_dim * torch.log(torch.clamp(share / floor_n, min=1.0))

    def log_prob(self, v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """log p(f_t | v window) per step (B, L), physical units [log 1/N³ for 3-D force]
        (a model with a floor share: of the force in units of its floor, ``NetConfig``).

        v: (B, L, input_dim) [m/s, rad/s]; f: (B, L, output_dim) [N].
        """
        mix = self.mixture(v)
        f_n = (f - self.out_mean) / self.out_std
        return mix.log_prob(f_n) - torch.log(self.out_std).sum() + self.scale_correction(v)

    def window_score(self, v: torch.Tensor, f: torch.Tensor, samples: int = 0) -> torch.Tensor:
        """The score (B,): Σ of log p(f_t | V) over the judged steps (:func:`judged_score`);
        ``samples = 0`` is the paper's, the whole force window."""
        return judged_score(self.log_prob(v, f), samples)

    def predict(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and standard deviation (B, L, output_dim) of the predicted force [N]."""
        mix = self.mixture(v)
        mean = mix.mean * self.out_std + self.out_mean
        std = mix.variance.sqrt() * self.out_std
        return mean, std


def judged_score(step_log_p, samples: int = 0):
    """Σ of the per-step log-likelihoods ``step_log_p`` (..., L) over the judged steps: the
    newest ``samples`` of the window, all L when ``samples`` is 0 (the paper's window score).
    A torch tensor or a numpy array; the result is of the same kind.

    The network sees the whole velocity window either way; judging only the newest samples
    counts each force sample once as the window slides by one sample period, instead of L
    times with predictions from every position in the window (``docs/supervisor.md``).
    """
    length = step_log_p.shape[-1]
    if not 0 <= samples <= length:
        raise ModelError(f"samples = {samples}: expected 0 (whole window) to {length}")
    return step_log_p[..., -samples if samples else 0 :].sum(-1)


def nll_loss(net: ForceNet, v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Training loss: mean negative log-likelihood per step (the paper's NLL, averaged).

    Averaged over steps rather than summed so the learning rate does not depend on the batch
    size or the window length; the minimiser is the same.
    """
    return -net.log_prob(v, f).mean()
