"""Contrastive Divergence Loss (Do et al., ICRA 2024), as docs/DESIGN.md describes it.

The Siamese pair is a backbone b (aggregated with the neighbours) and a sub-network s
(kept in the silo). With f = sigmoid of the scalar steering output and H the Bernoulli
KL divergence (Eq. 3-5 of the paper, read as a true divergence so it is never negative):

    L_b = L_lr(b(x), y) + beta * H(f(b(x)), f(s(x)).detach())    -> updates b only
    L_s = (1 - beta)   * H(f(s(x)), f(b(x)).detach())             -> updates s only

In round 0 both CDL terms are off; the sub-network then becomes a copy of the backbone
(``[train] cdl_sub_init``). The paper leaves f, the layer H applies to and beta's place
open, so the other honest readings are options of the same loss (docs/METHODS.md):
where H applies (:data:`CDL_ON`), what H is (:func:`divergence`), the weight on the
backbone's term (:func:`cdl_weights`) and what the sub-network is (``sub``, in
learn/methods/cdl.py). :func:`cdl_terms` assembles any of them; :func:`cdl_losses` is the
default reading on steering outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fedcdl.learn.method import torch  # imported on first use: the method registry reads this file without torch

_EPS = 1e-6
CDL_ON = ("output", "features", "projection")
SIGMA_EMA_RATE = 0.1   # gaussian: sigma^2 <- (1 - rate) sigma^2 + rate * batch MSE of the backbone
SIGMA2_FLOOR = 1e-4    # gaussian: sigma^2 never below this (a perfect fit would divide by ~0)


def bernoulli_kl(p: torch.Tensor, q: torch.Tensor, eps: float = _EPS) -> torch.Tensor:
    """Batch mean of KL(Bern(p) || Bern(q)); both clamped to [eps, 1-eps] so it is finite and >= 0."""
    p = p.clamp(eps, 1.0 - eps)
    q = q.clamp(eps, 1.0 - eps)
    kl = p * (torch.log(p) - torch.log(q)) + (1.0 - p) * (torch.log1p(-p) - torch.log1p(-q))
    return kl.clamp_min(0.0).mean()


def regression_loss(prediction: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """L_lr: MSE by default (the paper's code), MAE on request."""
    if kind == "mse":
        return torch.mean((prediction - target) ** 2)
    if kind == "mae":
        return torch.mean(torch.abs(prediction - target))
    raise ValueError(f"unknown regression loss {kind!r}; choose mse or mae")


@dataclass(frozen=True)
class BetaSchedule:
    """beta per round: constant, or decayed linearly / exponentially towards ``final``."""

    initial: float = 0.5
    kind: str = "constant"  # constant | linear | exp
    final: float = 0.0
    rounds: int = 1
    rate: float = 0.97

    def __post_init__(self) -> None:
        if not 0.0 <= self.initial <= 1.0 or not 0.0 <= self.final <= 1.0:
            raise ValueError(f"beta must lie in [0, 1]: initial={self.initial}, final={self.final}")
        if self.kind not in ("constant", "linear", "exp"):
            raise ValueError(f"unknown beta schedule {self.kind!r}; choose constant, linear or exp")

    def at(self, round_k: int) -> float:
        if self.kind == "constant":
            return self.initial
        if self.kind == "linear":
            frac = min(1.0, round_k / max(1, self.rounds - 1))
            return self.initial + (self.final - self.initial) * frac
        return self.final + (self.initial - self.final) * math.pow(self.rate, round_k)


@dataclass
class CdlTerms:
    total: torch.Tensor
    backbone_loss: torch.Tensor
    sub_network_loss: torch.Tensor
    regression: torch.Tensor
    divergence: torch.Tensor


def cdl_losses(backbone_out: torch.Tensor, sub_out: torch.Tensor, target: torch.Tensor,
               beta: float, cdl_on: bool = True, regression: str = "mse") -> CdlTerms:
    """L_b and L_s of the default reading (Bernoulli KL of sigmoids of the steering outputs).
    Their sum can be back-propagated once: each network only receives the gradient of its
    own term because the other side is detached."""
    if not cdl_on:
        l_lr = regression_loss(backbone_out, target, regression)
        zero = backbone_out.new_zeros(())
        return CdlTerms(l_lr, l_lr, zero, l_lr, zero)
    views = PairViews(backbone_out, backbone_out, sub_out.detach(), sub_out, sub_out, backbone_out.detach())
    return cdl_terms(views, target, beta, regression=regression)


# -- the readings ------------------------------------------------------------------------------
def gaussian_divergence(trained: torch.Tensor, target: torch.Tensor, sigma2: float) -> torch.Tensor:
    """The Gaussian reading of H: mean over batch (and dimensions) of (a - b)^2 / (2 sigma^2),
    the KL between two Gaussians of equal variance sigma^2 centred on a and b."""
    return torch.mean((trained - target) ** 2) / (2.0 * max(float(sigma2), SIGMA2_FLOOR))


def softmax_kl(trained: torch.Tensor, target: torch.Tensor, temperature: float) -> torch.Tensor:
    """Distillation's H (Hinton et al.): T^2 KL(softmax(target/T) || softmax(trained/T)) over
    the last dimension, batch mean; ``target`` is the teacher, as in knowledge distillation."""
    if trained.dim() < 2 or trained.shape[-1] < 2:
        raise ValueError("softmax KL needs vectors of at least 2 entries (features or projection)")
    log_q = torch.log_softmax(trained / temperature, dim=-1)
    log_p = torch.log_softmax(target / temperature, dim=-1)
    kl = torch.sum(log_p.exp() * (log_p - log_q), dim=-1)
    return temperature * temperature * kl.mean()


def divergence(kind: str, trained: torch.Tensor, target: torch.Tensor, *, sigma2: float = 1.0,
               temperature: float = 1.0) -> torch.Tensor:
    """H(trained, target) of ``[train] cdl_divergence``; only ``trained`` should carry gradient."""
    if kind == "bernoulli":
        return bernoulli_kl(torch.sigmoid(trained), torch.sigmoid(target))
    if kind == "gaussian":
        return gaussian_divergence(trained, target, sigma2)
    if kind == "softmax":
        return softmax_kl(trained, target, temperature)
    raise ValueError(f"unknown CDL divergence {kind!r}; choose bernoulli, gaussian or softmax")


def cdl_weights(beta: float, weight: str = "beta", lam: float = 1.0) -> tuple[float, float]:
    """(weight of the backbone's H, weight of the sub-network's H): beta and 1 - beta (Eq. 3,
    4), or 1 and 1 - beta (``one``: Eq. 10 has no beta on the backbone's term); both times lambda."""
    if weight == "beta":
        return lam * beta, lam * (1.0 - beta)
    if weight == "one":
        return lam, lam * (1.0 - beta)
    raise ValueError(f"unknown CDL weight {weight!r}; choose beta or one")


def random_projection(features: int, dim: int, seed: int) -> torch.Tensor:
    """The fixed (features x dim) Gaussian projection of ``cdl_on = "projection"``: entries
    N(0, 1/dim), drawn from ``seed`` alone, so every silo and both networks share it and
    nothing about it is trained, stored or sent (Johnson-Lindenstrauss: distances survive)."""
    generator = torch.Generator().manual_seed(int(seed) * 1_000_003 + 43)
    return torch.randn(features, dim, generator=generator, dtype=torch.float32) / math.sqrt(dim)


def residual_variance(previous: float | None, prediction: torch.Tensor, target: torch.Tensor,
                      rate: float = SIGMA_EMA_RATE) -> float:
    """The running sigma^2 of the Gaussian reading: the backbone's batch MSE (whatever L_lr
    is), the first batch's as is, then an exponential moving average with ``rate``."""
    mse = float(torch.mean((prediction.detach().float() - target.float()) ** 2))
    return mse if previous is None else (1.0 - rate) * previous + rate * mse


@dataclass
class PairViews:
    """What one CDL step computed of the Siamese pair on a batch.

    ``backbone_h``/``sub_h``: what H reads of each network (output, features or projection),
    with gradient; ``sub_target``/``backbone_target``: the other network's view, detached
    (train or eval mode). ``sub_out``/``sub_h`` are None when the sub-network is not trained."""

    backbone_out: torch.Tensor
    backbone_h: torch.Tensor
    sub_target: torch.Tensor
    sub_out: torch.Tensor | None = None
    sub_h: torch.Tensor | None = None
    backbone_target: torch.Tensor | None = None


def cdl_terms(views: PairViews, target: torch.Tensor, beta: float, *, divergence_kind: str = "bernoulli",
              weight: str = "beta", lam: float = 1.0, expert: bool = False, sigma2: float = 1.0,
              temperature: float = 1.0, regression: str = "mse") -> CdlTerms:
    """L_b = L_lr(b) + w_b H(b, s.detach()) and, when the sub-network is trained,
    L_s = [L_lr(s) if expert] + w_s H(s, b.detach()), with (w_b, w_s) from :func:`cdl_weights`."""
    w_b, w_s = cdl_weights(beta, weight, lam)
    h = dict(sigma2=sigma2, temperature=temperature)
    l_lr = regression_loss(views.backbone_out, target, regression)
    h_b = divergence(divergence_kind, views.backbone_h, views.sub_target.detach(), **h)
    l_b = l_lr + w_b * h_b
    if views.sub_h is None:
        l_s = l_b.new_zeros(())
    else:
        assert views.backbone_target is not None
        l_s = w_s * divergence(divergence_kind, views.sub_h, views.backbone_target.detach(), **h)
        if expert:
            assert views.sub_out is not None
            l_s = regression_loss(views.sub_out, target, regression) + l_s
    return CdlTerms(l_b + l_s, l_b, l_s, l_lr, h_b.detach())
